#include "daemon/plc_handshake.h"

#include <spdlog/spdlog.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <limits>

#include "surfgrind/sim/error.h"

namespace surfgrind::daemon {
namespace {

namespace mb = drivers::modbus;

// The one account PLC commands are audited and submitted as.
constexpr const char* kPlcWho = "plc";

mb::CommandError CommandErrorOf(ErrorCode code) {
  switch (code) {
    case ErrorCode::kNotFound:
      return mb::CommandError::kNotFound;
    case ErrorCode::kInvalidArgument:
      return mb::CommandError::kInvalidArgument;
    case ErrorCode::kFailedPrecondition:
    case ErrorCode::kPermissionDenied:
      return mb::CommandError::kRefused;
    case ErrorCode::kUnavailable:
    case ErrorCode::kResourceExhausted:  // the queue is full: try again later
      return mb::CommandError::kUnavailable;
    default:
      return mb::CommandError::kInternal;
  }
}

mb::CommandResult Failed(const Error& e) {
  mb::CommandResult r;
  r.error = CommandErrorOf(e.code());
  r.detail = e.what();
  return r;
}

mb::JobState StateOf(const v1::JobSnapshot& s) {
  switch (s.state()) {
    case v1::QUEUED:
      return mb::JobState::kQueued;
    case v1::RUNNING:
      if (s.cancel_requested()) return mb::JobState::kCancelling;
      return s.phase() == v1::WAITING || s.phase() == v1::BUILDING_MODEL
                 ? mb::JobState::kParsing
                 : mb::JobState::kSimulating;
    case v1::SUCCEEDED:
      return mb::JobState::kSucceeded;
    case v1::FAILED:
      return mb::JobState::kFailed;
    case v1::CANCELLED:
      return mb::JobState::kCancelled;
    default:
      return mb::JobState::kNone;
  }
}

// mm beyond a limit, as whole µm; 0 inside. A non-finite value (no surfel assessed) is 0 too,
// since the register cannot say "unknown" and the verdict already does.
std::int32_t MicrometresBeyond(double beyond_mm) {
  if (!std::isfinite(beyond_mm) || beyond_mm <= 0) return 0;
  const double um = std::round(beyond_mm * 1000.0);
  return um >= std::numeric_limits<std::int32_t>::max() ? std::numeric_limits<std::int32_t>::max()
                                                        : static_cast<std::int32_t>(um);
}

}  // namespace

mb::JobSnapshot PlcViewOf(const v1::JobSnapshot& s, double lower_mm, double upper_mm) {
  mb::JobSnapshot v;
  v.job_id = s.plc_job_number();
  v.program_id = s.plc_program_number();
  v.state = StateOf(s);
  if (s.state() == v1::SUCCEEDED) {
    v.verdict = s.verdict() == v1::PASS       ? mb::Verdict::kPass
                : s.verdict() == v1::REJECTED ? mb::Verdict::kRejected
                                              : mb::Verdict::kNone;
  }
  const bool finished =
      s.state() == v1::SUCCEEDED || s.state() == v1::FAILED || s.state() == v1::CANCELLED;
  if (finished && s.state() != v1::CANCELLED) {
    v.progress_permille = 1000;
  } else if (s.points_total() > 0) {
    v.progress_permille = static_cast<std::uint16_t>(
        std::min<uint64_t>(1000, s.points_done() * 1000 / s.points_total()));
  }
  const v1::ErrorStatistics& e = s.error();
  v.max_abs_error_mm = static_cast<float>(std::max(std::abs(e.min_mm()), std::abs(e.max_mm())));
  v.rms_error_mm = static_cast<float>(e.rms_mm());
  v.removed_volume_mm3 = static_cast<float>(s.removed_volume_mm3());
  if (std::isfinite(lower_mm) && std::isfinite(upper_mm)) {
    v.max_undercut_um = MicrometresBeyond(e.max_mm() - upper_mm);
    v.max_gouge_um = MicrometresBeyond(lower_mm - e.min_mm());
  }
  v.released = s.released();
  return v;
}

PlcHandshake::PlcHandshake(JobManager& jobs, mb::HandshakeServerConfig config, PlcHooks hooks)
    : jobs_(jobs),
      hooks_(std::move(hooks)),
      bind_address_(config.bind_address),
      server_(std::move(config), *this) {}

PlcHandshake::~PlcHandshake() { Stop(); }

void PlcHandshake::Start() {
  server_.Start();
  peer_ = "modbus-tcp:" + bind_address_ + ":" + std::to_string(server_.port());
  stop_ = false;
  publisher_ = std::thread([this] { PublishLoop(); });
  spdlog::info("PLC handshake: Modbus TCP on port {}", server_.port());
}

void PlcHandshake::Stop() {
  stop_ = true;
  if (publisher_.joinable()) publisher_.join();
  server_.Stop();
}

mb::JobSnapshot PlcHandshake::ViewOf(const std::string& job_id) {
  const v1::JobSnapshot s = jobs_.Snapshot(job_id);
  double lower = std::numeric_limits<double>::quiet_NaN(), upper = lower;
  if (s.state() == v1::SUCCEEDED) {
    const v1::GetResultResponse r = jobs_.Result(job_id);
    lower = r.result().lower_mm();
    upper = r.result().upper_mm();
  }
  return PlcViewOf(s, lower, upper);
}

void PlcHandshake::Show(const std::string& job_id) {
  std::lock_guard lock(mu_);
  shown_ = job_id;
  shown_version_ = 0;
  shown_final_ = false;
}

mb::CommandResult PlcHandshake::Validate(std::uint32_t program_number) {
  try {
    const JobManager::Submitted sub = jobs_.SubmitPlcProgram(program_number, kPlcWho);
    spdlog::info("PLC: validate program {}: job {} (number {})", program_number, sub.job_id,
                 sub.plc_number);
    Show(sub.job_id);
    mb::CommandResult r;
    r.job = ViewOf(sub.job_id);
    return r;
  } catch (const Error& e) {
    spdlog::warn("PLC: validate program {} refused: {}", program_number, e.what());
    return Failed(e);
  }
}

mb::CommandResult PlcHandshake::Release(std::uint32_t job_number) {
  try {
    const std::string id = jobs_.JobIdOfPlcNumber(job_number);
    hooks_.release(id, kPlcWho, peer_);
    Show(id);
    mb::CommandResult r;
    r.job = ViewOf(id);
    return r;
  } catch (const Error& e) {
    spdlog::warn("PLC: release of job number {} refused: {}", job_number, e.what());
    return Failed(e);
  }
}

void PlcHandshake::ReleaseRefused(std::uint32_t job_number, const std::string& why) {
  if (!hooks_.audit_refusal) return;
  std::string id;
  try {
    id = jobs_.JobIdOfPlcNumber(job_number);
  } catch (const Error&) {
    // Audited without a job: the number names none.
  }
  hooks_.audit_refusal(id, kPlcWho, peer_, why);
}

mb::CommandResult PlcHandshake::Cancel(std::uint32_t job_number) {
  try {
    const std::string id = jobs_.JobIdOfPlcNumber(job_number);
    jobs_.Cancel(id);
    spdlog::info("PLC: cancel job {} (number {})", id, job_number);
    Show(id);
    mb::CommandResult r;
    r.job = ViewOf(id);
    return r;
  } catch (const Error& e) {
    return Failed(e);
  }
}

mb::CommandResult PlcHandshake::ResetFault() {
  mb::CommandResult r;
  const std::string left = hooks_.reset_fault ? hooks_.reset_fault() : std::string();
  std::string shown;
  {
    std::lock_guard lock(mu_);
    shown = shown_;
  }
  if (!left.empty()) {
    r.error = mb::CommandError::kRefused;
    r.detail = "a fault remains: " + left;
    return r;
  }
  // On success the registers show the job as before; publish it again (kNone publishes r.job).
  if (!shown.empty()) {
    try {
      r.job = ViewOf(shown);
    } catch (const Error&) {
      // The job was pruned meanwhile: show none.
    }
  }
  spdlog::info("PLC: reset fault");
  return r;
}

void PlcHandshake::PublishLoop() {
  using namespace std::chrono_literals;
  uint64_t pose_seq = 0, force_seq = 0;
  std::uint32_t force_counter = 0;
  auto last_flags = std::chrono::steady_clock::now() - 1s;
  while (!stop_) {
    std::this_thread::sleep_for(4ms);  // the cell link's 250 Hz
    if (hooks_.poses) {
      if (auto p = hooks_.poses->LatestPose(); p && p->sequence != pose_seq) {
        pose_seq = p->sequence;
        server_.PublishPose(*p);
      }
    }
    if (hooks_.forces) {
      if (auto f = hooks_.forces->LatestForce(); f && f->sequence != force_seq) {
        force_seq = f->sequence;
        server_.PublishForce(*f, Eigen::Vector3d::Zero(), ++force_counter);
      }
    }
    const auto now = std::chrono::steady_clock::now();
    if (now - last_flags >= 50ms) {
      last_flags = now;
      if (hooks_.cell_flags) server_.PublishCellFlags(hooks_.cell_flags());
      // The shown job while it changes; once finished it changes no more (a release is
      // published by the Release command itself).
      std::string id;
      uint64_t seen = 0;
      {
        std::lock_guard lock(mu_);
        if (shown_.empty() || shown_final_) continue;
        id = shown_;
        seen = shown_version_;
      }
      const uint64_t version = jobs_.Version(id);  // grows with each change; 0 once finished
      if (version != 0 && version == seen) continue;
      try {
        const mb::JobSnapshot view = ViewOf(id);
        const bool final = view.state == mb::JobState::kSucceeded ||
                           view.state == mb::JobState::kFailed ||
                           view.state == mb::JobState::kCancelled;
        std::lock_guard lock(mu_);
        if (shown_ != id) continue;  // a command showed another job meanwhile
        shown_version_ = version;
        shown_final_ = final;
        server_.PublishJob(view);
      } catch (const Error& e) {
        spdlog::warn("PLC: cannot publish job {}: {}", id, e.what());
        std::lock_guard lock(mu_);
        if (shown_ == id) shown_final_ = true;
      }
    }
  }
}

}  // namespace surfgrind::daemon
