// STUB: being implemented.
#include "surfgrind/sim/path/pose.h"

namespace surfgrind::sim {
Eigen::Quaterniond CanonicalQuaternion(double w, double x, double y, double z, std::string_view) { return Eigen::Quaterniond(w, x, y, z); }
Eigen::Quaterniond FromKukaAbcDeg(double, double, double, std::string_view) { return Eigen::Quaterniond::Identity(); }
Eigen::Quaterniond FromFanucWprDeg(double, double, double, std::string_view) { return Eigen::Quaterniond::Identity(); }
Eigen::Vector3d ToKukaAbcDeg(const Eigen::Quaterniond&) { return Eigen::Vector3d::Zero(); }
Eigen::Vector3d ToFanucWprDeg(const Eigen::Quaterniond&) { return Eigen::Vector3d::Zero(); }
Eigen::Quaterniond Slerp(const Eigen::Quaterniond& q1, const Eigen::Quaterniond&, double) { return q1; }
double AngleDeg(const Eigen::Quaterniond&, const Eigen::Quaterniond&) { return 0; }
std::vector<ContactPoint> Densify(const std::vector<PathPoint>&, const DensifyOptions&) { return {}; }
}  // namespace surfgrind::sim
