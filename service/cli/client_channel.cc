// The CLI's connection to surfgrindd, gRPC statuses as exit codes, and SHA-256.
#include <google/protobuf/util/json_util.h>
#include <openssl/evp.h>

#include <chrono>
#include <fstream>
#include <sstream>

#include "cli/client.h"
#include "surfgrind/service/exit_codes.h"
#include "surfgrind/sim/error.h"

namespace surfgrind::cli {
namespace {

std::string ReadPem(const std::string& path, const std::string& flag) {
  std::ifstream in(path, std::ios::binary);
  if (!in) throw Error(ErrorCode::kNotFound, flag, "cannot read '" + path + "'");
  std::ostringstream text;
  text << in.rdbuf();
  return text.str();
}

}  // namespace

const char* RpcError::code_name() const { return GrpcCodeName(grpc_code_); }

int RpcError::exit_code() const {
  // The codes that surfgrind's own errors share with gRPC map through the one table of exit
  // codes; a deadline is a daemon that did not answer in time, as good as unreachable.
  switch (static_cast<grpc::StatusCode>(grpc_code_)) {
    case grpc::StatusCode::INVALID_ARGUMENT:
    case grpc::StatusCode::NOT_FOUND:
    case grpc::StatusCode::RESOURCE_EXHAUSTED:
    case grpc::StatusCode::FAILED_PRECONDITION:
    case grpc::StatusCode::UNAVAILABLE:
    case grpc::StatusCode::UNAUTHENTICATED:
    case grpc::StatusCode::PERMISSION_DENIED:
      return service::ExitCodeFor(static_cast<ErrorCode>(grpc_code_));
    case grpc::StatusCode::DEADLINE_EXCEEDED:
      return service::kExitUnavailable;
    default:
      return service::kExitInternal;
  }
}

Client::Client(const ConnectionOptions& options) : options_(options) {
  if (options_.server.empty()) ThrowInvalid("--server", "is empty; expected HOST:PORT");
  if (options_.tls_cert_file.empty() != options_.tls_key_file.empty()) {
    ThrowInvalid(options_.tls_cert_file.empty() ? "--tls-cert" : "--tls-key",
                 "is required with " +
                     std::string(options_.tls_cert_file.empty() ? "--tls-key" : "--tls-cert") +
                     " (a client certificate and its key go together)");
  }
  std::shared_ptr<grpc::ChannelCredentials> credentials;
  if (!options_.tls_ca_file.empty() || !options_.tls_cert_file.empty()) {
    grpc::SslCredentialsOptions tls;
    // An empty root set means the system's roots, which is what a CA-less mTLS setup wants.
    if (!options_.tls_ca_file.empty())
      tls.pem_root_certs = ReadPem(options_.tls_ca_file, "--tls-ca");
    if (!options_.tls_cert_file.empty()) {
      tls.pem_cert_chain = ReadPem(options_.tls_cert_file, "--tls-cert");
      tls.pem_private_key = ReadPem(options_.tls_key_file, "--tls-key");
    }
    credentials = grpc::SslCredentials(tls);
  } else {
    credentials = grpc::InsecureChannelCredentials();
  }
  grpc::ChannelArguments args;
  args.SetMaxReceiveMessageSize(kMaxMessageBytes);
  args.SetMaxSendMessageSize(kMaxMessageBytes);
  // Watching a queued job can mean minutes without a message; pings keep NATs and proxies from
  // dropping the stream (the daemon allows one every 10 s).
  args.SetInt(GRPC_ARG_KEEPALIVE_TIME_MS, 30000);
  args.SetInt(GRPC_ARG_KEEPALIVE_TIMEOUT_MS, 10000);
  channel_ = grpc::CreateCustomChannel(options_.server, credentials, args);
  workpieces_ = v1::WorkpieceService::NewStub(channel_);
  cells_ = v1::CellService::NewStub(channel_);
  plc_programs_ = v1::PlcProgramService::NewStub(channel_);
  live_ = v1::LiveService::NewStub(channel_);
  jobs_ = v1::JobService::NewStub(channel_);
  queries_ = v1::ErrorQueryService::NewStub(channel_);
  releases_ = v1::ReleaseService::NewStub(channel_);
}

void Client::Prepare(grpc::ClientContext& context, bool streaming) const {
  // Metadata rather than call credentials: gRPC refuses call credentials on an insecure
  // channel, and the daemon's loopback development mode is one.
  if (!options_.token.empty()) context.AddMetadata("authorization", "Bearer " + options_.token);
  const double timeout_s =
      options_.timeout_s < 0 ? (streaming ? 0 : kDefaultUnaryTimeoutS) : options_.timeout_s;
  if (timeout_s > 0) {
    context.set_deadline(std::chrono::system_clock::now() +
                         std::chrono::microseconds(static_cast<int64_t>(timeout_s * 1e6)));
  }
}

void Client::Check(const grpc::Status& status, const char* method) const {
  if (status.ok()) return;
  std::string message = status.error_message();
  if (message.empty()) message = GrpcCodeName(status.error_code());
  // Transport failures name no field; say which daemon and which call they are about.
  if (status.error_code() == grpc::StatusCode::UNAVAILABLE ||
      status.error_code() == grpc::StatusCode::DEADLINE_EXCEEDED) {
    message += " (" + std::string(method) + " on surfgrindd at " + options_.server + ")";
  }
  throw RpcError(static_cast<int>(status.error_code()), message);
}

Sha256::Sha256() : ctx_(EVP_MD_CTX_new()) {
  if (!ctx_ || EVP_DigestInit_ex(static_cast<EVP_MD_CTX*>(ctx_), EVP_sha256(), nullptr) != 1) {
    throw Error(ErrorCode::kInternal, "sha256", "OpenSSL cannot start a SHA-256");
  }
}

Sha256::~Sha256() { EVP_MD_CTX_free(static_cast<EVP_MD_CTX*>(ctx_)); }

void Sha256::Update(std::string_view bytes) {
  if (EVP_DigestUpdate(static_cast<EVP_MD_CTX*>(ctx_), bytes.data(), bytes.size()) != 1) {
    throw Error(ErrorCode::kInternal, "sha256", "OpenSSL failed to hash");
  }
}

std::string Sha256::HexDigest() {
  unsigned char digest[EVP_MAX_MD_SIZE];
  unsigned int n = 0;
  if (EVP_DigestFinal_ex(static_cast<EVP_MD_CTX*>(ctx_), digest, &n) != 1) {
    throw Error(ErrorCode::kInternal, "sha256", "OpenSSL failed to finish the hash");
  }
  static const char kHex[] = "0123456789abcdef";
  std::string hex;
  for (unsigned int k = 0; k < n; ++k) {
    hex += kHex[digest[k] >> 4];
    hex += kHex[digest[k] & 15];
  }
  return hex;
}

int ExitCodeForJob(const v1::JobSnapshot& job) {
  switch (job.state()) {
    case v1::SUCCEEDED:
      if (job.verdict() == v1::PASS) return service::kExitOk;
      if (job.verdict() == v1::REJECTED) return service::kExitRejected;
      return service::kExitInternal;  // a finished job without a verdict is the daemon's bug
    case v1::CANCELLED:
      return service::kExitRejected;
    case v1::FAILED:
      return service::kExitJobFailed;
    default:
      return service::kExitInternal;  // not finished: the callers only ask about final states
  }
}

std::string JsonLine(const google::protobuf::Message& message) {
  google::protobuf::util::JsonPrintOptions options;
  options.add_whitespace = false;
  options.always_print_primitive_fields = true;
  std::string out;
  const auto status = google::protobuf::util::MessageToJsonString(message, &out, options);
  if (!status.ok()) {
    throw Error(ErrorCode::kInternal, message.GetTypeName(),
                "cannot be written as JSON: " + std::string(status.message()));
  }
  return out + "\n";
}

}  // namespace surfgrind::cli
