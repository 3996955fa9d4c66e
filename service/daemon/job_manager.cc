#include "daemon/job_manager.h"

#include "daemon/log_context.h"

#include <spdlog/spdlog.h>

#include <algorithm>
#include <cctype>
#include <chrono>
#include <cmath>
#include <cstring>
#include <fstream>
#include <iterator>

#include "surfgrind/service/job.h"
#include "surfgrind/service/process.h"
#include "surfgrind/service/report.h"
#include "surfgrind/service/simulate.h"
#include "surfgrind/sim/error.h"
#include "surfgrind/sim/geometry/step_import.h"
#include "surfgrind/sim/io/error_map.h"
#include "surfgrind/sim/io/ply_writer.h"
#include "surfgrind/store/sha256.h"

namespace surfgrind::daemon {
namespace {

using Clock = std::chrono::steady_clock;

int64_t NowUnixMs() {
  return std::chrono::duration_cast<std::chrono::milliseconds>(
             std::chrono::system_clock::now().time_since_epoch())
      .count();
}

// Where a workpiece's files live: an artefact folder of its own, beside the jobs'.
std::string WorkpieceFolder(const std::string& id) { return "workpiece-" + id; }

std::string DeterministicBytes(const google::protobuf::Message& m) {
  std::string out;
  google::protobuf::io::StringOutputStream stream(&out);
  google::protobuf::io::CodedOutputStream coded(&stream);
  coded.SetSerializationDeterministic(true);
  m.SerializeToCodedStream(&coded);
  coded.Trim();
  return out;
}

void AppendPart(std::string& out, std::string_view part) {
  const uint64_t n = part.size();
  char len[8];
  for (int i = 0; i < 8; ++i) len[i] = static_cast<char>((n >> (8 * i)) & 0xff);
  out.append(len, 8);
  out.append(part);
}

v1::JobState ProtoState(store::JobState s) {
  return static_cast<v1::JobState>(static_cast<int>(s));
}

bool Terminal(v1::JobState s) {
  return s == v1::SUCCEEDED || s == v1::FAILED || s == v1::CANCELLED;
}

v1::JobSnapshot SnapshotOf(const store::JobRecord& r) {
  v1::JobSnapshot s;
  s.set_job_id(r.id);
  s.set_state(ProtoState(r.state));
  s.set_phase(Terminal(s.state()) ? v1::DONE : v1::WAITING);
  s.set_points_done(static_cast<uint64_t>(r.points_done));
  s.set_points_total(static_cast<uint64_t>(r.points_total));
  s.set_verdict(static_cast<v1::Verdict>(r.verdict));
  s.set_error_code(r.error_code);
  s.set_error_message(r.error_message);
  s.set_cancel_requested(r.cancel_requested);
  s.set_workpiece_id(r.workpiece_id);
  s.set_cell_name(r.cell_name);
  s.set_cell_version(static_cast<uint32_t>(r.cell_version));
  s.set_program_name(r.program_name);
  s.set_program_sha256(r.program_sha256);
  s.set_attempts(static_cast<uint32_t>(r.attempts));
  s.set_created_unix_ms(r.created_unix_ms);
  s.set_updated_unix_ms(r.updated_unix_ms);
  s.set_finished_unix_ms(r.finished_unix_ms);
  s.set_submitted_by(r.submitted_by);
  s.set_plc_job_number(r.plc_number);
  s.set_plc_program_number(r.plc_program);
  return s;
}

void CheckName(const std::string& name, const std::string& field) {
  const bool ok =
      !name.empty() && name.size() <= 64 && std::all_of(name.begin(), name.end(), [](char c) {
        return std::isalnum(static_cast<unsigned char>(c)) || c == '_' || c == '.' || c == '-';
      });
  if (!ok) {
    ThrowInvalid(field, "'" + name + "' is not a valid name: 1 to 64 of A-Z a-z 0-9 _ . -");
  }
}

// Fixtures and designs cannot name files on the daemon's machine: uploads carry the bytes.
void CheckNoFiles(const v1::Cell& cell, const std::string& field) {
  for (int k = 0; k < cell.fixtures_size(); ++k) {
    if (!cell.fixtures(k).mesh_file().empty()) {
      ThrowInvalid(field + ".fixtures[" + std::to_string(k) + "].meshFile",
                   "files cannot be named over the API (the daemon does not read the client's "
                   "files); fixtures are not supported in submissions yet");
    }
  }
}

v1::WorkpieceHeader HeaderOf(const v1::Workpiece& w, const std::string& field) {
  if (!w.design().step_file().empty()) {
    ThrowInvalid(field + ".design.stepFile",
                 "files cannot be named over the API; upload the STEP file with CreateWorkpiece "
                 "and submit its workpieceId");
  }
  if (w.stock().has_mesh_file()) {
    ThrowInvalid(field + ".stock.meshFile",
                 "files cannot be named over the API; upload the mesh with CreateWorkpiece and "
                 "submit its workpieceId");
  }
  v1::WorkpieceHeader h;
  *h.mutable_patches() = w.design().patches();
  if (w.stock().has_uniform_allowance_mm()) {
    h.set_uniform_allowance_mm(w.stock().uniform_allowance_mm());
  }
  if (w.stock().has_max_allowance_mm()) h.set_max_allowance_mm(w.stock().max_allowance_mm());
  *h.mutable_sampling() = w.sampling();
  return h;
}

}  // namespace

struct JobManager::Live {
  std::mutex mu;
  v1::JobSnapshot snapshot;
  std::atomic<uint64_t> version{1};
  std::atomic<bool> cancel{false};
};

JobManager::JobManager(store::Store& store, JobManagerOptions options, JobObserver observer)
    : store_(store), options_(options), observer_(std::move(observer)) {
  options_.workers = std::max(1, options_.workers);
}

JobManager::~JobManager() { Shutdown(); }

void JobManager::Start() {
  std::filesystem::remove_all(store_.dir() / "scratch");  // a crash's half-written files
  for (const store::JobRecord& r : store_.JobsToResume()) {
    auto live = std::make_shared<Live>();
    live->snapshot = SnapshotOf(r);
    live->snapshot.set_state(v1::QUEUED);
    live->snapshot.set_phase(v1::WAITING);
    if (r.state == store::JobState::kRunning && r.attempts >= options_.max_attempts) {
      const std::string why = "the daemon stopped during each of its " +
                              std::to_string(r.attempts) +
                              " attempts (a crash on this job?); not run again";
      store_.FinishJob(r.id, store::JobState::kFailed, v1::VERDICT_UNSPECIFIED, "", "ABORTED", why);
      if (observer_.on_state) {
        observer_.on_state(store::JobState::kRunning, store::JobState::kFailed);
      }
      spdlog::error("job {}: {}", r.id, why);
      continue;
    }
    if (r.state == store::JobState::kRunning) {
      store_.RequeueJob(r.id);
      if (observer_.on_state)
        observer_.on_state(store::JobState::kRunning, store::JobState::kQueued);
    }
    std::lock_guard lock(mu_);
    live_[r.id] = live;
    queue_.push_back(r.id);
    spdlog::info("job {}: re-queued after a restart (attempt {})", r.id, r.attempts + 1);
  }
  for (int k = 0; k < options_.workers; ++k) workers_.emplace_back([this] { WorkerLoop(); });
}

void JobManager::Shutdown() {
  if (shutting_down_.exchange(true)) {
    for (auto& w : workers_) {
      if (w.joinable()) w.join();
    }
    return;
  }
  {
    std::lock_guard lock(mu_);
    for (auto& [id, live] : live_) live->cancel = true;  // stops running jobs at a boundary
  }
  queue_cv_.notify_all();
  for (auto& w : workers_) {
    if (w.joinable()) w.join();
  }
}

size_t JobManager::queue_depth() const {
  std::lock_guard lock(mu_);
  return queue_.size();
}

void JobManager::set_queue_capacity(int capacity) {
  std::lock_guard lock(mu_);
  options_.queue_capacity = capacity;
}

JobManager::CreatedWorkpiece JobManager::CreateWorkpiece(const v1::WorkpieceHeader& header,
                                                         const std::string& step,
                                                         const std::string& mesh) {
  // Validate as a job's workpiece would be, so a bad upload fails now, not in every job.
  if (header.patches_size() == 0 && step.empty()) {
    ThrowInvalid("header.patches", "a workpiece needs NURBS patches or STEP bytes");
  }
  if (header.patches_size() > 0 && !step.empty()) {
    ThrowInvalid("stepChunk", "give NURBS patches or a STEP file, not both");
  }
  if (!header.has_uniform_allowance_mm() && mesh.empty()) {
    ThrowInvalid("header.uniformAllowanceMm", "a workpiece needs an allowance or a stock mesh");
  }
  if (header.has_uniform_allowance_mm() && !mesh.empty()) {
    ThrowInvalid("stockMeshChunk", "give a uniform allowance or a stock mesh, not both");
  }
  if (!mesh.empty() && header.stock_mesh_format() != "stl" && header.stock_mesh_format() != "obj" &&
      header.stock_mesh_format() != "ply") {
    ThrowInvalid("header.stockMeshFormat", "'" + header.stock_mesh_format() +
                                               "' is not one of stl, obj, ply (the mesh's format)");
  }
  auto check_file = [](const std::string& bytes, uint64_t size, const std::string& sha,
                       const std::string& field) {
    if (size != 0 && size != bytes.size()) {
      throw Error(
          ErrorCode::kInvalidArgument, field,
          "announced " + std::to_string(size) + " bytes, received " + std::to_string(bytes.size()));
    }
    if (!sha.empty() && sha != store::Sha256Hex(bytes)) {
      throw Error(ErrorCode::kInvalidArgument, field + "Sha256",
                  "the SHA-256 of the received bytes differs from the announced one");
    }
  };
  check_file(step, header.step_size_bytes(), header.step_sha256(), "header.step");
  check_file(mesh, header.stock_mesh_size_bytes(), header.stock_mesh_sha256(), "header.stockMesh");
  v1::WorkpieceHeader identity = header;  // the id covers the content, not the name or checks
  identity.clear_name();
  identity.clear_step_size_bytes();
  identity.clear_stock_mesh_size_bytes();
  identity.clear_step_sha256();
  identity.clear_stock_mesh_sha256();
  std::string content = "surfgrind-workpiece-v1";
  AppendPart(content, DeterministicBytes(identity));
  AppendPart(content, step);
  AppendPart(content, mesh);
  const std::string id = store::Sha256Hex(content);
  if (store_.GetWorkpiece(id)) return {id, true};

  // A STEP upload is read now, as a job would read it, so a damaged or wrong file is refused
  // here, naming it, rather than stored and failing every job that uses it.
  if (!step.empty()) {
    const std::string name = header.name().empty() ? "the STEP upload" : "'" + header.name() + "'";
    const std::filesystem::path scratch =
        std::filesystem::temp_directory_path() /
        ("surfgrind-upload-" + id.substr(0, 16) + "-" + std::to_string(NowUnixMs()) + ".step");
    {
      std::ofstream out(scratch, std::ios::binary);
      out.write(step.data(), static_cast<std::streamsize>(step.size()));
      if (!out) ThrowInvalid("stepChunk", "could not be staged for checking");
    }
    try {
      sim::LoadStepPatches(scratch);
    } catch (const Error& e) {
      std::error_code ec;
      std::filesystem::remove(scratch, ec);
      throw Error(ErrorCode::kInvalidArgument, "stepChunk", name + ": " + e.reason());
    }
    std::error_code ec;
    std::filesystem::remove(scratch, ec);
  }

  // Write the files first, then the record: a record never names missing files.
  const std::string folder = WorkpieceFolder(id);
  if (!step.empty()) store_.WriteArtefact(folder, "design.step", step);
  if (!mesh.empty()) store_.WriteArtefact(folder, "stock." + header.stock_mesh_format(), mesh);
  store::WorkpieceRecord rec;
  rec.id = id;
  rec.name = header.name();
  rec.spec = DeterministicBytes(identity);
  rec.created_unix_ms = NowUnixMs();
  rec.size_bytes = static_cast<int64_t>(rec.spec.size() + step.size() + mesh.size());
  const bool created = store_.PutWorkpiece(rec);
  return {id, !created};
}

v1::WorkpieceInfo JobManager::WorkpieceInfo(const std::string& id) {
  const auto rec = store_.GetWorkpiece(id);
  if (!rec) throw Error(ErrorCode::kNotFound, "workpieceId", "no workpiece '" + id + "'");
  v1::WorkpieceHeader h;
  h.ParseFromString(rec->spec);
  v1::WorkpieceInfo info;
  info.set_workpiece_id(rec->id);
  info.set_name(rec->name);
  info.set_created_unix_ms(rec->created_unix_ms);
  info.set_size_bytes(static_cast<uint64_t>(rec->size_bytes));
  auto file_size = [&](const std::string& name) -> std::string {
    std::error_code ec;
    const auto n = std::filesystem::file_size(store_.ArtefactPath(WorkpieceFolder(id), name), ec);
    return ec ? "?" : std::to_string(n);
  };
  const int np = h.patches_size();
  info.set_design(np > 0 ? std::to_string(np) + (np == 1 ? " NURBS patch" : " NURBS patches")
                         : "STEP, " + file_size("design.step") + " bytes");
  info.set_stock(h.has_uniform_allowance_mm()
                     ? "uniform allowance " + FormatNumber(h.uniform_allowance_mm()) + " mm"
                     : h.stock_mesh_format() + " mesh, " +
                           file_size("stock." + h.stock_mesh_format()) + " bytes");
  std::lock_guard lock(model_mu_);
  for (const auto& [key, model] : models_) {
    if (key == id) {
      info.set_model_cached(true);
      info.set_surfel_count(model->model->size());
    }
  }
  return info;
}

std::vector<v1::WorkpieceInfo> JobManager::ListWorkpieces() {
  std::vector<v1::WorkpieceInfo> out;
  for (const store::WorkpieceRecord& r : store_.ListWorkpieces())
    out.push_back(WorkpieceInfo(r.id));
  return out;
}

v1::CellInfo JobManager::PutCell(const std::string& name, const v1::Cell& cell) {
  CheckName(name, "name");
  CheckNoFiles(cell, "cell");
  service::CellFromProto(cell, {}, "cell");  // validates with field paths
  const store::CellRecord rec = store_.PutCell(name, DeterministicBytes(cell));
  v1::CellInfo info;
  info.set_name(rec.name);
  info.set_version(static_cast<uint32_t>(rec.version));
  *info.mutable_cell() = cell;
  info.set_created_unix_ms(rec.created_unix_ms);
  return info;
}

v1::CellInfo JobManager::GetCell(const std::string& name, uint32_t version) {
  const auto rec = store_.GetCell(name, static_cast<int32_t>(version));
  if (!rec) {
    throw Error(ErrorCode::kNotFound, "cellName",
                "no cell '" + name + "'" +
                    (version ? " at version " + std::to_string(version) : std::string()));
  }
  v1::CellInfo info;
  info.set_name(rec->name);
  info.set_version(static_cast<uint32_t>(rec->version));
  info.mutable_cell()->ParseFromString(rec->spec);
  info.set_created_unix_ms(rec->created_unix_ms);
  return info;
}

std::vector<v1::CellInfo> JobManager::ListCells() {
  std::vector<v1::CellInfo> out;
  for (const store::CellRecord& r : store_.ListCells()) {
    out.push_back(GetCell(r.name, static_cast<uint32_t>(r.version)));
  }
  return out;
}

JobManager::Resolved JobManager::Resolve(const v1::SubmitProgramRequest& request,
                                         const std::string& who) {
  // Everything that can be checked without the model is checked now, so a malformed program is
  // INVALID_ARGUMENT with its field path rather than a failed job.
  if (request.idempotency_key().size() > 128) {
    ThrowInvalid("idempotencyKey", "is " + std::to_string(request.idempotency_key().size()) +
                                       " characters long; at most 128");
  }
  if (!request.has_program()) ThrowInvalid("program", "is required");
  if (!request.has_tolerance()) ThrowInvalid("tolerance", "is required");
  const service::ProgramInputs program = service::ProgramFromProto(request.program());
  size_t points = program.programmed_points;
  if (points > static_cast<size_t>(options_.max_program_points)) {
    throw Error(ErrorCode::kResourceExhausted, "program",
                "has " + std::to_string(points) + " points; this daemon takes at most " +
                    std::to_string(options_.max_program_points));
  }
  v1::Job job;
  *job.mutable_tolerance() = request.tolerance();
  *job.mutable_program() = request.program();
  service::ToleranceFromProto(job);

  std::string cell_name;
  int32_t cell_version = 0;
  switch (request.cell_source_case()) {
    case v1::SubmitProgramRequest::kCellName: {
      const v1::CellInfo info = GetCell(request.cell_name(), request.cell_version());
      cell_name = info.name();
      cell_version = static_cast<int32_t>(info.version());
      *job.mutable_cell() = info.cell();
      break;
    }
    case v1::SubmitProgramRequest::kCell:
      CheckNoFiles(request.cell(), "cell");
      *job.mutable_cell() = request.cell();
      break;
    default:
      ThrowInvalid("cellName", "a cell is required: cellName of a stored cell, or cell inline");
  }
  const service::CellInputs cell = service::CellFromProto(job.cell(), {}, "cell");
  // The program against this cell's wheel now, as a job would check it, not in a failed job.
  service::CheckInfeed(program, cell.wheel);

  std::string workpiece_id;
  switch (request.workpiece_source_case()) {
    case v1::SubmitProgramRequest::kWorkpieceId:
      if (!store_.GetWorkpiece(request.workpiece_id())) {
        throw Error(
            ErrorCode::kNotFound, "workpieceId",
            "no workpiece '" + request.workpiece_id() + "'; upload it with CreateWorkpiece");
      }
      workpiece_id = request.workpiece_id();
      break;
    case v1::SubmitProgramRequest::kWorkpiece: {
      v1::WorkpieceHeader h = HeaderOf(request.workpiece(), "workpiece");
      service::WorkpieceFromProto(request.workpiece(), {}, "workpiece");  // validates
      workpiece_id = CreateWorkpiece(h, "", "").id;
      break;
    }
    default:
      ThrowInvalid("workpieceId",
                   "a workpiece is required: workpieceId of an upload, or workpiece inline");
  }

  const std::string program_bytes = DeterministicBytes(request.program());
  store::JobRecord rec;
  rec.id = store::NewJobId();
  rec.idempotency_key = request.idempotency_key();
  rec.request_sha256 = store::Sha256Hex(DeterministicBytes(request));
  rec.workpiece_id = workpiece_id;
  rec.cell_name = cell_name;
  rec.cell_version = cell_version;
  rec.program_sha256 = store::Sha256Hex(program_bytes);
  rec.program_name = request.program().name();
  rec.request = DeterministicBytes(job);
  rec.state = store::JobState::kQueued;
  rec.submitted_by = who;
  rec.points_total = 0;
  return {std::move(rec), program_bytes};
}

JobManager::Submitted JobManager::Submit(const v1::SubmitProgramRequest& request,
                                         const std::string& who, uint32_t plc_program) {
  if (shutting_down_) {
    throw Error(ErrorCode::kUnavailable, "", "surfgrindd is shutting down; submit again later");
  }
  auto [rec, program_bytes] = Resolve(request, who);
  rec.plc_program = plc_program;
  const std::string workpiece_id = rec.workpiece_id;

  // The queue bound is checked before the job is stored: a refused submission leaves nothing.
  // The place is held while the job is written (an fsync), without holding the lock.
  {
    std::lock_guard lock(mu_);
    const int waiting = static_cast<int>(queue_.size()) + reserved_;
    if (waiting >= options_.queue_capacity) {
      throw Error(
          ErrorCode::kResourceExhausted, "",
          "the job queue is full (" + std::to_string(waiting) + " jobs waiting); retry later");
    }
    ++reserved_;
  }
  bool existing = false;
  store::JobRecord stored;
  try {
    stored = store_.CreateJob(rec, program_bytes, &existing);
  } catch (...) {
    std::lock_guard lock(mu_);
    --reserved_;
    throw;
  }
  {
    std::lock_guard lock(mu_);
    --reserved_;
    if (existing) return {stored.id, stored.program_sha256, true, stored.plc_number};
    auto live = std::make_shared<Live>();
    live->snapshot = SnapshotOf(stored);
    live_[stored.id] = live;
    queue_.push_back(stored.id);
  }
  queue_cv_.notify_one();
  if (observer_.on_state) observer_.on_state(store::JobState{}, store::JobState::kQueued);
  spdlog::info("job {}: queued, program '{}' sha256 {} on workpiece {} by {}", stored.id,
               rec.program_name, rec.program_sha256.substr(0, 12), workpiece_id.substr(0, 12), who);
  return {stored.id, stored.program_sha256, false, stored.plc_number};
}

v1::PlcProgram JobManager::PlcProgramOf(const store::PlcProgramRecord& r) {
  v1::PlcProgram p;
  p.set_number(r.number);
  p.set_program_name(r.program_name);
  p.set_program_sha256(r.program_sha256);
  p.set_workpiece_id(r.workpiece_id);
  p.set_cell_name(r.cell_name);
  p.set_cell_version(static_cast<uint32_t>(r.cell_version));
  p.set_updated_unix_ms(r.updated_unix_ms);
  p.set_updated_by(r.updated_by);
  if (!r.request.empty() && !p.mutable_submit()->ParseFromString(r.request)) {
    throw Error(ErrorCode::kInternal, "plcProgram",
                "stored PLC program " + std::to_string(r.number) + " cannot be parsed");
  }
  return p;
}

v1::PlcProgram JobManager::PutPlcProgram(uint32_t number, const v1::SubmitProgramRequest& submit,
                                         const std::string& who) {
  if (number == 0) ThrowInvalid("number", "is 0; PLC program numbers are 1 to 4294967295");
  if (!submit.idempotency_key().empty()) {
    ThrowInvalid("submit.idempotencyKey",
                 "must be empty: each Validate of a PLC program is a new job");
  }
  // Checked as SubmitProgram checks it, so the PLC's Validate cannot fail on the program's form.
  Resolved resolved;
  try {
    resolved = Resolve(submit, who);
  } catch (const Error& e) {
    throw Error(e.code(), e.where().empty() ? "submit" : "submit." + e.where(), e.reason());
  }
  store::PlcProgramRecord r;
  r.number = number;
  r.program_name = resolved.job.program_name;
  r.program_sha256 = resolved.job.program_sha256;
  r.workpiece_id = resolved.job.workpiece_id;
  // A stored cell is kept as named: version 0 means the latest at each Validate.
  if (submit.cell_source_case() == v1::SubmitProgramRequest::kCellName) {
    r.cell_name = submit.cell_name();
    r.cell_version = static_cast<int32_t>(submit.cell_version());
  }
  v1::SubmitProgramRequest kept = submit;
  if (submit.workpiece_source_case() == v1::SubmitProgramRequest::kWorkpiece) {
    kept.set_workpiece_id(r.workpiece_id);  // stored by Resolve: keep the reference, not a copy
  }
  r.request = DeterministicBytes(kept);
  r.updated_by = who;
  r = store_.PutPlcProgram(r);
  r.request.clear();
  spdlog::info("PLC program {}: '{}' sha256 {} stored by {}", number, r.program_name,
               r.program_sha256.substr(0, 12), who);
  return PlcProgramOf(r);
}

v1::PlcProgram JobManager::GetPlcProgram(uint32_t number) {
  const auto r = store_.GetPlcProgram(number);
  if (!r) throw Error(ErrorCode::kNotFound, "number", "no PLC program " + std::to_string(number));
  return PlcProgramOf(*r);
}

std::vector<v1::PlcProgram> JobManager::ListPlcPrograms() {
  std::vector<v1::PlcProgram> out;
  for (const store::PlcProgramRecord& r : store_.ListPlcPrograms()) out.push_back(PlcProgramOf(r));
  return out;
}

bool JobManager::DeletePlcProgram(uint32_t number) {
  const bool deleted = store_.DeletePlcProgram(number);
  if (deleted) spdlog::info("PLC program {}: deleted", number);
  return deleted;
}

JobManager::Submitted JobManager::SubmitPlcProgram(uint32_t number, const std::string& who) {
  const auto r = store_.GetPlcProgram(number);
  if (!r) throw Error(ErrorCode::kNotFound, "number", "no PLC program " + std::to_string(number));
  v1::SubmitProgramRequest request;
  if (!request.ParseFromString(r->request)) {
    throw Error(ErrorCode::kInternal, "plcProgram",
                "stored PLC program " + std::to_string(number) + " cannot be parsed");
  }
  return Submit(request, who, number);
}

std::string JobManager::JobIdOfPlcNumber(uint32_t number) {
  auto id = number == 0 ? std::nullopt : store_.JobIdOfPlcNumber(number);
  if (!id)
    throw Error(ErrorCode::kNotFound, "jobNumber", "no job number " + std::to_string(number));
  return *id;
}

std::shared_ptr<JobManager::Live> JobManager::LiveOf(const std::string& id) const {
  std::lock_guard lock(mu_);
  auto it = live_.find(id);
  return it == live_.end() ? nullptr : it->second;
}

v1::JobSnapshot JobManager::Snapshot(const std::string& id, uint64_t* version) {
  if (auto live = LiveOf(id)) {
    std::lock_guard lock(live->mu);
    if (version) *version = live->version;
    return live->snapshot;
  }
  const auto rec = store_.GetJob(id);
  if (!rec) throw Error(ErrorCode::kNotFound, "jobId", "no job '" + id + "'");
  if (version) *version = 0;
  v1::JobSnapshot s = SnapshotOf(*rec);
  if (rec->state == store::JobState::kSucceeded || rec->state == store::JobState::kCancelled) {
    v1::SimulationResult result;
    if (result.ParseFromString(rec->result)) {
      s.set_removed_volume_mm3(result.removed_volume_mm3());
      *s.mutable_error() = result.error();
      *s.mutable_classes() = result.classes();
    }
  }
  for (const store::AuditRecord& a : store_.ListAudit(id)) {
    if (a.outcome == "released") s.set_released(true);
  }
  return s;
}

uint64_t JobManager::Version(const std::string& id) const {
  auto live = LiveOf(id);
  return live ? live->version.load() : 0;
}

void JobManager::Publish(Live& live, const std::function<void(v1::JobSnapshot&)>& change) {
  std::lock_guard lock(live.mu);
  change(live.snapshot);
  live.snapshot.set_updated_unix_ms(NowUnixMs());
  ++live.version;
}

v1::JobSnapshot JobManager::Cancel(const std::string& id) {
  auto live = LiveOf(id);
  if (!live) return Snapshot(id);  // finished (or unknown: NOT_FOUND): nothing to do
  store_.RequestCancel(id);
  live->cancel = true;
  bool was_queued = false;
  {
    std::lock_guard lock(mu_);
    auto it = std::find(queue_.begin(), queue_.end(), id);
    if (it != queue_.end()) {
      queue_.erase(it);
      was_queued = true;
    }
  }
  if (was_queued) {
    store_.FinishJob(id, store::JobState::kCancelled, 0, "", "", "cancelled before it ran");
    Publish(*live, [](v1::JobSnapshot& s) {
      s.set_state(v1::CANCELLED);
      s.set_phase(v1::DONE);
      s.set_cancel_requested(true);
    });
    if (observer_.on_state)
      observer_.on_state(store::JobState::kQueued, store::JobState::kCancelled);
    Retire(id);
  } else {
    Publish(*live, [](v1::JobSnapshot& s) { s.set_cancel_requested(true); });
  }
  spdlog::info("job {}: cancel requested", id);
  return Snapshot(id);
}

void JobManager::Retire(const std::string& id) {
  std::lock_guard lock(mu_);
  live_.erase(id);
}

v1::GetResultResponse JobManager::Result(const std::string& id) {
  v1::GetResultResponse out;
  *out.mutable_job() = Snapshot(id);
  const v1::JobState s = out.job().state();
  if (!Terminal(s)) {
    throw Error(ErrorCode::kFailedPrecondition, "jobId",
                "job " + id + " is " + v1::JobState_Name(s) + "; WatchJob it until it finishes");
  }
  const auto rec = store_.GetJob(id);
  if (rec && !rec->result.empty()) out.mutable_result()->ParseFromString(rec->result);
  return out;
}

v1::ListJobsResponse JobManager::List(const v1::ListJobsRequest& request) {
  if (request.page_size() > 1000) {
    ThrowInvalid("pageSize", std::to_string(request.page_size()) + " is over the limit of 1000");
  }
  store::JobFilter f;
  if (request.state() != v1::JOB_STATE_UNSPECIFIED) {
    f.state = static_cast<store::JobState>(static_cast<int>(request.state()));
  }
  f.workpiece_id = request.workpiece_id();
  f.cell_name = request.cell_name();
  f.program_sha256 = request.program_sha256();
  f.since_unix_ms = request.since_unix_ms();
  f.until_unix_ms = request.until_unix_ms();
  std::string next;
  const int page = request.page_size() == 0 ? 50 : static_cast<int>(request.page_size());
  v1::ListJobsResponse out;
  for (const store::JobRecord& r : store_.ListJobs(f, page, request.page_token(), &next)) {
    if (auto live = LiveOf(r.id)) {
      std::lock_guard lock(live->mu);
      *out.add_jobs() = live->snapshot;
    } else {
      v1::JobSnapshot* s = out.add_jobs();
      *s = SnapshotOf(r);
      // Only a PASS can have been released: one indexed audit lookup for those alone.
      if (r.state == store::JobState::kSucceeded && r.verdict == store::kVerdictPass) {
        for (const store::AuditRecord& a : store_.ListAudit(r.id)) {
          if (a.outcome == "released") s->set_released(true);
        }
      }
    }
  }
  out.set_next_page_token(next);
  return out;
}

v1::Program JobManager::Program(const std::string& id) {
  const auto rec = store_.GetJob(id);
  if (!rec) throw Error(ErrorCode::kNotFound, "jobId", "no job '" + id + "'");
  v1::Program p;
  const auto bytes = store_.GetProgram(rec->program_sha256);
  if (!bytes || !p.ParseFromString(*bytes)) {
    throw Error(ErrorCode::kInternal, "jobId", "the program of job " + id + " is missing");
  }
  return p;
}

JobManager::Plan JobManager::PlanOf(const std::string& id) {
  const auto rec = store_.GetJob(id);
  if (!rec) throw Error(ErrorCode::kNotFound, "jobId", "no job '" + id + "'");
  v1::Job job;
  if (!job.ParseFromString(rec->request)) {
    throw Error(ErrorCode::kInternal, "jobId",
                "the stored request of job " + id + " does not parse");
  }
  Plan plan;
  plan.model = Model(rec->workpiece_id);
  plan.prepared = service::PrepareSimulation(job, *plan.model->model, plan.model->patch_count, {});
  return plan;
}

std::shared_ptr<const CachedModel> JobManager::Model(const std::string& workpiece_id) {
  std::promise<std::shared_ptr<const CachedModel>> promise;
  {
    std::unique_lock lock(model_mu_);
    for (auto it = models_.begin(); it != models_.end(); ++it) {
      if (it->first == workpiece_id) {
        models_.splice(models_.begin(), models_, it);  // most recently used first
        if (observer_.on_model) observer_.on_model(true);
        return models_.front().second;
      }
    }
    auto b = building_.find(workpiece_id);
    if (b != building_.end()) {  // another worker builds it: wait for that one
      auto future = b->second;
      lock.unlock();
      if (observer_.on_model) observer_.on_model(true);
      return future.get();
    }
    building_[workpiece_id] = promise.get_future().share();
  }
  auto finish = [&](std::shared_ptr<const CachedModel> m, std::exception_ptr e) {
    std::lock_guard lock(model_mu_);
    building_.erase(workpiece_id);
    if (m) {
      models_.emplace_front(workpiece_id, m);
      while (static_cast<int>(models_.size()) > std::max(1, options_.model_cache_size)) {
        models_.pop_back();
      }
      promise.set_value(m);
    } else {
      promise.set_exception(e);
    }
  };
  try {
    if (observer_.on_model) observer_.on_model(false);
    const auto rec = store_.GetWorkpiece(workpiece_id);
    if (!rec)
      throw Error(ErrorCode::kNotFound, "workpieceId", "no workpiece '" + workpiece_id + "'");
    v1::WorkpieceHeader h;
    h.ParseFromString(rec->spec);
    v1::Workpiece w;
    *w.mutable_design()->mutable_patches() = h.patches();
    const std::string folder = WorkpieceFolder(workpiece_id);
    if (h.patches_size() == 0) w.mutable_design()->set_step_file("design.step");
    if (h.has_uniform_allowance_mm()) {
      w.mutable_stock()->set_uniform_allowance_mm(h.uniform_allowance_mm());
    } else {
      w.mutable_stock()->set_mesh_file("stock." + h.stock_mesh_format());
    }
    if (h.has_max_allowance_mm()) w.mutable_stock()->set_max_allowance_mm(h.max_allowance_mm());
    *w.mutable_sampling() = h.sampling();
    const std::filesystem::path base = store_.ArtefactPath(folder, "design.step").parent_path();
    const service::WorkpieceInputs in = service::WorkpieceFromProto(w, base, "workpiece");
    auto m = std::make_shared<CachedModel>();
    m->model = service::BuildModel(in, "workpiece");
    m->patch_count = in.patches.size();
    finish(m, nullptr);
    return m;
  } catch (...) {
    finish(nullptr, std::current_exception());
    throw;
  }
}

void JobManager::WorkerLoop() {
  for (;;) {
    std::string id;
    {
      std::unique_lock lock(mu_);
      queue_cv_.wait(lock, [&] { return shutting_down_ || !queue_.empty(); });
      if (shutting_down_) return;  // queued jobs stay queued in the store: they run on restart
      id = queue_.front();
      queue_.pop_front();
    }
    ++running_;
    try {
      Run(id);
    } catch (const std::exception& e) {
      spdlog::error("job {}: internal error outside the job: {}", id, e.what());
    }
    --running_;
  }
}

void JobManager::Run(const std::string& id) {
  LogContext log_context(id, "");
  auto live = LiveOf(id);
  if (!live) return;  // cancelled while queued
  const auto rec = store_.GetJob(id);
  if (!rec) return;
  store_.SetJobRunning(id);
  const auto t_start = Clock::now();
  Publish(*live, [&](v1::JobSnapshot& s) {
    s.set_state(v1::RUNNING);
    s.set_phase(v1::BUILDING_MODEL);
    s.set_attempts(static_cast<uint32_t>(rec->attempts + 1));
  });
  if (observer_.on_state) observer_.on_state(store::JobState::kQueued, store::JobState::kRunning);
  spdlog::info("job {}: running (attempt {})", id, rec->attempts + 1);

  auto finish = [&](store::JobState state, v1::Verdict verdict, const std::string& result,
                    const std::string& code, const std::string& message) {
    store_.FinishJob(id, state, static_cast<int32_t>(verdict), result, code, message);
    Publish(*live, [&](v1::JobSnapshot& s) {
      s.set_state(ProtoState(state));
      s.set_phase(v1::DONE);
      s.set_verdict(verdict);
      s.set_error_code(code);
      s.set_error_message(message);
      s.set_finished_unix_ms(NowUnixMs());
      s.set_eta_s(0);
    });
    if (observer_.on_state) observer_.on_state(store::JobState::kRunning, state);
    Retire(id);
  };

  v1::Job job;
  if (!job.ParseFromString(rec->request)) {
    finish(store::JobState::kFailed, v1::VERDICT_UNSPECIFIED, "", "INTERNAL",
           "the stored request does not parse");
    return;
  }
  try {
    const auto t_model = Clock::now();
    const std::shared_ptr<const CachedModel> model = Model(rec->workpiece_id);
    const double model_ms =
        std::chrono::duration<double, std::milli>(Clock::now() - t_model).count();
    service::PreparedSimulation prepared;
    try {
      prepared = service::PrepareSimulation(job, *model->model, model->patch_count, {});
    } catch (const Error& e) {
      // The program does not fit this workpiece (out of reach, no such patch): a result, not an
      // RPC error, since it could only be known with the model.
      v1::SimulationResult result;
      result.set_verdict(v1::REJECTED);
      result.add_reasons(e.what());
      finish(store::JobState::kSucceeded, v1::REJECTED, result.SerializeAsString(), "", "");
      spdlog::info("job {}: REJECTED before simulation: {}", id, e.what());
      return;
    }
    const size_t total = prepared.points.size();
    store_.SetJobProgress(id, 0, static_cast<int64_t>(total));
    const auto t_sim = Clock::now();
    Publish(*live, [&](v1::JobSnapshot& s) {
      s.set_phase(v1::SIMULATING);
      s.set_points_total(total);
    });
    service::SimulationHooks hooks;
    hooks.progress_every = std::max<size_t>(10, std::min<size_t>(200, total / 50 + 1));
    hooks.on_progress = [&](const sim::ProgramProgress& p) {
      const double elapsed_s = std::chrono::duration<double>(Clock::now() - t_sim).count();
      const double rate = elapsed_s > 0 ? p.done / elapsed_s : 0;
      Publish(*live, [&](v1::JobSnapshot& s) {
        s.set_points_done(p.done);
        s.set_eta_s(rate > 0 ? (p.total - p.done) / rate : 0);
        s.set_removed_volume_mm3(p.removed_volume_mm3);
        service::FillAssessment(p.assessment, s.mutable_error(), s.mutable_classes());
        if (p.done == p.total) s.set_phase(v1::ASSESSING);
      });
      store_.SetJobProgress(id, static_cast<int64_t>(p.done), static_cast<int64_t>(p.total));
      return !live->cancel.load();
    };
    service::SimulationOutcome outcome = service::Simulate(*model->model, prepared, hooks);
    if (observer_.on_simulated && outcome.points_done > 0) {
      observer_.on_simulated(outcome.result.timings().per_contact_point_us(), outcome.points_done);
    }
    if (!outcome.completed && shutting_down_) {
      // Stopped by the shutdown, not by a user: it runs again from the start on restart.
      store_.RequeueJob(id);
      if (observer_.on_state)
        observer_.on_state(store::JobState::kRunning, store::JobState::kQueued);
      Publish(*live, [&](v1::JobSnapshot& s) {
        s.set_state(v1::QUEUED);
        s.set_phase(v1::WAITING);
      });
      spdlog::info("job {}: stopped at contact point {} by the shutdown; re-runs on restart", id,
                   outcome.points_done);
      return;
    }
    Publish(*live, [&](v1::JobSnapshot& s) { s.set_phase(v1::WRITING); });
    const auto t_write = Clock::now();
    // The artefacts first, then the result that points to them.
    const sim::SurfelState& state = *outcome.state;
    // The image and PLY writers write files: into a scratch folder, read back, and stored with
    // the final surfels as artefacts in one durable batch (one sync for all), before the result
    // that refers to them is committed.
    const std::filesystem::path scratch = store_.dir() / "scratch" / id;
    std::filesystem::remove_all(scratch);
    std::filesystem::create_directories(scratch);
    auto read = [&](const std::string& name) {
      std::ifstream in(scratch / name, std::ios::binary);
      return std::string((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
    };
    sim::WriteErrorMapPng(scratch / "error_map.png", *model->model, state, prepared.band);
    sim::WriteSurfelsPly(scratch / "surfels.ply", *model->model, state, prepared.band);
    const std::string png = read("error_map.png"), ply = read("surfels.ply");
    std::filesystem::remove_all(scratch);
    store_.WriteArtefacts(
        id, {{"error_map.png", png},
             {"surfels.ply", ply},
             {"final_d.f32", std::string_view(reinterpret_cast<const char*>(state.d_mm.data()),
                                              state.d_mm.size() * sizeof(float))}});
    v1::SimulationResult& result = outcome.result;
    auto* t = result.mutable_timings();
    t->set_model_ms(model_ms);
    t->set_write_ms(std::chrono::duration<double, std::milli>(Clock::now() - t_write).count());
    t->set_total_ms(std::chrono::duration<double, std::milli>(Clock::now() - t_start).count());
    const bool cancelled = !outcome.completed;
    finish(cancelled ? store::JobState::kCancelled : store::JobState::kSucceeded, result.verdict(),
           result.SerializeAsString(), "", cancelled ? "cancelled; the result is partial" : "");
    spdlog::info("job {}: {} {} in {:.0f} ms ({} contact points, {:.1f} us each)", id,
                 cancelled ? "CANCELLED" : "SUCCEEDED", v1::Verdict_Name(result.verdict()),
                 t->total_ms(), outcome.points_done, t->per_contact_point_us());
  } catch (const Error& e) {
    finish(store::JobState::kFailed, v1::VERDICT_UNSPECIFIED, "", ErrorCodeName(e.code()),
           e.what());
    spdlog::warn("job {}: FAILED: {}", id, e.what());
  } catch (const std::exception& e) {
    finish(store::JobState::kFailed, v1::VERDICT_UNSPECIFIED, "", "INTERNAL", e.what());
    spdlog::error("job {}: FAILED with an internal error: {}", id, e.what());
  }
}

int64_t FinishedState::Nearest(const Eigen::Vector3d& p, double* distance_mm) const {
  if (ids.empty()) return -1;
  const Eigen::Vector3d rel = (p - origin) / cell_mm;
  Eigen::Vector3i c;
  for (int k = 0; k < 3; ++k) {
    c[k] = std::clamp(static_cast<int>(std::floor(rel[k])), 0, dims[k] - 1);
  }
  // Rings of cells around the query's (clamped) cell, until no closer surfel can exist.
  double best2 = INFINITY;
  int64_t best = -1;
  const int max_ring = dims.maxCoeff();
  for (int ring = 0; ring <= max_ring; ++ring) {
    for (int z = c.z() - ring; z <= c.z() + ring; ++z) {
      if (z < 0 || z >= dims.z()) continue;
      for (int y = c.y() - ring; y <= c.y() + ring; ++y) {
        if (y < 0 || y >= dims.y()) continue;
        for (int x = c.x() - ring; x <= c.x() + ring; ++x) {
          if (x < 0 || x >= dims.x()) continue;
          if (std::max({std::abs(x - c.x()), std::abs(y - c.y()), std::abs(z - c.z())}) != ring) {
            continue;  // inner cells were searched in earlier rings
          }
          const size_t cell =
              x + static_cast<size_t>(dims.x()) * (y + static_cast<size_t>(dims.y()) * z);
          for (uint32_t k = cell_start[cell]; k < cell_start[cell + 1]; ++k) {
            const double d2 = (points[ids[k]].cast<double>() - p).squaredNorm();
            if (d2 < best2) {
              best2 = d2;
              best = ids[k];
            }
          }
        }
      }
    }
    // Any surfel outside the searched cube is at least this far from the query.
    const Eigen::Vector3d lo = origin + cell_mm * (c.cast<double>().array() - ring).matrix();
    const Eigen::Vector3d hi = origin + cell_mm * (c.cast<double>().array() + ring + 1).matrix();
    const double margin = std::min((p - lo).minCoeff(), (hi - p).minCoeff());
    if (best >= 0 && margin > 0 && best2 <= margin * margin) break;
  }
  if (distance_mm) *distance_mm = std::sqrt(best2);
  return best;
}

std::shared_ptr<const FinishedState> JobManager::Finished(const std::string& id) {
  {
    std::lock_guard lock(finished_mu_);
    for (auto it = finished_.begin(); it != finished_.end(); ++it) {
      if (it->first == id) {
        finished_.splice(finished_.begin(), finished_, it);
        return finished_.front().second;
      }
    }
  }
  const auto rec = store_.GetJob(id);
  if (!rec) throw Error(ErrorCode::kNotFound, "jobId", "no job '" + id + "'");
  if (rec->result.empty()) {
    throw Error(
        ErrorCode::kFailedPrecondition, "jobId",
        "job " + id + " has no result (it is " + v1::JobState_Name(ProtoState(rec->state)) + ")");
  }
  const auto d_bytes = store_.ReadArtefact(id, "final_d.f32");
  if (!d_bytes) {
    throw Error(ErrorCode::kFailedPrecondition, "jobId",
                "job " + id + " stopped before it was simulated; it has no predicted surface");
  }
  auto f = std::make_shared<FinishedState>();
  f->model = Model(rec->workpiece_id);
  const sim::WorkpieceModel& m = *f->model->model;
  if (d_bytes->size() != m.size() * sizeof(float)) {
    throw Error(ErrorCode::kInternal, "jobId",
                "the stored surfels of job " + id + " do not match its workpiece's model");
  }
  f->d_mm.resize(m.size());
  std::memcpy(f->d_mm.data(), d_bytes->data(), d_bytes->size());
  v1::Job job;
  job.ParseFromString(rec->request);
  f->band = service::ToleranceFromProto(job);
  f->toleranced = service::TolerancedPatches(job, f->model->patch_count);
  // Final displaced points and a uniform grid over them (cells of about 4 surfel spacings).
  f->points.resize(m.size());
  Eigen::Vector3d lo = Eigen::Vector3d::Constant(INFINITY), hi = -lo;
  for (size_t i = 0; i < m.size(); ++i) {
    const float d = f->d_mm[i];
    f->points[i] = std::isfinite(d) ? Eigen::Vector3f(m.p_WB[i] + d * m.n_W[i])
                                    : Eigen::Vector3f::Constant(NAN);
    if (std::isfinite(d)) {
      lo = lo.cwiseMin(f->points[i].cast<double>());
      hi = hi.cwiseMax(f->points[i].cast<double>());
    }
  }
  if (lo.allFinite()) {
    const Eigen::Vector3d ext = (hi - lo).cwiseMax(1e-3);
    // About 4 surfels per cell on a surface: cell edge from the area per surfel.
    double area = 0;
    for (size_t i = 0; i < m.size(); ++i) area += m.area_mm2[i];
    f->cell_mm = std::max(1e-3, 2.0 * std::sqrt(area / std::max<size_t>(1, m.size())));
    for (int k = 0; k < 3; ++k) {
      f->dims[k] = std::clamp(static_cast<int>(std::ceil(ext[k] / f->cell_mm)), 1, 1024);
    }
    f->cell_mm =
        std::max({f->cell_mm, ext.x() / f->dims.x(), ext.y() / f->dims.y(), ext.z() / f->dims.z()});
    f->origin = lo;
    const size_t cells = static_cast<size_t>(f->dims.x()) * f->dims.y() * f->dims.z();
    f->cell_start.assign(cells + 1, 0);
    std::vector<uint32_t> cell_of(m.size(), UINT32_MAX);
    for (size_t i = 0; i < m.size(); ++i) {
      if (!std::isfinite(f->d_mm[i])) continue;
      const Eigen::Vector3d rel = (f->points[i].cast<double>() - lo) / f->cell_mm;
      Eigen::Vector3i c;
      for (int k = 0; k < 3; ++k) {
        c[k] = std::clamp(static_cast<int>(std::floor(rel[k])), 0, f->dims[k] - 1);
      }
      cell_of[i] =
          static_cast<uint32_t>(c.x() + static_cast<size_t>(f->dims.x()) *
                                            (c.y() + static_cast<size_t>(f->dims.y()) * c.z()));
      ++f->cell_start[cell_of[i] + 1];
    }
    for (size_t c = 0; c < cells; ++c) f->cell_start[c + 1] += f->cell_start[c];
    f->ids.resize(f->cell_start[cells]);
    std::vector<uint32_t> cursor(f->cell_start.begin(), f->cell_start.end() - 1);
    for (size_t i = 0; i < m.size(); ++i) {
      if (cell_of[i] != UINT32_MAX) f->ids[cursor[cell_of[i]]++] = static_cast<uint32_t>(i);
    }
  }
  std::lock_guard lock(finished_mu_);
  finished_.emplace_front(id, f);
  while (static_cast<int>(finished_.size()) > std::max(1, options_.finished_cache_size)) {
    finished_.pop_back();
  }
  return f;
}

}  // namespace surfgrind::daemon
