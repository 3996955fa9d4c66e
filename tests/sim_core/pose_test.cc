// Path mathematics against independent constructions: Euler angles against textbook rotation
// matrices written out element by element, slerp against a rotation about the relative axis
// (q1 * AngleAxis(mu theta, axis)), and densification against the segment lengths and feeds.
#include "surfgrind/sim/path/pose.h"

#include <gtest/gtest.h>

#include <Eigen/Geometry>
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <numbers>
#include <random>
#include <string>
#include <vector>

#include "surfgrind/sim/error.h"

namespace surfgrind::sim {
namespace {

constexpr double kPi = std::numbers::pi;
constexpr double kDeg = kPi / 180;

// Rz(a) Ry(b) Rx(c), angles in degrees, written out as the product of the elementary matrices.
Eigen::Matrix3d TextbookZyx(double a_deg, double b_deg, double c_deg) {
  const double ca = std::cos(a_deg * kDeg), sa = std::sin(a_deg * kDeg);
  const double cb = std::cos(b_deg * kDeg), sb = std::sin(b_deg * kDeg);
  const double cc = std::cos(c_deg * kDeg), sc = std::sin(c_deg * kDeg);
  Eigen::Matrix3d r;
  r(0, 0) = ca * cb;
  r(0, 1) = ca * sb * sc - sa * cc;
  r(0, 2) = ca * sb * cc + sa * sc;
  r(1, 0) = sa * cb;
  r(1, 1) = sa * sb * sc + ca * cc;
  r(1, 2) = sa * sb * cc - ca * sc;
  r(2, 0) = -sb;
  r(2, 1) = cb * sc;
  r(2, 2) = cb * cc;
  return r;
}

// The elementary rotations about the fixed axes, element by element.
Eigen::Matrix3d Rx(double deg) {
  const double c = std::cos(deg * kDeg), s = std::sin(deg * kDeg);
  Eigen::Matrix3d r;
  r << 1, 0, 0, 0, c, -s, 0, s, c;
  return r;
}
Eigen::Matrix3d Ry(double deg) {
  const double c = std::cos(deg * kDeg), s = std::sin(deg * kDeg);
  Eigen::Matrix3d r;
  r << c, 0, s, 0, 1, 0, -s, 0, c;
  return r;
}
Eigen::Matrix3d Rz(double deg) {
  const double c = std::cos(deg * kDeg), s = std::sin(deg * kDeg);
  Eigen::Matrix3d r;
  r << c, -s, 0, s, c, 0, 0, 0, 1;
  return r;
}

double MaxDiff(const Eigen::Matrix3d& a, const Eigen::Matrix3d& b) {
  return (a - b).cwiseAbs().maxCoeff();
}

double RotationDiff(const Eigen::Quaterniond& a, const Eigen::Quaterniond& b) {
  return MaxDiff(a.toRotationMatrix(), b.toRotationMatrix());
}

// The difference of two angles in degrees, modulo 360, in [0, 180].
double WrappedDiffDeg(double a, double b) {
  const double d = std::remainder(a - b, 360.0);
  return std::abs(d);
}

Eigen::Quaterniond RandomQuaternion(std::mt19937_64& rng) {
  std::normal_distribution<double> n(0, 1);
  Eigen::Vector4d v(n(rng), n(rng), n(rng), n(rng));
  return Eigen::Quaterniond(Eigen::Vector4d(v.normalized()));
}

Eigen::Vector3d RandomAxis(std::mt19937_64& rng) {
  std::normal_distribution<double> n(0, 1);
  return Eigen::Vector3d(n(rng), n(rng), n(rng)).normalized();
}

// The rotation angle (radians, in [0, pi]) and axis of q1^-1 q2, taking the shorter way.
void RelativeAngleAxis(const Eigen::Quaterniond& q1, const Eigen::Quaterniond& q2, double* angle,
                       Eigen::Vector3d* axis) {
  Eigen::Quaterniond rel = q1.conjugate() * q2;
  if (rel.w() < 0) rel.coeffs() = -rel.coeffs();
  *angle = 2 * std::atan2(rel.vec().norm(), rel.w());
  *axis = rel.vec().normalized();
}

template <typename F>
Error CatchError(F&& f) {
  try {
    f();
  } catch (const Error& e) {
    return e;
  }
  ADD_FAILURE() << "no surfgrind::Error thrown";
  return Error(ErrorCode::kInternal, "", "");
}

// ---- CanonicalQuaternion --------------------------------------------------------------------

TEST(Pose, CanonicalQuaternionNormalisesANearlyUnitQuaternion) {
  const Eigen::Quaterniond q = CanonicalQuaternion(0.6 * 1.0005, 0.8 * 1.0005, 0, 0, "q");
  EXPECT_NEAR(q.norm(), 1, 1e-15);
  EXPECT_NEAR(q.w(), 0.6, 1e-15);
  EXPECT_NEAR(q.x(), 0.8, 1e-15);
}

TEST(Pose, CanonicalQuaternionGivesQAndMinusQTheSameCoefficients) {
  std::mt19937_64 rng(1);
  for (int i = 0; i < 100; ++i) {
    const Eigen::Quaterniond r = RandomQuaternion(rng);
    const Eigen::Quaterniond a = CanonicalQuaternion(r.w(), r.x(), r.y(), r.z(), "q");
    const Eigen::Quaterniond b = CanonicalQuaternion(-r.w(), -r.x(), -r.y(), -r.z(), "q");
    EXPECT_GT(a.w(), 0);
    EXPECT_EQ(a.coeffs(), b.coeffs());
    EXPECT_LT(RotationDiff(a, r), 1e-15);
  }
}

TEST(Pose, CanonicalQuaternionWithZeroWMakesTheFirstNonzeroVectorComponentPositive) {
  const Eigen::Quaterniond a = CanonicalQuaternion(0, -1, 0, 0, "q");
  EXPECT_EQ(a.coeffs(), Eigen::Vector4d(1, 0, 0, 0));
  EXPECT_FALSE(std::signbit(a.w()));
  const Eigen::Quaterniond b = CanonicalQuaternion(-0.0, 0, -0.6, 0.8, "q");
  EXPECT_EQ(b.coeffs(), Eigen::Vector4d(0, 0.6, -0.8, 0));
  const Eigen::Quaterniond c = CanonicalQuaternion(0, 0, 0, -1, "q");
  EXPECT_EQ(c.coeffs(), Eigen::Vector4d(0, 0, 1, 0));
  const Eigen::Quaterniond d = CanonicalQuaternion(0, 0, 0.6, -0.8, "q");
  EXPECT_EQ(d.coeffs(), Eigen::Vector4d(0, 0.6, -0.8, 0));
}

TEST(Pose, CanonicalQuaternionRejectsANormFarFromOneWithTheNormAndTheLimit) {
  const Error e = CatchError([] { CanonicalQuaternion(0.2, 0, 0, 0, "orientation"); });
  EXPECT_EQ(e.code(), ErrorCode::kInvalidArgument);
  EXPECT_EQ(e.where(), "orientation");
  EXPECT_EQ(e.reason(), "has norm 0.2, expected 1 ± 0.001");
  EXPECT_THROW(CanonicalQuaternion(1.0011, 0, 0, 0, "q"), Error);
  EXPECT_THROW(CanonicalQuaternion(0, 0, 0, 0, "q"), Error);
  EXPECT_NO_THROW(CanonicalQuaternion(1.0009, 0, 0, 0, "q"));
  EXPECT_NO_THROW(CanonicalQuaternion(0, 0, 0.9991, 0, "q"));
}

TEST(Pose, CanonicalQuaternionRejectsNonFiniteComponents) {
  const double nan = std::nan("");
  const double inf = INFINITY;
  for (const Eigen::Vector4d& v : {Eigen::Vector4d(nan, 0, 0, 0), Eigen::Vector4d(1, 0, inf, 0),
                                   Eigen::Vector4d(1, 0, 0, -inf)}) {
    const Error e = CatchError([&] { CanonicalQuaternion(v[0], v[1], v[2], v[3], "robtarget"); });
    EXPECT_EQ(e.code(), ErrorCode::kInvalidArgument);
    EXPECT_EQ(e.where(), "robtarget");
    EXPECT_NE(e.reason().find("is not finite"), std::string::npos) << e.reason();
  }
}

// ---- Euler angles ---------------------------------------------------------------------------

TEST(Pose, KukaAbcMatchesTheTextbookRotationMatrix) {
  std::mt19937_64 rng(2);
  std::uniform_real_distribution<double> angle(-400, 400);
  for (int i = 0; i < 1000; ++i) {
    const double a = angle(rng), b = angle(rng), c = angle(rng);
    const Eigen::Quaterniond q = FromKukaAbcDeg(a, b, c, "abc");
    EXPECT_LT(MaxDiff(q.toRotationMatrix(), TextbookZyx(a, b, c)), 1e-14)
        << a << " " << b << " " << c;
    EXPECT_LT(MaxDiff(q.toRotationMatrix(), Rz(a) * Ry(b) * Rx(c)), 1e-14);
    EXPECT_NEAR(q.norm(), 1, 1e-15);
    EXPECT_GE(q.w(), 0);
  }
}

TEST(Pose, FanucWprMatchesTheTextbookRotationMatrix) {
  std::mt19937_64 rng(3);
  std::uniform_real_distribution<double> angle(-400, 400);
  for (int i = 0; i < 1000; ++i) {
    const double w = angle(rng), p = angle(rng), r = angle(rng);
    const Eigen::Quaterniond q = FromFanucWprDeg(w, p, r, "wpr");
    // W about the fixed x first, then P about the fixed y, then R about the fixed z.
    EXPECT_LT(MaxDiff(q.toRotationMatrix(), Rz(r) * Ry(p) * Rx(w)), 1e-14);
    EXPECT_LT(MaxDiff(q.toRotationMatrix(), TextbookZyx(r, p, w)), 1e-14);
    EXPECT_GE(q.w(), 0);
  }
}

TEST(Pose, KukaANinetyDegreesTurnsTheXAxisIntoTheYAxis) {
  const Eigen::Quaterniond q = FromKukaAbcDeg(90, 0, 0, "abc");
  EXPECT_LT((q * Eigen::Vector3d::UnitX() - Eigen::Vector3d::UnitY()).norm(), 1e-15);
  EXPECT_LT((q * Eigen::Vector3d::UnitY() + Eigen::Vector3d::UnitX()).norm(), 1e-15);
  // B = 90 about y: x into -z; C = 90 about x: y into z.
  EXPECT_LT((FromKukaAbcDeg(0, 90, 0, "abc") * Eigen::Vector3d::UnitX() + Eigen::Vector3d::UnitZ())
                .norm(),
            1e-15);
  EXPECT_LT((FromKukaAbcDeg(0, 0, 90, "abc") * Eigen::Vector3d::UnitY() - Eigen::Vector3d::UnitZ())
                .norm(),
            1e-15);
}

TEST(Pose, FanucWprZeroZeroNinetyEqualsKukaAbcNinetyZeroZero) {
  const Eigen::Quaterniond wpr = FromFanucWprDeg(0, 0, 90, "wpr");
  const Eigen::Quaterniond abc = FromKukaAbcDeg(90, 0, 0, "abc");
  EXPECT_LT((wpr.coeffs() - abc.coeffs()).norm(), 1e-15);
  EXPECT_NEAR(wpr.w(), std::sqrt(0.5), 1e-15);
  EXPECT_NEAR(wpr.z(), std::sqrt(0.5), 1e-15);
  // In general WPR (w, p, r) is ABC (r, p, w).
  std::mt19937_64 rng(4);
  std::uniform_real_distribution<double> angle(-180, 180);
  for (int i = 0; i < 100; ++i) {
    const double w = angle(rng), p = angle(rng), r = angle(rng);
    EXPECT_LT(RotationDiff(FromFanucWprDeg(w, p, r, "wpr"), FromKukaAbcDeg(r, p, w, "abc")), 1e-15);
  }
}

TEST(Pose, EulerOrderMatters) {
  // ABC (90, 90, 0) = Rz(90) Ry(90): z goes to x (Ry), then to y (Rz). Ry(90) Rz(90) would send
  // z to x.
  const Eigen::Quaterniond q = FromKukaAbcDeg(90, 90, 0, "abc");
  EXPECT_LT((q * Eigen::Vector3d::UnitZ() - Eigen::Vector3d::UnitY()).norm(), 1e-15);
  EXPECT_GT((q.toRotationMatrix() - Ry(90) * Rz(90)).norm(), 1);
  // WPR (90, 90, 0): W = 90 about x first (z to -y), then P = 90 about y (-y stays -y).
  const Eigen::Quaterniond f = FromFanucWprDeg(90, 90, 0, "wpr");
  EXPECT_LT((f * Eigen::Vector3d::UnitZ() + Eigen::Vector3d::UnitY()).norm(), 1e-15);
  EXPECT_GT(RotationDiff(f, FromKukaAbcDeg(90, 90, 0, "abc")), 0.5);
}

TEST(Pose, KukaAbcRoundTripsThroughAQuaternion) {
  std::mt19937_64 rng(5);
  std::uniform_real_distribution<double> ac(-180, 180);
  std::uniform_real_distribution<double> b_in_range(-89.9, 89.9);
  std::uniform_real_distribution<double> any(-720, 720);
  for (int i = 0; i < 1000; ++i) {
    // B inside (-90, 90): the same angles come back.
    const double a = ac(rng), b = b_in_range(rng), c = ac(rng);
    const Eigen::Vector3d back = ToKukaAbcDeg(FromKukaAbcDeg(a, b, c, "abc"));
    EXPECT_LT(WrappedDiffDeg(back.x(), a), 1e-9);
    EXPECT_NEAR(back.y(), b, 1e-9);
    EXPECT_LT(WrappedDiffDeg(back.z(), c), 1e-9);
    // Any angles: the same rotation comes back, with B in [-90, 90].
    const Eigen::Quaterniond q = FromKukaAbcDeg(any(rng), any(rng), any(rng), "abc");
    const Eigen::Vector3d abc = ToKukaAbcDeg(q);
    EXPECT_GE(abc.y(), -90);
    EXPECT_LE(abc.y(), 90);
    EXPECT_LT(MaxDiff(q.toRotationMatrix(), TextbookZyx(abc.x(), abc.y(), abc.z())), 1e-14);
  }
}

TEST(Pose, FanucWprRoundTripsThroughAQuaternion) {
  std::mt19937_64 rng(6);
  std::uniform_real_distribution<double> wr(-180, 180);
  std::uniform_real_distribution<double> p_in_range(-89.9, 89.9);
  std::uniform_real_distribution<double> any(-720, 720);
  for (int i = 0; i < 1000; ++i) {
    const double w = wr(rng), p = p_in_range(rng), r = wr(rng);
    const Eigen::Vector3d back = ToFanucWprDeg(FromFanucWprDeg(w, p, r, "wpr"));
    EXPECT_LT(WrappedDiffDeg(back.x(), w), 1e-9);
    EXPECT_NEAR(back.y(), p, 1e-9);
    EXPECT_LT(WrappedDiffDeg(back.z(), r), 1e-9);
    const Eigen::Quaterniond q = FromFanucWprDeg(any(rng), any(rng), any(rng), "wpr");
    const Eigen::Vector3d wpr = ToFanucWprDeg(q);
    EXPECT_GE(wpr.y(), -90);
    EXPECT_LE(wpr.y(), 90);
    EXPECT_LT(MaxDiff(q.toRotationMatrix(), Rz(wpr.z()) * Ry(wpr.y()) * Rx(wpr.x())), 1e-14);
  }
}

TEST(Pose, EulerAtGimbalLockPutsTheWholeTurnIntoTheFirstAngleAndZerosTheLast) {
  std::mt19937_64 rng(7);
  std::uniform_real_distribution<double> angle(-180, 180);
  for (const double b : {90.0, -90.0}) {
    for (int i = 0; i < 200; ++i) {
      const double a = angle(rng), c = angle(rng);
      const Eigen::Quaterniond q = FromKukaAbcDeg(a, b, c, "abc");
      const Eigen::Vector3d abc = ToKukaAbcDeg(q);
      EXPECT_EQ(abc.y(), b);
      EXPECT_EQ(abc.z(), 0);
      // Compare rotations, not angles: only A - C (B = 90) or A + C (B = -90) is defined.
      EXPECT_LT(MaxDiff(q.toRotationMatrix(), TextbookZyx(abc.x(), abc.y(), abc.z())), 1e-14);
      const double expected_a = b > 0 ? a - c : a + c;
      EXPECT_LT(WrappedDiffDeg(abc.x(), expected_a), 1e-9);

      const Eigen::Quaterniond f = FromFanucWprDeg(c, b, a, "wpr");
      const Eigen::Vector3d wpr = ToFanucWprDeg(f);
      EXPECT_EQ(wpr.y(), b);
      EXPECT_EQ(wpr.x(), 0);
      EXPECT_LT(MaxDiff(f.toRotationMatrix(), Rz(wpr.z()) * Ry(wpr.y()) * Rx(wpr.x())), 1e-14);
    }
  }
}

TEST(Pose, EulerNearGimbalLockStillReproducesTheRotation) {
  std::mt19937_64 rng(8);
  std::uniform_real_distribution<double> angle(-180, 180);
  for (const double offset : {1e-3, 1e-6, 1e-9, 1e-11, 1e-13}) {
    for (const double b : {90 - offset, -90 + offset}) {
      for (int i = 0; i < 50; ++i) {
        const double a = angle(rng), c = angle(rng);
        const Eigen::Quaterniond q = FromKukaAbcDeg(a, b, c, "abc");
        const Eigen::Vector3d abc = ToKukaAbcDeg(q);
        EXPECT_LE(std::abs(abc.y()), 90);
        EXPECT_LT(MaxDiff(q.toRotationMatrix(), TextbookZyx(abc.x(), abc.y(), abc.z())), 1e-13)
            << "B = " << b;
      }
    }
  }
}

TEST(Pose, EulerAnglesMustBeFinite) {
  const Error e = CatchError([] { FromKukaAbcDeg(0, std::nan(""), 0, "points[2].abc"); });
  EXPECT_EQ(e.code(), ErrorCode::kInvalidArgument);
  EXPECT_EQ(e.where(), "points[2].abc");
  EXPECT_NE(e.reason().find("not finite"), std::string::npos) << e.reason();
  EXPECT_THROW(FromFanucWprDeg(INFINITY, 0, 0, "wpr"), Error);
  EXPECT_THROW(FromFanucWprDeg(0, 0, -INFINITY, "wpr"), Error);
}

// ---- AngleDeg -------------------------------------------------------------------------------

TEST(Pose, AngleDegIsTheShortestRotationAngle) {
  const Eigen::Quaterniond id = Eigen::Quaterniond::Identity();
  const auto about_z = [](double deg) {
    return Eigen::Quaterniond(Eigen::AngleAxisd(deg * kDeg, Eigen::Vector3d::UnitZ()));
  };
  EXPECT_NEAR(AngleDeg(id, about_z(90)), 90, 1e-12);
  EXPECT_NEAR(AngleDeg(id, about_z(180)), 180, 1e-12);
  EXPECT_NEAR(AngleDeg(id, about_z(270)), 90, 1e-12);
  EXPECT_NEAR(AngleDeg(about_z(-30), about_z(40)), 70, 1e-12);
  EXPECT_EQ(AngleDeg(about_z(33), about_z(33)), 0);
  Eigen::Quaterniond neg = about_z(33);
  neg.coeffs() = -neg.coeffs();
  EXPECT_EQ(AngleDeg(about_z(33), neg), 0);

  std::mt19937_64 rng(9);
  for (int i = 0; i < 1000; ++i) {
    const Eigen::Quaterniond a = RandomQuaternion(rng), b = RandomQuaternion(rng);
    const double d = AngleDeg(a, b);
    EXPECT_GE(d, 0);
    EXPECT_LE(d, 180);
    // Independent: trace of R_a^T R_b = 1 + 2 cos(angle).
    const double cos_angle =
        ((a.toRotationMatrix().transpose() * b.toRotationMatrix()).trace() - 1) / 2;
    EXPECT_NEAR(std::cos(d * kDeg), cos_angle, 1e-13);
    EXPECT_NEAR(AngleDeg(b, a), d, 1e-12);
  }
}

// ---- Slerp ----------------------------------------------------------------------------------

TEST(Pose, SlerpTurnsAtAConstantAngularRate) {
  std::mt19937_64 rng(10);
  for (int i = 0; i < 200; ++i) {
    const Eigen::Quaterniond q1 = RandomQuaternion(rng), q2 = RandomQuaternion(rng);
    const double total = AngleDeg(q1, q2);
    for (int k = 0; k <= 20; ++k) {
      const double mu = k / 20.0;
      const Eigen::Quaterniond q = Slerp(q1, q2, mu);
      EXPECT_NEAR(AngleDeg(q1, q), mu * total, 1e-10);
      EXPECT_NEAR(AngleDeg(q, q2), (1 - mu) * total, 1e-10);
    }
  }
}

TEST(Pose, SlerpIsARotationAboutTheRelativeAxis) {
  std::mt19937_64 rng(11);
  for (int i = 0; i < 200; ++i) {
    const Eigen::Quaterniond q1 = RandomQuaternion(rng), q2 = RandomQuaternion(rng);
    double angle = 0;
    Eigen::Vector3d axis;
    RelativeAngleAxis(q1, q2, &angle, &axis);
    for (int k = 0; k <= 10; ++k) {
      const double mu = k / 10.0;
      const Eigen::Quaterniond expected = q1 * Eigen::AngleAxisd(mu * angle, axis);
      EXPECT_LT(RotationDiff(Slerp(q1, q2, mu), expected), 1e-14) << "mu = " << mu;
    }
  }
}

TEST(Pose, SlerpKeepsUnitNormAndTheEndpointsExactly) {
  std::mt19937_64 rng(12);
  std::uniform_real_distribution<double> mu(0, 1);
  for (int i = 0; i < 200; ++i) {
    const Eigen::Quaterniond q1 = RandomQuaternion(rng), q2 = RandomQuaternion(rng);
    EXPECT_NEAR(Slerp(q1, q2, mu(rng)).norm(), 1, 4e-16);
    EXPECT_EQ(Slerp(q1, q2, 0).coeffs(), q1.coeffs());
    // mu = 1 gives q2 itself, or -q2 (the same rotation) where that is on the shorter arc.
    const double sign = q1.dot(q2) < 0 ? -1 : 1;
    EXPECT_EQ(Slerp(q1, q2, 1).coeffs(), Eigen::Vector4d(sign * q2.coeffs()));
  }
}

TEST(Pose, SlerpTakesTheShorterArcWhicheverSignTheQuaternionsHave) {
  std::mt19937_64 rng(13);
  for (int i = 0; i < 200; ++i) {
    const Eigen::Quaterniond q1 = RandomQuaternion(rng), q2 = RandomQuaternion(rng);
    Eigen::Quaterniond n1 = q1, n2 = q2;
    n1.coeffs() = -n1.coeffs();
    n2.coeffs() = -n2.coeffs();
    for (int k = 0; k <= 10; ++k) {
      const double mu = k / 10.0;
      const Eigen::Quaterniond q = Slerp(q1, q2, mu);
      EXPECT_LT(RotationDiff(Slerp(q1, n2, mu), q), 1e-14);
      EXPECT_LT(RotationDiff(Slerp(n1, q2, mu), q), 1e-14);
      EXPECT_LT(RotationDiff(Slerp(n1, n2, mu), q), 1e-14);
    }
    // Halfway is never farther than 90 degrees from either end.
    EXPECT_LE(AngleDeg(Slerp(q1, n2, 0.5), q1), 90 + 1e-12);
  }
}

TEST(Pose, SlerpOfNearlyEqualQuaternionsStaysFinite) {
  std::mt19937_64 rng(14);
  for (int i = 0; i < 100; ++i) {
    const Eigen::Quaterniond q1 = RandomQuaternion(rng);
    const Eigen::Vector3d axis = RandomAxis(rng);
    const double angle = 1e-9;  // radians
    const Eigen::Quaterniond q2 = q1 * Eigen::AngleAxisd(angle, axis);
    for (const double mu : {0.0, 1e-6, 0.3, 0.5, 0.999, 1.0}) {
      const Eigen::Quaterniond q = Slerp(q1, q2, mu);
      ASSERT_TRUE(q.coeffs().allFinite());
      EXPECT_NEAR(q.norm(), 1, 4e-16);
      EXPECT_LT(RotationDiff(q, q1 * Eigen::AngleAxisd(mu * angle, axis)), 4e-15);
    }
    // Equal inputs give the input back.
    EXPECT_EQ(Slerp(q1, q1, 0.4).coeffs(), q1.coeffs());
  }
}

TEST(Pose, SlerpOfNearlyOppositeRotationsFollowsTheShorterArc) {
  std::mt19937_64 rng(15);
  for (int i = 0; i < 100; ++i) {
    const Eigen::Quaterniond q1 = RandomQuaternion(rng);
    const Eigen::Vector3d axis = RandomAxis(rng);
    // 179.9 degrees about axis: the short way is about axis.
    const Eigen::Quaterniond q2 = q1 * Eigen::AngleAxisd(179.9 * kDeg, axis);
    // 180.1 degrees about axis: the short way is 179.9 degrees about -axis.
    const Eigen::Quaterniond q3 = q1 * Eigen::AngleAxisd(180.1 * kDeg, axis);
    EXPECT_NEAR(AngleDeg(q1, q2), 179.9, 1e-10);
    EXPECT_NEAR(AngleDeg(q1, q3), 179.9, 1e-10);
    for (int k = 0; k <= 10; ++k) {
      const double mu = k / 10.0;
      EXPECT_LT(RotationDiff(Slerp(q1, q2, mu), q1 * Eigen::AngleAxisd(mu * 179.9 * kDeg, axis)),
                1e-13);
      EXPECT_LT(RotationDiff(Slerp(q1, q3, mu), q1 * Eigen::AngleAxisd(mu * 179.9 * kDeg, -axis)),
                1e-13);
    }
  }
}

// ---- Densify --------------------------------------------------------------------------------

std::vector<PathPoint> RandomPath(std::mt19937_64& rng, int n) {
  std::uniform_real_distribution<double> pos(-50, 50);
  std::uniform_real_distribution<double> turn(-40, 40);
  std::uniform_real_distribution<double> feed(1, 80);
  std::uniform_real_distribution<double> force(0, 30);
  std::vector<PathPoint> path(n);
  Eigen::Quaterniond q = Eigen::Quaterniond::Identity();
  for (int k = 0; k < n; ++k) {
    path[k].p_WC = Eigen::Vector3d(pos(rng), pos(rng), pos(rng));
    q = q * FromKukaAbcDeg(turn(rng), turn(rng), turn(rng), "abc");
    path[k].q_WC = q.normalized();
    path[k].feed_mm_s = feed(rng);
    path[k].force_n = force(rng);
    path[k].infeed_mm = force(rng) / 100;
    path[k].force_control = k % 3 != 0;
  }
  // A pure rotation and a repeated point.
  path[3].p_WC = path[2].p_WC;
  path[6] = path[5];
  return path;
}

double PathTime(const std::vector<PathPoint>& path) {
  double t = 0;
  for (std::size_t k = 0; k + 1 < path.size(); ++k) {
    t += (path[k + 1].p_WC - path[k].p_WC).norm() / path[k].feed_mm_s;
  }
  return t;
}

TEST(Pose, DensifyKeepsEveryStepWithinBothBounds) {
  std::mt19937_64 rng(16);
  const std::vector<PathPoint> path = RandomPath(rng, 20);
  for (const DensifyOptions o : {DensifyOptions{0.25, 0.5}, DensifyOptions{2, 0.1},
                                 DensifyOptions{1e9, 1}, DensifyOptions{0.7, 1e9}}) {
    const std::vector<ContactPoint> out = Densify(path, o);
    ASSERT_GT(out.size(), path.size());
    for (std::size_t k = 0; k + 1 < out.size(); ++k) {
      EXPECT_LE((out[k + 1].p_WC - out[k].p_WC).norm(), o.max_step_mm * (1 + 1e-12));
      EXPECT_LE(AngleDeg(out[k].q_WC, out[k + 1].q_WC), o.max_step_deg * (1 + 1e-12) + 1e-12);
      EXPECT_NEAR(out[k].q_WC.norm(), 1, 1e-15);
      EXPECT_LE(out[k].source_index, out[k + 1].source_index);
    }
  }
}

TEST(Pose, DensifyUsesTheFewestStepsThatMeetBothBounds) {
  std::mt19937_64 rng(17);
  const std::vector<PathPoint> path = RandomPath(rng, 12);
  const DensifyOptions o{0.5, 0.75};
  const std::vector<ContactPoint> out = Densify(path, o);
  std::vector<int> per_segment(path.size(), 0);
  for (const ContactPoint& c : out) ++per_segment[c.source_index];
  for (std::size_t k = 0; k + 1 < path.size(); ++k) {
    const double length = (path[k + 1].p_WC - path[k].p_WC).norm();
    const double angle = AngleDeg(path[k].q_WC, path[k + 1].q_WC);
    const double n =
        std::max({std::ceil(length / o.max_step_mm), std::ceil(angle / o.max_step_deg), 1.0});
    EXPECT_EQ(per_segment[k], static_cast<int>(n)) << "segment " << k;
  }
  EXPECT_EQ(per_segment.back(), 1);
}

TEST(Pose, DensifyKeepsTheProgrammedPointsExactly) {
  std::mt19937_64 rng(18);
  const std::vector<PathPoint> path = RandomPath(rng, 15);
  const std::vector<ContactPoint> out = Densify(path, DensifyOptions{1, 1});
  std::size_t next = 0;
  for (std::size_t i = 0; i < out.size(); ++i) {
    if (i > 0 && out[i].source_index == out[i - 1].source_index) continue;
    ASSERT_EQ(out[i].source_index, static_cast<int>(next));
    EXPECT_EQ(out[i].p_WC, path[next].p_WC);
    EXPECT_EQ(out[i].q_WC.coeffs(), path[next].q_WC.coeffs());
    EXPECT_EQ(out[i].force_n, path[next].force_n);
    EXPECT_EQ(out[i].infeed_mm, path[next].infeed_mm);
    ++next;
  }
  EXPECT_EQ(next, path.size());
  EXPECT_EQ(out.front().p_WC, path.front().p_WC);
  EXPECT_EQ(out.back().p_WC, path.back().p_WC);
  EXPECT_EQ(out.back().q_WC.coeffs(), path.back().q_WC.coeffs());
}

TEST(Pose, DensifyTotalDwellEqualsThePathTime) {
  std::mt19937_64 rng(19);
  for (int trial = 0; trial < 5; ++trial) {
    const std::vector<PathPoint> path = RandomPath(rng, 30);
    const std::vector<ContactPoint> out = Densify(path, DensifyOptions{0.25, 0.5});
    double total = 0;
    for (const ContactPoint& c : out) total += c.dwell_s;
    const double expected = PathTime(path);
    EXPECT_NEAR(total, expected, 1e-12 * expected);
  }
}

TEST(Pose, DensifyDwellIsHalfTheWayToEachNeighbourOverTheSegmentFeed) {
  std::mt19937_64 rng(20);
  const std::vector<PathPoint> path = RandomPath(rng, 10);
  const std::vector<ContactPoint> out = Densify(path, DensifyOptions{3, 5});
  const auto half = [&](std::size_t from) {  // half the step from out[from] to out[from + 1]
    return (out[from + 1].p_WC - out[from].p_WC).norm() / (2 * out[from].feed_mm_s);
  };
  for (std::size_t k = 0; k < out.size(); ++k) {
    double expected = 0;
    if (k > 0) expected += half(k - 1);
    if (k + 1 < out.size()) expected += half(k);
    EXPECT_NEAR(out[k].dwell_s, expected, 1e-12 * (1 + expected)) << "point " << k;
  }
}

TEST(Pose, DensifyOfASixtyMillimetreLineGives241Points) {
  std::vector<PathPoint> path(2);
  path[0].p_WC = Eigen::Vector3d(10, 20, 5);
  path[1].p_WC = Eigen::Vector3d(70, 20, 5);
  path[0].feed_mm_s = 20;
  path[1].feed_mm_s = 999;  // the last point's feed leads nowhere
  const std::vector<ContactPoint> out = Densify(path, DensifyOptions{0.25, 0.5});
  ASSERT_EQ(out.size(), 241u);
  const double v = 20;
  EXPECT_DOUBLE_EQ(out.front().dwell_s, 0.125 / v);
  EXPECT_DOUBLE_EQ(out.back().dwell_s, 0.125 / v);
  for (std::size_t k = 1; k + 1 < out.size(); ++k) {
    EXPECT_DOUBLE_EQ(out[k].dwell_s, 0.25 / v);
    EXPECT_NEAR(out[k].p_WC.x(), 10 + 0.25 * static_cast<double>(k), 1e-12);
    EXPECT_EQ(out[k].source_index, 0);
    EXPECT_EQ(out[k].feed_mm_s, v);
  }
  EXPECT_EQ(out.back().source_index, 1);
  EXPECT_EQ(out.back().p_WC, path[1].p_WC);
}

TEST(Pose, DensifyOfAPureRotationIsDrivenByTheAngleBoundAndDwellsZero) {
  std::vector<PathPoint> path(2);
  path[0].p_WC = path[1].p_WC = Eigen::Vector3d(1, 2, 3);
  path[1].q_WC = FromKukaAbcDeg(90, 0, 0, "abc");
  const std::vector<ContactPoint> out = Densify(path, DensifyOptions{0.25, 0.5});
  ASSERT_EQ(out.size(), 181u);
  for (std::size_t k = 0; k < out.size(); ++k) {
    EXPECT_EQ(out[k].dwell_s, 0);
    EXPECT_EQ(out[k].p_WC, path[0].p_WC);
    EXPECT_NEAR(AngleDeg(out[k].q_WC, path[0].q_WC), 0.5 * static_cast<double>(k), 1e-10);
  }
  // Rotation and translation together: the tighter bound wins (45 degrees / 0.5 = 90 steps
  // against 10 mm / 0.25 = 40).
  path[1].p_WC = path[0].p_WC + Eigen::Vector3d(0, 10, 0);
  path[1].q_WC = FromKukaAbcDeg(0, 45, 0, "abc");
  EXPECT_EQ(Densify(path, DensifyOptions{0.25, 0.5}).size(), 91u);
  EXPECT_EQ(Densify(path, DensifyOptions{0.05, 0.5}).size(), 201u);
}

TEST(Pose, DensifyLerpsForceAndInfeedAndTakesFeedAndModeFromTheSegmentStart) {
  std::vector<PathPoint> path(3);
  path[1].p_WC = Eigen::Vector3d(4, 0, 0);
  path[2].p_WC = Eigen::Vector3d(4, 2, 0);
  path[0].force_n = 10;
  path[1].force_n = 30;
  path[2].force_n = 0;
  path[0].infeed_mm = 0.2;
  path[1].infeed_mm = 0.6;
  path[2].infeed_mm = 0;
  path[0].feed_mm_s = 5;
  path[1].feed_mm_s = 50;
  path[2].feed_mm_s = 7;
  path[0].force_control = true;
  path[1].force_control = false;
  path[2].force_control = true;
  const std::vector<ContactPoint> out = Densify(path, DensifyOptions{1, 1});
  ASSERT_EQ(out.size(), 7u);  // 4 + 2 steps and the end
  const double force[] = {10, 15, 20, 25, 30, 15, 0};
  const double infeed[] = {0.2, 0.3, 0.4, 0.5, 0.6, 0.3, 0};
  const double feed[] = {5, 5, 5, 5, 50, 50, 7};
  const bool mode[] = {true, true, true, true, false, false, true};
  const int source[] = {0, 0, 0, 0, 1, 1, 2};
  for (int k = 0; k < 7; ++k) {
    EXPECT_NEAR(out[k].force_n, force[k], 1e-12) << k;
    EXPECT_NEAR(out[k].infeed_mm, infeed[k], 1e-12) << k;
    EXPECT_EQ(out[k].feed_mm_s, feed[k]) << k;
    EXPECT_EQ(out[k].force_control, mode[k]) << k;
    EXPECT_EQ(out[k].source_index, source[k]) << k;
  }
  // The corner point: half a step of each segment at its own feed.
  EXPECT_DOUBLE_EQ(out[4].dwell_s, 0.5 / 5 + 0.5 / 50);
}

TEST(Pose, DensifyOfOnePointIsATouchWithZeroDwell) {
  std::vector<PathPoint> path(1);
  path[0].p_WC = Eigen::Vector3d(1, 2, 3);
  path[0].force_n = 12;
  path[0].feed_mm_s = 0;  // unused: there is no segment
  const std::vector<ContactPoint> out = Densify(path, DensifyOptions{});
  ASSERT_EQ(out.size(), 1u);
  EXPECT_EQ(out[0].dwell_s, 0);
  EXPECT_EQ(out[0].p_WC, path[0].p_WC);
  EXPECT_EQ(out[0].force_n, 12);
  EXPECT_EQ(out[0].source_index, 0);
}

TEST(Pose, DensifyRejectsAnEmptyPathAndNonPositiveSteps) {
  std::vector<PathPoint> path(2);
  path[1].p_WC = Eigen::Vector3d(1, 0, 0);
  EXPECT_EQ(CatchError([] { Densify({}, DensifyOptions{}); }).code(), ErrorCode::kInvalidArgument);
  for (const double bad : {0.0, -1.0, std::nan("")}) {
    const Error mm = CatchError([&] { Densify(path, DensifyOptions{bad, 0.5}); });
    EXPECT_EQ(mm.code(), ErrorCode::kInvalidArgument);
    EXPECT_EQ(mm.where(), "options.max_step_mm");
    const Error deg = CatchError([&] { Densify(path, DensifyOptions{0.25, bad}); });
    EXPECT_EQ(deg.code(), ErrorCode::kInvalidArgument);
    EXPECT_EQ(deg.where(), "options.max_step_deg");
  }
}

TEST(Pose, DensifyRejectsABadFeedPositionOrOrientation) {
  std::vector<PathPoint> path(3);
  path[1].p_WC = Eigen::Vector3d(1, 0, 0);
  path[2].p_WC = Eigen::Vector3d(2, 0, 0);
  {
    std::vector<PathPoint> p = path;
    p[1].feed_mm_s = 0;
    const Error e = CatchError([&] { Densify(p, DensifyOptions{}); });
    EXPECT_EQ(e.code(), ErrorCode::kInvalidArgument);
    EXPECT_EQ(e.where(), "path[1].feed_mm_s");
    EXPECT_EQ(e.reason(), "is 0, expected finite and > 0");
  }
  {
    std::vector<PathPoint> p = path;
    p[2].p_WC.y() = std::nan("");
    EXPECT_EQ(CatchError([&] { Densify(p, DensifyOptions{}); }).where(), "path[2].p_WC");
  }
  {
    std::vector<PathPoint> p = path;
    p[0].q_WC.coeffs() *= 0.5;
    const Error e = CatchError([&] { Densify(p, DensifyOptions{}); });
    EXPECT_EQ(e.where(), "path[0].q_WC");
    EXPECT_EQ(e.reason(), "has norm 0.5, expected 1 ± 0.001");
  }
  {
    std::vector<PathPoint> p = path;
    p[2].p_WC.x() = 1e300;  // far more contact points than memory holds
    EXPECT_EQ(CatchError([&] { Densify(p, DensifyOptions{}); }).code(),
              ErrorCode::kResourceExhausted);
  }
}

// Timing is measured in bench/, never asserted here; this checks a long program densifies whole.
TEST(Pose, DensifyOfALongProgramKeepsEveryBound) {
  std::vector<PathPoint> path(1001);
  for (int k = 0; k < 1001; ++k) {
    path[k].p_WC = Eigen::Vector3d(25 * k, 10 * std::sin(k), 0);
    path[k].q_WC = FromKukaAbcDeg(k % 40, 20 * std::cos(k), 0, "abc");
  }
  const std::vector<ContactPoint> out = Densify(path, DensifyOptions{0.25, 0.5});
  EXPECT_GE(out.size(), 100'000u);
  for (size_t k = 1; k < out.size(); ++k) {
    ASSERT_LE((out[k].p_WC - out[k - 1].p_WC).norm(), 0.25 * (1 + 1e-9));
    ASSERT_LE(AngleDeg(out[k].q_WC, out[k - 1].q_WC), 0.5 * (1 + 1e-9));
  }
}

}  // namespace
}  // namespace surfgrind::sim
