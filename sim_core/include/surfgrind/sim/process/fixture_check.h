// Interference of the wheel with fixtures (clamps, tables): each fixture mesh is sampled into
// points no farther apart than sample_mm, and a contact point collides when any of them lies
// inside the wheel's solid cylinder (radius R, face width w) at that contact.
#pragma once

#include <Eigen/Core>
#include <Eigen/Geometry>
#include <span>
#include <vector>

#include "surfgrind/sim/contact/contact_solver.h"
#include "surfgrind/sim/mesh/triangle_mesh.h"

namespace surfgrind::sim {

class FixtureCheck {
 public:
  FixtureCheck(std::span<const TriangleMesh> fixtures, double sample_mm);

  struct Hit {
    int points = 0;    // fixture sample points inside the wheel
    int fixture = -1;  // the first fixture hit (index into the constructor's span)
  };
  // The wheel of contact frame (q_WC, p_WC) pressed in by approach_mm: centre p + (R - delta) z.
  Hit Check(const Eigen::Quaterniond& q_WC, const Eigen::Vector3d& p_WC, const WheelSpec& wheel,
            double approach_mm) const;

  size_t sample_count() const { return x_.size(); }

 private:
  // Sample points sorted by x, so a check scans only the wheel's x range.
  std::vector<double> x_;
  std::vector<Eigen::Vector3d> p_;
  std::vector<int> fixture_;
};

}  // namespace surfgrind::sim
