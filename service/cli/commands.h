// Subcommands of the `surfgrind` CLI.
#pragma once

#include <CLI/CLI.hpp>
#include <cstdint>
#include <stdexcept>
#include <string>
#include <vector>

namespace surfgrind::cli {

struct ModelOptions {
  std::string job_path;
  std::string out_dir;
  bool json = false;   // print the report JSON on stdout instead of the summary
  bool quiet = false;  // print nothing on success
  int image_width_px = 1280, image_height_px = 800;
};

// `surfgrind model JOB.json --out DIR`: builds the surfel model and writes report.json,
// surfels.ply and error_map.png into DIR. Returns the process exit code.
void AddModelCommand(CLI::App& app, ModelOptions& options);
int RunModel(const ModelOptions& options);

struct SimulateOptions {
  std::string job_path;
  std::string out_dir;
  std::vector<int> trace;    // contact points (after densification) to trace
  int snapshot_every = 0;    // error-map snapshots every N points (0: none)
  int progress_every = 100;  // online assessment every N points
  bool json = false;
  bool quiet = false;
  bool exit_by_verdict = false;  // exit 7 when the verdict is REJECTED (default: 0 either way)
};

// `surfgrind simulate JOB.json --out DIR [--trace K,...] [--snapshot-every N]`.
void AddSimulateCommand(CLI::App& app, SimulateOptions& options);
int RunSimulate(const SimulateOptions& options);

// Prepares an offline subcommand's output folder before any work is done: creates `dir` (the
// value of the option `flag`) and `subdirs` inside it, and checks that a file can be created in
// each. Throws surfgrind::Error (INVALID_ARGUMENT, exit 3) naming the path and the system's reason,
// and saying so when a file is in the way of a folder.
void PrepareOutputDir(const std::string& flag, const std::string& dir,
                      const std::vector<std::string>& subdirs = {});

// How the client subcommands reach surfgrindd; every one of them takes these flags.
struct ConnectionOptions {
  std::string server;  // HOST:PORT; default $SURFGRIND_SERVER, else 127.0.0.1:50051
  std::string token;   // default $SURFGRIND_TOKEN; sent as `authorization: Bearer <token>`
  std::string tls_ca_file, tls_cert_file, tls_key_file;  // PEM; any of them turns TLS on
  double timeout_s = -1;  // per-RPC deadline in s; < 0: unset (see client.h), 0: none
  bool json = false;      // print proto JSON instead of the human summary
};

// The client subcommands' flags (only the parsed subcommand's are set).
struct ClientOptions {
  ConnectionOptions connection;
  std::string job_path;  // submit, workpieces upload, cells put
  std::string job_id;    // watch, result, query, release, jobs cancel|show
  // submit
  std::string workpiece_id, cell, idempotency_key;
  bool watch = false, wait = false;
  // watch (and submit --watch/--wait)
  uint32_t interval_ms = 0;
  // result
  std::string out_dir;
  // query
  std::vector<std::string> at;
  bool stats = false, regions = false;
  std::string box;
  std::vector<uint32_t> patch_ids;
  uint32_t bins = 0;
  // release
  std::string sha256;
  bool audit = false, link_status = false;
  // jobs
  std::string state, workpiece_filter, page_token;
  uint32_t limit = 0;
  // cells, workpieces
  std::string name, id;
  uint32_t version = 0;
  // plc
  uint32_t number = 0;
};

// `surfgrind submit|watch|result|query|release|jobs|cells|workpieces|plc|live`: the daemon's
// client.
void AddClientCommands(CLI::App& app, ClientOptions& options);
// Runs the client subcommand that `app` parsed and sets *exit_code; false if none was parsed.
bool RunClientCommand(const CLI::App& app, const ClientOptions& options, int* exit_code);

// A failed call to surfgrindd: the gRPC status code (gRPC's numbering) and message.
class RpcError : public std::runtime_error {
 public:
  RpcError(int grpc_code, const std::string& message)
      : std::runtime_error(message), grpc_code_(grpc_code) {}
  int grpc_code() const { return grpc_code_; }
  const char* code_name() const;  // "NOT_FOUND"
  int exit_code() const;          // see the exit codes in the --help footer

 private:
  int grpc_code_;
};

}  // namespace surfgrind::cli
