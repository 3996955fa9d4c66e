// The client side of surfgrindd's gRPC API for the CLI's client subcommands: the channel (TLS,
// token, message limits, deadlines), gRPC statuses as exit codes, SHA-256 for the transfers, and
// the human summaries of the daemon's answers. Private to service/cli.
#pragma once

#include "surfgrind/service/grpc_code_name.h"

#include <grpcpp/grpcpp.h>

#include <cstdint>
#include <memory>
#include <string>
#include <string_view>

#include "cli/commands.h"
#include "surfgrind/v1/service.grpc.pb.h"

namespace surfgrind::cli {

// Both directions: results and artefacts of large models are far over gRPC's 4 MiB default,
// and the daemon's own limit defaults to 64 MiB.
inline constexpr int kMaxMessageBytes = 64 << 20;
// Unary calls get this deadline unless --timeout-s says otherwise; streams (uploads, downloads,
// watching) get none, since their length depends on the file or the job.
inline constexpr double kDefaultUnaryTimeoutS = 60;

// One connection to surfgrindd and what every call on it carries.
class Client {
 public:
  // Reads the TLS files (NOT_FOUND naming the flag) and creates the channel; connecting is lazy,
  // so an unreachable daemon shows up as UNAVAILABLE on the first call.
  explicit Client(const ConnectionOptions& options);

  // Adds the bearer token and the deadline to a call's context.
  void Prepare(grpc::ClientContext& context, bool streaming) const;
  // Throws RpcError for a failed status; `method` and the server go into transport errors.
  void Check(const grpc::Status& status, const char* method) const;

  // A unary call: `call(context, response)` invokes the stub.
  template <class Response, class Call>
  Response Unary(const char* method, Call&& call) const {
    grpc::ClientContext context;
    Prepare(context, false);
    Response response;
    Check(call(&context, &response), method);
    return response;
  }

  v1::WorkpieceService::Stub& workpieces() const { return *workpieces_; }
  v1::CellService::Stub& cells() const { return *cells_; }
  v1::JobService::Stub& jobs() const { return *jobs_; }
  v1::ErrorQueryService::Stub& queries() const { return *queries_; }
  v1::ReleaseService::Stub& releases() const { return *releases_; }
  v1::PlcProgramService::Stub& plc_programs() const { return *plc_programs_; }
  v1::LiveService::Stub& live() const { return *live_; }
  const ConnectionOptions& options() const { return options_; }

 private:
  ConnectionOptions options_;
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<v1::WorkpieceService::Stub> workpieces_;
  std::unique_ptr<v1::CellService::Stub> cells_;
  std::unique_ptr<v1::JobService::Stub> jobs_;
  std::unique_ptr<v1::ErrorQueryService::Stub> queries_;
  std::unique_ptr<v1::ReleaseService::Stub> releases_;
  std::unique_ptr<v1::PlcProgramService::Stub> plc_programs_;
  std::unique_ptr<v1::LiveService::Stub> live_;
};

// gRPC's name of a status code ("FAILED_PRECONDITION").
using service::GrpcCodeName;

// Incremental SHA-256 (OpenSSL), as lowercase hex: the form the API's checksums take.
class Sha256 {
 public:
  Sha256();
  ~Sha256();
  Sha256(const Sha256&) = delete;
  Sha256& operator=(const Sha256&) = delete;
  void Update(std::string_view bytes);
  std::string HexDigest();  // once, at the end

 private:
  void* ctx_;  // EVP_MD_CTX, kept out of this header
};

// The exit status a finished job stands for: 0 PASS, 7 REJECTED or CANCELLED, 10 FAILED.
int ExitCodeForJob(const v1::JobSnapshot& job);

// Proto JSON on one line (for streams: one message per line) or indented (one message).
std::string JsonLine(const google::protobuf::Message& message);

// Human summaries, on stdout.
std::string FormatUnixMs(int64_t unix_ms);   // "2024-05-01 12:34:56Z" (UTC), "-" for 0
std::string ShortId(const std::string& id);  // the first 12 characters of a hash
void PrintSnapshot(const v1::JobSnapshot& s);
void PrintResult(const v1::GetResultResponse& r);
// One line of progress: "[#####.....] 1234/5000 points  eta 3.2 s  removed ... max err ...";
// bar_width 0 leaves the bar out (for logs).
std::string ProgressLine(const v1::JobSnapshot& s, int bar_width);
// The final line of a watch: "job j-... SUCCEEDED, verdict PASS, ...".
std::string FinalLine(const v1::JobSnapshot& s);

}  // namespace surfgrind::cli
