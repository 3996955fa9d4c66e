// Orientations and robot paths: quaternions (w, x, y, z, as ABB RAPID writes them), KUKA ABC and
// Fanuc WPR Euler angles, slerp, and the densification of a path into contact points.
#pragma once

#include <Eigen/Core>
#include <Eigen/Geometry>
#include <string_view>
#include <vector>

namespace surfgrind::sim {

// A unit quaternion with the canonical sign (w > 0, or the first nonzero of x, y, z positive
// when w == 0), so q and -q (the same rotation) compare equal. Throws surfgrind::Error
// (INVALID_ARGUMENT, where = `where`) if a component is not finite or the norm is farther from
// 1 than 1e-3 ("has norm 0.2, expected 1 +- 0.001"); a norm within that is renormalised.
Eigen::Quaterniond CanonicalQuaternion(double w, double x, double y, double z,
                                       std::string_view where);

// KUKA A, B, C in degrees: R = Rz(A) Ry(B) Rx(C) (A about z, then B about the new y, then C about
// the newest x). Fanuc W, P, R in degrees: R = Rz(R) Ry(P) Rx(W) (W about the fixed x, then P
// about the fixed y, then R about the fixed z). Both return canonical unit quaternions; angles
// must be finite (else INVALID_ARGUMENT naming `where`).
Eigen::Quaterniond FromKukaAbcDeg(double a, double b, double c, std::string_view where);
Eigen::Quaterniond FromFanucWprDeg(double w, double p, double r, std::string_view where);
// The inverses, angles in degrees, B (resp. P) in [-90, 90].
Eigen::Vector3d ToKukaAbcDeg(const Eigen::Quaterniond& q);
Eigen::Vector3d ToFanucWprDeg(const Eigen::Quaterniond& q);

// Spherical linear interpolation (paper Eq. 6) along the shorter arc (q1 and -q1 are one
// rotation), numerically stable for nearly equal quaternions (no division by a tiny sin theta).
Eigen::Quaterniond Slerp(const Eigen::Quaterniond& q1, const Eigen::Quaterniond& q2, double mu);

// The angle between two orientations in degrees, in [0, 180].
double AngleDeg(const Eigen::Quaterniond& a, const Eigen::Quaterniond& b);

// A programmed point after conversion: position in mm in the workpiece frame W, orientation of
// the contact frame C in W, and the feed toward the next point.
struct PathPoint {
  Eigen::Vector3d p_WC = Eigen::Vector3d::Zero();  // mm
  Eigen::Quaterniond q_WC = Eigen::Quaterniond::Identity();
  double feed_mm_s = 10;  // V_w, > 0
  double force_n = 0;     // force control target (when force_control)
  bool force_control = true;
  double infeed_mm = 0;  // position control: extra depth past touching
};

struct DensifyOptions {
  double max_step_mm = 0.25;  // at most this far between consecutive contact points
  double max_step_deg = 0.5;  // at most this much rotation between them
};

// A contact point after densification: the pose, how long the wheel dwells there, and which
// programmed segment it came from.
struct ContactPoint {
  Eigen::Vector3d p_WC = Eigen::Vector3d::Zero();
  Eigen::Quaterniond q_WC = Eigen::Quaterniond::Identity();
  double dwell_s = 0;  // the path halfway to each neighbour, divided by the feed
  double force_n = 0;
  bool force_control = true;
  double infeed_mm = 0;
  double feed_mm_s = 10;
  int source_index = 0;  // the programmed point this one starts from
};

// Inserts points so that consecutive ones are at most max_step_mm and max_step_deg apart:
// positions lerped, orientations slerped (Eq. 6); force, infeed and feed of a segment are those
// of its start point, except that force and infeed are lerped too. Each point stands for the
// path halfway to its neighbours: dwell_k = |p_k - p_k-1| / (2 V_k-1) + |p_k+1 - p_k| / (2 V_k),
// with V the feed of the segment. A path of one point has dwell 0 (a touch); so does a pure
// rotation (the wheel does not move along the surface). Throws INVALID_ARGUMENT for an empty
// path, non-positive steps, a non-finite position, a quaternion norm off by more than 1e-3 or a
// segment feed that is not > 0, and RESOURCE_EXHAUSTED past 10 million points. Step counts
// round down anything within 1e-12 (relative) above a whole number.
std::vector<ContactPoint> Densify(const std::vector<PathPoint>& path, const DensifyOptions& o);

}  // namespace surfgrind::sim
