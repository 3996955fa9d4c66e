// Live mode against independent truth: rigid-body composition done by hand for both mounts, and
// the removal law (removed volume proportional to force times dwell, Preston/Hammann with
// alpha = 1) when the measured forces differ from the plan.
#include "live/live_simulation.h"

#include <gtest/gtest.h>

#include <filesystem>

#include "surfgrind/service/job.h"
#include "surfgrind/sim/error.h"

namespace surfgrind::live {
namespace {

Eigen::Isometry3d Translation(double x, double y, double z) {
  Eigen::Isometry3d X = Eigen::Isometry3d::Identity();
  X.translation() = Eigen::Vector3d(x, y, z);
  return X;
}

TEST(ContactFrame, PartOnRobotMovesTheContactTheOtherWay) {
  // The wheel's contact sits 100 mm along x of the robot base; the part is the tool frame. When
  // the robot moves the part +10 mm in x, the contact lies at x = 90 mm on the part.
  CellCalibration cal;
  cal.mount = Mount::kPartOnRobot;
  cal.X_BC = Translation(100, 0, 0);
  const Eigen::Isometry3d X_WC = ContactFrameOf(cal, Translation(10, 0, 0));
  EXPECT_TRUE(X_WC.translation().isApprox(Eigen::Vector3d(90, 0, 0), 1e-12));
  // Turned a quarter about z, base x maps to part -y: the contact at (0, -90, 0)... of the part
  // rotated by +90 deg: a point at base (100,0,0) is at part (R^T (100 - 10, 0, 0)).
  Eigen::Isometry3d X_BT = Translation(10, 0, 0);
  X_BT.rotate(Eigen::AngleAxisd(M_PI / 2, Eigen::Vector3d::UnitZ()));
  EXPECT_TRUE(ContactFrameOf(cal, X_BT).translation().isApprox(Eigen::Vector3d(0, -90, 0), 1e-12));
}

TEST(ContactFrame, WheelOnRobotCarriesTheContact) {
  // The part's frame is 50 mm below the base; the contact is 5 mm below the tool. With the tool
  // at (20, 0, 0) the contact is at base (20, 0, -5), which is (20, 0, 45) on the part.
  CellCalibration cal;
  cal.mount = Mount::kWheelOnRobot;
  cal.X_BW = Translation(0, 0, -50);
  cal.X_TC = Translation(0, 0, -5);
  const Eigen::Isometry3d X_WC = ContactFrameOf(cal, Translation(20, 0, 0));
  EXPECT_TRUE(X_WC.translation().isApprox(Eigen::Vector3d(20, 0, 45), 1e-12));
}

TEST(ContactFrame, ToolPoseIsTheInverseForBothMounts) {
  std::srand(7);
  for (Mount m : {Mount::kPartOnRobot, Mount::kWheelOnRobot}) {
    CellCalibration cal;
    cal.mount = m;
    auto random = [] {
      Eigen::Isometry3d X = Eigen::Isometry3d::Identity();
      X.rotate(Eigen::Quaterniond(Eigen::Vector4d::Random()).normalized());
      X.translation() = 100 * Eigen::Vector3d::Random();
      return X;
    };
    cal.X_TW = random();
    cal.X_BC = random();
    cal.X_BW = random();
    cal.X_TC = random();
    for (int k = 0; k < 20; ++k) {
      const Eigen::Isometry3d X_WC = random();
      const Eigen::Isometry3d back = ContactFrameOf(cal, ToolPoseFor(cal, X_WC));
      EXPECT_TRUE(back.isApprox(X_WC, 1e-9));
    }
  }
}

// The plate of examples/plate_pass.json, coarse, WINKLER: the plan and the model.
struct Plan {
  v1::Job job;
  std::shared_ptr<const sim::WorkpieceModel> model;
  service::PreparedSimulation prepared;
};

Plan MakePlan() {
  Plan p;
  p.job =
      service::LoadJobFile(std::filesystem::path(SURFGRIND_SOURCE_DIR) / "examples/plate_pass.json")
          .job;
  p.job.mutable_workpiece()->mutable_sampling()->set_spacing_mm(1.0);
  p.job.mutable_cell()->mutable_wheel()->set_contact_model(v1::WINKLER);
  const service::WorkpieceInputs in = service::WorkpieceFromProto(p.job.workpiece(), {});
  p.model = service::BuildModel(in);
  p.prepared = service::PrepareSimulation(p.job, *p.model, in.patches.size(), {});
  return p;
}

Eigen::Isometry3d FrameOf(const sim::ContactPoint& cp) {
  Eigen::Isometry3d X = Eigen::Isometry3d::Identity();
  X.linear() = cp.q_WC.toRotationMatrix();
  X.translation() = cp.p_WC;
  return X;
}

TEST(LiveSimulation, MeasuredAsPlannedPredictsWhatTheValidationDid) {
  const Plan p = MakePlan();
  const double offline = service::Simulate(*p.model, p.prepared, {}).result.removed_volume_mm3();
  LiveSimulation live(*p.model, p.prepared);
  for (const sim::ContactPoint& cp : p.prepared.points) {
    const LiveUpdate u = live.Feed(FrameOf(cp), cp.force_n, cp.dwell_s);
    EXPECT_TRUE(u.alerts.empty()) << u.alerts[0].what;
    EXPECT_NEAR(u.pose_deviation_mm, 0, 1e-9);
    EXPECT_DOUBLE_EQ(u.planned_force_n, cp.force_n);
  }
  EXPECT_NEAR(live.total_removed_mm3(), offline, 1e-9 * offline);
  EXPECT_GT(offline, 0);
}

TEST(LiveSimulation, ForcesTenPercentHighGrindTenPercentDeeperAndAlertOnce) {
  const Plan p = MakePlan();
  LiveSimulation planned(*p.model, p.prepared), high(*p.model, p.prepared);
  for (const sim::ContactPoint& cp : p.prepared.points) {
    planned.Feed(FrameOf(cp), cp.force_n, cp.dwell_s);
    high.Feed(FrameOf(cp), 1.1 * cp.force_n, cp.dwell_s);
  }
  // Hammann with alpha = 1: the removal rate is proportional to the pressure, whose integral
  // over the contact is the force, so the volume scales with the force.
  EXPECT_NEAR(high.total_removed_mm3() / planned.total_removed_mm3(), 1.1, 0.01);
  ASSERT_EQ(high.alerts().size(), 1u);  // one crossing of the band, not one per sample
  EXPECT_EQ(high.alerts()[0].kind, LiveAlert::Kind::kForce);
  EXPECT_EQ(high.alerts()[0].update, 1u);
  EXPECT_NE(high.alerts()[0].what.find("10 %"), std::string::npos) << high.alerts()[0].what;
  EXPECT_TRUE(planned.alerts().empty());
  // The as-ground prediction is deeper where the wheel ran.
  float deepest_planned = 1, deepest_high = 1;
  for (size_t i = 0; i < p.model->size(); ++i) {
    deepest_planned = std::min(deepest_planned, planned.state().d_mm[i]);
    deepest_high = std::min(deepest_high, high.state().d_mm[i]);
  }
  EXPECT_LT(deepest_high, deepest_planned);
  EXPECT_NEAR((0.2 - deepest_high) / (0.2 - deepest_planned), 1.1, 0.02);
}

TEST(LiveSimulation, PoseOffTheProgramAlertsAndUndercutLeftAtTheEnd) {
  const Plan p = MakePlan();
  LiveSimulation live(*p.model, p.prepared);
  const auto& pts = p.prepared.points;
  for (size_t k = 0; k < pts.size(); ++k) {
    Eigen::Isometry3d X = FrameOf(pts[k]);
    if (k >= 100 && k < 120) X.translation().y() += 1.0;  // 1 mm sideways for 20 samples
    live.Feed(X, pts[k].force_n, pts[k].dwell_s);
  }
  std::vector<LiveAlert> pose;
  for (const LiveAlert& a : live.alerts()) {
    if (a.kind == LiveAlert::Kind::kPose) pose.push_back(a);
  }
  ASSERT_EQ(pose.size(), 1u);
  EXPECT_EQ(pose[0].update, 101u);
  // One pass over a plate with 0.2 mm allowance against +-0.02: most of it is left undercut.
  const LiveUpdate end = live.Finish();
  ASSERT_EQ(end.alerts.size(), 1u);
  EXPECT_EQ(end.alerts[0].kind, LiveAlert::Kind::kUndercutLeft);
}

// The largest |d| difference between two predictions, and the deepest removal of the first
// from the 0.2 mm stock, mm.
float MaxDifference(const sim::SurfelState& a, const sim::SurfelState& b) {
  float worst = 0;
  for (size_t i = 0; i < a.d_mm.size(); ++i) {
    if (std::isnan(a.d_mm[i]) || std::isnan(b.d_mm[i])) continue;
    worst = std::max(worst, std::abs(a.d_mm[i] - b.d_mm[i]));
  }
  return worst;
}
float Depth(const sim::SurfelState& s) {
  float lowest = 1;
  for (float d : s.d_mm) {
    if (!std::isnan(d)) lowest = std::min(lowest, d);
  }
  return 0.2f - lowest;
}

TEST(LiveSimulation, AGapsDwellIsSpreadAlongThePathItSkipped) {
  // Every tenth planned point arrives, with the time since the last one (the dwell of the nine
  // it skipped and its own) and the count of samples missed: the prediction is the one that saw
  // every point. Without the count the whole dwell lands at the points that arrived: a row of
  // deep spots.
  const Plan p = MakePlan();
  const auto& pts = p.prepared.points;
  LiveSimulation all(*p.model, p.prepared), gaps(*p.model, p.prepared),
      dumped(*p.model, p.prepared);
  double since = 0;
  for (size_t k = 0; k < pts.size(); ++k) {
    all.Feed(FrameOf(pts[k]), pts[k].force_n, pts[k].dwell_s);
    since += pts[k].dwell_s;
    if (k % 10 != 0 && k + 1 != pts.size()) continue;
    const uint64_t missed = k == 0 ? 0 : (k % 10 == 0 ? 9 : k % 10 - 1);
    const LiveUpdate u = gaps.Feed(FrameOf(pts[k]), pts[k].force_n, since, missed);
    dumped.Feed(FrameOf(pts[k]), pts[k].force_n, since);
    // 10 points 0.25 mm apart (the plan's densification) are 10 steps of the same spacing.
    if (k > 0) {
      EXPECT_EQ(u.steps, static_cast<int>(missed) + 1) << k;
    }
    since = 0;
  }
  EXPECT_EQ(gaps.updates(), pts.size() / 10 + 1);
  const float depth = Depth(all.state());
  ASSERT_GT(depth, 0.01f);
  EXPECT_NEAR(gaps.total_removed_mm3(), all.total_removed_mm3(), 0.01 * all.total_removed_mm3());
  EXPECT_LT(MaxDifference(gaps.state(), all.state()), 0.05f * depth);
  EXPECT_GT(MaxDifference(dumped.state(), all.state()), 0.15f * depth);
}

TEST(LiveSimulation, AContactThatStoodStillOverAGapDwellsThere) {
  // Missed samples at one place are a real dwell: one step, as without the count.
  const Plan p = MakePlan();
  const Eigen::Isometry3d X = FrameOf(p.prepared.points[60]);
  LiveSimulation with(*p.model, p.prepared), without(*p.model, p.prepared);
  with.Feed(X, 20, 0);
  without.Feed(X, 20, 0);
  const LiveUpdate u = with.Feed(X, 20, 0.5, 124);
  without.Feed(X, 20, 0.5);
  EXPECT_EQ(u.steps, 1);
  EXPECT_GT(u.removed_mm3, 0);
  EXPECT_EQ(MaxDifference(with.state(), without.state()), 0.0f);
}

TEST(LiveSimulation, AGapTakesTheFewerOfItsSamplesAndItsLengthInSteps) {
  const Plan p = MakePlan();
  const auto& pts = p.prepared.points;
  const double step_mm = p.prepared.cell.densify.max_step_mm;
  auto steps = [&](size_t from, size_t to, uint64_t missed) {
    LiveSimulation live(*p.model, p.prepared);
    live.Feed(FrameOf(pts[from]), 20, 0);
    return live.Feed(FrameOf(pts[to]), 20, 0.1, missed).steps;
  };
  const double length_mm = (pts[100].p_WC - pts[0].p_WC).norm();
  ASSERT_GT(length_mm / step_mm, 50);
  EXPECT_EQ(steps(0, 100, 5), 6);  // the samples
  EXPECT_EQ(steps(0, 100, 10000), static_cast<int>(std::ceil(length_mm / step_mm - 1e-9)));
  EXPECT_EQ(steps(0, 1, 0), 1);  // nothing missed: one step, however far
  // The whole program in one gap: at most kMaxGapSteps.
  const double whole_mm = (pts.back().p_WC - pts.front().p_WC).norm();
  EXPECT_EQ(steps(0, pts.size() - 1, 10000),
            std::min(LiveSimulation::kMaxGapSteps,
                     static_cast<int>(std::ceil(whole_mm / step_mm - 1e-9))));
}

TEST(LiveSimulation, BadSamplesAreRefusedWithTheField) {
  const Plan p = MakePlan();
  LiveSimulation live(*p.model, p.prepared);
  const Eigen::Isometry3d X = FrameOf(p.prepared.points[0]);
  EXPECT_THROW(live.Feed(X, NAN, 0.01), Error);
  EXPECT_THROW(live.Feed(X, -1, 0.01), Error);
  EXPECT_THROW(live.Feed(X, 20, -0.01), Error);
  Eigen::Isometry3d bad = X;
  bad.translation().x() = INFINITY;
  try {
    live.Feed(bad, 20, 0.01);
    FAIL() << "expected an error";
  } catch (const Error& e) {
    EXPECT_EQ(e.where(), "pose");
  }
  EXPECT_EQ(live.updates(), 0u);
}

}  // namespace
}  // namespace surfgrind::live
