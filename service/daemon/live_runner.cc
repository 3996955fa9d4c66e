#include "daemon/live_runner.h"

#include <spdlog/spdlog.h>

#include <algorithm>
#include <array>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <exception>
#include <filesystem>

#include "daemon/log_context.h"
#include "surfgrind/service/report.h"
#include "surfgrind/sim/error.h"

namespace surfgrind::daemon {
namespace {

constexpr const char* kCsvHeader =
    "update,unix_ms,x_mm,y_mm,z_mm,measured_force_n,planned_force_n,planned_point,"
    "pose_deviation_mm,pose_deviation_deg,removed_mm3\n";

int64_t NowUnixMs() {
  return std::chrono::duration_cast<std::chrono::milliseconds>(
             std::chrono::system_clock::now().time_since_epoch())
      .count();
}

std::string SourceText(const std::string& name, drivers::LinkState state) {
  return name + ": " + drivers::LinkStateName(state);
}

long long Ms(drivers::SampleClock::duration d) {
  return std::chrono::duration_cast<std::chrono::milliseconds>(d).count();
}

// The non-negative integer `key` of a live.json (as WriteRecord writes it), or -1 if it has
// none.
int64_t IntegerOf(const std::string& json, std::string_view key) {
  std::string quoted(1, '"');  // built in steps: GCC 12 warns (-Wrestrict) on "\"" + key
  quoted.append(key);
  quoted.append("\":");
  const size_t at = json.find(quoted);
  if (at == std::string::npos) return -1;
  size_t i = at + quoted.size();
  while (i < json.size() && json[i] == ' ') ++i;
  if (i == json.size() || json[i] < '0' || json[i] > '9') return -1;
  int64_t v = 0;
  for (; i < json.size() && json[i] >= '0' && json[i] <= '9' && v < 100000000000000LL; ++i) {
    v = v * 10 + (json[i] - '0');
  }
  return v;
}

// The "run" of a live.json, or 0 if it has none.
int RunOf(const std::string& json) {
  const int64_t run = IntegerOf(json, "run");
  return run > 0 && run < 100000000 ? static_cast<int>(run) : 0;
}

}  // namespace

LiveRunner::LiveRunner(JobManager& jobs, store::Store& store, drivers::PoseSource* poses,
                       drivers::ForceSource* forces, live::CellCalibration calibration,
                       live::LiveBands bands, LinkStatusFn cell_link, LiveRunnerOptions options)
    : jobs_(jobs),
      store_(store),
      poses_(poses),
      forces_(forces),
      calibration_(calibration),
      bands_(bands),
      cell_link_(std::move(cell_link)),
      options_(options) {}

LiveRunner::~LiveRunner() {
  try {
    Stop();
  } catch (const std::exception& e) {
    spdlog::error("live mode: the as-ground record could not be stored at shutdown: {}", e.what());
  }
}

int LiveRunner::KeepPreviousRecord(const std::string& job_id) {
  const auto json = store_.ReadArtefact(job_id, "live.json");
  const auto csv = store_.ReadArtefact(job_id, "live.csv");
  const auto d = store_.ReadArtefact(job_id, "as_ground_d.f32");
  if (!json && !csv && !d) return 1;
  // The run that wrote it; a record without one (live.json is missing or unreadable) takes the
  // first number not used yet, so nothing kept before is overwritten.
  int previous = json ? RunOf(*json) : 0;
  if (previous <= 0) {
    previous = 1;
    while (std::filesystem::exists(
               store_.ArtefactPath(job_id, "live-" + std::to_string(previous) + ".csv")) ||
           std::filesystem::exists(
               store_.ArtefactPath(job_id, "live-" + std::to_string(previous) + ".json"))) {
      ++previous;
    }
  }
  const std::string n = std::to_string(previous);
  std::vector<std::pair<std::string, std::string_view>> files;
  if (d) files.emplace_back("as_ground_d-" + n + ".f32", *d);
  if (csv) {
    // The lines its live.json vouches for: a crash may have left a tail past them.
    std::string_view lines = *csv;
    const int64_t bytes = json ? IntegerOf(*json, "live_csv_bytes") : -1;
    if (bytes >= 0 && static_cast<uint64_t>(bytes) < lines.size()) lines = lines.substr(0, bytes);
    files.emplace_back("live-" + n + ".csv", lines);
  }
  if (json) files.emplace_back("live-" + n + ".json", *json);  // last, as in a checkpoint
  store_.WriteArtefacts(job_id, files);
  spdlog::info("live mode: kept the previous as-ground record of job {} as run {}", job_id, n);
  return previous + 1;
}

v1::LiveState LiveRunner::Start(const std::string& job_id) {
  std::lock_guard run(run_mu_);
  if (thread_.joinable()) {
    throw Error(ErrorCode::kFailedPrecondition, "jobId",
                "live mode already follows job " + State().job_id() + "; StopLive first");
  }
  if (!poses_ || !forces_) {
    throw Error(ErrorCode::kFailedPrecondition, "",
                "no cell link gives poses and forces (configure one to use live mode)");
  }
  const v1::JobSnapshot s = jobs_.Snapshot(job_id);  // NOT_FOUND
  if (s.state() != v1::SUCCEEDED || s.verdict() != v1::PASS || !s.released()) {
    throw Error(ErrorCode::kFailedPrecondition, "jobId",
                "job " + job_id + " is " + v1::JobState_Name(s.state()) + " with verdict " +
                    v1::Verdict_Name(s.verdict()) + (s.released() ? "" : ", not released") +
                    "; live mode follows a released program that passed");
  }
  JobManager::Plan plan = jobs_.PlanOf(job_id);
  const int run_number = KeepPreviousRecord(job_id);
  model_ = plan.model;
  planned_points_ = plan.prepared.points.size();
  live_ = std::make_unique<live::LiveSimulation>(*model_->model, std::move(plan.prepared), bands_);
  job_id_ = job_id;
  run_ = run_number;
  started_unix_ms_ = NowUnixMs();
  started_ = drivers::SampleClock::now();
  pending_.clear();
  faulted_ = fault_alerted_ = fault_alerted_logged_ = false;
  last_pose_received_.reset();
  interval_next_ = interval_count_ = 0;
  period_s_ = 0;
  csv_durable_ = 0;
  csv_unwritten_ = kCsvHeader;
  ckpt_.reset();
  writer_stop_ = false;
  {
    std::lock_guard lock(mu_);
    state_.Clear();
    state_.set_running(true);
    state_.set_job_id(job_id);
    state_.set_updated_unix_ms(started_unix_ms_);
  }
  RefreshSources();
  ++version_;
  stop_ = false;
  writer_ = std::thread([this] { WriterLoop(); });
  thread_ = std::thread([this] { Loop(); });
  spdlog::info("live mode: following job {} (run {})", job_id, run_number);
  return State();
}

void LiveRunner::Loop() {
  LogContext log_context(job_id_, "");
  std::optional<uint64_t> last_sequence;
  drivers::SampleClock::time_point last_time{};
  auto next_refresh = drivers::SampleClock::now() + options_.source_refresh;
  auto last_handover = drivers::SampleClock::now();
  uint64_t handed_updates = 0;
  HandOver();  // the run's first checkpoint: it started, nothing is followed yet
  while (!stop_) {
    const auto now = drivers::SampleClock::now();
    if (now >= next_refresh) {
      next_refresh = now + options_.source_refresh;
      if (RefreshSources()) ++version_;
    }
    const uint64_t updates = live_->updates();
    if (updates > handed_updates && (updates - handed_updates >= options_.checkpoint_updates ||
                                     now - last_handover >= options_.checkpoint_interval)) {
      HandOver();
      handed_updates = updates;
      last_handover = now;
    }
    const auto pose = poses_->LatestPose();
    // A sample from before Start belongs to no run (a cell that stopped streaming leaves its
    // last one): following it would give the first real sample the whole wait as its dwell.
    if (!pose || pose->received < started_ || (last_sequence && pose->sequence == *last_sequence)) {
      // A 250 Hz stream gives a sample every 4 ms: polling at 0.25 ms keeps the added latency
      // far below one cycle.
      std::this_thread::sleep_for(std::chrono::microseconds(250));
      continue;
    }
    const auto force = forces_->LatestForce();
    // Sequence numbers only grow on one stream; one that starts over is a new stream, no gap.
    const uint64_t dropped =
        last_sequence && pose->sequence > *last_sequence ? pose->sequence - *last_sequence - 1 : 0;
    // The first sample has no interval before it: it starts the clock.
    const double dt_s =
        last_sequence ? std::chrono::duration<double>(pose->received - last_time).count() : 0.0;
    last_sequence = pose->sequence;
    last_time = pose->received;
    last_pose_received_ = pose->received;
    const uint64_t missed = MissedSamples(dropped, dt_s);
    Eigen::Isometry3d X_BT = Eigen::Isometry3d::Identity();
    X_BT.linear() = pose->q.normalized().toRotationMatrix();
    X_BT.translation() = pose->p_mm;
    try {
      const live::LiveUpdate u =
          live_->Feed(live::ContactFrameOf(calibration_, X_BT), force ? force->normal_n : 0.0,
                      std::max(0.0, dt_s), missed);
      std::lock_guard lock(mu_);
      state_.set_updates(u.update);
      state_.set_samples_dropped(state_.samples_dropped() + dropped);
      const Eigen::Vector3d p = u.X_WC.translation();
      state_.mutable_contact_mm()->set_x(p.x());
      state_.mutable_contact_mm()->set_y(p.y());
      state_.mutable_contact_mm()->set_z(p.z());
      state_.set_measured_force_n(u.measured_force_n);
      state_.set_planned_force_n(u.planned_force_n);
      state_.set_planned_point(u.planned_point);
      state_.set_pose_deviation_mm(u.pose_deviation_mm);
      state_.set_pose_deviation_deg(u.pose_deviation_deg);
      state_.set_removed_volume_mm3(u.total_removed_mm3);
      if (u.assessed)
        service::FillAssessment(u.assessment, state_.mutable_error(), state_.mutable_classes());
      for (const live::LiveAlert& a : u.alerts) {
        v1::LiveAlert* m = state_.add_alerts();
        m->set_kind(live::LiveAlertName(a.kind));
        m->set_update(a.update);
        m->set_what(a.what);
        spdlog::warn("live alert ({}): {}", m->kind(), a.what);
      }
      state_.set_updated_unix_ms(NowUnixMs());
      char line[256];
      std::snprintf(line, sizeof line, "%llu,%lld,%.5f,%.5f,%.5f,%.4f,%.4f,%d,%.5f,%.4f,%.6g\n",
                    static_cast<unsigned long long>(u.update),
                    static_cast<long long>(state_.updated_unix_ms()), p.x(), p.y(), p.z(),
                    u.measured_force_n, u.planned_force_n, u.planned_point, u.pose_deviation_mm,
                    u.pose_deviation_deg, u.removed_mm3);
      pending_ += line;
    } catch (const Error& e) {
      spdlog::warn("live mode: a sample was refused: {}", e.what());
    }
    // The first update brings the sources out of their state before the stream (no sample).
    if (live_->updates() == 1) {
      next_refresh = drivers::SampleClock::now() + options_.source_refresh;
      RefreshSources();
    }
    ++version_;
  }
}

uint64_t LiveRunner::MissedSamples(uint64_t dropped, double dt_s) {
  if (dt_s <= 0) return dropped;
  // By time: a CAN counter has 8 bits, so an outage of 256 samples or more hides in the
  // sequence, and a polled source has no sequence gaps at all.
  uint64_t by_time = 0;
  if (period_s_ > 0 && dt_s > 1.5 * period_s_) {
    by_time = static_cast<uint64_t>(std::llround(dt_s / period_s_)) - 1;
  }
  if (dropped == 0 && (period_s_ == 0 || dt_s < 1.5 * period_s_)) {
    // The period from the gap-free intervals (a median: jitter and late datagrams are outliers).
    intervals_s_[interval_next_] = dt_s;
    interval_next_ = (interval_next_ + 1) % intervals_s_.size();
    interval_count_ = std::min(interval_count_ + 1, intervals_s_.size());
    std::array<double, kPeriodWindow> sorted = intervals_s_;
    std::nth_element(sorted.begin(), sorted.begin() + interval_count_ / 2,
                     sorted.begin() + interval_count_);
    period_s_ = sorted[interval_count_ / 2];
  }
  return std::max(dropped, by_time);
}

bool LiveRunner::RefreshSources() {
  const drivers::LinkState pose_state = poses_->pose_state();
  const drivers::LinkState force_state = forces_->force_state();
  std::optional<drivers::LinkStatus> link;
  if (cell_link_) {
    try {
      link = cell_link_();
    } catch (const std::exception& e) {
      link = drivers::LinkStatus{};
      link->state = drivers::LinkState::kFault;
      link->detail = std::string("its state cannot be read: ") + e.what();
    }
  }
  std::string pose_text = SourceText(poses_->name(), pose_state);
  std::string force_text = SourceText(forces_->name(), force_state);
  if (link) {
    const std::string l = std::string(" (cell link ") + drivers::LinkStateName(link->state) +
                          (link->detail.empty() ? "" : ": " + link->detail) + ")";
    pose_text += l;
    force_text += l;
  }
  const bool fault = pose_state == drivers::LinkState::kFault ||
                     force_state == drivers::LinkState::kFault ||
                     (link && link->state == drivers::LinkState::kFault);
  const uint64_t updates = live_ ? live_->updates() : 0;
  std::lock_guard lock(mu_);
  bool changed = state_.pose_source() != pose_text || state_.force_source() != force_text;
  state_.set_pose_source(pose_text);
  state_.set_force_source(force_text);
  // A fault matters while the program runs: after the first update, before its last planned
  // point (a cell that stops streaming at the end of the program is not in fault).
  const bool following =
      updates > 0 && static_cast<size_t>(state_.planned_point()) + 1 < planned_points_;
  const auto now = drivers::SampleClock::now();
  if (fault && !faulted_) fault_since_ = now;
  if (!fault) {
    fault_alerted_ = false;
  } else if (following && !fault_alerted_ && now - fault_since_ >= options_.link_alert_after) {
    fault_alerted_ = true;
    std::string why;
    if (pose_state == drivers::LinkState::kFault) {
      why = "the pose source " + poses_->name() + " is in fault (no pose for " +
            std::to_string(last_pose_received_ ? Ms(now - *last_pose_received_) : 0) + " ms)";
    } else if (force_state == drivers::LinkState::kFault) {
      why = "the force source " + forces_->name() + " is in fault (no fresh force)";
    } else {
      why = "the cell link is in fault: " + link->detail;
    }
    why += " after update " + std::to_string(updates) + " at contact point " +
           std::to_string(state_.planned_point()) + " of " + std::to_string(planned_points_);
    v1::LiveAlert* m = state_.add_alerts();
    m->set_kind(live::LiveAlertName(live::LiveAlert::Kind::kLink));
    m->set_update(updates);
    m->set_what(why);
    spdlog::warn("live alert (link): {}", why);
    changed = true;
  }
  if (!fault && fault_alerted_logged_) {
    spdlog::info("live mode: the cell link is back after {} ms: {}; {}", Ms(now - fault_since_),
                 pose_text, force_text);
  }
  fault_alerted_logged_ = fault && fault_alerted_;
  faulted_ = fault;
  if (changed) state_.set_updated_unix_ms(NowUnixMs());
  return changed;
}

void LiveRunner::HandOver() {
  Checkpoint c;
  const sim::SurfelState& st = live_->state();
  c.d_mm.assign(st.d_mm.begin(), st.d_mm.end());
  c.lines.swap(pending_);
  c.updates = live_->updates();
  {
    std::lock_guard lock(mu_);
    c.samples_dropped = state_.samples_dropped();
    c.removed_volume_mm3 = state_.removed_volume_mm3();
  }
  c.unix_ms = NowUnixMs();
  {
    std::lock_guard lock(ckpt_mu_);
    if (ckpt_) {
      // The writer is behind: this one supersedes the waiting one, whose lines come first.
      ckpt_->lines += c.lines;
      c.lines = std::move(ckpt_->lines);
    }
    ckpt_ = std::move(c);
  }
  ckpt_cv_.notify_one();
}

void LiveRunner::WriterLoop() {
  LogContext log_context(job_id_, "");
  for (;;) {
    Checkpoint c;
    {
      std::unique_lock lock(ckpt_mu_);
      ckpt_cv_.wait(lock, [&] { return ckpt_.has_value() || writer_stop_; });
      if (writer_stop_) return;  // Stop writes the whole record
      c = std::move(*ckpt_);
      ckpt_.reset();
    }
    csv_unwritten_ += c.lines;
    try {
      WriteRecord(c, /*complete=*/false);
      ++checkpoints_written_;
    } catch (const std::exception& e) {
      // Live mode goes on; the next checkpoint tries again with everything so far.
      if (checkpoint_failures_++ == 0 || checkpoint_failures_ % 60 == 0) {
        spdlog::warn("live mode: a checkpoint of the as-ground record failed ({} so far): {}",
                     checkpoint_failures_.load(), e.what());
      }
    }
  }
}

void LiveRunner::WriteRecord(const Checkpoint& c, bool complete) {
  const uint64_t csv_bytes = csv_durable_ + csv_unwritten_.size();
  const std::string_view d(reinterpret_cast<const char*>(c.d_mm.data()),
                           c.d_mm.size() * sizeof(float));
  char json[768];
  std::snprintf(json, sizeof json,
                "{\n"
                "  \"job_id\": \"%s\",\n"
                "  \"run\": %d,\n"
                "  \"state\": \"%s\",\n"
                "  \"updates\": %llu,\n"
                "  \"samples_dropped\": %llu,\n"
                "  \"removed_volume_mm3\": %.9g,\n"
                "  \"started_unix_ms\": %lld,\n"
                "  \"written_unix_ms\": %lld,\n"
                "  \"surfels\": %zu,\n"
                "  \"as_ground_d_f32_bytes\": %zu,\n"
                "  \"live_csv_bytes\": %zu\n"
                "}\n",
                job_id_.c_str(), run_, complete ? "complete" : "running",
                static_cast<unsigned long long>(c.updates),
                static_cast<unsigned long long>(c.samples_dropped), c.removed_volume_mm3,
                static_cast<long long>(started_unix_ms_), static_cast<long long>(c.unix_ms),
                c.d_mm.size(), d.size(), static_cast<size_t>(csv_bytes));
  // live.json goes last: renamed after the files it describes.
  if (csv_durable_ == 0) {
    // The run's first record replaces the files a previous run left (kept under numbered names
    // by Start) all at once, so no live.json ever describes another run's live.csv.
    store_.WriteArtefacts(
        job_id_,
        {{"as_ground_d.f32", d}, {"live.csv", csv_unwritten_}, {"live.json", std::string(json)}});
  } else {
    try {
      store_.WriteArtefactAt(job_id_, "live.csv", csv_durable_, csv_unwritten_);
    } catch (const Error& e) {
      if (e.code() != ErrorCode::kFailedPrecondition) throw;
      // live.csv lost what it held (removed or cut by someone else): start it again with the
      // lines not yet written, rather than failing every checkpoint from now on.
      spdlog::warn("live mode: {}; live.csv of job {} starts again with the lines not yet written",
                   e.what(), job_id_);
      csv_unwritten_.insert(0, kCsvHeader);
      csv_durable_ = 0;
      WriteRecord(c, complete);
      return;
    }
    store_.WriteArtefacts(job_id_, {{"as_ground_d.f32", d}, {"live.json", std::string(json)}});
  }
  csv_durable_ = csv_bytes;
  csv_unwritten_.clear();
}

v1::LiveState LiveRunner::Stop() {
  std::lock_guard run(run_mu_);
  if (!thread_.joinable()) return State();
  stop_ = true;
  thread_.join();
  {
    std::lock_guard lock(ckpt_mu_);
    writer_stop_ = true;
  }
  ckpt_cv_.notify_all();
  writer_.join();  // after the checkpoint it is writing, if any
  if (ckpt_) csv_unwritten_ += ckpt_->lines;
  ckpt_.reset();
  csv_unwritten_ += pending_;
  pending_.clear();
  const live::LiveUpdate end = live_->Finish();
  Checkpoint c;
  {
    std::lock_guard lock(mu_);
    state_.set_running(false);
    service::FillAssessment(end.assessment, state_.mutable_error(), state_.mutable_classes());
    for (const live::LiveAlert& a : end.alerts) {
      v1::LiveAlert* m = state_.add_alerts();
      m->set_kind(live::LiveAlertName(a.kind));
      m->set_update(a.update);
      m->set_what(a.what);
    }
    state_.set_updated_unix_ms(NowUnixMs());
    c.samples_dropped = state_.samples_dropped();
    c.removed_volume_mm3 = state_.removed_volume_mm3();
    c.unix_ms = state_.updated_unix_ms();
  }
  // The as-ground record beside the job: the predicted final surfels and the update log.
  const sim::SurfelState& st = live_->state();
  c.d_mm.assign(st.d_mm.begin(), st.d_mm.end());
  c.updates = live_->updates();
  std::exception_ptr failure;
  try {
    WriteRecord(c, /*complete=*/true);
    spdlog::info("live mode: stopped following job {} after {} updates; as-ground record stored",
                 job_id_, c.updates);
  } catch (const std::exception& e) {
    spdlog::error("live mode: stopped following job {}; the as-ground record failed: {}", job_id_,
                  e.what());
    failure = std::current_exception();
  }
  live_.reset();
  model_.reset();
  csv_unwritten_ = std::string();
  ++version_;
  if (failure) std::rethrow_exception(failure);
  return State();
}

v1::LiveState LiveRunner::State(uint64_t* version) const {
  std::lock_guard lock(mu_);
  if (version) *version = version_;
  return state_;
}

}  // namespace surfgrind::daemon
