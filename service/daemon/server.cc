#include "daemon/server.h"

#include <grpcpp/ext/proto_server_reflection_plugin.h>
#include <grpcpp/grpcpp.h>
#include <grpcpp/health_check_service_interface.h>
#include <spdlog/spdlog.h>

#include <chrono>
#include <cmath>
#include <condition_variable>
#include <map>
#include <mutex>
#include <optional>
#include <set>
#include <thread>

#include "daemon/live_runner.h"
#include "daemon/log_context.h"
#include "daemon/plc_handshake.h"
#include "surfgrind/service/grpc_code_name.h"
#include "surfgrind/service/process.h"
#include "surfgrind/service/report.h"
#include "surfgrind/sim/error.h"
#include "surfgrind/store/sha256.h"
#include "surfgrind/v1/service.grpc.pb.h"

namespace surfgrind::daemon {
namespace {

using Clock = std::chrono::steady_clock;

int64_t NowUnixMs() {
  return std::chrono::duration_cast<std::chrono::milliseconds>(
             std::chrono::system_clock::now().time_since_epoch())
      .count();
}

grpc::Status ToStatus(const Error& e) {
  return grpc::Status(static_cast<grpc::StatusCode>(GrpcCodeFor(e.code())), e.what());
}

const char* RoleName(Role r) {
  switch (r) {
    case Role::kViewer:
      return "viewer";
    case Role::kOperator:
      return "operator";
    case Role::kController:
      return "controller";
  }
  return "?";
}

// Who is calling: the token's name and role.
struct Caller {
  std::string name = "anonymous";
  std::string peer;
  bool all_roles = false;  // no tokens configured (loopback development mode)
  Role role = Role::kViewer;
  bool Has(Role needed) const { return all_roles || needed == Role::kViewer || role == needed; }
};

constexpr size_t kChunkBytes = 1 << 20;

}  // namespace

template <class Msg>
struct StreamSlot;
template <class Msg>
class StreamWriter;
using WatchSlot = StreamSlot<v1::JobSnapshot>;
using CellSlot = StreamSlot<v1::LiveState>;

int GrpcCodeFor(ErrorCode code) { return static_cast<int>(code); }

struct Daemon::Impl {
  ServerSettings settings;
  std::unique_ptr<store::Store> store;
  std::unique_ptr<JobManager> jobs;
  std::unique_ptr<drivers::ControllerLink> link;
  std::unique_ptr<metrics::Registry> own_registry;
  metrics::Registry* registry = nullptr;
  std::unique_ptr<grpc::Server> server;
  int port = 0;

  std::mutex tokens_mu;
  std::vector<Token> tokens;

  std::atomic<bool> shutting_down{false};
  std::mutex done_mu;
  std::condition_variable done_cv;
  bool done = false;

  // Metrics.
  metrics::Family<metrics::Counter>* rpcs = nullptr;
  metrics::Family<metrics::Gauge>* jobs_by_state = nullptr;
  metrics::Gauge* queue_depth = nullptr;
  metrics::Gauge* running = nullptr;
  metrics::Counter* sim_points = nullptr;
  metrics::Counter* sim_seconds = nullptr;
  metrics::Histogram* us_per_point = nullptr;
  metrics::Family<metrics::Counter>* models = nullptr;
  metrics::Family<metrics::Counter>* releases = nullptr;
  metrics::Family<metrics::Gauge>* link_state = nullptr;
  metrics::Family<metrics::Gauge>* cell_link_state = nullptr;
  metrics::Family<metrics::Counter>* cell_link_events = nullptr;
  std::map<std::string, uint64_t> cell_link_events_seen;  // RefreshHealth's (the pump thread)
  metrics::Family<metrics::Gauge>* plc_state = nullptr;
  metrics::Gauge* plc_clients = nullptr;
  metrics::Family<metrics::Counter>* plc_events = nullptr;
  std::map<std::string, uint64_t> plc_events_seen;  // pump thread only

  // Watchers: the pump thread feeds every open WatchJob stream.
  std::mutex watchers_mu;  // guards both sets
  std::set<std::shared_ptr<StreamSlot<v1::JobSnapshot>>> watchers;
  std::set<std::shared_ptr<StreamSlot<v1::LiveState>>> cell_watchers;
  std::unique_ptr<LiveRunner> live;
  std::unique_ptr<PlcHandshake> plc;  // the PLC's Modbus handshake, when configured
  std::thread pump;
  std::condition_variable pump_cv;
  bool pump_stop = false;  // guarded by watchers_mu

  // The services.
  class Workpieces;
  class Cells;
  class Jobs;
  class Queries;
  class Releases;
  class Live;
  class PlcPrograms;
  std::unique_ptr<Live> live_service;
  std::unique_ptr<PlcPrograms> plc_programs_service;
  std::unique_ptr<Workpieces> workpieces_service;
  std::unique_ptr<Cells> cells_service;
  std::unique_ptr<Jobs> jobs_service;
  std::unique_ptr<Queries> queries_service;
  std::unique_ptr<Releases> releases_service;

  // Authenticates (bearer token) and authorizes (role) a call; logs and counts refusals.
  Caller Authorize(grpc::CallbackServerContext* ctx, Role needed) {
    Caller c;
    c.peer = ctx->peer();
    std::lock_guard lock(tokens_mu);
    if (tokens.empty()) {
      c.all_roles = true;
      return c;
    }
    const auto& md = ctx->client_metadata();
    auto it = md.find("authorization");
    if (it == md.end()) {
      throw Error(ErrorCode::kUnauthenticated, "authorization",
                  "missing: send the metadata 'authorization: Bearer <token>'");
    }
    const std::string value(it->second.data(), it->second.size());
    const std::string prefix = "Bearer ";
    if (value.rfind(prefix, 0) != 0) {
      throw Error(ErrorCode::kUnauthenticated, "authorization", "must be 'Bearer <token>'");
    }
    const std::string token = value.substr(prefix.size());
    const Token* found = nullptr;
    for (const Token& t : tokens) {
      // Constant time in the token's length: no early exit on the first differing byte.
      if (t.token.size() != token.size()) continue;
      unsigned char diff = 0;
      for (size_t k = 0; k < token.size(); ++k) diff |= t.token[k] ^ token[k];
      if (diff == 0) found = &t;
    }
    if (!found) throw Error(ErrorCode::kUnauthenticated, "authorization", "unknown token");
    c.name = found->name;
    c.role = found->role;
    if (!c.Has(needed)) {
      throw Error(
          ErrorCode::kPermissionDenied, "",
          "'" + c.name + "' has the role " + RoleName(c.role) + "; this needs " + RoleName(needed));
    }
    return c;
  }

  void Count(const char* method, const grpc::Status& s) {
    if (!rpcs) return;
    rpcs->WithLabels({method, service::GrpcCodeName(static_cast<int>(s.error_code()))}).Inc();
  }

  // Runs a unary handler body: errors become statuses, every call is counted and failures are
  // logged with the peer.
  // `role`: what the call needs; nullopt: the body authorizes itself (to audit refusals).
  template <class F>
  grpc::ServerUnaryReactor* Unary(grpc::CallbackServerContext* ctx, const char* method,
                                  std::optional<Role> role, F&& body) {
    grpc::ServerUnaryReactor* reactor = ctx->DefaultReactor();
    grpc::Status status;
    LogContext log_context("", ctx->peer());
    try {
      Caller caller;
      caller.peer = ctx->peer();
      if (role) caller = Authorize(ctx, *role);
      body(caller);
    } catch (const Error& e) {
      status = ToStatus(e);
    } catch (const std::exception& e) {
      status = grpc::Status(grpc::StatusCode::INTERNAL, e.what());
      spdlog::error("{}: internal error: {}", method, e.what());
    }
    if (!status.ok()) {
      spdlog::info("{} refused: {} {}", method, static_cast<int>(status.error_code()),
                   status.error_message());
    }
    Count(method, status);
    reactor->Finish(status);
    return reactor;
  }

  void RefreshHealth() {
    if (!server) return;
    auto* health = server->GetHealthCheckService();
    if (!health) return;
    const drivers::LinkStatus ls = link->status();
    health->SetServingStatus("surfgrind.controller_link", ls.state == drivers::LinkState::kArmed);
    if (link_state) {
      for (auto s : {drivers::LinkState::kUnconfigured, drivers::LinkState::kMonitoring,
                     drivers::LinkState::kArmed, drivers::LinkState::kFault}) {
        link_state->WithLabels({link->name(), drivers::LinkStateName(s)})
            .Set(ls.state == s ? 1 : 0);
      }
    }
    if (settings.cell_link_health) RefreshCellLinkHealth(*health);
  }

  // The cell link: serving while monitoring or armed (a fault, e.g. stale data, is not); its
  // state one-hot, and its event counters advanced by what they grew since the last refresh.
  void RefreshCellLinkHealth(grpc::HealthCheckServiceInterface& health) {
    const CellLinkHealth h = settings.cell_link_health();
    health.SetServingStatus("surfgrind.cell_link", h.state == drivers::LinkState::kMonitoring ||
                                                       h.state == drivers::LinkState::kArmed);
    if (cell_link_state) {
      for (auto s : {drivers::LinkState::kUnconfigured, drivers::LinkState::kMonitoring,
                     drivers::LinkState::kArmed, drivers::LinkState::kFault}) {
        cell_link_state->WithLabels({h.kind, drivers::LinkStateName(s)}).Set(h.state == s ? 1 : 0);
      }
    }
    if (cell_link_events) {
      for (const auto& [event, value] : h.counters) {
        metrics::Counter& counter = cell_link_events->WithLabels({h.kind, event});  // 0 at first
        uint64_t& seen = cell_link_events_seen[event];
        if (value > seen) counter.Inc(static_cast<double>(value - seen));
        seen = std::max(seen, value);
      }
    }
  }

  // The release gate: the job SUCCEEDED with verdict PASS, `audit.program_sha256` is its
  // program's hash, and the controller link is armed; then the program goes to the link. Every
  // outcome is audited (`audit` has who, peer and what was asked) before this returns or throws
  // (FAILED_PRECONDITION, NOT_FOUND) with the reason.
  v1::ReleaseProgramResponse ReleaseJob(store::AuditRecord audit);
  // A release's audit record: now, who, from where, which job and the hash asked for.
  static store::AuditRecord ReleaseAudit(const std::string& who, const std::string& peer,
                                         const std::string& job_id, const std::string& sha256);
  // Records a refused release (audit, metric, log) before it is answered.
  void AuditRefusal(store::AuditRecord audit, const std::string& why);
  // A PLC names a job by number, not by hash: its audit carries the job's own hash ("" when
  // there is no such job, which the gate then reports).
  store::AuditRecord PlcReleaseAudit(const std::string& job_id, const std::string& who,
                                     const std::string& peer);

  // The PLC handshake's state for health and /metrics (pump thread).
  void RefreshPlcHealth();

  void PumpLoop();
  void SetupMetrics();
};

// ---------------------------------------------------------------------------------------------
// WatchJob and WatchCell: a write reactor fed by the pump thread from a one-slot state (the job's
// snapshot, the live runner's state). One write in flight at a time, so a slow watcher only
// misses intermediate states.

template <class Msg>
struct StreamSlot {
  std::recursive_mutex mu;
  StreamWriter<Msg>* reactor = nullptr;  // null once the RPC is done
  std::string job_id;                    // WatchJob's job
  std::chrono::milliseconds interval{100};
  Clock::time_point last_write{};
  uint64_t last_version = UINT64_MAX;
  bool in_flight = false;
  bool finishing = false;   // to finish (after the write in flight, if any)
  bool finished = false;    // Finish called
  bool final_sent = false;  // the last state went out: finish after its write
  grpc::Status finish_status;
  Msg pending;
};

template <class Msg>
class StreamWriter : public grpc::ServerWriteReactor<Msg> {
 public:
  using Registry = std::set<std::shared_ptr<StreamSlot<Msg>>>;
  StreamWriter(Daemon::Impl& d, const char* method, Registry& registry,
               std::shared_ptr<StreamSlot<Msg>> slot)
      : d_(d), method_(method), registry_(registry), slot_(std::move(slot)) {}

  void OnWriteDone(bool ok) override {
    std::lock_guard lock(slot_->mu);
    slot_->in_flight = false;
    if (!ok) {
      FinishLocked(grpc::Status(grpc::StatusCode::CANCELLED, "the watcher went away"));
    } else if (slot_->final_sent) {
      FinishLocked(grpc::Status::OK);  // the last state is out: the stream ends
    } else if (slot_->finishing) {
      FinishLocked(slot_->finish_status);
    }
    d_.pump_cv.notify_one();
  }
  void OnCancel() override {
    std::lock_guard lock(slot_->mu);
    FinishLocked(grpc::Status(grpc::StatusCode::CANCELLED, "cancelled by the client"));
  }
  void OnDone() override {
    {
      std::lock_guard lock(slot_->mu);
      slot_->reactor = nullptr;
    }
    {
      std::lock_guard lock(d_.watchers_mu);
      registry_.erase(slot_);
    }
    delete this;
  }

  // With slot_->mu held. With a write in flight, it finishes after it.
  void FinishLocked(const grpc::Status& s) {
    if (slot_->finished) return;
    slot_->finishing = true;
    if (slot_->in_flight) {
      slot_->finish_status = s;
      return;
    }
    slot_->finished = true;
    d_.Count(method_, s);
    this->Finish(s);
  }
  // With slot_->mu held. `last`: the stream ends after this state.
  void Write(const Msg& s, bool last) {
    slot_->pending = s;
    slot_->in_flight = true;
    slot_->final_sent = last;
    this->StartWrite(&slot_->pending);
  }

 private:
  Daemon::Impl& d_;
  const char* method_;
  Registry& registry_;
  std::shared_ptr<StreamSlot<Msg>> slot_;
};

store::AuditRecord Daemon::Impl::ReleaseAudit(const std::string& who, const std::string& peer,
                                              const std::string& job_id,
                                              const std::string& sha256) {
  store::AuditRecord audit;
  audit.at_unix_ms = NowUnixMs();
  audit.who = who;
  audit.peer = peer;
  audit.action = "release";
  audit.job_id = job_id;
  audit.program_sha256 = sha256;
  return audit;
}

void Daemon::Impl::AuditRefusal(store::AuditRecord audit, const std::string& why) {
  audit.outcome = "refused";
  audit.reason = why;
  store->AppendAudit(audit);
  if (releases) releases->WithLabels({"refused"}).Inc();
  spdlog::warn("release refused: {}", why);
}

store::AuditRecord Daemon::Impl::PlcReleaseAudit(const std::string& job_id, const std::string& who,
                                                 const std::string& peer) {
  std::string sha256;
  if (!job_id.empty()) {
    try {
      sha256 = jobs->Snapshot(job_id).program_sha256();
    } catch (const Error&) {
      // No such job: ReleaseJob audits and reports it.
    }
  }
  return ReleaseAudit(who, peer, job_id, sha256);
}

v1::ReleaseProgramResponse Daemon::Impl::ReleaseJob(store::AuditRecord audit) {
  LogContext job_context(audit.job_id, audit.peer);
  // Every refusal is audited before it is answered.
  auto refuse = [&](ErrorCode code, const std::string& field, const std::string& why) {
    AuditRefusal(audit, why);
    throw Error(code, field, why);
  };
  v1::JobSnapshot s;
  try {
    s = jobs->Snapshot(audit.job_id);
  } catch (const Error& e) {
    refuse(e.code(), "jobId", e.reason());
  }
  if (s.state() != v1::SUCCEEDED) {
    refuse(ErrorCode::kFailedPrecondition, "jobId",
           "job " + s.job_id() + " is " + v1::JobState_Name(s.state()) +
               "; only a job that SUCCEEDED with verdict PASS can be released");
  }
  if (s.verdict() != v1::PASS) {
    refuse(ErrorCode::kFailedPrecondition, "jobId",
           "job " + s.job_id() + " has verdict " + v1::Verdict_Name(s.verdict()) +
               "; only PASS can be released");
  }
  if (audit.program_sha256 != s.program_sha256()) {
    refuse(ErrorCode::kFailedPrecondition, "programSha256",
           "'" + audit.program_sha256 + "' is not the SHA-256 of job " + s.job_id() +
               "'s program (" + s.program_sha256() + ")");
  }
  const drivers::LinkStatus ls = link->status();
  if (ls.state != drivers::LinkState::kArmed) {
    refuse(ErrorCode::kFailedPrecondition, "",
           "the controller link '" + link->name() + "' is " + drivers::LinkStateName(ls.state) +
               ", not armed" + (ls.detail.empty() ? std::string() : ": " + ls.detail));
  }
  // The program as the simulation read it: canonical quaternions, whatever the input form.
  const v1::Program program = jobs->Program(audit.job_id);
  const service::ProgramInputs in = service::ProgramFromProto(program);
  drivers::ReleasedProgram rp;
  rp.job_id = s.job_id();
  rp.program_sha256 = s.program_sha256();
  rp.name = in.name.empty() ? s.job_id() : in.name;
  rp.released_by = audit.who;
  rp.released_unix_ms = audit.at_unix_ms;
  for (size_t k = 0; k < in.paths.size(); ++k) {
    drivers::ProgramPath path;
    path.name = in.path_names[k];
    for (const sim::PathPoint& p : in.paths[k]) {
      drivers::ProgramPoint q;
      q.p_WC_mm = p.p_WC;
      q.q_WC = p.q_WC;
      q.feed_mm_s = p.feed_mm_s;
      if (p.force_control) {
        q.force_n = p.force_n;
      } else {
        q.infeed_mm = p.infeed_mm;
      }
      path.points.push_back(q);
    }
    rp.paths.push_back(std::move(path));
  }
  try {
    link->Release(rp);
  } catch (const drivers::LinkError& e) {
    refuse(ErrorCode::kFailedPrecondition, "",
           std::string("the controller link refused: ") + e.what());
  }
  audit.outcome = "released";
  v1::ReleaseProgramResponse resp;
  resp.set_audit_seq(store->AppendAudit(audit));
  resp.set_link(link->name());
  resp.set_released_unix_ms(audit.at_unix_ms);
  if (releases) releases->WithLabels({"released"}).Inc();
  spdlog::info("released program {} to '{}' by {}", s.program_sha256().substr(0, 12), link->name(),
               audit.who);
  return resp;
}

void Daemon::Impl::RefreshPlcHealth() {
  if (!plc || !server) return;
  const drivers::modbus::HandshakeStatus ps = plc->status();
  if (auto* health = server->GetHealthCheckService()) {
    // Serving while it answers; monitoring (PLC heartbeat stale) is serving, not armed.
    health->SetServingStatus("surfgrind.plc", ps.state == drivers::LinkState::kMonitoring ||
                                                  ps.state == drivers::LinkState::kArmed);
  }
  if (plc_state) {
    for (auto st : {drivers::LinkState::kUnconfigured, drivers::LinkState::kMonitoring,
                    drivers::LinkState::kArmed, drivers::LinkState::kFault}) {
      plc_state->WithLabels({drivers::LinkStateName(st)}).Set(ps.state == st ? 1 : 0);
    }
  }
  if (plc_clients) plc_clients->Set(ps.clients);
  if (plc_events) {
    const std::pair<const char*, uint64_t> now[] = {{"requests", ps.requests},
                                                    {"exceptions", ps.exceptions},
                                                    {"read_only_rejects", ps.read_only_rejects},
                                                    {"clients_accepted", ps.clients_accepted},
                                                    {"clients_dropped", ps.clients_dropped},
                                                    {"commands", ps.commands}};
    for (const auto& [event, value] : now) {
      uint64_t& seen = plc_events_seen[event];
      if (value > seen) plc_events->WithLabels({event}).Inc(static_cast<double>(value - seen));
      seen = std::max(seen, value);
    }
  }
}

void Daemon::Impl::PumpLoop() {
  auto last_health = Clock::now() - std::chrono::seconds(10);
  auto last_prune = Clock::now() - std::chrono::minutes(10);  // once at start, then each minute
  for (;;) {
    std::vector<std::shared_ptr<WatchSlot>> slots;
    std::vector<std::shared_ptr<CellSlot>> cell_slots;
    {
      std::unique_lock lock(watchers_mu);
      pump_cv.wait_for(lock, std::chrono::milliseconds(10));
      slots.assign(watchers.begin(), watchers.end());
      cell_slots.assign(cell_watchers.begin(), cell_watchers.end());
      if (pump_stop) return;
    }
    const auto now = Clock::now();
    if (now - last_prune > std::chrono::minutes(1)) {
      last_prune = now;
      try {
        const int64_t pruned = store->Prune(NowUnixMs());
        if (pruned > 0) spdlog::info("retention: removed {} finished jobs", pruned);
      } catch (const Error& e) {
        spdlog::error("retention: {}", e.what());
      }
    }
    if (now - last_health > std::chrono::seconds(1)) {
      last_health = now;
      RefreshHealth();
      RefreshPlcHealth();
      if (queue_depth) queue_depth->Set(static_cast<double>(jobs->queue_depth()));
      if (running) running->Set(jobs->running());
    }
    for (const auto& slot : cell_slots) {
      std::lock_guard lock(slot->mu);
      StreamWriter<v1::LiveState>* w = slot->reactor;
      if (!w || slot->in_flight || slot->finishing || slot->finished) continue;
      if (shutting_down) {
        w->FinishLocked(grpc::Status(grpc::StatusCode::UNAVAILABLE, "surfgrindd is shutting down"));
        continue;
      }
      if (now - slot->last_write < slot->interval || live->Version() == slot->last_version) {
        continue;
      }
      uint64_t v = 0;
      const v1::LiveState s = live->State(&v);
      slot->last_version = v;
      slot->last_write = now;
      w->Write(s, !s.running());
    }
    for (const auto& slot : slots) {
      std::lock_guard lock(slot->mu);
      StreamWriter<v1::JobSnapshot>* w = slot->reactor;
      if (!w || slot->in_flight || slot->finishing || slot->finished) continue;
      if (shutting_down) {
        w->FinishLocked(grpc::Status(grpc::StatusCode::UNAVAILABLE,
                                     "surfgrindd is shutting down; a running job re-runs when "
                                     "it is back: watch it again then"));
        continue;
      }
      if (now - slot->last_write < slot->interval) continue;
      const uint64_t version = jobs->Version(slot->job_id);
      if (version != 0 && version == slot->last_version) continue;
      try {
        uint64_t v = 0;
        v1::JobSnapshot s = jobs->Snapshot(slot->job_id, &v);
        const bool terminal =
            s.state() == v1::SUCCEEDED || s.state() == v1::FAILED || s.state() == v1::CANCELLED;
        if (v == 0 && !terminal) continue;  // between the store and the live map: next round
        slot->last_version = v;
        slot->last_write = now;
        w->Write(s, terminal);
      } catch (const Error& e) {
        w->FinishLocked(ToStatus(e));
      }
    }
  }
}

// ---------------------------------------------------------------------------------------------

class Daemon::Impl::Workpieces : public v1::WorkpieceService::CallbackService {
 public:
  explicit Workpieces(Daemon::Impl& d) : d_(d) {}

  class Upload : public grpc::ServerReadReactor<v1::WorkpieceUpload> {
   public:
    Upload(Daemon::Impl& d, grpc::CallbackServerContext* ctx, v1::CreateWorkpieceResponse* resp)
        : d_(d), resp_(resp), peer_(ctx->peer()) {
      try {
        d_.Authorize(ctx, Role::kOperator);
      } catch (const Error& e) {
        Done(ToStatus(e));
        return;
      }
      StartRead(&msg_);
    }
    void OnReadDone(bool ok) override {
      if (!ok) {  // the client finished sending
        Complete();
        return;
      }
      try {
        switch (msg_.part_case()) {
          case v1::WorkpieceUpload::kHeader:
            if (have_header_) ThrowInvalid("header", "sent twice; it comes once, first");
            header_ = msg_.header();
            have_header_ = true;
            break;
          case v1::WorkpieceUpload::kStepChunk:
            if (!have_header_) ThrowInvalid("header", "must come first");
            step_ += msg_.step_chunk();
            break;
          case v1::WorkpieceUpload::kStockMeshChunk:
            if (!have_header_) ThrowInvalid("header", "must come first");
            mesh_ += msg_.stock_mesh_chunk();
            break;
          default:
            ThrowInvalid("part", "an empty upload message");
        }
        const size_t limit = static_cast<size_t>(d_.settings.max_upload_mib) << 20;
        if (step_.size() + mesh_.size() > limit) {
          throw Error(ErrorCode::kResourceExhausted, "",
                      "the upload is over the limit of " +
                          std::to_string(d_.settings.max_upload_mib) + " MiB");
        }
      } catch (const Error& e) {
        Done(ToStatus(e));
        return;
      }
      StartRead(&msg_);
    }
    void OnDone() override { delete this; }

   private:
    void Complete() {
      LogContext log_context("", peer_);
      try {
        if (!have_header_) ThrowInvalid("header", "is required (the first message)");
        const JobManager::CreatedWorkpiece w = d_.jobs->CreateWorkpiece(header_, step_, mesh_);
        resp_->set_workpiece_id(w.id);
        resp_->set_existing(w.existing);
        resp_->set_step_bytes(step_.size());
        resp_->set_stock_mesh_bytes(mesh_.size());
        spdlog::info("workpiece {} {} ({} B STEP, {} B mesh)", w.id.substr(0, 12),
                     w.existing ? "exists" : "stored", step_.size(), mesh_.size());
        Done(grpc::Status::OK);
      } catch (const Error& e) {
        Done(ToStatus(e));
      } catch (const std::exception& e) {
        Done(grpc::Status(grpc::StatusCode::INTERNAL, e.what()));
      }
    }
    void Done(const grpc::Status& s) {
      d_.Count("CreateWorkpiece", s);
      Finish(s);
    }
    Daemon::Impl& d_;
    v1::CreateWorkpieceResponse* resp_;
    std::string peer_;
    v1::WorkpieceUpload msg_;
    v1::WorkpieceHeader header_;
    bool have_header_ = false;
    std::string step_, mesh_;
  };

  grpc::ServerReadReactor<v1::WorkpieceUpload>* CreateWorkpiece(
      grpc::CallbackServerContext* ctx, v1::CreateWorkpieceResponse* resp) override {
    return new Upload(d_, ctx, resp);
  }
  grpc::ServerUnaryReactor* GetWorkpiece(grpc::CallbackServerContext* ctx,
                                         const v1::GetWorkpieceRequest* req,
                                         v1::WorkpieceInfo* resp) override {
    return d_.Unary(ctx, "GetWorkpiece", Role::kViewer,
                    [&](const Caller&) { *resp = d_.jobs->WorkpieceInfo(req->workpiece_id()); });
  }
  grpc::ServerUnaryReactor* ListWorkpieces(grpc::CallbackServerContext* ctx,
                                           const v1::ListWorkpiecesRequest*,
                                           v1::ListWorkpiecesResponse* resp) override {
    return d_.Unary(ctx, "ListWorkpieces", Role::kViewer, [&](const Caller&) {
      for (auto& w : d_.jobs->ListWorkpieces()) *resp->add_workpieces() = std::move(w);
    });
  }

 private:
  Daemon::Impl& d_;
};

class Daemon::Impl::Cells : public v1::CellService::CallbackService {
 public:
  explicit Cells(Daemon::Impl& d) : d_(d) {}
  grpc::ServerUnaryReactor* PutCell(grpc::CallbackServerContext* ctx, const v1::PutCellRequest* req,
                                    v1::CellInfo* resp) override {
    return d_.Unary(ctx, "PutCell", Role::kOperator, [&](const Caller& c) {
      *resp = d_.jobs->PutCell(req->name(), req->cell());
      spdlog::info("cell {} version {} stored by {}", resp->name(), resp->version(), c.name);
    });
  }
  grpc::ServerUnaryReactor* GetCell(grpc::CallbackServerContext* ctx, const v1::GetCellRequest* req,
                                    v1::CellInfo* resp) override {
    return d_.Unary(ctx, "GetCell", Role::kViewer,
                    [&](const Caller&) { *resp = d_.jobs->GetCell(req->name(), req->version()); });
  }
  grpc::ServerUnaryReactor* ListCells(grpc::CallbackServerContext* ctx, const v1::ListCellsRequest*,
                                      v1::ListCellsResponse* resp) override {
    return d_.Unary(ctx, "ListCells", Role::kViewer, [&](const Caller&) {
      for (auto& c : d_.jobs->ListCells()) *resp->add_cells() = std::move(c);
    });
  }

 private:
  Daemon::Impl& d_;
};

class Daemon::Impl::Jobs : public v1::JobService::CallbackService {
 public:
  explicit Jobs(Daemon::Impl& d) : d_(d) {}
  grpc::ServerUnaryReactor* SubmitProgram(grpc::CallbackServerContext* ctx,
                                          const v1::SubmitProgramRequest* req,
                                          v1::SubmitProgramResponse* resp) override {
    return d_.Unary(ctx, "SubmitProgram", Role::kOperator, [&](const Caller& c) {
      if (d_.shutting_down) {
        throw Error(ErrorCode::kUnavailable, "", "surfgrindd is shutting down; submit later");
      }
      const JobManager::Submitted s = d_.jobs->Submit(*req, c.name);
      resp->set_job_id(s.job_id);
      resp->set_program_sha256(s.program_sha256);
      resp->set_existing(s.existing);
      *resp->mutable_job() = d_.jobs->Snapshot(s.job_id);
    });
  }
  grpc::ServerWriteReactor<v1::JobSnapshot>* WatchJob(grpc::CallbackServerContext* ctx,
                                                      const v1::WatchJobRequest* req) override {
    auto slot = std::make_shared<WatchSlot>();
    auto* w = new StreamWriter<v1::JobSnapshot>(d_, "WatchJob", d_.watchers, slot);
    std::lock_guard lock(slot->mu);
    slot->reactor = w;
    slot->job_id = req->job_id();
    try {
      d_.Authorize(ctx, Role::kViewer);
      if (d_.shutting_down) throw Error(ErrorCode::kUnavailable, "", "surfgrindd is shutting down");
      if (req->min_interval_ms() != 0 && req->min_interval_ms() < 10) {
        ThrowInvalid("minIntervalMs", std::to_string(req->min_interval_ms()) +
                                          " is below the minimum of 10 ms (0: the default)");
      }
      slot->interval =
          std::chrono::milliseconds(req->min_interval_ms() == 0 ? 100 : req->min_interval_ms());
      // The current snapshot first (NOT_FOUND for an unknown job), then the pump takes over.
      uint64_t v = 0;
      v1::JobSnapshot s = d_.jobs->Snapshot(req->job_id(), &v);
      slot->last_version = v;
      slot->last_write = Clock::now();
      const bool terminal =
          s.state() == v1::SUCCEEDED || s.state() == v1::FAILED || s.state() == v1::CANCELLED;
      {
        std::lock_guard wl(d_.watchers_mu);
        d_.watchers.insert(slot);
      }
      w->Write(s, terminal);
    } catch (const Error& e) {
      w->FinishLocked(ToStatus(e));
    }
    return w;
  }
  grpc::ServerUnaryReactor* GetJob(grpc::CallbackServerContext* ctx, const v1::GetJobRequest* req,
                                   v1::JobSnapshot* resp) override {
    return d_.Unary(ctx, "GetJob", Role::kViewer,
                    [&](const Caller&) { *resp = d_.jobs->Snapshot(req->job_id()); });
  }
  grpc::ServerUnaryReactor* GetResult(grpc::CallbackServerContext* ctx,
                                      const v1::GetResultRequest* req,
                                      v1::GetResultResponse* resp) override {
    return d_.Unary(ctx, "GetResult", Role::kViewer,
                    [&](const Caller&) { *resp = d_.jobs->Result(req->job_id()); });
  }
  grpc::ServerUnaryReactor* CancelJob(grpc::CallbackServerContext* ctx,
                                      const v1::CancelJobRequest* req,
                                      v1::JobSnapshot* resp) override {
    return d_.Unary(ctx, "CancelJob", Role::kOperator, [&](const Caller& c) {
      LogContext job_context(req->job_id(), ctx->peer());
      *resp = d_.jobs->Cancel(req->job_id());
      spdlog::info("cancel by {}", c.name);
    });
  }
  grpc::ServerUnaryReactor* ListJobs(grpc::CallbackServerContext* ctx,
                                     const v1::ListJobsRequest* req,
                                     v1::ListJobsResponse* resp) override {
    return d_.Unary(ctx, "ListJobs", Role::kViewer,
                    [&](const Caller&) { *resp = d_.jobs->List(*req); });
  }

 private:
  Daemon::Impl& d_;
};

// Streams a stored file in chunks, one write in flight at a time.
class ChunkWriter : public grpc::ServerWriteReactor<v1::Chunk> {
 public:
  ChunkWriter(Daemon::Impl& d, const char* method) : d_(d), method_(method) {}
  void Start(std::string bytes) {
    bytes_ = std::move(bytes);
    sha_ = store::Sha256Hex(bytes_);
    Next();
  }
  void Fail(const grpc::Status& s) {
    d_.Count(method_, s);
    Finish(s);
  }
  void OnWriteDone(bool ok) override {
    if (!ok) {
      Fail(grpc::Status(grpc::StatusCode::CANCELLED, "the client went away"));
      return;
    }
    Next();
  }
  void OnDone() override { delete this; }

 private:
  void Next() {
    if (offset_ >= bytes_.size() && offset_ > 0) {
      d_.Count(method_, grpc::Status::OK);
      Finish(grpc::Status::OK);
      return;
    }
    const size_t n = std::min(kChunkBytes, bytes_.size() - offset_);
    chunk_.Clear();
    chunk_.set_data(bytes_.substr(offset_, n));
    chunk_.set_offset(offset_);
    chunk_.set_total_bytes(bytes_.size());
    offset_ += n;
    if (offset_ >= bytes_.size()) chunk_.set_sha256(sha_);
    if (n == 0) offset_ = 1;  // an empty file: one empty chunk, then finish
    StartWrite(&chunk_);
  }
  Daemon::Impl& d_;
  const char* method_;
  std::string bytes_, sha_;
  size_t offset_ = 0;
  v1::Chunk chunk_;
};

class Daemon::Impl::Queries : public v1::ErrorQueryService::CallbackService {
 public:
  explicit Queries(Daemon::Impl& d) : d_(d) {}

  grpc::ServerUnaryReactor* ErrorAtPoints(grpc::CallbackServerContext* ctx,
                                          const v1::ErrorAtPointsRequest* req,
                                          v1::ErrorAtPointsResponse* resp) override {
    return d_.Unary(ctx, "ErrorAtPoints", Role::kViewer, [&](const Caller&) {
      if (req->points_mm_size() > 10000) {
        ThrowInvalid("pointsMm",
                     std::to_string(req->points_mm_size()) + " points; at most 10000 per request");
      }
      const auto f = d_.jobs->Finished(req->job_id());
      const sim::WorkpieceModel& m = *f->model->model;
      resp->set_lower_mm(f->band.lower_mm);
      resp->set_upper_mm(f->band.upper_mm);
      for (int k = 0; k < req->points_mm_size(); ++k) {
        const v1::Vec3& q = req->points_mm(k);
        const Eigen::Vector3d p(q.x(), q.y(), q.z());
        if (!p.allFinite()) {
          ThrowInvalid("pointsMm[" + std::to_string(k) + "]", "is not finite");
        }
        double dist = 0;
        const int64_t i = f->Nearest(p, &dist);
        v1::PointError* e = resp->add_points();
        *e->mutable_query_mm() = q;
        if (i < 0) {
          e->set_error_class(v1::NO_STOCK);
          e->set_error_mm(NAN);
          continue;
        }
        const float d = f->d_mm[i];
        e->set_error_mm(d);
        switch (sim::Classify(d, f->band)) {
          case sim::ErrorClass::kOk:
            e->set_error_class(v1::OK);
            break;
          case sim::ErrorClass::kUndercut:
            e->set_error_class(v1::UNDERCUT);
            break;
          case sim::ErrorClass::kGouge:
            e->set_error_class(v1::GOUGE);
            break;
          case sim::ErrorClass::kNoStock:
            e->set_error_class(v1::NO_STOCK);
            break;
        }
        e->set_distance_mm(dist);
        e->set_surfel(static_cast<uint32_t>(i));
        e->set_patch_id(m.patch_id[i]);
        e->mutable_surfel_mm()->set_x(f->points[i].x());
        e->mutable_surfel_mm()->set_y(f->points[i].y());
        e->mutable_surfel_mm()->set_z(f->points[i].z());
      }
    });
  }

  grpc::ServerUnaryReactor* ErrorStatistics(grpc::CallbackServerContext* ctx,
                                            const v1::ErrorStatisticsRequest* req,
                                            v1::ErrorStatisticsResponse* resp) override {
    return d_.Unary(ctx, "ErrorStatistics", Role::kViewer, [&](const Caller&) {
      if (req->histogram_bins() > 1000) {
        ThrowInvalid("histogramBins", std::to_string(req->histogram_bins()) + " is over 1000");
      }
      const auto f = d_.jobs->Finished(req->job_id());
      const sim::WorkpieceModel& m = *f->model->model;
      std::vector<uint8_t> on_patch;
      for (int k = 0; k < req->patch_ids_size(); ++k) {
        const uint32_t id = req->patch_ids(k);
        if (id >= f->model->patch_count) {
          ThrowInvalid("patchIds[" + std::to_string(k) + "]",
                       "patch " + std::to_string(id) + " does not exist; the workpiece has " +
                           std::to_string(f->model->patch_count) + " patches");
        }
        on_patch.resize(f->model->patch_count, 0);
        on_patch[id] = 1;
      }
      Eigen::Vector3d lo = Eigen::Vector3d::Constant(-INFINITY), hi = -lo;
      if (req->has_box()) {
        lo = {req->box().min_mm().x(), req->box().min_mm().y(), req->box().min_mm().z()};
        hi = {req->box().max_mm().x(), req->box().max_mm().y(), req->box().max_mm().z()};
        if (!lo.allFinite() || !hi.allFinite() || (lo.array() > hi.array()).any()) {
          ThrowInvalid("box", "needs finite corners with minMm <= maxMm on every axis");
        }
      }
      sim::SurfelArray<float> d, area;
      std::vector<float> dv, av;
      for (size_t i = 0; i < m.size(); ++i) {
        if (!on_patch.empty() && !on_patch[m.patch_id[i]]) continue;
        if (req->has_box()) {
          // Surfels without stock have no predicted position: their base point decides.
          const Eigen::Vector3d p =
              std::isfinite(f->d_mm[i]) ? f->points[i].cast<double>() : m.p_WB[i].cast<double>();
          if ((p.array() < lo.array()).any() || (p.array() > hi.array()).any()) continue;
        }
        dv.push_back(f->d_mm[i]);
        av.push_back(m.area_mm2[i]);
      }
      resp->set_surfels(dv.size());
      const sim::Assessment a = sim::Assess(dv, av, f->band);
      service::FillAssessment(a, resp->mutable_error(), resp->mutable_classes());
      if (a.with_stock() == 0) resp->clear_error();
      const int bins = req->histogram_bins() == 0 ? 40 : static_cast<int>(req->histogram_bins());
      if (a.with_stock() > 0) {
        service::FillHistogram(sim::Histogram(dv, a.min_mm, a.max_mm, bins),
                               resp->mutable_histogram());
      }
    });
  }

  grpc::ServerUnaryReactor* ProblemRegions(grpc::CallbackServerContext* ctx,
                                           const v1::ProblemRegionsRequest* req,
                                           v1::ProblemRegionsResponse* resp) override {
    return d_.Unary(ctx, "ProblemRegions", Role::kViewer, [&](const Caller&) {
      const v1::GetResultResponse r = d_.jobs->Result(req->job_id());
      *resp->mutable_regions() = r.result().problem_regions();
    });
  }

  grpc::ServerWriteReactor<v1::Chunk>* GetErrorMap(grpc::CallbackServerContext* ctx,
                                                   const v1::ArtefactRequest* req) override {
    return Artefact(ctx, req->job_id(), "error_map.png", "GetErrorMap");
  }
  grpc::ServerWriteReactor<v1::Chunk>* GetSurfels(grpc::CallbackServerContext* ctx,
                                                  const v1::ArtefactRequest* req) override {
    return Artefact(ctx, req->job_id(), "surfels.ply", "GetSurfels");
  }

 private:
  ChunkWriter* Artefact(grpc::CallbackServerContext* ctx, const std::string& job_id,
                        const std::string& name, const char* method) {
    auto* w = new ChunkWriter(d_, method);
    try {
      d_.Authorize(ctx, Role::kViewer);
      const v1::JobSnapshot s = d_.jobs->Snapshot(job_id);  // NOT_FOUND
      auto bytes = d_.store->ReadArtefact(job_id, name);
      if (!bytes) {
        throw Error(
            ErrorCode::kFailedPrecondition, "jobId",
            "job " + job_id + " has no " + name + " (it is " + v1::JobState_Name(s.state()) + ")");
      }
      w->Start(std::move(*bytes));
    } catch (const Error& e) {
      w->Fail(ToStatus(e));
    }
    return w;
  }
  Daemon::Impl& d_;
};

class Daemon::Impl::Releases : public v1::ReleaseService::CallbackService {
 public:
  explicit Releases(Daemon::Impl& d) : d_(d) {}

  grpc::ServerUnaryReactor* ReleaseProgram(grpc::CallbackServerContext* ctx,
                                           const v1::ReleaseProgramRequest* req,
                                           v1::ReleaseProgramResponse* resp) override {
    return d_.Unary(ctx, "ReleaseProgram", std::nullopt, [&](const Caller& anonymous) {
      LogContext job_context(req->job_id(), anonymous.peer);
      store::AuditRecord audit =
          Impl::ReleaseAudit(anonymous.name, anonymous.peer, req->job_id(), req->program_sha256());
      // A caller without the controller role is refused, and that refusal is audited too.
      Caller c;
      try {
        c = d_.Authorize(ctx, Role::kController);
      } catch (const Error& e) {
        d_.AuditRefusal(audit, e.what());
        throw;
      }
      audit.who = c.name;
      *resp = d_.ReleaseJob(audit);
    });
  }

  grpc::ServerUnaryReactor* ListAudit(grpc::CallbackServerContext* ctx,
                                      const v1::ListAuditRequest* req,
                                      v1::ListAuditResponse* resp) override {
    return d_.Unary(ctx, "ListAudit", Role::kViewer, [&](const Caller&) {
      for (const store::AuditRecord& a : d_.store->ListAudit(req->job_id())) {
        v1::AuditEntry* e = resp->add_entries();
        e->set_seq(a.seq);
        e->set_at_unix_ms(a.at_unix_ms);
        e->set_who(a.who);
        e->set_peer(a.peer);
        e->set_action(a.action);
        e->set_job_id(a.job_id);
        e->set_program_sha256(a.program_sha256);
        e->set_outcome(a.outcome);
        e->set_reason(a.reason);
      }
    });
  }

  grpc::ServerUnaryReactor* GetLinkStatus(grpc::CallbackServerContext* ctx,
                                          const v1::GetLinkStatusRequest*,
                                          v1::LinkStatus* resp) override {
    return d_.Unary(ctx, "GetLinkStatus", Role::kViewer, [&](const Caller&) {
      const drivers::LinkStatus ls = d_.link->status();
      resp->set_link(d_.link->name());
      resp->set_state(drivers::LinkStateName(ls.state));
      resp->set_detail(ls.detail);
      if (d_.settings.cell_link_health) {
        const CellLinkHealth h = d_.settings.cell_link_health();
        v1::LinkStatus* cell = resp->mutable_cell_link();
        cell->set_link(h.kind);
        cell->set_state(drivers::LinkStateName(h.state));
        cell->set_detail(h.detail);
        for (const auto& [event, value] : h.counters) (*cell->mutable_counters())[event] = value;
      }
      if (d_.plc) {
        const drivers::modbus::HandshakeStatus ps = d_.plc->status();
        v1::LinkStatus* plc = resp->mutable_plc();
        plc->set_link("modbus-server");
        plc->set_state(drivers::LinkStateName(ps.state));
        plc->set_detail(ps.detail);
        auto& counters = *plc->mutable_counters();
        counters["clients"] = static_cast<uint64_t>(ps.clients);
        counters["requests"] = ps.requests;
        counters["exceptions"] = ps.exceptions;
        counters["read_only_rejects"] = ps.read_only_rejects;
        counters["clients_accepted"] = ps.clients_accepted;
        counters["clients_dropped"] = ps.clients_dropped;
        counters["commands"] = ps.commands;
        counters["port"] = static_cast<uint64_t>(ps.port);
      }
    });
  }

 private:
  Daemon::Impl& d_;
};

// ---------------------------------------------------------------------------------------------

class Daemon::Impl::PlcPrograms : public v1::PlcProgramService::CallbackService {
 public:
  explicit PlcPrograms(Daemon::Impl& d) : d_(d) {}

  grpc::ServerUnaryReactor* PutPlcProgram(grpc::CallbackServerContext* ctx,
                                          const v1::PutPlcProgramRequest* req,
                                          v1::PlcProgram* resp) override {
    return d_.Unary(ctx, "PutPlcProgram", Role::kOperator, [&](const Caller& c) {
      if (!req->has_submit()) ThrowInvalid("submit", "is required");
      *resp = d_.jobs->PutPlcProgram(req->number(), req->submit(), c.name);
    });
  }
  grpc::ServerUnaryReactor* GetPlcProgram(grpc::CallbackServerContext* ctx,
                                          const v1::GetPlcProgramRequest* req,
                                          v1::PlcProgram* resp) override {
    return d_.Unary(ctx, "GetPlcProgram", Role::kViewer,
                    [&](const Caller&) { *resp = d_.jobs->GetPlcProgram(req->number()); });
  }
  grpc::ServerUnaryReactor* ListPlcPrograms(grpc::CallbackServerContext* ctx,
                                            const v1::ListPlcProgramsRequest*,
                                            v1::ListPlcProgramsResponse* resp) override {
    return d_.Unary(ctx, "ListPlcPrograms", Role::kViewer, [&](const Caller&) {
      for (v1::PlcProgram& p : d_.jobs->ListPlcPrograms()) *resp->add_programs() = std::move(p);
    });
  }
  grpc::ServerUnaryReactor* DeletePlcProgram(grpc::CallbackServerContext* ctx,
                                             const v1::DeletePlcProgramRequest* req,
                                             v1::DeletePlcProgramResponse* resp) override {
    return d_.Unary(ctx, "DeletePlcProgram", Role::kOperator, [&](const Caller& c) {
      resp->set_deleted(d_.jobs->DeletePlcProgram(req->number()));
      if (resp->deleted()) spdlog::info("PLC program {} deleted by {}", req->number(), c.name);
    });
  }

 private:
  Daemon::Impl& d_;
};

class Daemon::Impl::Live : public v1::LiveService::CallbackService {
 public:
  explicit Live(Daemon::Impl& d) : d_(d) {}
  grpc::ServerUnaryReactor* StartLive(grpc::CallbackServerContext* ctx,
                                      const v1::StartLiveRequest* req,
                                      v1::LiveState* resp) override {
    return d_.Unary(ctx, "StartLive", Role::kOperator, [&](const Caller& c) {
      LogContext job_context(req->job_id(), c.peer);
      if (d_.shutting_down) throw Error(ErrorCode::kUnavailable, "", "surfgrindd is shutting down");
      *resp = d_.live->Start(req->job_id());
    });
  }
  grpc::ServerUnaryReactor* StopLive(grpc::CallbackServerContext* ctx, const v1::StopLiveRequest*,
                                     v1::LiveState* resp) override {
    return d_.Unary(ctx, "StopLive", Role::kOperator,
                    [&](const Caller&) { *resp = d_.live->Stop(); });
  }
  grpc::ServerWriteReactor<v1::LiveState>* WatchCell(grpc::CallbackServerContext* ctx,
                                                     const v1::WatchCellRequest* req) override {
    auto slot = std::make_shared<CellSlot>();
    auto* w = new StreamWriter<v1::LiveState>(d_, "WatchCell", d_.cell_watchers, slot);
    std::lock_guard lock(slot->mu);
    slot->reactor = w;
    try {
      d_.Authorize(ctx, Role::kViewer);
      if (d_.shutting_down) throw Error(ErrorCode::kUnavailable, "", "surfgrindd is shutting down");
      if (req->min_interval_ms() != 0 && req->min_interval_ms() < 10) {
        ThrowInvalid("minIntervalMs", std::to_string(req->min_interval_ms()) +
                                          " is below the minimum of 10 ms (0: the default)");
      }
      slot->interval =
          std::chrono::milliseconds(req->min_interval_ms() == 0 ? 100 : req->min_interval_ms());
      uint64_t v = 0;
      const v1::LiveState s = d_.live->State(&v);
      slot->last_version = v;
      slot->last_write = Clock::now();
      {
        std::lock_guard wl(d_.watchers_mu);
        d_.cell_watchers.insert(slot);
      }
      w->Write(s, !s.running());  // the current state first; a stopped one ends the stream
    } catch (const Error& e) {
      w->FinishLocked(ToStatus(e));
    }
    return w;
  }

 private:
  Daemon::Impl& d_;
};

// ---------------------------------------------------------------------------------------------

void Daemon::Impl::SetupMetrics() {
  metrics::Registry& r = *registry;
  rpcs = &r.AddCounter("surfgrind_rpcs_total", "gRPC calls handled, by method and status code.",
                       {"method", "code"});
  jobs_by_state = &r.AddGauge("surfgrind_jobs", "Jobs in the store, by state.", {"state"});
  queue_depth = &r.AddGauge("surfgrind_queue_depth", "Jobs waiting for a worker.").WithLabels({});
  running = &r.AddGauge("surfgrind_jobs_running", "Jobs being simulated now.").WithLabels({});
  sim_points = &r.AddCounter("surfgrind_simulated_contact_points_total",
                             "Contact points simulated (after densification).")
                    .WithLabels({});
  sim_seconds =
      &r.AddCounter("surfgrind_simulation_seconds_total", "Time spent stepping contact points, s.")
           .WithLabels({});
  us_per_point = &r.AddHistogram("surfgrind_contact_point_seconds",
                                 "Mean simulation time per contact point of each job, s.", {},
                                 {1e-5, 3e-5, 1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2, 0.1})
                      .WithLabels({});
  models = &r.AddCounter("surfgrind_model_requests_total",
                         "Surfel models needed by jobs and queries: from the cache or built.",
                         {"source"});
  releases =
      &r.AddCounter("surfgrind_releases_total", "Release requests, by outcome.", {"outcome"});
  link_state = &r.AddGauge("surfgrind_link_state",
                           "The controller link's lifecycle state (1 for the current one).",
                           {"link", "state"});
  cell_link_state = &r.AddGauge("surfgrind_cell_link_state",
                                "The cell link's lifecycle state (1 for the current one), by its "
                                "kind: monitoring or armed while poses and forces are fresh.",
                                {"link", "state"});
  cell_link_events = &r.AddCounter(
      "surfgrind_cell_link_events_total",
      "Cell link events since start: CAN frames and the bad ones (counter, checksum, error "
      "frames, bus-off, ...), or Modbus polls, poll errors, missed cycles and reconnects.",
      {"link", "event"});
  plc_state = &r.AddGauge("surfgrind_plc_state",
                          "The PLC handshake server's state (1 for the current one): armed while "
                          "the PLC heartbeat is fresh.",
                          {"state"});
  plc_clients =
      &r.AddGauge("surfgrind_plc_clients", "Modbus clients connected to the PLC handshake server.")
           .WithLabels({});
  plc_events = &r.AddCounter("surfgrind_plc_events_total",
                             "PLC handshake server events: requests, exceptions, read-only "
                             "rejects, clients accepted and dropped, commands.",
                             {"event"});
}

Daemon::Daemon(ServerSettings settings, std::unique_ptr<drivers::ControllerLink> link,
               metrics::Registry* registry)
    : impl_(std::make_unique<Impl>()) {
  impl_->settings = std::move(settings);
  impl_->link = std::move(link);
  if (registry) {
    impl_->registry = registry;
  } else {
    impl_->own_registry = std::make_unique<metrics::Registry>();
    impl_->registry = impl_->own_registry.get();
  }
  impl_->tokens = impl_->settings.tokens;
}

Daemon::~Daemon() { Shutdown(); }

void Daemon::Start() {
  Impl& d = *impl_;
  d.SetupMetrics();
  if (!d.link) {
    try {
      d.link = drivers::MakeControllerLink(d.settings.link);
    } catch (const drivers::LinkError& e) {
      throw Error(ErrorCode::kInvalidArgument, "release.link", e.what());
    }
  }
  // The link starts monitoring and is armed: this links have no handshake that arms them
  // (a PLC will, over the field bus). A link that cannot arm now stays monitoring, and releases
  // are refused with its reason.
  d.link->Start();
  try {
    d.link->Arm();
  } catch (const drivers::LinkError& e) {
    spdlog::warn("controller link '{}' not armed: {}", d.link->name(), e.what());
  }
  d.store = store::Store::Open(d.settings.store_dir, d.settings.retention);
  JobObserver observer;
  observer.on_simulated = [&d](double us, size_t points) {
    d.sim_points->Inc(static_cast<double>(points));
    d.sim_seconds->Inc(us * 1e-6 * points);
    d.us_per_point->Observe(us * 1e-6);
  };
  static const char* kStateNames[] = {"", "queued", "running", "succeeded", "failed", "cancelled"};
  observer.on_state = [&d](store::JobState from, store::JobState to) {
    const int f = static_cast<int>(from), t = static_cast<int>(to);
    if (f >= 1 && f <= 5) d.jobs_by_state->WithLabels({kStateNames[f]}).Add(-1);
    if (t >= 1 && t <= 5) d.jobs_by_state->WithLabels({kStateNames[t]}).Add(1);
  };
  observer.on_model = [&d](bool cached) {
    d.models->WithLabels({cached ? "cache" : "built"}).Inc();
  };
  // Jobs by state as stored now; the observer keeps the gauges current from here on.
  for (int s = 1; s <= 5; ++s) {
    store::JobFilter f;
    f.state = static_cast<store::JobState>(s);
    d.jobs_by_state->WithLabels({kStateNames[s]}).Set(static_cast<double>(d.store->CountJobs(f)));
  }
  d.jobs = std::make_unique<JobManager>(*d.store, d.settings.jobs, observer);

  d.workpieces_service = std::make_unique<Impl::Workpieces>(d);
  d.cells_service = std::make_unique<Impl::Cells>(d);
  d.jobs_service = std::make_unique<Impl::Jobs>(d);
  d.queries_service = std::make_unique<Impl::Queries>(d);
  d.releases_service = std::make_unique<Impl::Releases>(d);
  // Live mode shows the cell link's own state (a heartbeat that says fault), not only whether
  // samples are fresh.
  LiveRunner::LinkStatusFn cell_link;
  if (d.settings.cell_link_health) {
    cell_link = [health = d.settings.cell_link_health] {
      const CellLinkHealth c = health();
      drivers::LinkStatus s;
      s.state = c.state;
      s.detail = c.detail;
      return s;
    };
  }
  d.live = std::make_unique<LiveRunner>(*d.jobs, *d.store, d.settings.poses, d.settings.forces,
                                        d.settings.calibration, d.settings.live_bands,
                                        std::move(cell_link));
  d.live_service = std::make_unique<Impl::Live>(d);
  d.plc_programs_service = std::make_unique<Impl::PlcPrograms>(d);

  grpc::EnableDefaultHealthCheckService(true);
  if (d.settings.reflection) grpc::reflection::InitProtoReflectionServerBuilderPlugin();
  grpc::ServerBuilder builder;
  std::shared_ptr<grpc::ServerCredentials> creds;
  if (!d.settings.tls_cert_pem.empty()) {
    grpc::SslServerCredentialsOptions o(
        d.settings.tls_client_ca_pem.empty()
            ? GRPC_SSL_DONT_REQUEST_CLIENT_CERTIFICATE
            : GRPC_SSL_REQUEST_AND_REQUIRE_CLIENT_CERTIFICATE_AND_VERIFY);
    o.pem_root_certs = d.settings.tls_client_ca_pem;
    o.pem_key_cert_pairs.push_back({d.settings.tls_key_pem, d.settings.tls_cert_pem});
    creds = grpc::SslServerCredentials(o);
  } else {
    creds = grpc::InsecureServerCredentials();
  }
  builder.AddListeningPort(d.settings.listen, creds, &d.port);
  const int limit = d.settings.max_message_mib << 20;
  builder.SetMaxReceiveMessageSize(limit);
  builder.SetMaxSendMessageSize(limit);
  // Long idle WatchJob streams: allow client keepalive pings every 10 s, even without calls.
  builder.AddChannelArgument(GRPC_ARG_HTTP2_MIN_RECV_PING_INTERVAL_WITHOUT_DATA_MS, 10000);
  builder.AddChannelArgument(GRPC_ARG_KEEPALIVE_PERMIT_WITHOUT_CALLS, 1);
  builder.RegisterService(d.workpieces_service.get());
  builder.RegisterService(d.cells_service.get());
  builder.RegisterService(d.jobs_service.get());
  builder.RegisterService(d.queries_service.get());
  builder.RegisterService(d.releases_service.get());
  builder.RegisterService(d.live_service.get());
  builder.RegisterService(d.plc_programs_service.get());
  d.server = builder.BuildAndStart();
  if (!d.server || d.port == 0) {
    throw Error(
        ErrorCode::kUnavailable, "server.listen",
        "cannot listen on '" + d.settings.listen + "' (in use, or not an address of this machine)");
  }
  d.jobs->Start();
  auto* health = d.server->GetHealthCheckService();
  for (const char* name :
       {"", "surfgrind.v1.WorkpieceService", "surfgrind.v1.CellService", "surfgrind.v1.JobService",
        "surfgrind.v1.ErrorQueryService", "surfgrind.v1.ReleaseService", "surfgrind.v1.LiveService",
        "surfgrind.v1.PlcProgramService", "surfgrind.store", "surfgrind.workers"}) {
    health->SetServingStatus(name, true);
  }
  d.RefreshHealth();
  if (d.settings.plc) {
    PlcHooks hooks;
    hooks.release = [&d](const std::string& job_id, const std::string& who,
                         const std::string& peer) {
      d.ReleaseJob(d.PlcReleaseAudit(job_id, who, peer));
      // A program the PLC releases is about to run: follow it live, if the cell link can (the
      // program before it has ended, so its record is stored first).
      if (d.settings.poses && d.settings.forces && d.live) {
        try {
          if (d.live->State().running()) d.live->Stop();
          d.live->Start(job_id);
          spdlog::info("live mode: following job {}, released by the PLC", job_id);
        } catch (const std::exception& e) {
          spdlog::warn("live mode: cannot follow job {} released by the PLC: {}", job_id, e.what());
        }
      }
    };
    hooks.audit_refusal = [&d](const std::string& job_id, const std::string& who,
                               const std::string& peer, const std::string& reason) {
      d.AuditRefusal(d.PlcReleaseAudit(job_id, who, peer), reason);
    };
    hooks.reset_fault = [&d]() -> std::string {
      d.link->ResetFault();
      try {
        d.link->Arm();  // as at start: the daemon's links are armed while they can be
      } catch (const drivers::LinkError&) {
      }
      const drivers::LinkStatus ls = d.link->status();
      if (ls.state == drivers::LinkState::kFault) return "controller link: " + ls.detail;
      return {};
    };
    hooks.cell_flags = [&d] {
      drivers::modbus::CellFlags f;
      f.fault = d.link->status().state == drivers::LinkState::kFault;
      if (d.settings.cell_link_health) {
        const CellLinkHealth h = d.settings.cell_link_health();
        const bool ok =
            h.state == drivers::LinkState::kMonitoring || h.state == drivers::LinkState::kArmed;
        f.can_ok = ok && h.kind != "modbus-tcp" && h.kind != "modbus-rtu";
        f.robot_link_ok = ok;
      }
      return f;
    };
    hooks.poses = d.settings.poses;
    hooks.forces = d.settings.forces;
    d.plc = std::make_unique<PlcHandshake>(*d.jobs, *d.settings.plc, std::move(hooks));
    try {
      d.plc->Start();
    } catch (const std::exception& e) {
      throw Error(ErrorCode::kUnavailable, "modbus_server",
                  std::string("cannot start the PLC handshake server: ") + e.what());
    }
  }
  d.pump = std::thread([&d] { d.PumpLoop(); });
  {
    std::lock_guard lock(d.tokens_mu);
    if (d.tokens.empty()) {
      spdlog::warn("no tokens configured: every caller has every role (loopback only)");
    }
  }
  spdlog::info("surfgrindd listening on {} (port {}), {} workers, queue of {}, store {}",
               d.settings.listen, d.port, d.settings.jobs.workers, d.settings.jobs.queue_capacity,
               d.settings.store_dir.string());
}

int Daemon::port() const { return impl_->port; }
int Daemon::plc_port() const { return impl_->plc ? impl_->plc->port() : 0; }

void Daemon::Shutdown() {
  Impl& d = *impl_;
  if (d.shutting_down.exchange(true)) {
    Wait();
    return;
  }
  spdlog::info("shutting down: refusing submissions, stopping jobs at a contact point");
  if (d.server) {
    if (auto* health = d.server->GetHealthCheckService()) health->Shutdown();  // NOT_SERVING
  }
  if (d.plc) d.plc->Stop();  // no PLC command starts from here on
  if (d.live) {
    try {
      d.live->Stop();  // the as-ground record so far is stored
    } catch (const std::exception& e) {
      // The last checkpoint stays; shutting down must go on.
      spdlog::error("live mode: the final as-ground record was not written: {}", e.what());
    }
  }
  if (d.jobs) d.jobs->Shutdown();  // running jobs stop at a boundary and are re-queued
  // Let the pump finish the watch streams (UNAVAILABLE), then stop the server.
  if (d.pump.joinable()) {
    const auto until = Clock::now() + std::chrono::seconds(2);
    for (;;) {
      {
        std::lock_guard lock(d.watchers_mu);
        if (d.watchers.empty() && d.cell_watchers.empty()) break;
      }
      if (Clock::now() > until) break;
      d.pump_cv.notify_one();
      std::this_thread::sleep_for(std::chrono::milliseconds(5));
    }
  }
  if (d.server) {
    d.server->Shutdown(std::chrono::system_clock::now() +
                       std::chrono::seconds(std::max(1, d.settings.shutdown_grace_s)));
    d.server->Wait();
  }
  {
    std::lock_guard lock(d.watchers_mu);
    d.pump_stop = true;
  }
  d.pump_cv.notify_all();
  if (d.pump.joinable()) d.pump.join();
  {
    std::lock_guard lock(d.done_mu);
    d.done = true;
  }
  d.done_cv.notify_all();
  spdlog::info("surfgrindd stopped");
}

void Daemon::Wait() {
  std::unique_lock lock(impl_->done_mu);
  impl_->done_cv.wait(lock, [&] { return impl_->done; });
}

void Daemon::Reload(const std::vector<Token>& tokens, const store::StoreOptions& retention,
                    int queue_capacity) {
  {
    std::lock_guard lock(impl_->tokens_mu);
    impl_->tokens = tokens;
  }
  impl_->store->set_options(retention);
  impl_->jobs->set_queue_capacity(queue_capacity);
  spdlog::info("reloaded: {} tokens, queue of {}", tokens.size(), queue_capacity);
}

JobManager& Daemon::jobs() { return *impl_->jobs; }
store::Store& Daemon::store() { return *impl_->store; }
drivers::ControllerLink& Daemon::link() { return *impl_->link; }
metrics::Registry& Daemon::registry() { return *impl_->registry; }

}  // namespace surfgrind::daemon
