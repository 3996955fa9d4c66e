#include "live/live_simulation.h"

#include <algorithm>
#include <cmath>

#include "surfgrind/sim/error.h"

namespace surfgrind::live {

Eigen::Isometry3d ContactFrameOf(const CellCalibration& cal, const Eigen::Isometry3d& X_BT) {
  if (cal.mount == Mount::kPartOnRobot) {
    // X_WC = X_WB X_BC, with X_BW = X_BT X_TW.
    return (X_BT * cal.X_TW).inverse() * cal.X_BC;
  }
  // X_WC = X_WB X_BT X_TC.
  return cal.X_BW.inverse() * X_BT * cal.X_TC;
}

Eigen::Isometry3d ToolPoseFor(const CellCalibration& cal, const Eigen::Isometry3d& X_WC) {
  if (cal.mount == Mount::kPartOnRobot) {
    // X_BT = X_BW X_WT = X_BC X_CW X_WT.
    return cal.X_BC * X_WC.inverse() * cal.X_TW.inverse();
  }
  // X_BT = X_BW X_WC X_CT.
  return cal.X_BW * X_WC * cal.X_TC.inverse();
}

const char* LiveAlertName(LiveAlert::Kind kind) {
  switch (kind) {
    case LiveAlert::Kind::kForce:
      return "force";
    case LiveAlert::Kind::kPose:
      return "pose";
    case LiveAlert::Kind::kGouge:
      return "gouge";
    case LiveAlert::Kind::kUndercutLeft:
      return "undercut";
    case LiveAlert::Kind::kLink:
      return "link";
  }
  return "?";
}

LiveSimulation::LiveSimulation(const sim::WorkpieceModel& model, service::PreparedSimulation plan,
                               LiveBands bands)
    : model_(model), plan_(std::move(plan)), bands_(bands) {
  if (plan_.points.empty()) ThrowInvalid("program", "the released program has no contact points");
  state_ = std::make_unique<sim::SurfelState>(sim::MakeSurfelState(model_));
  sim_ = std::make_unique<sim::ProcessSimulation>(model_, *state_, plan_.cell.wheel,
                                                  plan_.cell.process);
  area_tol_ = model_.area_mm2;
  d_tol_ = state_->d_mm;
  for (size_t i = 0; i < model_.size(); ++i) {
    if (!plan_.toleranced[model_.patch_id[i]]) area_tol_[i] = 0.0f;
  }
}

LiveSimulation::~LiveSimulation() = default;

double LiveSimulation::total_removed_mm3() const { return sim_->removed_volume_mm3(); }

sim::Assessment LiveSimulation::Assess() {
  sim_->FlushNormals();
  for (size_t i = 0; i < model_.size(); ++i) {
    d_tol_[i] = plan_.toleranced[model_.patch_id[i]] ? state_->d_mm[i] : 0.0f;
  }
  last_ = sim::Assess(d_tol_, area_tol_, plan_.band);
  return last_;
}

LiveUpdate LiveSimulation::Feed(const Eigen::Isometry3d& X_WC, double force_n, double dt_s,
                                uint64_t missed) {
  if (!X_WC.matrix().allFinite()) ThrowInvalid("pose", "is not finite");
  if (!std::isfinite(force_n) || force_n < 0) {
    ThrowInvalid("force", "must be finite and >= 0, got " + FormatNumber(force_n));
  }
  if (!std::isfinite(dt_s) || dt_s < 0) {
    ThrowInvalid("dt", "must be finite and >= 0, got " + FormatNumber(dt_s));
  }
  LiveUpdate u;
  u.update = ++updates_;
  u.X_WC = X_WC;
  u.measured_force_n = force_n;
  // The nearest planned point, searched forward from the last match (the program runs in
  // order), within a window that a dropped stretch of samples cannot outrun.
  const Eigen::Vector3d p = X_WC.translation();
  const size_t n = plan_.points.size();
  const size_t hi = std::min(n, cursor_ + 400);
  double best = INFINITY;
  size_t best_k = cursor_;
  for (size_t k = cursor_ > 20 ? cursor_ - 20 : 0; k < hi; ++k) {
    const double d2 = (plan_.points[k].p_WC - p).squaredNorm();
    if (d2 < best) {
      best = d2;
      best_k = k;
    }
  }
  cursor_ = best_k;
  const sim::ContactPoint& planned = plan_.points[best_k];
  u.planned_point = static_cast<int>(best_k);
  u.planned_force_n = planned.force_control ? planned.force_n : NAN;
  u.pose_deviation_mm = std::sqrt(best);
  const Eigen::Quaterniond q(X_WC.rotation());
  u.pose_deviation_deg = q.angularDistance(planned.q_WC) * 180.0 / M_PI;

  const Eigen::Quaterniond q_WC = q.normalized();
  int steps = 1;
  if (missed > 0 && have_last_ && dt_s > 0) {
    const sim::DensifyOptions& dens = plan_.cell.densify;
    const double by_mm = std::ceil((p - last_p_WC_).norm() / dens.max_step_mm - 1e-9);
    const double by_deg =
        std::ceil(last_q_WC_.angularDistance(q_WC) * 180.0 / M_PI / dens.max_step_deg - 1e-9);
    const double by_samples = static_cast<double>(std::min<uint64_t>(missed, kMaxGapSteps)) + 1;
    steps = static_cast<int>(
        std::clamp(std::min(std::max(by_mm, by_deg), by_samples), 1.0, double{kMaxGapSteps}));
  }
  sim::ContactPoint cp;
  cp.force_control = true;
  cp.dwell_s = dt_s / steps;
  cp.feed_mm_s = planned.feed_mm_s;
  for (int s = 1; s <= steps; ++s) {
    const double t = static_cast<double>(s) / steps;
    cp.p_WC = s == steps ? p : Eigen::Vector3d(last_p_WC_ + t * (p - last_p_WC_));
    cp.q_WC = s == steps ? q_WC : last_q_WC_.slerp(t, q_WC);
    cp.force_n = s == steps ? force_n : last_force_n_ + t * (force_n - last_force_n_);
    const sim::ContactPointResult r = sim_->Step(cp, static_cast<int>(best_k));
    u.removed_mm3 += r.removed_mm3;
    u.solver_iterations += r.iterations;
  }
  u.steps = steps;
  u.total_removed_mm3 = sim_->removed_volume_mm3();
  have_last_ = true;
  last_p_WC_ = p;
  last_q_WC_ = q_WC;
  last_force_n_ = force_n;

  auto raise = [&](LiveAlert::Kind kind, std::string what) {
    LiveAlert a{kind, u.update, std::move(what)};
    alerts_.push_back(a);
    u.alerts.push_back(std::move(a));
  };
  // Each band fires when it is crossed, not at every sample outside it.
  if (planned.force_control && planned.force_n > 0) {
    const double off = std::abs(force_n - planned.force_n) / planned.force_n;
    const bool out = off > bands_.force_fraction;
    if (out && !force_out_) {
      raise(LiveAlert::Kind::kForce,
            "measured force " + FormatNumber(std::round(force_n * 100) / 100) + " N is " +
                FormatNumber(std::round(off * 1000) / 10) + " % off the planned " +
                FormatNumber(planned.force_n) + " N at contact point " + std::to_string(best_k));
    }
    force_out_ = out;
  }
  const bool pose_out =
      u.pose_deviation_mm > bands_.pose_mm || u.pose_deviation_deg > bands_.pose_deg;
  if (pose_out && !pose_out_) {
    raise(LiveAlert::Kind::kPose,
          "the contact frame is " + FormatNumber(std::round(u.pose_deviation_mm * 1000) / 1000) +
              " mm, " + FormatNumber(std::round(u.pose_deviation_deg * 100) / 100) +
              " deg off the program at contact point " + std::to_string(best_k));
  }
  pose_out_ = pose_out;
  if (bands_.assess_every > 0 && updates_ % bands_.assess_every == 0) {
    u.assessed = true;
    u.assessment = Assess();
    const uint64_t gouged = u.assessment.count[static_cast<int>(sim::ErrorClass::kGouge)];
    if (gouged > 0 && !gouge_seen_) {
      raise(LiveAlert::Kind::kGouge,
            std::to_string(gouged) + " toleranced surfels are predicted gouged (down to " +
                FormatNumber(std::round(u.assessment.min_mm * 1e4) / 1e4) + " mm)");
      gouge_seen_ = true;
    }
  } else {
    u.assessment = last_;
  }
  return u;
}

LiveUpdate LiveSimulation::Finish() {
  LiveUpdate u;
  u.update = updates_;
  u.total_removed_mm3 = sim_->removed_volume_mm3();
  u.assessed = true;
  u.assessment = Assess();
  const uint64_t left = u.assessment.count[static_cast<int>(sim::ErrorClass::kUndercut)];
  if (left > 0) {
    LiveAlert a{LiveAlert::Kind::kUndercutLeft, u.update,
                std::to_string(left) + " toleranced surfels are predicted undercut at the end"};
    alerts_.push_back(a);
    u.alerts.push_back(a);
  }
  return u;
}

}  // namespace surfgrind::live
