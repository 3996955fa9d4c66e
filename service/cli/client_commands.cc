// The CLI's client subcommands: surfgrindd's gRPC API (proto/surfgrind/v1/service.proto) from
// the command line. Job files are read and their files uploaded here; everything else the daemon
// validates, and its status becomes the exit code.
#include <google/protobuf/struct.pb.h>
#include <google/protobuf/util/json_util.h>
#include <unistd.h>

#include <algorithm>
#include <cctype>
#include <cinttypes>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <optional>
#include <sstream>

#include "cli/client.h"
#include "cli/commands.h"
#include "surfgrind/service/exit_codes.h"
#include "surfgrind/service/job.h"
#include "surfgrind/service/report.h"
#include "surfgrind/sim/error.h"
#include "surfgrind/sim/io/atomic_file.h"

namespace surfgrind::cli {
namespace {

namespace fs = std::filesystem;

constexpr size_t kChunkBytes = 1 << 20;  // what the daemon sends, and what we send it
constexpr int kBarWidth = 30;

constexpr const char* kExitCodesFooter =
    "Exit codes:\n"
    "  0   ok; for submit --wait and result: the job passed (verdict PASS)\n"
    "  1   internal error, or an unexpected gRPC status\n"
    "  2   bad command line\n"
    "  3   invalid job, file or request (INVALID_ARGUMENT)\n"
    "  4   no such file, job, workpiece or cell (NOT_FOUND)\n"
    "  5   over a size or queue limit (RESOURCE_EXHAUSTED)\n"
    "  6   refused in the current state, e.g. releasing a rejected job (FAILED_PRECONDITION)\n"
    "  7   submit --wait, result: the verdict is REJECTED, or the job was cancelled\n"
    "  8   surfgrindd unreachable, shutting down or too slow (UNAVAILABLE, DEADLINE_EXCEEDED)\n"
    "  9   missing or unknown token, or the wrong role (UNAUTHENTICATED, PERMISSION_DENIED)\n"
    "  10  submit --wait, result: the job could not be simulated (FAILED)\n"
    "Errors are printed as 'surfgrind: error: <message> [<gRPC code>]'. See docs/CLI.md.";

// "1.5,-2,3e-1" as exactly `n` finite numbers, or empty.
std::vector<double> ParseNumbers(const std::string& text, size_t n) {
  std::vector<double> out;
  std::stringstream ss(text);
  std::string item;
  while (std::getline(ss, item, ',')) {
    char* end = nullptr;
    const double v = std::strtod(item.c_str(), &end);
    if (item.empty() || end == item.c_str() || *end != '\0' || !std::isfinite(v)) return {};
    out.push_back(v);
  }
  if (!text.empty() && text.back() == ',') return {};
  return out.size() == n ? out : std::vector<double>{};
}

CLI::Validator NumbersValidator(size_t n, const std::string& form) {
  return CLI::Validator(
      [n, form](std::string& value) -> std::string {
        if (ParseNumbers(value, n).empty()) {
          return "'" + value + "' is not " + form + " (" + std::to_string(n) +
                 " finite numbers in mm, comma-separated)";
        }
        return "";
      },
      form);
}

// NAME or NAME@VERSION, VERSION >= 1.
bool ParseCellRef(const std::string& ref, std::string* name, uint32_t* version) {
  const size_t at = ref.find('@');
  *name = ref.substr(0, at);
  *version = 0;
  if (name->empty()) return false;
  if (at == std::string::npos) return true;
  const std::string v = ref.substr(at + 1);
  if (v.empty() || v.size() > 9 || !std::all_of(v.begin(), v.end(), ::isdigit)) return false;
  *version = static_cast<uint32_t>(std::stoul(v));
  return *version >= 1;
}

v1::Vec3 Vec3Of(const std::vector<double>& v, size_t first) {
  v1::Vec3 p;
  p.set_x(v[first]);
  p.set_y(v[first + 1]);
  p.set_z(v[first + 2]);
  return p;
}

void AddConnectionOptions(CLI::App* cmd, ConnectionOptions& c) {
  cmd->add_option("--server", c.server,
                  "surfgrindd's address HOST:PORT (default: $SURFGRIND_SERVER, else "
                  "127.0.0.1:50051)");
  cmd->add_option("--token", c.token,
                  "Bearer token, sent as 'authorization: Bearer <token>' (default: "
                  "$SURFGRIND_TOKEN)");
  cmd->add_option("--tls-ca", c.tls_ca_file, "Use TLS, trusting this root CA (PEM file)");
  CLI::Option* cert =
      cmd->add_option("--tls-cert", c.tls_cert_file, "Client certificate for mTLS (PEM file)");
  CLI::Option* key =
      cmd->add_option("--tls-key", c.tls_key_file, "Client certificate's private key (PEM file)");
  cert->needs(key);
  key->needs(cert);
  cmd->add_option("--timeout-s", c.timeout_s,
                  "Deadline of each call in s (default 60 for single calls, none for uploads, "
                  "downloads and watching; 0: none)")
      ->check(CLI::NonNegativeNumber);
  cmd->add_flag("--json", c.json,
                "Print the daemon's answer as proto JSON (streams: one per line)");
  cmd->footer(kExitCodesFooter);
}

[[noreturn]] void ThrowDataLoss(const std::string& what) { throw RpcError(15, what); }

bool Terminal(v1::JobState s) {
  return s == v1::SUCCEEDED || s == v1::FAILED || s == v1::CANCELLED;
}

fs::path Resolve(const fs::path& base_dir, const std::string& file) {
  const fs::path p(file);
  return p.is_absolute() ? p : base_dir / p;
}

// The size and SHA-256 of a file that is about to be uploaded (the daemon checks both).
struct FileToSend {
  fs::path path;
  uint64_t size_bytes = 0;
  std::string sha256;
};

FileToSend Inspect(const fs::path& path, const std::string& field) {
  std::ifstream in(path, std::ios::binary);
  std::error_code ec;
  if (!in || fs::is_directory(path, ec)) {
    throw Error(ErrorCode::kNotFound, field, "cannot read '" + path.string() + "'");
  }
  FileToSend f;
  f.path = path;
  Sha256 sha;
  std::string buf(kChunkBytes, '\0');
  while (in) {
    in.read(buf.data(), static_cast<std::streamsize>(buf.size()));
    const auto n = static_cast<size_t>(in.gcount());
    sha.Update(std::string_view(buf.data(), n));
    f.size_bytes += n;
  }
  if (in.bad()) throw Error(ErrorCode::kNotFound, field, "cannot read '" + path.string() + "'");
  if (f.size_bytes == 0) {
    ThrowInvalid(field, "'" + path.string() + "' is empty (0 bytes): nothing to upload");
  }
  f.sha256 = sha.HexDigest();
  return f;
}

// Streams a file as chunks; false if the daemon ended the call early (its status says why).
bool SendFile(grpc::ClientWriter<v1::WorkpieceUpload>& writer, const FileToSend& f, bool step) {
  std::ifstream in(f.path, std::ios::binary);
  if (!in) throw Error(ErrorCode::kNotFound, f.path.string(), "cannot be read");
  std::string buf(kChunkBytes, '\0');
  v1::WorkpieceUpload msg;
  uint64_t sent = 0;
  while (in) {
    in.read(buf.data(), static_cast<std::streamsize>(buf.size()));
    const auto n = static_cast<size_t>(in.gcount());
    if (n == 0) break;
    if (step) {
      msg.set_step_chunk(buf.data(), n);
    } else {
      msg.set_stock_mesh_chunk(buf.data(), n);
    }
    if (!writer.Write(msg)) return false;
    sent += n;
  }
  // The header announced the size; a file that changed since it was hashed is caught by the
  // daemon's check, but a short read here is ours to report.
  if (sent != f.size_bytes) {
    throw Error(ErrorCode::kInvalidArgument, f.path.string(),
                "changed while it was uploaded (" + std::to_string(sent) + " bytes sent, " +
                    std::to_string(f.size_bytes) + " hashed)");
  }
  return true;
}

bool NamesFiles(const v1::Workpiece& w) {
  return !w.design().step_file().empty() || w.stock().has_mesh_file();
}

// CreateWorkpiece for a job file's workpiece: the header (NURBS patches or the STEP file's
// size and hash; the allowance or the mesh's format, size and hash), then the files' bytes.
v1::CreateWorkpieceResponse Upload(const Client& client, const service::JobFile& job) {
  if (!job.job.has_workpiece()) ThrowInvalid("workpiece", "is required to upload a workpiece");
  const v1::Workpiece& w = job.job.workpiece();
  v1::WorkpieceHeader header;
  header.set_name(job.path.stem().string());
  std::optional<FileToSend> step, mesh;
  if (!w.design().step_file().empty()) {
    if (w.design().patches_size() > 0) {
      ThrowInvalid("workpiece.design", "gives both patches and stepFile; give one of them");
    }
    step = Inspect(Resolve(job.base_dir, w.design().step_file()), "workpiece.design.stepFile");
    header.set_name(step->path.filename().string());
    header.set_step_size_bytes(step->size_bytes);
    header.set_step_sha256(step->sha256);
  } else {
    *header.mutable_patches() = w.design().patches();
  }
  if (w.stock().has_mesh_file()) {
    const fs::path path = Resolve(job.base_dir, w.stock().mesh_file());
    std::string ext = path.extension().string();
    std::transform(ext.begin(), ext.end(), ext.begin(),
                   [](unsigned char ch) { return static_cast<char>(std::tolower(ch)); });
    if (ext != ".stl" && ext != ".obj" && ext != ".ply") {
      ThrowInvalid("workpiece.stock.meshFile", "'" + w.stock().mesh_file() +
                                                   "' has the extension '" + ext +
                                                   "'; the daemon reads .stl, .obj and .ply");
    }
    mesh = Inspect(path, "workpiece.stock.meshFile");
    header.set_stock_mesh_format(ext.substr(1));
    header.set_stock_mesh_size_bytes(mesh->size_bytes);
    header.set_stock_mesh_sha256(mesh->sha256);
  } else if (w.stock().has_uniform_allowance_mm()) {
    header.set_uniform_allowance_mm(w.stock().uniform_allowance_mm());
  } else {
    ThrowInvalid("workpiece.stock", "is required: uniformAllowanceMm or meshFile");
  }
  if (w.stock().has_max_allowance_mm()) header.set_max_allowance_mm(w.stock().max_allowance_mm());
  *header.mutable_sampling() = w.sampling();

  grpc::ClientContext context;
  client.Prepare(context, true);
  v1::CreateWorkpieceResponse response;
  auto writer = client.workpieces().CreateWorkpiece(&context, &response);
  v1::WorkpieceUpload first;
  *first.mutable_header() = header;
  // A false Write means the daemon has already answered (a refused header, a limit): Finish
  // brings its status, which says more than any message of ours.
  bool open = writer->Write(first);
  if (open && step) open = SendFile(*writer, *step, true);
  if (open && mesh) open = SendFile(*writer, *mesh, false);
  if (open) writer->WritesDone();
  client.Check(writer->Finish(), "CreateWorkpiece");
  const uint64_t step_sent = step ? step->size_bytes : 0, mesh_sent = mesh ? mesh->size_bytes : 0;
  if (response.step_bytes() != step_sent || response.stock_mesh_bytes() != mesh_sent) {
    ThrowDataLoss("CreateWorkpiece: the daemon received " + std::to_string(response.step_bytes()) +
                  " STEP and " + std::to_string(response.stock_mesh_bytes()) +
                  " mesh bytes; sent were " + std::to_string(step_sent) + " and " +
                  std::to_string(mesh_sent));
  }
  return response;
}

void CheckFixturesSendable(const v1::Cell& cell, const std::string& field) {
  for (int k = 0; k < cell.fixtures_size(); ++k) {
    if (!cell.fixtures(k).mesh_file().empty()) {
      ThrowInvalid(field + ".fixtures[" + std::to_string(k) + "].meshFile",
                   "fixtures cannot be uploaded yet: the daemon's API has no way to carry the "
                   "mesh; leave the fixture out, or check it offline with `surfgrind simulate`");
    }
  }
}

// Streams WatchJob to the job's final snapshot and returns it. `progress`: a bar on stderr when
// it is a terminal, else a line per snapshot; `json`: each snapshot as a JSON line on stdout.
v1::JobSnapshot Watch(const Client& client, const std::string& job_id, uint32_t interval_ms,
                      bool progress, bool json) {
  grpc::ClientContext context;
  client.Prepare(context, true);
  v1::WatchJobRequest request;
  request.set_job_id(job_id);
  request.set_min_interval_ms(interval_ms);
  auto reader = client.jobs().WatchJob(&context, request);
  const bool tty = progress && isatty(STDERR_FILENO);
  v1::JobSnapshot snapshot, last;
  bool drawn = false;
  while (reader->Read(&snapshot)) {
    last = snapshot;
    if (json) {
      std::fputs(JsonLine(snapshot).c_str(), stdout);
      std::fflush(stdout);
    }
    if (tty) {
      // \r and erase-to-end redraw the one line in place.
      std::fprintf(stderr, "\r%s\033[K", ProgressLine(snapshot, kBarWidth).c_str());
      drawn = true;
    } else if (progress) {
      std::fprintf(stderr, "%s %s %s\n", snapshot.job_id().c_str(),
                   v1::JobState_Name(snapshot.state()).c_str(), ProgressLine(snapshot, 0).c_str());
    }
    std::fflush(stderr);
  }
  if (drawn) std::fputc('\n', stderr);
  client.Check(reader->Finish(), "WatchJob");
  if (!Terminal(last.state())) {
    throw RpcError(2, "WatchJob: the stream ended before job " + job_id + " finished (last " +
                          v1::JobState_Name(last.state()) + ")");
  }
  return last;
}

// Downloads an artefact stream into `path`, checking that the chunks are contiguous, that their
// total is what the daemon announced, and the SHA-256 on the last chunk. Returns the bytes.
uint64_t Download(const Client& client, const std::string& job_id, bool surfels,
                  const fs::path& path) {
  const char* method = surfels ? "GetSurfels" : "GetErrorMap";
  const std::string name = path.filename().string();
  grpc::ClientContext context;
  client.Prepare(context, true);
  v1::ArtefactRequest request;
  request.set_job_id(job_id);
  auto reader = surfels ? client.queries().GetSurfels(&context, request)
                        : client.queries().GetErrorMap(&context, request);
  sim::AtomicFile out(path);
  Sha256 sha;
  uint64_t received = 0, total = 0;
  std::string last_sha, problem;
  bool first = true;
  v1::Chunk chunk;
  while (reader->Read(&chunk)) {
    if (chunk.offset() != received) {
      problem = "a chunk at offset " + std::to_string(chunk.offset()) + ", expected " +
                std::to_string(received);
    } else if (!first && chunk.total_bytes() != total) {
      problem = "the announced size changed from " + std::to_string(total) + " to " +
                std::to_string(chunk.total_bytes()) + " bytes";
    } else if (received + chunk.data().size() > chunk.total_bytes()) {
      problem = "more bytes than the announced " + std::to_string(chunk.total_bytes());
    }
    if (!problem.empty()) break;
    total = chunk.total_bytes();
    first = false;
    sha.Update(chunk.data());
    out.Write(chunk.data().data(), chunk.data().size());
    received += chunk.data().size();
    last_sha = chunk.sha256();
  }
  if (!problem.empty()) {
    context.TryCancel();
    while (reader->Read(&chunk)) {
    }
    reader->Finish();
    ThrowDataLoss(name + ": " + method + " sent " + problem);
  }
  client.Check(reader->Finish(), method);
  if (first) ThrowDataLoss(name + ": " + method + " sent no chunk");
  if (received != total) {
    ThrowDataLoss(name + ": " + method + " ended after " + std::to_string(received) + " of " +
                  std::to_string(total) + " bytes");
  }
  if (last_sha.empty()) ThrowDataLoss(name + ": the last chunk carries no SHA-256");
  const std::string actual = sha.HexDigest();
  if (actual != last_sha) {
    ThrowDataLoss(name + ": the SHA-256 of the received bytes is " + actual + ", the daemon's " +
                  last_sha);
  }
  out.Commit();
  return received;
}

// ---------------------------------------------------------------------------------------------

// The submission of a job file: the flags' stored cell and workpiece, or the job's own (its
// workpiece's files uploaded first). *workpiece_note says which, for the summary.
v1::SubmitProgramRequest SubmissionOf(const Client& client, const ClientOptions& o,
                                      const service::JobFile& job, std::string* workpiece_note) {
  if (!job.job.has_program()) ThrowInvalid("program", "is required to submit a job");
  v1::SubmitProgramRequest request;
  std::string cell_name;
  uint32_t cell_version = 0;
  if (!o.cell.empty()) {
    ParseCellRef(o.cell, &cell_name, &cell_version);  // the flag's check has accepted it
    request.set_cell_name(cell_name);
    request.set_cell_version(cell_version);
  } else {
    if (!job.job.has_cell()) {
      ThrowInvalid("cell", "is required: in the job, or a stored one with --cell NAME[@VERSION]");
    }
    CheckFixturesSendable(job.job.cell(), "cell");
    *request.mutable_cell() = job.job.cell();
  }
  if (!o.workpiece_id.empty()) {
    request.set_workpiece_id(o.workpiece_id);
    *workpiece_note = "given";
  } else if (!job.job.has_workpiece()) {
    ThrowInvalid("workpiece", "is required: in the job, or an uploaded one with --workpiece-id");
  } else if (NamesFiles(job.job.workpiece())) {
    const v1::CreateWorkpieceResponse up = Upload(client, job);
    request.set_workpiece_id(up.workpiece_id());
    *workpiece_note = std::string(up.existing() ? "uploaded before" : "uploaded") + ", " +
                      std::to_string(up.step_bytes() + up.stock_mesh_bytes()) + " bytes of files";
  } else {
    *request.mutable_workpiece() = job.job.workpiece();
    *workpiece_note = "inline";
  }
  *request.mutable_program() = job.job.program();
  if (job.job.has_tolerance()) *request.mutable_tolerance() = job.job.tolerance();
  request.set_idempotency_key(o.idempotency_key);
  return request;
}

int RunSubmit(const Client& client, const ClientOptions& o) {
  const service::JobFile job = service::LoadJobFile(o.job_path);
  std::string workpiece_note;
  const v1::SubmitProgramRequest request = SubmissionOf(client, o, job, &workpiece_note);

  const v1::SubmitProgramResponse response = client.Unary<v1::SubmitProgramResponse>(
      "SubmitProgram",
      [&](auto* ctx, auto* resp) { return client.jobs().SubmitProgram(ctx, request, resp); });
  const bool json = o.connection.json;
  if (json) {
    std::fputs(JsonLine(response).c_str(), stdout);
  } else {
    std::printf("job        %s  (%s%s)\n", response.job_id().c_str(),
                v1::JobState_Name(response.job().state()).c_str(),
                response.existing() ? "; the idempotency key matched an earlier submission" : "");
    std::printf("sha256     %s  (program %s; release names it)\n",
                response.program_sha256().c_str(),
                job.job.program().name().empty() ? "(unnamed)" : job.job.program().name().c_str());
    std::printf("workpiece  %s  (%s)\n", response.job().workpiece_id().c_str(),
                workpiece_note.c_str());
  }
  std::fflush(stdout);
  if (!o.watch && !o.wait) return service::kExitOk;

  const v1::JobSnapshot last =
      Watch(client, response.job_id(), o.interval_ms, o.watch && !json, o.watch && json);
  if (!o.wait) {
    if (!json) std::printf("%s\n", FinalLine(last).c_str());
    return service::kExitOk;
  }
  v1::GetResultRequest result_request;
  result_request.set_job_id(response.job_id());
  const v1::GetResultResponse result = client.Unary<v1::GetResultResponse>(
      "GetResult",
      [&](auto* ctx, auto* resp) { return client.jobs().GetResult(ctx, result_request, resp); });
  if (json) {
    std::fputs(JsonLine(result).c_str(), stdout);
  } else {
    PrintResult(result);
  }
  return ExitCodeForJob(result.job());
}

int RunWatch(const Client& client, const ClientOptions& o) {
  const bool json = o.connection.json;
  const v1::JobSnapshot last = Watch(client, o.job_id, o.interval_ms, !json, json);
  if (!json) std::printf("%s\n", FinalLine(last).c_str());
  return service::kExitOk;
}

int RunResult(const Client& client, const ClientOptions& o) {
  v1::GetResultRequest request;
  request.set_job_id(o.job_id);
  const v1::GetResultResponse response = client.Unary<v1::GetResultResponse>(
      "GetResult",
      [&](auto* ctx, auto* resp) { return client.jobs().GetResult(ctx, request, resp); });
  if (o.connection.json) {
    std::cout << service::ToJson(response);
  } else {
    PrintResult(response);
  }
  std::cout.flush();
  const v1::JobState state = response.job().state();
  if (!o.out_dir.empty() && state != v1::FAILED) {
    const fs::path out(o.out_dir);
    std::error_code ec;
    fs::create_directories(out, ec);
    if (ec) ThrowInvalid("--out", "'" + o.out_dir + "' cannot be created: " + ec.message());
    if (response.has_result()) service::WriteJsonFile(out / "result.json", response.result());
    std::string wrote = (out / "result.json").string();
    for (const bool surfels : {false, true}) {
      const fs::path path = out / (surfels ? "surfels.ply" : "error_map.png");
      try {
        const uint64_t bytes = Download(client, o.job_id, surfels, path);
        wrote += ", " + path.string() + " (" + std::to_string(bytes) + " bytes)";
      } catch (const RpcError& e) {
        // A job cancelled before its first contact point may have no artefacts; a finished one
        // always has them.
        if (state != v1::CANCELLED || e.grpc_code() != 9) throw;
        std::fprintf(stderr, "surfgrind: note: %s\n", e.what());
      }
    }
    if (!o.connection.json) std::printf("  wrote      %s\n", wrote.c_str());
  }
  return ExitCodeForJob(response.job());
}

void PrintHistogram(const v1::Histogram& h) {
  uint64_t peak = 0;
  for (uint64_t c : h.counts()) peak = std::max(peak, c);
  constexpr int kWidth = 50;
  std::printf("  histogram  %d bins of %.4g mm\n", h.counts_size(), h.bin_width_mm());
  for (int k = 0; k < h.counts_size(); ++k) {
    const double lo = h.min_mm() + k * h.bin_width_mm();
    const uint64_t c = h.counts(k);
    // Any non-empty bin gets at least one mark, so a lone outlier is not drawn as nothing.
    const int n =
        peak == 0
            ? 0
            : std::max(c > 0 ? 1 : 0, static_cast<int>(std::lround(kWidth * static_cast<double>(c) /
                                                                   static_cast<double>(peak))));
    std::printf("    %+.4f .. %+.4f mm %9" PRIu64 " %s\n", lo, lo + h.bin_width_mm(), c,
                std::string(n, '#').c_str());
  }
}

// How far from the query point the nearest surfel may be for its error to answer the query.
constexpr double kNearSurfaceMm = 1.0;

int RunQuery(const Client& client, const ClientOptions& o) {
  const bool json = o.connection.json;
  if (!o.at.empty()) {
    v1::ErrorAtPointsRequest request;
    request.set_job_id(o.job_id);
    for (const std::string& a : o.at) *request.add_points_mm() = Vec3Of(ParseNumbers(a, 3), 0);
    const auto r = client.Unary<v1::ErrorAtPointsResponse>(
        "ErrorAtPoints",
        [&](auto* ctx, auto* resp) { return client.queries().ErrorAtPoints(ctx, request, resp); });
    if (json) {
      std::cout << service::ToJson(r);
      return service::kExitOk;
    }
    std::printf("surfgrind query: %s, error at %d point(s), band [%+.4f, %+.4f] mm\n",
                o.job_id.c_str(), r.points_size(), r.lower_mm(), r.upper_mm());
    for (const v1::PointError& p : r.points()) {
      std::printf("  (%.3f, %.3f, %.3f) mm: %-9s %+.4f mm", p.query_mm().x(), p.query_mm().y(),
                  p.query_mm().z(), v1::ErrorClassKind_Name(p.error_class()).c_str(), p.error_mm());
      if (p.error_class() != v1::NO_STOCK || p.distance_mm() > 0) {
        std::printf("  surfel %u on patch %u at (%.3f, %.3f, %.3f) mm, %.3f mm away", p.surfel(),
                    p.patch_id(), p.surfel_mm().x(), p.surfel_mm().y(), p.surfel_mm().z(),
                    p.distance_mm());
        // A point measured on the part lies within a fraction of a millimetre of a surfel; far
        // from every surfel the answer is about some other place.
        if (p.distance_mm() > kNearSurfaceMm) {
          std::printf("  FAR: no surfel within %.0f mm, so this is not the error there",
                      kNearSurfaceMm);
        }
      }
      std::printf("\n");
    }
    return service::kExitOk;
  }
  if (o.stats) {
    v1::ErrorStatisticsRequest request;
    request.set_job_id(o.job_id);
    if (!o.box.empty()) {
      const std::vector<double> b = ParseNumbers(o.box, 6);
      *request.mutable_box()->mutable_min_mm() = Vec3Of(b, 0);
      *request.mutable_box()->mutable_max_mm() = Vec3Of(b, 3);
    }
    for (uint32_t id : o.patch_ids) request.add_patch_ids(id);
    request.set_histogram_bins(o.bins);
    const auto r =
        client.Unary<v1::ErrorStatisticsResponse>("ErrorStatistics", [&](auto* ctx, auto* resp) {
          return client.queries().ErrorStatistics(ctx, request, resp);
        });
    if (json) {
      std::cout << service::ToJson(r);
      return service::kExitOk;
    }
    std::printf("surfgrind query: %s, statistics over %" PRIu64 " surfels\n", o.job_id.c_str(),
                r.surfels());
    if (r.has_error()) {
      std::printf("  error      min %+.4f  max %+.4f  mean %+.4f  rms %.4f mm\n",
                  r.error().min_mm(), r.error().max_mm(), r.error().mean_mm(), r.error().rms_mm());
    } else {
      std::printf("  error      none of these surfels has stock\n");
    }
    const v1::ClassSummary& c = r.classes();
    std::printf("  classes    ok %" PRIu64 "  undercut %" PRIu64 "  gouge %" PRIu64
                "  no stock %" PRIu64 " of %.1f mm^2\n",
                c.ok_count(), c.undercut_count(), c.gouge_count(), c.no_stock_count(),
                c.total_area_mm2());
    if (r.has_histogram()) PrintHistogram(r.histogram());
    return service::kExitOk;
  }
  v1::ProblemRegionsRequest request;
  request.set_job_id(o.job_id);
  const auto r = client.Unary<v1::ProblemRegionsResponse>(
      "ProblemRegions",
      [&](auto* ctx, auto* resp) { return client.queries().ProblemRegions(ctx, request, resp); });
  if (json) {
    std::cout << service::ToJson(r);
    return service::kExitOk;
  }
  std::printf("surfgrind query: %s, %d problem region(s), largest first\n", o.job_id.c_str(),
              r.regions_size());
  if (r.regions_size() > 0) {
    std::printf("  %-8s %12s  %-30s %10s %8s  %s\n", "KIND", "AREA mm^2", "CENTROID mm", "WORST mm",
                "SURFELS", "CONTACT POINTS");
  }
  for (const v1::ProblemRegion& g : r.regions()) {
    char centroid[96];
    std::snprintf(centroid, sizeof centroid, "(%.3f, %.3f, %.3f)", g.centroid_mm().x(),
                  g.centroid_mm().y(), g.centroid_mm().z());
    std::string touched = "never touched";
    if (g.first_contact_point() >= 0) {
      touched =
          std::to_string(g.first_contact_point()) + ".." + std::to_string(g.last_contact_point());
    }
    std::printf("  %-8s %12.3f  %-30s %10.4f %8u  %s\n", g.kind().c_str(), g.area_mm2(), centroid,
                g.worst_mm(), g.surfels(), touched.c_str());
  }
  return service::kExitOk;
}

int RunRelease(const Client& client, const ClientOptions& o) {
  const bool json = o.connection.json;
  if (o.link_status) {
    const auto r = client.Unary<v1::LinkStatus>("GetLinkStatus", [&](auto* ctx, auto* resp) {
      return client.releases().GetLinkStatus(ctx, v1::GetLinkStatusRequest(), resp);
    });
    if (json) {
      std::cout << service::ToJson(r);
    } else {
      std::printf("link %s: %s%s%s\n", r.link().c_str(), r.state().c_str(),
                  r.detail().empty() ? "" : ": ", r.detail().c_str());
    }
    return service::kExitOk;
  }
  if (o.audit) {
    v1::ListAuditRequest request;
    request.set_job_id(o.job_id);
    const auto r = client.Unary<v1::ListAuditResponse>("ListAudit", [&](auto* ctx, auto* resp) {
      return client.releases().ListAudit(ctx, request, resp);
    });
    if (json) {
      std::cout << service::ToJson(r);
      return service::kExitOk;
    }
    std::printf("%-6s %-21s %-18s %-12s %-9s %-14s %s\n", "SEQ", "AT", "JOB", "PROGRAM", "OUTCOME",
                "WHO", "REASON");
    for (const v1::AuditEntry& e : r.entries()) {
      std::printf("%-6" PRId64 " %-21s %-18s %-12s %-9s %-14s %s\n", e.seq(),
                  FormatUnixMs(e.at_unix_ms()).c_str(), e.job_id().c_str(),
                  ShortId(e.program_sha256()).c_str(), e.outcome().c_str(),
                  (e.who() + "@" + e.peer()).c_str(), e.reason().c_str());
    }
    return service::kExitOk;
  }
  v1::ReleaseProgramRequest request;
  request.set_job_id(o.job_id);
  request.set_program_sha256(o.sha256);
  const auto r = client.Unary<v1::ReleaseProgramResponse>(
      "ReleaseProgram",
      [&](auto* ctx, auto* resp) { return client.releases().ReleaseProgram(ctx, request, resp); });
  if (json) {
    std::cout << service::ToJson(r);
  } else {
    std::printf("released job %s to link '%s' at %s, audit seq %" PRId64 "\n", o.job_id.c_str(),
                r.link().c_str(), FormatUnixMs(r.released_unix_ms()).c_str(), r.audit_seq());
  }
  return service::kExitOk;
}

int RunJobs(const Client& client, const ClientOptions& o, const CLI::App& jobs) {
  const bool json = o.connection.json;
  if (jobs.got_subcommand("cancel") || jobs.got_subcommand("show")) {
    const bool cancel = jobs.got_subcommand("cancel");
    v1::JobSnapshot s;
    if (cancel) {
      v1::CancelJobRequest request;
      request.set_job_id(o.job_id);
      s = client.Unary<v1::JobSnapshot>("CancelJob", [&](auto* ctx, auto* resp) {
        return client.jobs().CancelJob(ctx, request, resp);
      });
    } else {
      v1::GetJobRequest request;
      request.set_job_id(o.job_id);
      s = client.Unary<v1::JobSnapshot>("GetJob", [&](auto* ctx, auto* resp) {
        return client.jobs().GetJob(ctx, request, resp);
      });
    }
    if (json) {
      std::cout << service::ToJson(s);
    } else if (cancel) {
      // Cancelling is idempotent: a finished job stays as it was, and that is no error.
      if (Terminal(s.state()) && !s.cancel_requested()) {
        std::printf("job %s had already finished (%s); nothing to cancel\n", s.job_id().c_str(),
                    v1::JobState_Name(s.state()).c_str());
      } else if (s.state() == v1::CANCELLED) {
        std::printf("job %s CANCELLED\n", s.job_id().c_str());
      } else {
        std::printf("job %s %s: cancel requested; it stops at the next contact point\n",
                    s.job_id().c_str(), v1::JobState_Name(s.state()).c_str());
      }
    } else {
      PrintSnapshot(s);
    }
    return service::kExitOk;
  }
  v1::ListJobsRequest request;
  if (!o.state.empty()) {
    std::string upper = o.state;
    std::transform(upper.begin(), upper.end(), upper.begin(),
                   [](unsigned char ch) { return static_cast<char>(std::toupper(ch)); });
    v1::JobState state = v1::JOB_STATE_UNSPECIFIED;
    if (!v1::JobState_Parse(upper, &state))
      ThrowInvalid("--state", "'" + o.state + "' is no state");
    request.set_state(state);
  }
  request.set_workpiece_id(o.workpiece_filter);
  request.set_page_size(o.limit);
  request.set_page_token(o.page_token);
  const auto r = client.Unary<v1::ListJobsResponse>("ListJobs", [&](auto* ctx, auto* resp) {
    return client.jobs().ListJobs(ctx, request, resp);
  });
  if (json) {
    std::cout << service::ToJson(r);
    return service::kExitOk;
  }
  std::printf("%-18s %-10s %-9s %-21s %-32s %s\n", "ID", "STATE", "VERDICT", "POINTS", "PROGRAM",
              "CREATED");
  for (const v1::JobSnapshot& s : r.jobs()) {
    const std::string verdict =
        s.state() == v1::SUCCEEDED ? v1::Verdict_Name(s.verdict()) : std::string("-");
    const std::string points =
        std::to_string(s.points_done()) + "/" + std::to_string(s.points_total());
    const std::string program = (s.program_name().empty() ? "(unnamed)" : s.program_name()) + " " +
                                ShortId(s.program_sha256());
    std::printf("%-18s %-10s %-9s %-21s %-32s %s\n", s.job_id().c_str(),
                v1::JobState_Name(s.state()).c_str(), verdict.c_str(), points.c_str(),
                program.c_str(), FormatUnixMs(s.created_unix_ms()).c_str());
  }
  if (!r.next_page_token().empty()) {
    std::printf("more: surfgrind jobs --page-token %s\n", r.next_page_token().c_str());
  }
  return service::kExitOk;
}

// A cell from a job file (its `cell`) or from a file holding only a Cell in proto JSON.
v1::Cell CellFromFile(const std::string& path) {
  std::string text = service::ReadJobText(path);
  if (text.rfind("\xEF\xBB\xBF", 0) == 0) text.erase(0, 3);  // a UTF-8 byte order mark
  google::protobuf::Struct top;
  if (!google::protobuf::util::JsonStringToMessage(text, &top).ok()) {
    // Not JSON at all, or not strict JSON: the strict check says where.
    return service::ParseCellJson(text, path);
  }
  const auto& f = top.fields();
  const bool is_job = f.contains("cell") || f.contains("program") || f.contains("workpiece") ||
                      f.contains("tolerance");
  if (is_job) {
    const v1::Job job = service::ParseJobJson(text, path);
    if (!job.has_cell()) ThrowInvalid("cell", "is missing from the job " + path);
    return job.cell();
  }
  return service::ParseCellJson(text, path);
}

int RunCells(const Client& client, const ClientOptions& o, const CLI::App& cells) {
  const bool json = o.connection.json;
  if (cells.got_subcommand("put")) {
    v1::PutCellRequest request;
    request.set_name(o.name);
    *request.mutable_cell() = CellFromFile(o.job_path);
    CheckFixturesSendable(request.cell(), "cell");
    const auto r = client.Unary<v1::CellInfo>("PutCell", [&](auto* ctx, auto* resp) {
      return client.cells().PutCell(ctx, request, resp);
    });
    if (json) {
      std::cout << service::ToJson(r);
    } else {
      std::printf("cell %s version %u (%s)\n", r.name().c_str(), r.version(),
                  FormatUnixMs(r.created_unix_ms()).c_str());
    }
    return service::kExitOk;
  }
  if (cells.got_subcommand("get")) {
    v1::GetCellRequest request;
    request.set_name(o.name);
    request.set_version(o.version);
    const auto r = client.Unary<v1::CellInfo>("GetCell", [&](auto* ctx, auto* resp) {
      return client.cells().GetCell(ctx, request, resp);
    });
    if (json) {
      std::cout << service::ToJson(r);
    } else {
      std::printf("cell %s version %u (%s)\n%s", r.name().c_str(), r.version(),
                  FormatUnixMs(r.created_unix_ms()).c_str(), service::ToJson(r.cell()).c_str());
    }
    return service::kExitOk;
  }
  const auto r = client.Unary<v1::ListCellsResponse>("ListCells", [&](auto* ctx, auto* resp) {
    return client.cells().ListCells(ctx, v1::ListCellsRequest(), resp);
  });
  if (json) {
    std::cout << service::ToJson(r);
    return service::kExitOk;
  }
  std::printf("%-24s %-8s %-21s %s\n", "NAME", "VERSION", "CREATED", "WHEEL / BELT");
  for (const v1::CellInfo& c : r.cells()) {
    char wheel[160];
    std::snprintf(wheel, sizeof wheel, "R %.4g mm, width %.4g mm, E %.4g MPa; belt %.4g m/s",
                  c.cell().wheel().radius_mm(), c.cell().wheel().width_mm(),
                  c.cell().wheel().youngs_modulus_mpa(), c.cell().belt().speed_m_per_s());
    std::printf("%-24s %-8u %-21s %s\n", c.name().c_str(), c.version(),
                FormatUnixMs(c.created_unix_ms()).c_str(), wheel);
  }
  return service::kExitOk;
}

void PrintPlcProgram(const v1::PlcProgram& p) {
  std::printf(
      "%-10u %-24s %.12s  %-20s %-21s %s\n", p.number(),
      p.program_name().empty() ? "(unnamed)" : p.program_name().c_str(), p.program_sha256().c_str(),
      p.cell_name().empty()
          ? "(inline cell)"
          : (p.cell_name() + (p.cell_version() == 0 ? std::string("@latest")
                                                    : "@" + std::to_string(p.cell_version())))
                .c_str(),
      FormatUnixMs(p.updated_unix_ms()).c_str(), p.updated_by().c_str());
}

int RunPlc(const Client& client, const ClientOptions& o, const CLI::App& plc) {
  const bool json = o.connection.json;
  if (plc.got_subcommand("put")) {
    const service::JobFile job = service::LoadJobFile(o.job_path);
    std::string workpiece_note;
    v1::PutPlcProgramRequest request;
    request.set_number(o.number);
    *request.mutable_submit() = SubmissionOf(client, o, job, &workpiece_note);
    const auto r = client.Unary<v1::PlcProgram>("PutPlcProgram", [&](auto* ctx, auto* resp) {
      return client.plc_programs().PutPlcProgram(ctx, request, resp);
    });
    if (json) {
      std::fputs(JsonLine(r).c_str(), stdout);
    } else {
      std::printf("PLC program %u: '%s' sha256 %s (workpiece %s)\n", r.number(),
                  r.program_name().c_str(), r.program_sha256().c_str(), workpiece_note.c_str());
    }
    return service::kExitOk;
  }
  if (plc.got_subcommand("get")) {
    v1::GetPlcProgramRequest request;
    request.set_number(o.number);
    const auto r = client.Unary<v1::PlcProgram>("GetPlcProgram", [&](auto* ctx, auto* resp) {
      return client.plc_programs().GetPlcProgram(ctx, request, resp);
    });
    std::cout << service::ToJson(r);
    return service::kExitOk;
  }
  if (plc.got_subcommand("delete")) {
    v1::DeletePlcProgramRequest request;
    request.set_number(o.number);
    const auto r =
        client.Unary<v1::DeletePlcProgramResponse>("DeletePlcProgram", [&](auto* ctx, auto* resp) {
          return client.plc_programs().DeletePlcProgram(ctx, request, resp);
        });
    if (json) {
      std::fputs(JsonLine(r).c_str(), stdout);
    } else {
      std::printf("PLC program %u %s\n", o.number,
                  r.deleted() ? "deleted" : "was not stored (nothing to delete)");
    }
    return service::kExitOk;
  }
  const auto r =
      client.Unary<v1::ListPlcProgramsResponse>("ListPlcPrograms", [&](auto* ctx, auto* resp) {
        return client.plc_programs().ListPlcPrograms(ctx, v1::ListPlcProgramsRequest(), resp);
      });
  if (json) {
    std::cout << service::ToJson(r);
    return service::kExitOk;
  }
  std::printf("%-10s %-24s %-13s %-20s %-21s %s\n", "NUMBER", "PROGRAM", "SHA256", "CELL",
              "UPDATED", "BY");
  for (const v1::PlcProgram& p : r.programs()) PrintPlcProgram(p);
  return service::kExitOk;
}

// One line of live mode's state, for people.
std::string LiveLine(const v1::LiveState& s) {
  char line[512];
  std::snprintf(line, sizeof line,
                "%s %s  updates %llu (%llu dropped)  force %.2f N / plan %.2f N  pose off %.3f mm "
                "%.2f deg  removed %.3f mm^3  error [%.4f, %.4f] mm  alerts %d",
                s.job_id().empty() ? "(none)" : s.job_id().c_str(),
                s.running() ? "running" : "stopped", static_cast<unsigned long long>(s.updates()),
                static_cast<unsigned long long>(s.samples_dropped()), s.measured_force_n(),
                s.planned_force_n(), s.pose_deviation_mm(), s.pose_deviation_deg(),
                s.removed_volume_mm3(), s.error().min_mm(), s.error().max_mm(), s.alerts_size());
  return line;
}

void PrintLive(const v1::LiveState& s, bool json) {
  if (json) {
    std::fputs(JsonLine(s).c_str(), stdout);
    return;
  }
  std::printf("%s\n", LiveLine(s).c_str());
  if (!s.pose_source().empty() || !s.force_source().empty()) {
    std::printf("  sources: pose %s, force %s\n", s.pose_source().c_str(),
                s.force_source().c_str());
  }
  for (const v1::LiveAlert& a : s.alerts()) {
    std::printf("  alert %-8s at update %llu: %s\n", a.kind().c_str(),
                static_cast<unsigned long long>(a.update()), a.what().c_str());
  }
}

int RunLive(const Client& client, const ClientOptions& o, const CLI::App& live) {
  const bool json = o.connection.json;
  if (live.got_subcommand("start")) {
    v1::StartLiveRequest request;
    request.set_job_id(o.job_id);
    PrintLive(client.Unary<v1::LiveState>("StartLive",
                                          [&](auto* ctx, auto* resp) {
                                            return client.live().StartLive(ctx, request, resp);
                                          }),
              json);
    return service::kExitOk;
  }
  if (live.got_subcommand("stop")) {
    PrintLive(client.Unary<v1::LiveState>("StopLive",
                                          [&](auto* ctx, auto* resp) {
                                            return client.live().StopLive(
                                                ctx, v1::StopLiveRequest(), resp);
                                          }),
              json);
    return service::kExitOk;
  }
  // watch: the stream ends when live mode stops.
  grpc::ClientContext context;
  client.Prepare(context, true);
  v1::WatchCellRequest request;
  request.set_min_interval_ms(o.interval_ms);
  auto reader = client.live().WatchCell(&context, request);
  v1::LiveState state, last;
  size_t alerts = 0;
  while (reader->Read(&state)) {
    last = state;
    if (json) {
      std::fputs(JsonLine(state).c_str(), stdout);
    } else {
      std::printf("%s\n", LiveLine(state).c_str());
      for (; alerts < static_cast<size_t>(state.alerts_size()); ++alerts) {
        const v1::LiveAlert& a = state.alerts(static_cast<int>(alerts));
        std::printf("  alert %s: %s\n", a.kind().c_str(), a.what().c_str());
      }
    }
    std::fflush(stdout);
  }
  client.Check(reader->Finish(), "WatchCell");
  return service::kExitOk;
}

void PrintWorkpiece(const v1::WorkpieceInfo& w) {
  std::printf("workpiece %s\n", w.workpiece_id().c_str());
  std::printf("  name       %s\n", w.name().c_str());
  std::printf("  design     %s\n", w.design().c_str());
  std::printf("  stock      %s\n", w.stock().c_str());
  std::printf("  size       %" PRIu64 " bytes\n", w.size_bytes());
  std::printf("  model      %s", w.model_cached() ? "cached" : "not in memory");
  if (w.surfel_count() > 0) std::printf(", %" PRIu64 " surfels", w.surfel_count());
  std::printf("\n  created    %s\n", FormatUnixMs(w.created_unix_ms()).c_str());
}

int RunWorkpieces(const Client& client, const ClientOptions& o, const CLI::App& workpieces) {
  const bool json = o.connection.json;
  if (workpieces.got_subcommand("upload")) {
    const v1::CreateWorkpieceResponse r = Upload(client, service::LoadJobFile(o.job_path));
    if (json) {
      std::cout << service::ToJson(r);
    } else {
      std::printf("workpiece  %s  (%s; %" PRIu64 " STEP bytes, %" PRIu64 " mesh bytes)\n",
                  r.workpiece_id().c_str(), r.existing() ? "uploaded before" : "stored",
                  r.step_bytes(), r.stock_mesh_bytes());
    }
    return service::kExitOk;
  }
  if (workpieces.got_subcommand("get")) {
    v1::GetWorkpieceRequest request;
    request.set_workpiece_id(o.id);
    const auto r = client.Unary<v1::WorkpieceInfo>("GetWorkpiece", [&](auto* ctx, auto* resp) {
      return client.workpieces().GetWorkpiece(ctx, request, resp);
    });
    if (json) {
      std::cout << service::ToJson(r);
    } else {
      PrintWorkpiece(r);
    }
    return service::kExitOk;
  }
  const auto r =
      client.Unary<v1::ListWorkpiecesResponse>("ListWorkpieces", [&](auto* ctx, auto* resp) {
        return client.workpieces().ListWorkpieces(ctx, v1::ListWorkpiecesRequest(), resp);
      });
  if (json) {
    std::cout << service::ToJson(r);
    return service::kExitOk;
  }
  std::printf("%-13s %-20s %-24s %-28s %12s %-21s\n", "ID", "NAME", "DESIGN", "STOCK", "BYTES",
              "CREATED");
  for (const v1::WorkpieceInfo& w : r.workpieces()) {
    std::printf("%-13s %-20s %-24s %-28s %12" PRIu64 " %-21s\n", ShortId(w.workpiece_id()).c_str(),
                w.name().c_str(), w.design().c_str(), w.stock().c_str(), w.size_bytes(),
                FormatUnixMs(w.created_unix_ms()).c_str());
  }
  return service::kExitOk;
}

}  // namespace

void AddClientCommands(CLI::App& app, ClientOptions& o) {
  // Defaults from the environment, read before parsing so an explicit flag wins.
  const char* server = std::getenv("SURFGRIND_SERVER");
  o.connection.server = server && *server ? server : "127.0.0.1:50051";
  if (const char* token = std::getenv("SURFGRIND_TOKEN")) o.connection.token = token;
  ConnectionOptions& c = o.connection;
  app.footer(kExitCodesFooter);
  const auto cell_ref = CLI::Validator(
      [](std::string& value) -> std::string {
        std::string name;
        uint32_t version = 0;
        if (!ParseCellRef(value, &name, &version)) {
          return "'" + value + "' is not NAME or NAME@VERSION (VERSION 1, 2, ...)";
        }
        return "";
      },
      "NAME[@VERSION]");

  CLI::App* submit = app.add_subcommand(
      "submit",
      "Submit a job's program to surfgrindd (uploading the workpiece's files); prints the job id "
      "and the program's SHA-256");
  submit->add_option("job", o.job_path, "Job file (proto JSON) with workpiece, cell and program")
      ->required();
  submit->add_option("--workpiece-id", o.workpiece_id,
                     "Use this uploaded workpiece instead of the job's");
  submit
      ->add_option(
          "--cell", o.cell,
          "Use this stored cell instead of the job's: NAME (the latest version) or NAME@VERSION")
      ->check(cell_ref);
  submit->add_option("--idempotency-key", o.idempotency_key,
                     "Resubmitting with the same key returns the first job");
  submit->add_flag("--watch", o.watch, "Then watch the job with a progress bar");
  submit->add_flag("--wait", o.wait,
                   "Then wait for the result, print it and exit by its verdict (0, 7 or 10)");
  submit->add_option("--interval-ms", o.interval_ms,
                     "With --watch/--wait: at most one progress update per this many ms (>= 10)");
  AddConnectionOptions(submit, c);

  CLI::App* watch = app.add_subcommand(
      "watch", "Follow a job to its end: a live progress bar, then its final state and verdict");
  watch->add_option("job_id", o.job_id, "The job (j-...)")->required();
  watch->add_option("--interval-ms", o.interval_ms,
                    "At most one update per this many ms (>= 10; default: the daemon's, 100)");
  AddConnectionOptions(watch, c);

  CLI::App* result = app.add_subcommand(
      "result",
      "A finished job's result: verdict, reasons, statistics, problem regions, forces; exits by "
      "the verdict");
  result->add_option("job_id", o.job_id, "The job (j-...)")->required();
  result->add_option("--out", o.out_dir,
                     "Also write result.json and download error_map.png and surfels.ply here");
  AddConnectionOptions(result, c);

  CLI::App* query = app.add_subcommand(
      "query", "Ask about a finished job's predicted error: at points, statistics, regions");
  query->add_option("job_id", o.job_id, "The job (j-...)")->required();
  CLI::Option_group* mode = query->add_option_group("what", "Exactly one of these");
  mode->add_option("--at", o.at, "The error at the surfel nearest X,Y,Z (mm); repeatable")
      ->check(NumbersValidator(3, "X,Y,Z"));
  CLI::Option* stats = mode->add_flag("--stats", o.stats, "Statistics and a histogram");
  mode->add_flag("--regions", o.regions, "The problem regions, largest first");
  mode->require_option(1);
  query->add_option("--box", o.box, "With --stats: only surfels in the box X0,Y0,Z0,X1,Y1,Z1 (mm)")
      ->check(NumbersValidator(6, "X0,Y0,Z0,X1,Y1,Z1"))
      ->needs(stats);
  query->add_option("--patch", o.patch_ids, "With --stats: only these patches; repeatable")
      ->needs(stats);
  query->add_option("--bins", o.bins, "With --stats: histogram bins (default 40, at most 1000)")
      ->needs(stats);
  AddConnectionOptions(query, c);

  CLI::App* release = app.add_subcommand(
      "release",
      "Release a PASSed job's program to the robot controller (JOB_ID --sha256 HASH), or show "
      "the audit log (--audit [JOB_ID]) or the controller link (--link-status)");
  release->add_option("job_id", o.job_id, "The job (j-...)");
  CLI::Option* sha = release->add_option(
      "--sha256", o.sha256, "The program's SHA-256, as submit printed it (guards the release)");
  CLI::Option* audit =
      release->add_flag("--audit", o.audit, "List the audit log (of JOB_ID if given)");
  CLI::Option* link =
      release->add_flag("--link-status", o.link_status, "Show the controller link's state");
  audit->excludes(sha);
  link->excludes(sha)->excludes(audit);
  release->callback([&o] {
    if (o.link_status && !o.job_id.empty()) {
      throw CLI::ValidationError("job_id", "--link-status takes no job id");
    }
    if (!o.audit && !o.link_status && (o.job_id.empty() || o.sha256.empty())) {
      throw CLI::ValidationError(
          "release", "give JOB_ID and --sha256 HASH to release, or --audit, or --link-status");
    }
  });
  AddConnectionOptions(release, c);

  CLI::App* jobs = app.add_subcommand(
      "jobs", "List jobs, newest first (jobs cancel JOB_ID, jobs show JOB_ID for one)");
  jobs->add_option("--state", o.state, "Only jobs in this state")
      ->check(CLI::IsMember({"queued", "running", "succeeded", "failed", "cancelled"},
                            CLI::ignore_case));
  jobs->add_option("--workpiece", o.workpiece_filter, "Only jobs on this workpiece id");
  jobs->add_option("--limit", o.limit, "At most this many (default 50, at most 1000)");
  jobs->add_option("--page-token", o.page_token, "The next page, as the previous one printed");
  jobs->require_subcommand(0, 1);
  AddConnectionOptions(jobs, c);
  CLI::App* cancel =
      jobs->add_subcommand("cancel", "Cancel a job (idempotent: a finished job stays as it is)");
  cancel->add_option("job_id", o.job_id, "The job (j-...)")->required();
  AddConnectionOptions(cancel, c);
  CLI::App* show = jobs->add_subcommand("show", "A job's current state");
  show->add_option("job_id", o.job_id, "The job (j-...)")->required();
  AddConnectionOptions(show, c);

  CLI::App* cells = app.add_subcommand("cells", "Stored cells: wheel, belt and process settings");
  cells->require_subcommand(1);
  AddConnectionOptions(cells, c);
  CLI::App* put = cells->add_subcommand("put", "Store a cell (a new version when it changed)");
  put->add_option("name", o.name, "The cell's name ([A-Za-z0-9_.-]{1,64})")->required();
  put->add_option("file", o.job_path, "A job file (its cell) or a cell in proto JSON")->required();
  AddConnectionOptions(put, c);
  CLI::App* get = cells->add_subcommand("get", "A stored cell");
  get->add_option("name", o.name, "The cell's name")->required();
  get->add_option("--version", o.version, "This version (default: the latest)");
  AddConnectionOptions(get, c);
  AddConnectionOptions(cells->add_subcommand("list", "The latest version of every cell"), c);

  CLI::App* workpieces = app.add_subcommand("workpieces", "Uploaded workpieces (design and stock)");
  workpieces->require_subcommand(1);
  AddConnectionOptions(workpieces, c);
  CLI::App* upload = workpieces->add_subcommand(
      "upload", "Upload a job's workpiece (and its STEP and mesh files); prints its id");
  upload->add_option("job", o.job_path, "Job file with the workpiece")->required();
  AddConnectionOptions(upload, c);
  CLI::App* wget = workpieces->add_subcommand("get", "An uploaded workpiece");
  wget->add_option("id", o.id, "The workpiece id (SHA-256)")->required();
  AddConnectionOptions(wget, c);
  AddConnectionOptions(workpieces->add_subcommand("list", "Every uploaded workpiece"), c);

  CLI::App* plc = app.add_subcommand(
      "plc", "Programs stored by number for the cell PLC's Modbus Validate command");
  plc->require_subcommand(1);
  AddConnectionOptions(plc, c);
  CLI::App* pput = plc->add_subcommand(
      "put", "Store a job's submission under a number (replacing one there); checked as submit is");
  pput->add_option("number", o.number, "The number the PLC names it by (1 .. 4294967295)")
      ->required()
      ->check(CLI::Range(1u, 4294967295u));
  pput->add_option("job", o.job_path, "Job file (proto JSON) with workpiece, cell and program")
      ->required();
  pput->add_option("--workpiece-id", o.workpiece_id,
                   "Use this uploaded workpiece instead of the job's");
  pput->add_option("--cell", o.cell,
                   "Use this stored cell (NAME: its latest version at each Validate)")
      ->check(cell_ref);
  AddConnectionOptions(pput, c);
  CLI::App* pget = plc->add_subcommand("get", "A stored PLC program, its submission included");
  pget->add_option("number", o.number, "The program's number")->required();
  AddConnectionOptions(pget, c);
  CLI::App* pdel = plc->add_subcommand("delete", "Delete a stored PLC program (idempotent)");
  pdel->add_option("number", o.number, "The program's number")->required();
  AddConnectionOptions(pdel, c);
  AddConnectionOptions(plc->add_subcommand("list", "Every stored PLC program"), c);

  CLI::App* live = app.add_subcommand(
      "live", "Live mode: follow a released job from the cell link's measured poses and forces");
  live->require_subcommand(1);
  AddConnectionOptions(live, c);
  CLI::App* lstart = live->add_subcommand("start", "Start following a released PASS job");
  lstart->add_option("job_id", o.job_id, "The job (j-...)")->required();
  AddConnectionOptions(lstart, c);
  AddConnectionOptions(
      live->add_subcommand("stop", "Stop following; the as-ground record is stored by the job"), c);
  CLI::App* lwatch = live->add_subcommand(
      "watch", "Stream the live prediction, force and pose deviation until live mode stops");
  lwatch->add_option("--interval-ms", o.interval_ms, "At most one state per this many ms (>= 10)");
  AddConnectionOptions(lwatch, c);
}

bool RunClientCommand(const CLI::App& app, const ClientOptions& o, int* exit_code) {
  static const char* kCommands[] = {"submit", "watch", "result",     "query", "release",
                                    "jobs",   "cells", "workpieces", "plc",   "live"};
  const char* command = nullptr;
  for (const char* name : kCommands) {
    if (app.got_subcommand(name)) command = name;
  }
  if (!command) return false;
  const Client client(o.connection);
  const std::string c = command;
  const CLI::App& sub = *app.get_subcommand(command);
  if (c == "submit") {
    *exit_code = RunSubmit(client, o);
  } else if (c == "watch") {
    *exit_code = RunWatch(client, o);
  } else if (c == "result") {
    *exit_code = RunResult(client, o);
  } else if (c == "query") {
    *exit_code = RunQuery(client, o);
  } else if (c == "release") {
    *exit_code = RunRelease(client, o);
  } else if (c == "jobs") {
    *exit_code = RunJobs(client, o, sub);
  } else if (c == "cells") {
    *exit_code = RunCells(client, o, sub);
  } else if (c == "plc") {
    *exit_code = RunPlc(client, o, sub);
  } else if (c == "live") {
    *exit_code = RunLive(client, o, sub);
  } else {
    *exit_code = RunWorkpieces(client, o, sub);
  }
  std::fflush(stdout);
  return true;
}

}  // namespace surfgrind::cli
