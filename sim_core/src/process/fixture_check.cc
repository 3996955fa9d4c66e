#include "surfgrind/sim/process/fixture_check.h"

#include <algorithm>
#include <cmath>
#include <numeric>

namespace surfgrind::sim {

FixtureCheck::FixtureCheck(std::span<const TriangleMesh> fixtures, double sample_mm) {
  struct Sample {
    Eigen::Vector3d p;
    int fixture;
  };
  std::vector<Sample> samples;
  for (size_t f = 0; f < fixtures.size(); ++f) {
    const TriangleMesh& m = fixtures[f];
    for (const auto& t : m.triangles) {
      const Eigen::Vector3d a = m.vertices_mm[t[0]].cast<double>();
      const Eigen::Vector3d b = m.vertices_mm[t[1]].cast<double>();
      const Eigen::Vector3d c = m.vertices_mm[t[2]].cast<double>();
      const double longest = std::max({(b - a).norm(), (c - b).norm(), (a - c).norm()});
      const int n = std::clamp(static_cast<int>(std::ceil(longest / sample_mm)), 1, 2000);
      // A barycentric lattice of n steps per edge covers the triangle at most longest/n apart.
      for (int i = 0; i <= n; ++i) {
        for (int j = 0; i + j <= n; ++j) {
          const double u = static_cast<double>(i) / n, v = static_cast<double>(j) / n;
          samples.push_back({a + u * (b - a) + v * (c - a), static_cast<int>(f)});
        }
      }
    }
  }
  std::sort(samples.begin(), samples.end(),
            [](const Sample& l, const Sample& r) { return l.p.x() < r.p.x(); });
  for (const Sample& s : samples) {
    x_.push_back(s.p.x());
    p_.push_back(s.p);
    fixture_.push_back(s.fixture);
  }
}

FixtureCheck::Hit FixtureCheck::Check(const Eigen::Quaterniond& q_WC, const Eigen::Vector3d& p_WC,
                                      const WheelSpec& wheel, double approach_mm) const {
  Hit hit;
  if (x_.empty()) return hit;
  const Eigen::Matrix3d R_WC = q_WC.toRotationMatrix();
  const Eigen::Vector3d centre_W = p_WC + (wheel.radius_mm - approach_mm) * R_WC.col(2);
  const double reach = std::hypot(wheel.radius_mm, 0.5 * wheel.width_mm);  // bounding sphere
  const auto lo = std::lower_bound(x_.begin(), x_.end(), centre_W.x() - reach);
  const auto hi = std::upper_bound(x_.begin(), x_.end(), centre_W.x() + reach);
  for (auto it = lo; it != hi; ++it) {
    const size_t k = static_cast<size_t>(it - x_.begin());
    const Eigen::Vector3d d = R_WC.transpose() * (p_[k] - centre_W);  // from the centre, in C
    if (std::abs(d.y()) < 0.5 * wheel.width_mm &&
        d.x() * d.x() + d.z() * d.z() < wheel.radius_mm * wheel.radius_mm) {
      if (hit.points++ == 0) hit.fixture = fixture_[k];
    }
  }
  return hit;
}

}  // namespace surfgrind::sim
