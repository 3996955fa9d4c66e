// Live mode: the online simulation of a program as the cell runs it. Measured robot poses become
// contact frames through the cell's calibrated transforms, and each one, with the measured wheel
// force, steps the same contact simulation the offline validation ran. Each update compares the
// measurement with the released program (planned force, pose deviation), and alerts fire when a
// band is crossed. Knows nothing of buses: the service feeds it samples from any source.
#pragma once

#include <Eigen/Geometry>
#include <memory>
#include <string>
#include <vector>

#include "surfgrind/service/simulate.h"
#include "surfgrind/sim/process/simulation.h"

namespace surfgrind::live {

// Who holds what. Frames (docs/NOTATION.md): B the robot base, T the tool frame the controller
// reports, W the workpiece, C the contact frame on the wheel.
enum class Mount {
  kPartOnRobot,   // the robot holds the part against a fixed grinding machine: X_TW and X_BC fixed
  kWheelOnRobot,  // the robot holds the wheel against a fixed part: X_BW and X_TC fixed
};

struct CellCalibration {
  Mount mount = Mount::kPartOnRobot;
  Eigen::Isometry3d X_TW = Eigen::Isometry3d::Identity();  // part on robot: W in the tool frame
  Eigen::Isometry3d X_BC = Eigen::Isometry3d::Identity();  // part on robot: the wheel's C in B
  Eigen::Isometry3d X_BW = Eigen::Isometry3d::Identity();  // wheel on robot: W in B
  Eigen::Isometry3d X_TC = Eigen::Isometry3d::Identity();  // wheel on robot: C in the tool frame
};

// The contact frame in the workpiece frame, X_WC, for the measured tool pose X_BT.
Eigen::Isometry3d ContactFrameOf(const CellCalibration& cal, const Eigen::Isometry3d& X_BT);
// The tool pose that puts the contact frame at X_WC (the inverse: what a controller is told).
Eigen::Isometry3d ToolPoseFor(const CellCalibration& cal, const Eigen::Isometry3d& X_WC);

struct LiveBands {
  double force_fraction = 0.05;  // |measured - planned| / planned above this: a force alert
  double pose_mm = 0.5;          // the contact frame farther than this from the program: alert
  double pose_deg = 2.0;
  size_t assess_every = 25;  // updates between online assessments (a 250 Hz stream: 10 Hz)
};

struct LiveAlert {
  // kLink: the cell link or a source went to fault while the program ran (raised by the
  // daemon's live runner, which watches the sources; the simulation never sees the bus).
  enum class Kind { kForce, kPose, kGouge, kUndercutLeft, kLink };
  Kind kind;
  uint64_t update = 0;  // the update that raised it
  std::string what;
};
// "force", "pose", "gouge", "undercut", "link".
const char* LiveAlertName(LiveAlert::Kind kind);

struct LiveUpdate {
  uint64_t update = 0;
  Eigen::Isometry3d X_WC = Eigen::Isometry3d::Identity();
  double measured_force_n = 0;
  double planned_force_n = 0;  // of the nearest planned contact point
  int planned_point = -1;      // its index in the densified program
  double pose_deviation_mm = 0, pose_deviation_deg = 0;
  double removed_mm3 = 0;         // this update
  int steps = 1;                  // contact steps it took (more when a gap was interpolated)
  int solver_iterations = 0;      // the elastic solver's, summed over the steps (diagnostics)
  double total_removed_mm3 = 0;   // since the start
  bool assessed = false;          // `assessment` is from this update
  sim::Assessment assessment;     // over the toleranced patches, the latest
  std::vector<LiveAlert> alerts;  // raised by this update (each kind fires once per crossing)
};

class LiveSimulation {
 public:
  // `plan`: the released program, validated and densified against `model` (PrepareSimulation);
  // its cell is the cell's. The model outlives this.
  LiveSimulation(const sim::WorkpieceModel& model, service::PreparedSimulation plan,
                 LiveBands bands = {});
  ~LiveSimulation();

  // One measured sample: the contact frame, the measured normal force (N) and the time since
  // the previous sample (s), which is the dwell of this contact point.
  //
  // `missed`: how many samples should have come since the previous one and did not (lost on
  // the bus, or skipped by a busy reader). The wheel went on along the path meanwhile, so the
  // gap's dwell is spread over the stretch from the previous sample to this one instead of
  // landing at this point: the contact is interpolated (position linearly, orientation by
  // slerp, force linearly) in missed + 1 steps, or fewer where the stretch takes fewer steps
  // of the program's densification (cell densify max_step_mm / max_step_deg), and at most
  // kMaxGapSteps, each with dt_s / steps of dwell. A contact that stood still over the gap stays
  // one step: a real dwell. The planned-point match and the alerts are those of this sample.
  LiveUpdate Feed(const Eigen::Isometry3d& X_WC, double force_n, double dt_s, uint64_t missed = 0);
  static constexpr int kMaxGapSteps = 200;

  // At the end of the program: the final assessment; raises kUndercutLeft if toleranced
  // surfels stayed above the band (during the run, undercut is only material not ground yet).
  LiveUpdate Finish();

  const sim::SurfelState& state() const { return *state_; }  // the as-ground prediction
  double total_removed_mm3() const;
  const std::vector<LiveAlert>& alerts() const { return alerts_; }
  uint64_t updates() const { return updates_; }

 private:
  const sim::WorkpieceModel& model_;
  service::PreparedSimulation plan_;
  LiveBands bands_;
  std::unique_ptr<sim::SurfelState> state_;
  std::unique_ptr<sim::ProcessSimulation> sim_;
  sim::SurfelArray<float> area_tol_;  // the toleranced patches' areas, 0 elsewhere
  sim::SurfelArray<float> d_tol_;     // scratch: d on toleranced patches, 0 (ok) elsewhere
  sim::Assessment last_;
  size_t cursor_ = 0;  // the planned point matched last: the search goes on from here
  // The previous sample's contact and force (the start of an interpolated gap).
  bool have_last_ = false;
  Eigen::Vector3d last_p_WC_ = Eigen::Vector3d::Zero();
  Eigen::Quaterniond last_q_WC_ = Eigen::Quaterniond::Identity();
  double last_force_n_ = 0;
  uint64_t updates_ = 0;
  bool force_out_ = false, pose_out_ = false, gouge_seen_ = false;
  sim::Assessment Assess();
  std::vector<LiveAlert> alerts_;
};

}  // namespace surfgrind::live
