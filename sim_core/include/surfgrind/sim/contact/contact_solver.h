// The elastic contact wheel against the workpiece on one contact point: the Signorini problem on
// a regular grid in the contact frame C (docs/NOTATION.md): x along the belt, y along the wheel
// axis, z the tangent-plane normal from the workpiece toward the wheel centre. Pressures in MPa,
// lengths in mm, forces in N.
#pragma once

#include <cstdint>
#include <memory>
#include <span>

namespace surfgrind::sim {

enum class ContactModel {
  kElasticLayer,  // a rubber layer of the given thickness bonded to a rigid hub (default)
  kHalfSpace,     // an elastic half-space (Boussinesq), the thick-layer limit
  kWinkler,       // independent springs (the oedometric layer stiffness), the fast model
};

struct WheelSpec {
  double radius_mm = 50;           // R, to the belt surface
  double width_mm = 25;            // w, the face width along y
  double edge_radius_mm = 3;       // r_e, the rounded edges of the face (0: sharp)
  double youngs_modulus_mpa = 10;  // E of the rubber
  double poisson_ratio = 0.45;     // nu of the rubber, in [0, 0.5)
  double rubber_thickness_mm = 20;
  ContactModel model = ContactModel::kElasticLayer;
};

// The undeformed wheel's height above the contact plane at (x, y) in C, mm: 0 at the origin,
// R - sqrt(R^2 - x^2) from the cylinder, plus the drop of the rounded edge where
// |y| > w/2 - r_e. +infinity where the wheel has no face (|y| >= w/2, |x| >= R).
double WheelGap(const WheelSpec& wheel, double x_mm, double y_mm);

// The contact grid: nx * ny cells of dx * dy, cell (i, j) centred at
// (x0 + (i + 0.5) dx, y0 + (j + 0.5) dy); arrays are indexed i + nx * j.
struct ContactGrid {
  int nx = 64, ny = 64;
  double dx_mm = 0.5, dy_mm = 0.5;
  double x0_mm = -16, y0_mm = -16;
  double cell_area_mm2() const { return dx_mm * dy_mm; }
};

struct ContactSolverOptions {
  double tolerance = 1e-8;  // on the relative pressure change per iteration
  int max_iterations = 500;
  double force_rel_tol = 1e-6;  // force control: |F - F_target| <= this * F_target
};

struct ContactResult {
  double force_n = 0;      // the total contact force
  double approach_mm = 0;  // delta: how far the wheel is pressed down past touching z = 0
  double max_pressure_mpa = 0;
  int contact_cells = 0;
  int iterations = 0;  // of the elastic solver, summed over a force-control search
  bool converged = false;
};

// Solves the frictionless normal contact between the wheel and the workpiece surface
// height_mm[i + nx j] (the workpiece's height above the contact plane, mm; cells with
// mask = 0 hold no workpiece and carry no pressure). With approach delta, the undeformed
// interference is height + delta - WheelGap; pressures p >= 0 make the gap after elastic
// deflection >= 0, with p * gap = 0.
//
// Kernels, FFT plans and all buffers are made once, in the constructor; Solve* allocate
// nothing. Not thread-safe: one solver per thread.
class ContactSolver {
 public:
  ContactSolver(const WheelSpec& wheel, const ContactGrid& grid,
                const ContactSolverOptions& options = {});
  ~ContactSolver();
  ContactSolver(const ContactSolver&) = delete;
  ContactSolver& operator=(const ContactSolver&) = delete;

  const ContactGrid& grid() const;
  const WheelSpec& wheel() const;

  // Position control: the approach is given; reports the force.
  ContactResult SolvePosition(std::span<const float> height_mm, std::span<const uint8_t> mask,
                              double approach_mm, std::span<float> pressure_mpa);

  // Force control: finds the approach that gives force_n (a bracketed root find, the force to
  // options.force_rel_tol relative). A force of 0 gives zero pressure.
  ContactResult SolveForce(std::span<const float> height_mm, std::span<const uint8_t> mask,
                           double force_n, std::span<float> pressure_mpa);

  // Warm start: when true, each solve starts from the previous solution's pressure.
  void set_warm_start(bool on);

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace surfgrind::sim
