// The belt-grinding process on a surfel model: for each contact point, localise the surfels under
// the wheel, grid their penetration onto the contact mesh, solve the elastic wheel, turn pressure
// into removal by Hammann's local model, and lower the surfels (docs/PROCESS.md).
#pragma once

#include <Eigen/Core>
#include <array>
#include <functional>
#include <memory>
#include <span>
#include <string>
#include <vector>

#include "surfgrind/sim/assess/assessment.h"
#include "surfgrind/sim/contact/contact_solver.h"
#include "surfgrind/sim/path/pose.h"
#include "surfgrind/sim/process/surfel_index.h"
#include "surfgrind/sim/surfel/surfel_state.h"
#include "surfgrind/sim/vector_isa.h"

namespace surfgrind::sim {

enum class Gridding { kShepard, kKriging };

struct ProcessSpec {
  double removal_coefficient_mm2_per_n = 2.5e-5;  // C_A
  double grit_factor = 1.0;                       // K_A
  double belt_speed_mm_s = 20000.0;               // V_b (users give m/s; converted at the edge)
  double pressure_exponent = 1.0;                 // alpha in f(p) = p^alpha, p in MPa
  double wear_volume_mm3 = INFINITY;              // k_t = exp(-V/wear_volume - t/wear_time)
  double wear_time_s = INFINITY;
  Gridding gridding = Gridding::kShepard;
  double kriging_nugget_mm2 = 0.0;
  double kriging_slope_mm = 1e-4;
  int grid_nx = 64, grid_ny = 64;
  double half_length_mm = 0;  // 0: sqrt(2 R * 0.5 mm)
  // Surfels down to this far below the contact plane are found (more when the infeed or the
  // last approach needs it).
  double contact_depth_mm = 2.0;
};

// What one contact point did.
struct ContactPointResult {
  double force_n = 0;
  double approach_mm = 0;
  double max_pressure_mpa = 0;
  double removed_mm3 = 0;  // volume removed here (surfel area times their lowering)
  int surfels = 0;         // surfels under the wheel
  int contact_cells = 0;
  int iterations = 0;
  bool converged = true;
  bool no_contact = false;  // the wheel touched nothing
  // Workpiece inside the wheel's body where the contact model cannot hold it: deeper than the
  // rubber (the hub), or anywhere in the wheel beyond the searched region (a pose that puts the
  // wheel into or through the part).
  int collision_surfels = 0;
  // Workpiece in the wheel's rubber beyond the contact grid's length: a contact longer than the
  // grid (a tilted or deeply pressed wheel). Not modelled there; raise the contact half length.
  int off_grid_surfels = 0;
  double off_grid_reach_mm = 0;  // how far along the belt (|x| in C) that material reaches
};

// A numeric or process problem, counted, with the contact point where it happened.
struct SimulationWarning {
  int contact_point = 0;
  std::string what;
};

// The contact grid of one traced point: penetration, pressure and removal per cell.
struct ContactTrace {
  ContactGrid grid;
  std::vector<float> penetration_mm, pressure_mpa, removal_mm;
  std::vector<uint8_t> mask;
};

struct StepOptions {
  bool trace = false;  // fill the trace of this point
};

// Grids scattered points (x, y, z in the contact frame; z the height above the contact plane)
// onto the contact grid: Shepard's inverse-distance weighting (power 2) over the points within
// radius_mm of each cell centre, or ordinary kriging with a linear variogram over the 12 nearest
// of them. A cell with no point within the radius is masked (mask 0, height 0): never
// extrapolated. IDW is a convex combination, so it never creates a peak the data lack.
struct GriddingParams {
  Gridding method = Gridding::kShepard;
  double radius_mm = 1.0;
  double kriging_nugget_mm2 = 0.0;
  double kriging_slope_mm = 1e-4;
};
struct GriddingScratch {
  std::vector<uint32_t> cell_start, cell_ids, cursor;
  // Shepard: weight and weighted-height sums in padded rows ((nx + 4) x (ny + 1)), cell centres.
  std::vector<float> wsum, zsum, centre_x, centre_y;
  // The narrow scatter's staging slots: zeros except where it writes its points' values.
  std::vector<float> slots;
};
void GridPoints(std::span<const Eigen::Vector3f> points_C, const ContactGrid& grid,
                const GriddingParams& params, GriddingScratch& scratch, std::span<float> height_mm,
                std::span<uint8_t> mask);
// The same on structure-of-arrays points (point k is x_mm[k], y_mm[k], z_mm[k]; equal sizes),
// the contact step's layout.
void GridPoints(std::span<const float> x_mm, std::span<const float> y_mm,
                std::span<const float> z_mm, const ContactGrid& grid, const GriddingParams& params,
                GriddingScratch& scratch, std::span<float> height_mm, std::span<uint8_t> mask);

// The simulation of a program on one surfel state. Everything a step needs is allocated here.
class ProcessSimulation {
 public:
  ProcessSimulation(const WorkpieceModel& model, SurfelState& state, const WheelSpec& wheel,
                    const ProcessSpec& process);
  ~ProcessSimulation();

  // Simulates one contact point. Allocates nothing once the buffers have grown to the largest
  // contact seen (the first steps may grow them).
  ContactPointResult Step(const ContactPoint& cp, int index, const StepOptions& options = {});

  // Brings every displaced normal up to date (Eq. 4), each surfel that steps lowered (and its
  // dependents) once. Steps leave n_WD alone (they use the design normals): call this before
  // reading n_WD (outputs, snapshots). RunProgram calls it at the end.
  void FlushNormals();

  const ContactTrace& last_trace() const { return trace_; }
  const WorkpieceModel& model() const { return model_; }
  const SurfelState& state() const { return state_; }
  double removed_volume_mm3() const { return removed_mm3_; }
  double grinding_time_s() const { return time_s_; }
  double belt_factor() const;  // k_t now
  const SurfelIndex& index() const { return index_; }
  double spacing_mm() const { return spacing_mm_; }  // the typical surfel spacing (estimated)
  const ContactGrid& grid() const { return grid_; }
  // For each surfel, the first and last contact point that lowered it (-1: never).
  const std::vector<int32_t>& first_touch() const { return first_touch_; }
  const std::vector<int32_t>& last_touch() const { return last_touch_; }

 private:
  void GrowLocal(size_t count);  // room for this many candidates in the local_* buffers
  // The wheel's body at this pose (approach known) against all the workpiece outside the
  // localisation's box (the surfels in it were judged by the step): counts into out.
  struct SearchBox {
    float hx, hy, hz, hz_up;  // |x| <= hx, |y| <= hy, -hz <= z <= hz_up, in C
  };
  void CheckWheelBody(const Eigen::Matrix3f& R_CW, const Eigen::Vector3f& p_WC,
                      const SearchBox& box, double approach_mm, ContactPointResult& out) const;
  void FindFreeEdges();  // fills edge_id_, edge_inward_, edge_chunks_ and edge_reach_mm_
  // The free-edge points in the search box (lo_W, hi_W its bounds in W): their place and inward
  // direction in the contact plane, into edge_x_ .. edge_uy_.
  void CollectFreeEdges(const Eigen::Matrix3f& R_CW, const Eigen::Vector3f& p_WC,
                        const Eigen::Vector3f& lo_W, const Eigen::Vector3f& hi_W,
                        const SearchBox& box);
  // Masks the cells beyond the part's free edges (nearest free-edge point under the wheel:
  // outside its inward side), which the gridding radius reaches from the points at the edge.
  void MaskBeyondFreeEdges();
  // The removal the surfels read: removal_, or removal_read_ with ghost values where masked
  // cells border removing ones, so that a surfel at the edge of the data reads its neighbours'
  // removal rather than a share of zero.
  const float* RemovalForReading();

  const WorkpieceModel& model_;
  SurfelState& state_;
  WheelSpec wheel_;
  ProcessSpec process_;
  ContactGrid grid_;
  double spacing_mm_;  // the typical surfel spacing, estimated once (before index_ needs it)
  ContactSolver solver_;
  SurfelIndex index_;
  double gridding_radius_mm_ = 1.0;
  double removed_mm3_ = 0, time_s_ = 0;
  double last_approach_mm_ = 0;
  // Scratch, sized once.
  std::vector<uint32_t> normal_scratch_;
  // The surfels under the wheel: their positions in the index's cell order (there, their ids).
  std::vector<uint32_t> local_pos_;
  // Their displaced points in C and n_W . z_C, structure-of-arrays (the step streams them).
  std::vector<float> local_x_, local_y_, local_z_, local_cos_;
  // The removal's lists (positions in local_*): the surfels it lowers and by how much (mm,
  // along the design normal), and those that may collide.
  std::vector<uint32_t> removal_candidates_, collide_candidates_;
  std::vector<uint32_t> lowered_at_;  // the lowered surfels' positions in the cell order
  std::vector<float> lowered_mm_;
  GriddingScratch gridding_;
  std::vector<float> height_, pressure_, removal_;
  std::vector<uint8_t> mask_;
  // The part's free edges (docs/PROCESS.md, "Gridding"): the surfels on them (boundary surfels,
  // and the grid surfels along an untrimmed face's domain edges) where no other face's edge runs
  // within 0.75 spacings (a seam is no edge), each with its inward tangent, in chunks along the
  // edges; empty if the part has none. Those under the wheel (in C), the nearest one's squared
  // distance and inward side per cell, the cells those reached, and the removal with ghost
  // values in masked cells beside removing ones (for the surfels' bilinear read only).
  static constexpr size_t kEdgeChunk = 32;  // edge points a chunk holds at most
  struct EdgeChunk {
    Eigen::Vector3f lo, hi;       // the base points' box, W
    float reach_mm = 0;           // the largest |displacement| at the build
    uint32_t begin = 0, end = 0;  // its edge points [begin, end)
  };
  std::vector<uint32_t> edge_id_;
  std::vector<Eigen::Vector3f> edge_inward_;
  std::vector<EdgeChunk> edge_chunks_;
  // The chunks' boxes grown by their reach, per axis (structure-of-arrays: the step tests them
  // all in lanes), and which meet the step's search box.
  std::array<std::vector<float>, 3> edge_lo_, edge_hi_;
  std::vector<uint8_t> edge_meets_;
  std::vector<float> edge_x_, edge_y_, edge_ux_, edge_uy_;
  std::vector<float> edge_d2_;
  std::vector<uint8_t> edge_inside_;
  std::vector<uint32_t> edge_cells_;
  std::vector<float> removal_read_;
  std::vector<float> removal_padded_;  // removal_read_ with its edge cells repeated (Step)
  double edge_reach_mm_ = 0;  // how far from a free-edge surfel cells are tested: radius + h
  std::vector<int32_t> first_touch_, last_touch_;
  NormalStamps normal_stamp_;
  std::vector<uint32_t> dirty_;  // surfels whose normals are out of date: [0, dirty_count_)
  size_t dirty_count_ = 0;
  std::vector<uint8_t> dirty_flag_;
  ContactTrace trace_;
};

// Online assessment while a program runs: statistics of the whole part after every k points.
struct ProgramProgress {
  size_t done = 0, total = 0;  // contact points simulated so far, of all
  double removed_volume_mm3 = 0;
  Assessment assessment;  // of all surfels, against the run's band
};

struct RunOptions {
  ToleranceBand band;
  size_t progress_every = 100;  // call on_progress every this many points, and after the last
  // Called with the progress; return false to stop at this contact-point boundary (cancel).
  std::function<bool(const ProgramProgress&)> on_progress;
  // Called after each point with its index and result (traces, snapshots, counters).
  std::function<void(size_t, const ContactPointResult&)> on_point;
  std::vector<uint8_t> trace;  // per point: 1 to fill the trace before on_point sees it
};

// Runs the contact points in order (the program entry point that the CLI, the daemon's workers
// and the live mode share). Returns the results of the points that ran; fewer than the program
// if on_progress stopped it. Displaced normals are up to date on return.
std::vector<ContactPointResult> RunProgram(ProcessSimulation& simulation,
                                           std::span<const ContactPoint> points,
                                           const RunOptions& options);

// A connected undercut or gouge area (over the surfel neighbours).
struct ProblemRegion {
  ErrorClass kind = ErrorClass::kUndercut;
  double area_mm2 = 0;
  Eigen::Vector3d centroid_mm = Eigen::Vector3d::Zero();
  double worst_mm = 0;  // the largest excess over the band (undercut) or deficit (gouge)
  int surfels = 0;
  int first_contact = -1, last_contact = -1;  // contact points that touched it (-1: none)
};

// Connected problem regions of the toleranced surfels (patch_toleranced[patch] != 0), over the
// surfel neighbours and across the seams where patches meet (their boundary surfels within 0.75
// grid spacings of each other).
std::vector<ProblemRegion> FindProblemRegions(const WorkpieceModel& model, const SurfelState& state,
                                              const ToleranceBand& band,
                                              const std::vector<uint8_t>& patch_toleranced,
                                              const std::vector<int32_t>& first_touch,
                                              const std::vector<int32_t>& last_touch);

}  // namespace surfgrind::sim
