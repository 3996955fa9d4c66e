// Quaternions, KUKA ABC / Fanuc WPR Euler angles, slerp and path densification.
//
// Conventions:
//  * Both Euler sets decompose R = Rz(alpha) Ry(beta) Rx(gamma); KUKA returns (A, B, C) =
//    (alpha, beta, gamma), Fanuc (W, P, R) = (gamma, beta, alpha). beta is in [-90, 90], alpha and
//    gamma in (-180, 180].
//  * Gimbal lock (cos beta below 1e-14, i.e. beta within about 6e-13 degrees of +-90; an exact
//    +-90 converts to cos beta below 1e-15): gamma (KUKA C, Fanuc W) is 0, beta is exactly +-90,
//    and alpha carries the whole rotation about z (alpha = A - C for B = 90, A + C for B = -90).
//    Snapping costs at most 1e-14 rad of rotation; outside the lock alpha is computed from the
//    gamma found, so the rotation is reproduced to rounding however close to the lock.
//  * Slerp works on the half angle theta between the 4-vectors, computed as
//    theta = 2 atan2(|q1 - q2|, |q1 + q2|) (accurate for every theta, unlike acos of the dot
//    product, which loses half the digits near 1), and weighs q1, q2 by sin((1 - mu) theta) /
//    sin theta and sin(mu theta) / sin theta. Both sines carry full relative precision even for a
//    tiny theta, so their ratio does too (about mu, never 0/0 except for theta == 0 exactly, which
//    returns q1). The result therefore needs no lerp fallback and no threshold.
#include "surfgrind/sim/path/pose.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <numbers>
#include <sstream>
#include <string>

#include "surfgrind/sim/error.h"

namespace surfgrind::sim {
namespace {

constexpr double kDegPerRad = 180.0 / std::numbers::pi;
constexpr double kRadPerDeg = std::numbers::pi / 180.0;
constexpr double kNormTolerance = 1e-3;
// Below this cos(beta) the first and last Euler angles are no longer separable.
constexpr double kGimbalLockCos = 1e-14;
// Densify refuses to produce more contact points than this (about 1 GB of ContactPoint).
constexpr std::int64_t kMaxContactPoints = 10'000'000;

std::string Num(double v) {
  std::ostringstream s;
  s.precision(9);
  s << v;
  return s.str();
}

// R = Rz(alpha) Ry(beta) Rx(gamma), angles in degrees, as a canonical quaternion.
Eigen::Quaterniond FromZyxDeg(double alpha, double beta, double gamma) {
  const Eigen::Quaterniond q = Eigen::AngleAxisd(alpha * kRadPerDeg, Eigen::Vector3d::UnitZ()) *
                               Eigen::AngleAxisd(beta * kRadPerDeg, Eigen::Vector3d::UnitY()) *
                               Eigen::AngleAxisd(gamma * kRadPerDeg, Eigen::Vector3d::UnitX());
  return CanonicalQuaternion(q.w(), q.x(), q.y(), q.z(), "");
}

// The inverse of FromZyxDeg: (alpha, beta, gamma) in degrees with beta in [-90, 90].
Eigen::Vector3d ToZyxDeg(const Eigen::Quaterniond& q) {
  const Eigen::Matrix3d r = q.normalized().toRotationMatrix();
  // R = [ca cb, ca sb sg - sa cg, ca sb cg + sa sg;
  //      sa cb, sa sb sg + ca cg, sa sb cg - ca sg;
  //      -sb,   cb sg,            cb cg].
  const double cos_beta = std::hypot(r(2, 1), r(2, 2));
  double beta = std::atan2(-r(2, 0), cos_beta);
  double gamma = 0;
  if (cos_beta < kGimbalLockCos) {
    beta = std::copysign(std::numbers::pi / 2, -r(2, 0));  // gamma stays 0 by convention
  } else {
    gamma = std::atan2(r(2, 1), r(2, 2));
  }
  // alpha from R Rx(-gamma) = Rz(alpha) Ry(beta), whose column 1 is (-sa, ca, 0): consistent with
  // the gamma just chosen, so the rotation is reproduced even where alpha and gamma are
  // ill-conditioned individually (near gimbal lock).
  const double sg = std::sin(gamma);
  const double cg = std::cos(gamma);
  const double alpha = std::atan2(r(0, 2) * sg - r(0, 1) * cg, r(1, 1) * cg - r(1, 2) * sg);
  return {alpha * kDegPerRad, beta * kDegPerRad, gamma * kDegPerRad};
}

// ceil(x), except that an x within 1e-12 (relative) above an integer rounds down: a segment of
// 45.000000000000007 degrees (rounding in AngleDeg) at 0.5 degrees takes 90 steps, not 91. The
// step bounds therefore hold to 1e-12 relative.
double Steps(double x) { return std::ceil(x * (1 - 1e-12)); }

void RequireFiniteAngles(double a, double b, double c, std::string_view names,
                         std::string_view where) {
  if (std::isfinite(a) && std::isfinite(b) && std::isfinite(c)) return;
  ThrowInvalid(std::string(where), "angles " + std::string(names) + " = (" + Num(a) + ", " +
                                       Num(b) + ", " + Num(c) + ") degrees: one is not finite");
}

}  // namespace

Eigen::Quaterniond CanonicalQuaternion(double w, double x, double y, double z,
                                       std::string_view where) {
  if (!std::isfinite(w) || !std::isfinite(x) || !std::isfinite(y) || !std::isfinite(z)) {
    ThrowInvalid(std::string(where), "quaternion (w, x, y, z) = (" + Num(w) + ", " + Num(x) + ", " +
                                         Num(y) + ", " + Num(z) +
                                         ") has a component that is not finite");
  }
  Eigen::Quaterniond q(w, x, y, z);
  const double norm = q.norm();
  if (!(std::abs(norm - 1) <= kNormTolerance)) {
    ThrowInvalid(std::string(where),
                 "has norm " + Num(norm) + ", expected 1 ± " + Num(kNormTolerance));
  }
  q.coeffs() /= norm;
  const bool flip =
      q.w() < 0 ||
      (q.w() == 0 && (q.x() < 0 || (q.x() == 0 && (q.y() < 0 || (q.y() == 0 && q.z() < 0)))));
  if (flip) q.coeffs() = -q.coeffs();
  if (q.w() == 0) q.w() = 0;  // no -0
  return q;
}

Eigen::Quaterniond FromKukaAbcDeg(double a, double b, double c, std::string_view where) {
  RequireFiniteAngles(a, b, c, "(A, B, C)", where);
  return FromZyxDeg(a, b, c);
}

Eigen::Quaterniond FromFanucWprDeg(double w, double p, double r, std::string_view where) {
  RequireFiniteAngles(w, p, r, "(W, P, R)", where);
  return FromZyxDeg(r, p, w);
}

Eigen::Vector3d ToKukaAbcDeg(const Eigen::Quaterniond& q) { return ToZyxDeg(q); }

Eigen::Vector3d ToFanucWprDeg(const Eigen::Quaterniond& q) {
  const Eigen::Vector3d zyx = ToZyxDeg(q);
  return {zyx.z(), zyx.y(), zyx.x()};
}

Eigen::Quaterniond Slerp(const Eigen::Quaterniond& q1, const Eigen::Quaterniond& q2, double mu) {
  // The shorter arc: q2 and -q2 are one rotation, take the one within 90 degrees of q1 in R^4.
  const Eigen::Vector4d a = q1.coeffs();
  const Eigen::Vector4d b = a.dot(q2.coeffs()) < 0 ? Eigen::Vector4d(-q2.coeffs()) : q2.coeffs();
  if (mu == 0) return q1;
  if (mu == 1) return Eigen::Quaterniond(b);  // exactly q2 (or -q2 on the shorter arc)
  // The half angle theta in [0, pi/2] (the rotation angle is 2 theta), from |a - b| = 2 sin(theta
  // / 2) and |a + b| = 2 cos(theta / 2).
  const double theta = 2 * std::atan2((a - b).norm(), (a + b).norm());
  if (theta == 0) return q1;
  const double sin_theta = std::sin(theta);
  const double wa = std::sin((1 - mu) * theta) / sin_theta;
  const double wb = std::sin(mu * theta) / sin_theta;
  return Eigen::Quaterniond(Eigen::Vector4d(wa * a + wb * b)).normalized();
}

double AngleDeg(const Eigen::Quaterniond& a, const Eigen::Quaterniond& b) {
  const Eigen::Vector4d u = a.coeffs().normalized();
  Eigen::Vector4d v = b.coeffs().normalized();
  if (u.dot(v) < 0) v = -v;
  // Rotation angle = 2 * half angle theta, theta = 2 atan2(|u - v|, |u + v|) in [0, pi/2].
  return 4 * std::atan2((u - v).norm(), (u + v).norm()) * kDegPerRad;
}

std::vector<ContactPoint> Densify(const std::vector<PathPoint>& path, const DensifyOptions& o) {
  if (path.empty()) ThrowInvalid("path", "is empty, expected at least one point");
  if (!(o.max_step_mm > 0)) {
    ThrowInvalid("options.max_step_mm", "is " + Num(o.max_step_mm) + ", expected > 0");
  }
  if (!(o.max_step_deg > 0)) {
    ThrowInvalid("options.max_step_deg", "is " + Num(o.max_step_deg) + ", expected > 0");
  }
  const auto field = [](std::size_t k, const char* name) {
    return "path[" + std::to_string(k) + "]." + name;
  };
  for (std::size_t k = 0; k < path.size(); ++k) {
    const PathPoint& pt = path[k];
    if (!pt.p_WC.allFinite()) ThrowInvalid(field(k, "p_WC"), "has a component that is not finite");
    const double norm = pt.q_WC.coeffs().norm();
    if (!(std::abs(norm - 1) <= kNormTolerance)) {
      ThrowInvalid(field(k, "q_WC"),
                   "has norm " + Num(norm) + ", expected 1 ± " + Num(kNormTolerance));
    }
    // The feed of the last point leads nowhere and is not used.
    if (k + 1 < path.size() && !(pt.feed_mm_s > 0 && std::isfinite(pt.feed_mm_s))) {
      ThrowInvalid(field(k, "feed_mm_s"), "is " + Num(pt.feed_mm_s) + ", expected finite and > 0");
    }
  }

  // Sub-steps per segment.
  std::vector<std::int64_t> steps(path.size() - 1);
  std::int64_t total = 1;
  for (std::size_t k = 0; k + 1 < path.size(); ++k) {
    const double length = (path[k + 1].p_WC - path[k].p_WC).norm();
    const double angle = AngleDeg(path[k].q_WC, path[k + 1].q_WC);
    const double n = std::max({Steps(length / o.max_step_mm), Steps(angle / o.max_step_deg), 1.0});
    if (!(n <= static_cast<double>(kMaxContactPoints - total))) {
      throw Error(ErrorCode::kResourceExhausted, "path",
                  "densifies to more than " + std::to_string(kMaxContactPoints) +
                      " contact points (segment " + std::to_string(k) + " is " + Num(length) +
                      " mm and " + Num(angle) + " degrees long at steps of " + Num(o.max_step_mm) +
                      " mm and " + Num(o.max_step_deg) + " degrees)");
    }
    const auto ni = static_cast<std::int64_t>(n);
    steps[k] = ni;
    total += ni;
  }

  std::vector<ContactPoint> out;
  out.reserve(static_cast<std::size_t>(total));
  double carry_s = 0;  // the half sub-step of dwell that the previous segment hands on
  for (std::size_t k = 0; k + 1 < path.size(); ++k) {
    const PathPoint& s = path[k];
    const PathPoint& e = path[k + 1];
    const std::int64_t n = steps[k];
    const Eigen::Vector3d d = e.p_WC - s.p_WC;
    // Every sub-step is length / n long; a pure rotation (length 0) dwells 0: the wheel does not
    // move along the surface while the tool turns on the spot.
    const double step_s = d.norm() / static_cast<double>(n) / s.feed_mm_s;
    for (std::int64_t j = 0; j < n; ++j) {
      const double mu = static_cast<double>(j) / static_cast<double>(n);
      ContactPoint c;
      c.p_WC = j == 0 ? s.p_WC : Eigen::Vector3d(s.p_WC + mu * d);
      c.q_WC = j == 0 ? s.q_WC : Slerp(s.q_WC, e.q_WC, mu);
      c.dwell_s = j == 0 ? carry_s + 0.5 * step_s : step_s;
      c.force_n = s.force_n + mu * (e.force_n - s.force_n);
      c.force_control = s.force_control;
      c.infeed_mm = s.infeed_mm + mu * (e.infeed_mm - s.infeed_mm);
      c.feed_mm_s = s.feed_mm_s;
      c.source_index = static_cast<int>(k);
      out.push_back(c);
    }
    carry_s = 0.5 * step_s;
  }
  const PathPoint& last = path.back();
  ContactPoint c;
  c.p_WC = last.p_WC;
  c.q_WC = last.q_WC;
  c.dwell_s = carry_s;
  c.force_n = last.force_n;
  c.force_control = last.force_control;
  c.infeed_mm = last.infeed_mm;
  c.feed_mm_s = last.feed_mm_s;
  c.source_index = static_cast<int>(path.size() - 1);
  out.push_back(c);
  return out;
}

}  // namespace surfgrind::sim
