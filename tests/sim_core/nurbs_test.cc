// NURBS evaluation against independent formulas: a closed-form plane, an exact rational circle,
// a Bernstein-basis rational Bezier written out by the quotient rule, and OpenCASCADE's own
// B-spline evaluator on random surfaces with interior knots and weights.
#include "surfgrind/sim/geometry/nurbs.h"

#include <gtest/gtest.h>
#include <Geom_BSplineSurface.hxx>
#include <TColStd_Array1OfInteger.hxx>
#include <TColStd_Array1OfReal.hxx>
#include <TColStd_Array2OfReal.hxx>
#include <TColgp_Array2OfPnt.hxx>
#include <gp_Pnt.hxx>
#include <gp_Vec.hxx>

#include <Eigen/Geometry>
#include <cmath>
#include <random>

#include "surfgrind/sim/error.h"

namespace surfgrind::sim {
namespace {

NurbsSurface Plate() {
  NurbsSurface s;
  s.degree_u = s.degree_v = 1;
  s.count_u = s.count_v = 2;
  s.knots_u = s.knots_v = {0, 0, 1, 1};
  s.control_points = {{0, 0, 0}, {100, 0, 0}, {0, 50, 0}, {100, 50, 0}};
  return s;
}

// A quarter cylinder of radius r and height h: an exact rational quadratic arc in u.
NurbsSurface QuarterCylinder(double r, double h) {
  NurbsSurface s;
  s.degree_u = 2;
  s.degree_v = 1;
  s.count_u = 3;
  s.count_v = 2;
  s.knots_u = {0, 0, 0, 1, 1, 1};
  s.knots_v = {0, 0, 1, 1};
  const double w = std::sqrt(0.5);
  for (double z : {0.0, h}) {
    s.control_points.insert(s.control_points.end(), {{r, 0, z}, {r, r, z}, {0, r, z}});
    s.weights.insert(s.weights.end(), {1, w, 1});
  }
  return s;
}

TEST(Nurbs, EvaluatesBilinearPlateInClosedForm) {
  const NurbsSurface s = Plate();
  ValidateNurbs(s, "p");
  for (double u : {0.0, 0.3, 1.0}) {
    for (double v : {0.0, 0.7, 1.0}) {
      const SurfaceDerivatives d = EvaluateNurbs(s, u, v);
      EXPECT_NEAR((d.p - Eigen::Vector3d(100 * u, 50 * v, 0)).norm(), 0, 1e-12);
      EXPECT_NEAR((d.du - Eigen::Vector3d(100, 0, 0)).norm(), 0, 1e-12);
      EXPECT_NEAR((d.dv - Eigen::Vector3d(0, 50, 0)).norm(), 0, 1e-12);
      EXPECT_NEAR(d.duu.norm() + d.duv.norm() + d.dvv.norm(), 0, 1e-12);
    }
  }
  NurbsPatch patch(s, "p");
  SurfaceFrame f;
  const Eigen::Vector2d uv(0.5, 0.5);
  patch.Evaluate(std::span(&uv, 1), std::span(&f, 1));
  EXPECT_NEAR((f.n - Eigen::Vector3d::UnitZ()).norm(), 0, 1e-12);
  NurbsSurface r = s;
  r.reverse_normal = true;
  NurbsPatch reversed(r, "r");
  reversed.Evaluate(std::span(&uv, 1), std::span(&f, 1));
  EXPECT_NEAR((f.n + Eigen::Vector3d::UnitZ()).norm(), 0, 1e-12);
}

TEST(Nurbs, RationalArcIsAnExactCircleWithCurvatureOneOverRadius) {
  const double r = 40.0;
  const NurbsSurface s = QuarterCylinder(r, 30.0);
  ValidateNurbs(s, "cyl");
  NurbsPatch patch(s, "cyl");
  for (int k = 0; k <= 20; ++k) {
    const double u = k / 20.0, v = 0.37;
    const SurfaceDerivatives d = EvaluateNurbs(s, u, v);
    const Eigen::Vector2d radial(d.p.x(), d.p.y());
    EXPECT_NEAR(radial.norm(), r, 1e-10) << "u=" << u;
    EXPECT_NEAR(d.p.z(), 0.37 * 30.0, 1e-10);
    EXPECT_NEAR(d.du.dot(Eigen::Vector3d(d.p.x(), d.p.y(), 0)), 0, 1e-8);  // tangent to circle
    const double curvature = d.du.cross(d.duu).norm() / std::pow(d.du.norm(), 3);
    EXPECT_NEAR(curvature, 1.0 / r, 1e-10);
    SurfaceFrame f;
    const Eigen::Vector2d uv(u, v);
    patch.Evaluate(std::span(&uv, 1), std::span(&f, 1));
    // P_u x P_v with u counter-clockwise and v = +z points radially outward.
    EXPECT_NEAR((f.n - Eigen::Vector3d(d.p.x() / r, d.p.y() / r, 0)).norm(), 0, 1e-10);
  }
}

// An independent rational Bezier evaluation: Bernstein polynomials and the quotient rule.
double Bernstein(int n, int i, double t) {
  if (i < 0 || i > n) return 0.0;
  return std::tgamma(n + 1) / (std::tgamma(i + 1) * std::tgamma(n - i + 1)) * std::pow(t, i) *
         std::pow(1 - t, n - i);
}
double BernsteinD(int n, int i, double t, int order) {
  if (order == 0) return Bernstein(n, i, t);
  return n * (BernsteinD(n - 1, i - 1, t, order - 1) - BernsteinD(n - 1, i, t, order - 1));
}

TEST(Nurbs, MatchesRationalBezierWrittenOutByTheQuotientRule) {
  std::mt19937 rng(7);
  std::uniform_real_distribution<double> coord(-50, 50), weight(0.5, 2.0), param(0, 1);
  for (int trial = 0; trial < 20; ++trial) {
    NurbsSurface s;
    s.degree_u = 2 + trial % 2;
    s.degree_v = 3 - trial % 2;
    s.count_u = s.degree_u + 1;
    s.count_v = s.degree_v + 1;
    for (int k = 0; k <= s.degree_u; ++k) s.knots_u.push_back(0);
    for (int k = 0; k <= s.degree_u; ++k) s.knots_u.push_back(1);
    for (int k = 0; k <= s.degree_v; ++k) s.knots_v.push_back(0);
    for (int k = 0; k <= s.degree_v; ++k) s.knots_v.push_back(1);
    for (int k = 0; k < s.count_u * s.count_v; ++k) {
      s.control_points.emplace_back(coord(rng), coord(rng), coord(rng));
      s.weights.push_back(weight(rng));
    }
    const double u = param(rng), v = param(rng);
    // A(k,l) = sum B^(k)(u) B^(l)(v) w P, W(k,l) likewise; then S, S_u, S_v, S_uu, S_uv, S_vv.
    Eigen::Vector3d a[3][3];
    double w[3][3];
    for (int k = 0; k < 3; ++k) {
      for (int l = 0; l < 3; ++l) {
        a[k][l].setZero();
        w[k][l] = 0;
        for (int j = 0; j < s.count_v; ++j) {
          for (int i = 0; i < s.count_u; ++i) {
            const double b = BernsteinD(s.degree_u, i, u, k) * BernsteinD(s.degree_v, j, v, l);
            const int idx = i + s.count_u * j;
            a[k][l] += b * s.weights[idx] * s.control_points[idx];
            w[k][l] += b * s.weights[idx];
          }
        }
      }
    }
    const Eigen::Vector3d S = a[0][0] / w[0][0];
    const Eigen::Vector3d Su = (a[1][0] - w[1][0] * S) / w[0][0];
    const Eigen::Vector3d Sv = (a[0][1] - w[0][1] * S) / w[0][0];
    const Eigen::Vector3d Suu = (a[2][0] - 2 * w[1][0] * Su - w[2][0] * S) / w[0][0];
    const Eigen::Vector3d Svv = (a[0][2] - 2 * w[0][1] * Sv - w[0][2] * S) / w[0][0];
    const Eigen::Vector3d Suv = (a[1][1] - w[1][0] * Sv - w[0][1] * Su - w[1][1] * S) / w[0][0];
    const SurfaceDerivatives d = EvaluateNurbs(s, u, v);
    const double tol = 1e-9 * 1000;  // relative 1e-9 on values of order 100..1000
    EXPECT_NEAR((d.p - S).norm(), 0, tol);
    EXPECT_NEAR((d.du - Su).norm(), 0, tol);
    EXPECT_NEAR((d.dv - Sv).norm(), 0, tol);
    EXPECT_NEAR((d.duu - Suu).norm(), 0, 10 * tol);
    EXPECT_NEAR((d.duv - Suv).norm(), 0, 10 * tol);
    EXPECT_NEAR((d.dvv - Svv).norm(), 0, 10 * tol);
  }
}

// A random clamped knot vector with interior knots, one of them doubled.
std::vector<double> RandomKnots(int count, int degree, std::mt19937& rng) {
  std::vector<double> interior;
  std::uniform_real_distribution<double> t(0.05, 0.95);
  while (static_cast<int>(interior.size()) < count - degree - 1) interior.push_back(t(rng));
  std::sort(interior.begin(), interior.end());
  if (interior.size() >= 3 && degree >= 2) interior[2] = interior[1];  // a double knot
  std::vector<double> k(degree + 1, 0.0);
  k.insert(k.end(), interior.begin(), interior.end());
  k.insert(k.end(), degree + 1, 1.0);
  return k;
}

void ToOcct(const std::vector<double>& flat, TColStd_Array1OfReal*& knots,
            TColStd_Array1OfInteger*& mults) {
  std::vector<double> distinct;
  std::vector<int> m;
  for (double x : flat) {
    if (!distinct.empty() && distinct.back() == x) {
      ++m.back();
    } else {
      distinct.push_back(x);
      m.push_back(1);
    }
  }
  knots = new TColStd_Array1OfReal(1, static_cast<int>(distinct.size()));
  mults = new TColStd_Array1OfInteger(1, static_cast<int>(distinct.size()));
  for (size_t i = 0; i < distinct.size(); ++i) {
    knots->SetValue(static_cast<int>(i) + 1, distinct[i]);
    mults->SetValue(static_cast<int>(i) + 1, m[i]);
  }
}

Eigen::Vector3d E(const gp_Pnt& p) { return {p.X(), p.Y(), p.Z()}; }
Eigen::Vector3d E(const gp_Vec& p) { return {p.X(), p.Y(), p.Z()}; }

TEST(Nurbs, MatchesOpenCascadeOnRandomSurfacesWithInteriorKnotsAndWeights) {
  std::mt19937 rng(11);
  std::uniform_real_distribution<double> coord(-100, 100), weight(0.3, 3.0), param(0, 1);
  for (int trial = 0; trial < 10; ++trial) {
    NurbsSurface s;
    s.degree_u = 1 + trial % 3;
    s.degree_v = 3 - trial % 3;
    s.count_u = s.degree_u + 4 + trial % 2;
    s.count_v = s.degree_v + 3;
    s.knots_u = RandomKnots(s.count_u, s.degree_u, rng);
    s.knots_v = RandomKnots(s.count_v, s.degree_v, rng);
    TColgp_Array2OfPnt poles(1, s.count_u, 1, s.count_v);
    TColStd_Array2OfReal weights(1, s.count_u, 1, s.count_v);
    for (int j = 0; j < s.count_v; ++j) {
      for (int i = 0; i < s.count_u; ++i) {
        const Eigen::Vector3d c(coord(rng), coord(rng), coord(rng));
        const double w = weight(rng);
        s.control_points.push_back(c);
        s.weights.push_back(w);
        poles.SetValue(i + 1, j + 1, gp_Pnt(c.x(), c.y(), c.z()));
        weights.SetValue(i + 1, j + 1, w);
      }
    }
    ValidateNurbs(s, "random");
    TColStd_Array1OfReal *uk, *vk;
    TColStd_Array1OfInteger *um, *vm;
    ToOcct(s.knots_u, uk, um);
    ToOcct(s.knots_v, vk, vm);
    Handle(Geom_BSplineSurface) occt =
        new Geom_BSplineSurface(poles, weights, *uk, *vk, *um, *vm, s.degree_u, s.degree_v);
    delete uk;
    delete vk;
    delete um;
    delete vm;
    for (int k = 0; k < 25; ++k) {
      const double u = k < 2 ? k : param(rng), v = k < 2 ? 1 - k : param(rng);
      gp_Pnt p;
      gp_Vec du, dv, duu, dvv, duv;
      occt->D2(u, v, p, du, dv, duu, dvv, duv);
      const SurfaceDerivatives d = EvaluateNurbs(s, u, v);
      const double scale = 1.0 + E(du).norm() + E(dv).norm();
      EXPECT_NEAR((d.p - E(p)).norm(), 0, 1e-9 * 100) << "trial " << trial;
      EXPECT_NEAR((d.du - E(du)).norm(), 0, 1e-9 * scale * 100);
      EXPECT_NEAR((d.dv - E(dv)).norm(), 0, 1e-9 * scale * 100);
      const double scale2 = 1.0 + E(duu).norm() + E(dvv).norm() + E(duv).norm();
      EXPECT_NEAR((d.duu - E(duu)).norm(), 0, 1e-8 * scale2);
      EXPECT_NEAR((d.dvv - E(dvv)).norm(), 0, 1e-8 * scale2);
      EXPECT_NEAR((d.duv - E(duv)).norm(), 0, 1e-8 * scale2);
    }
  }
}

TEST(Nurbs, GridEvaluationEqualsPointEvaluation) {
  std::mt19937 rng(3);
  NurbsSurface s = QuarterCylinder(10, 5);
  NurbsPatch patch(s, "q");
  const std::vector<double> us = {0, 0.1, 0.5, 0.9, 1}, vs = {0, 0.25, 1};
  std::vector<SurfaceFrame> grid(us.size() * vs.size());
  patch.EvaluateGrid(us, vs, grid);
  for (size_t j = 0; j < vs.size(); ++j) {
    for (size_t i = 0; i < us.size(); ++i) {
      SurfaceFrame f;
      const Eigen::Vector2d uv(us[i], vs[j]);
      patch.Evaluate(std::span(&uv, 1), std::span(&f, 1));
      EXPECT_EQ(f.p, grid[i + us.size() * j].p);
      EXPECT_EQ(f.n, grid[i + us.size() * j].n);
    }
  }
}

void ExpectInvalid(const NurbsSurface& s, const std::string& message) {
  try {
    ValidateNurbs(s, "workpiece.design.patches[0]");
    FAIL() << "expected an error containing: " << message;
  } catch (const Error& e) {
    EXPECT_EQ(e.code(), ErrorCode::kInvalidArgument);
    EXPECT_NE(std::string(e.what()).find(message), std::string::npos) << e.what();
  }
}

TEST(Nurbs, RejectsKnotVectorOfTheWrongLength) {
  NurbsSurface s = Plate();
  s.knots_u = {0, 0, 0.5, 1, 1};
  ExpectInvalid(s,
                "workpiece.design.patches[0].knotsU: has 5 knots, expected countU + degreeU "
                "+ 1 = 4");
}

TEST(Nurbs, RejectsNaNControlPoint) {
  NurbsSurface s = Plate();
  s.control_points[2].y() = std::nan("");
  ExpectInvalid(s, "workpiece.design.patches[0].controlPointsMm[2]: is not finite");
}

TEST(Nurbs, RejectsDecreasingKnots) {
  NurbsSurface s = Plate();
  s.knots_v = {0, 0.5, 0.4, 1};
  ExpectInvalid(s, "knotsV[2]: decreases: 0.4 after 0.5");
}

TEST(Nurbs, RejectsNonPositiveWeight) {
  NurbsSurface s = Plate();
  s.weights = {1, 1, 0, 1};
  ExpectInvalid(s, "weights[2]: is 0, expected a finite weight > 0");
}

TEST(Nurbs, RejectsWrongControlPointCount) {
  NurbsSurface s = Plate();
  s.control_points.pop_back();
  ExpectInvalid(s, "controlPointsMm: has 3 points, expected countU * countV = 4");
}

TEST(Nurbs, RejectsTooFewControlPointsForTheDegree) {
  NurbsSurface s = Plate();
  s.degree_u = 2;
  ExpectInvalid(s, "countU: is 2, expected at least degreeU + 1 = 3");
}

TEST(Nurbs, RejectsDegeneratePatchWithCoincidentControlPoints) {
  NurbsSurface s = Plate();
  for (auto& c : s.control_points) c = {5, 5, 5};
  ExpectInvalid(s, "workpiece.design.patches[0]: is degenerate");
}

TEST(Nurbs, RejectsDegeneratePatchWithCollinearControlPoints) {
  NurbsSurface s = Plate();
  s.control_points = {{0, 0, 0}, {100, 0, 0}, {0, 0, 0}, {100, 0, 0}};
  ExpectInvalid(s, "is degenerate: its surface has no area");
}

TEST(Nurbs, BoundaryOfAPlateIsItsFourEdges) {
  NurbsPatch patch(Plate(), "plate");
  const auto lines = patch.BoundaryPolylines(1.0);
  ASSERT_EQ(lines.size(), 4u);
  std::vector<SurfaceFrame> f(2);
  const std::vector<Eigen::Vector2d> ends = {lines[0].front(), lines[0].back()};
  patch.Evaluate(ends, f);
  EXPECT_NEAR((f[0].p - Eigen::Vector3d(0, 0, 0)).norm(), 0, 1e-12);
  EXPECT_NEAR((f[1].p - Eigen::Vector3d(100, 0, 0)).norm(), 0, 1e-12);
  EXPECT_GE(lines[0].size(), 101u);  // at most 1 mm between vertices along 100 mm
}

TEST(Nurbs, BoundaryLeavesOutACollapsedEdge) {
  NurbsSurface s = Plate();
  s.control_points[2] = s.control_points[3] = {50, 50, 0};  // a triangle: the v = 1 edge is a point
  NurbsPatch patch(s, "triangle");
  EXPECT_EQ(patch.BoundaryPolylines(1.0).size(), 3u);
}

}  // namespace
}  // namespace surfgrind::sim
