// The surfel model against analytic geometry: planes, cylinders and spheres with offset stock
// meshes (tolerance: the mesh's own chordal error, measured from the mesh), tilted stock planes
// (exact normals), the O(h) approximation order, trimming, poles and boundary re-sampling.
#include "surfgrind/sim/surfel/workpiece_model.h"

#include <gtest/gtest.h>

#include <atomic>
#include <cmath>
#include <random>

#include "sim_core/test_shapes.h"
#include "surfgrind/sim/error.h"
#include "surfgrind/sim/surfel/surfel_state.h"

namespace surfgrind::sim {
namespace {

using testing::ChordalError;

// Float storage of points (about 1e-5 mm at 100 mm) and Embree's float ray arithmetic.
constexpr double kFloatTol = 2e-5;

std::shared_ptr<const WorkpieceModel> Build(const NurbsSurface& s, double spacing,
                                            const StockSpec& stock, double e = -1) {
  const NurbsPatch patch(s, "patches[0]");
  const SurfacePatch* p = &patch;
  return BuildWorkpieceModel(std::span(&p, 1), {spacing, e > 0 ? e : spacing / 2}, stock);
}

StockSpec Uniform(double a) { return {StockSpec::Kind::kUniformAllowance, a, nullptr, 5.0}; }
StockSpec Mesh(const TriangleMesh& m, double max = 5.0) {
  return {StockSpec::Kind::kMesh, 0.0, &m, max};
}

TEST(WorkpieceModel, SamplesThePlateExampleOnAQuarterMillimetreGrid) {
  const auto m = Build(testing::Plate(), 0.25, Uniform(0.2));
  ASSERT_EQ(m->patches.size(), 1u);
  EXPECT_EQ(m->patches[0].grid_nu, 401);  // 100 mm / 0.25 mm + 1
  EXPECT_EQ(m->patches[0].grid_nv, 201);
  EXPECT_EQ(m->grid_surfel_count, 401u * 201u);
  double area = 0;
  for (size_t i = 0; i < m->size(); ++i) {
    area += m->area_mm2[i];
    EXPECT_FLOAT_EQ(m->d0_mm[i], 0.2f);
    EXPECT_NEAR((m->n_W[i] - Eigen::Vector3f::UnitZ()).norm(), 0, 1e-6);
  }
  EXPECT_NEAR(area, 5000.0, 5000.0 * 1e-5);  // trapezoid weights integrate a plane exactly
  // Grid neighbours are explicit and 0.25 mm apart.
  for (size_t i = 0; i < m->grid_surfel_count; ++i) {
    for (int32_t j : m->neighbours[i]) {
      if (j >= 0) {
        EXPECT_NEAR((m->p_WB[j] - m->p_WB[i]).norm(), 0.25, 1e-4);
      }
    }
  }
  EXPECT_EQ(m->no_hit_count, 0u);
}

TEST(WorkpieceModel, InsertsBoundarySurfelsOfRadiusEAlongEveryEdgeAtIntervalE) {
  const double e = 0.1;
  const auto m = Build(testing::Plate(20, 10), 0.5, Uniform(0.2), e);
  const auto& pi = m->patches[0];
  ASSERT_GT(pi.boundary_count, 0u);
  // Boundary surfels and grid surfels together cover each edge at most e apart.
  std::vector<double> bottom;  // x of every surfel on the edge y = 0
  for (size_t i = 0; i < m->size(); ++i) {
    const Eigen::Vector3f p = m->p_WB[i];
    const double dist = std::min<double>({p.x(), 20.0 - p.x(), p.y(), 10.0 - p.y()});
    if (m->kind[i] == SurfelKind::kBoundary) {
      EXPECT_NEAR(dist, 0.0, kFloatTol) << "a boundary surfel must lie on the boundary";
      EXPECT_FLOAT_EQ(m->radius_mm[i], static_cast<float>(e));
      EXPECT_EQ(m->area_mm2[i], 0.0f);
    } else {
      // The paper's shrink rule: no grid surfel's disc reaches past the boundary by more than e.
      EXPECT_LE(m->radius_mm[i], std::max(e, dist) + kFloatTol) << "at " << p.transpose();
    }
    if (std::abs(p.y()) < 1e-6) bottom.push_back(p.x());
  }
  std::sort(bottom.begin(), bottom.end());
  ASSERT_FALSE(bottom.empty());
  EXPECT_NEAR(bottom.front(), 0.0, kFloatTol);
  EXPECT_NEAR(bottom.back(), 20.0, kFloatTol);
  for (size_t k = 1; k < bottom.size(); ++k) EXPECT_LE(bottom[k] - bottom[k - 1], e * 1.001);
}

TEST(WorkpieceModel, DisplacesPlaneToParallelStockMeshByTheOffset) {
  const TriangleMesh stock = testing::PlaneMesh(0.3, 0, 0);
  const auto m = Build(testing::Plate(), 1.0, Mesh(stock));
  for (size_t i = 0; i < m->size(); ++i) EXPECT_NEAR(m->d0_mm[i], 0.3, kFloatTol);
  EXPECT_EQ(m->no_hit_count, 0u);
}

TEST(WorkpieceModel, TiltedStockPlaneGivesItsNormalAsTheDisplacedNormal) {
  const double a = 0.2, bx = 0.01, by = -0.004;
  const TriangleMesh stock = testing::PlaneMesh(a, bx, by);
  const auto m = Build(testing::Plate(), 1.0, Mesh(stock));
  const SurfelState s = MakeSurfelState(*m);
  const Eigen::Vector3f expected = Eigen::Vector3f(-bx, -by, 1).normalized();
  for (size_t i = 0; i < m->size(); ++i) {
    const Eigen::Vector3f p = m->p_WB[i];
    EXPECT_NEAR(s.d_mm[i], a + bx * p.x() + by * p.y(), kFloatTol);
    // Float differences of 1e-5 mm over 1 mm neighbour spacing: about 1e-5 rad.
    EXPECT_NEAR((s.n_WD[i] - expected).norm(), 0, 5e-5)
        << (m->kind[i] == SurfelKind::kBoundary ? "boundary" : "grid") << " surfel at "
        << p.transpose();
  }
}

TEST(WorkpieceModel, DisplacesCylinderToOffsetMeshWithinTheMeshChordalError) {
  const double r = 30, delta = 0.5;
  const TriangleMesh stock = testing::CylinderMesh(r + delta, -10, 50, 180);
  const double chord = ChordalError(stock, r + delta, true);
  ASSERT_GT(chord, 1e-4);  // the bound below is not trivially tight
  const auto m = Build(testing::HalfCylinder(r, 40), 0.5, Mesh(stock));
  EXPECT_EQ(m->no_hit_count, 0u);
  double lo = 1e9, hi = -1e9;
  for (size_t i = 0; i < m->size(); ++i) {
    const Eigen::Vector3f p = m->p_WB[i];
    EXPECT_NEAR(std::hypot(p.x(), p.y()), r, kFloatTol);
    lo = std::min<double>(lo, m->d0_mm[i]);
    hi = std::max<double>(hi, m->d0_mm[i]);
  }
  EXPECT_GE(lo, delta - chord - kFloatTol);
  EXPECT_LE(hi, delta + kFloatTol);
  EXPECT_GT(hi - lo, 0.5 * chord);  // the facets are resolved, not averaged away
}

TEST(WorkpieceModel, DisplacesSphereToOffsetIcosphereWithinTheMeshChordalError) {
  const double r = 20, delta = 0.3;
  const TriangleMesh stock = testing::IcosphereMesh(r + delta, 5);
  const double chord = ChordalError(stock, r + delta, false);
  const auto m = Build(testing::Sphere(r), 0.5, Mesh(stock));
  EXPECT_EQ(m->no_hit_count, 0u);
  for (size_t i = 0; i < m->size(); ++i) {
    const Eigen::Vector3f p = m->p_WB[i];
    EXPECT_NEAR(p.norm(), r, kFloatTol);
    EXPECT_NEAR((m->n_W[i] - p.normalized()).norm(), 0, 1e-4) << "outward normal at a pole too";
    EXPECT_GE(m->d0_mm[i], delta - chord - kFloatTol);
    EXPECT_LE(m->d0_mm[i], delta + kFloatTol);
  }
}

TEST(WorkpieceModel, MergesEachPoleOfASphereIntoOneSurfel) {
  const double r = 10;
  const auto m = Build(testing::Sphere(r), 0.5, Uniform(0.1));
  int north = 0, south = 0;
  for (size_t i = 0; i < m->grid_surfel_count; ++i) {
    if ((m->p_WB[i] - Eigen::Vector3f(0, 0, r)).norm() < 1e-4) ++north;
    if ((m->p_WB[i] - Eigen::Vector3f(0, 0, -r)).norm() < 1e-4) ++south;
  }
  EXPECT_EQ(north, 1);
  EXPECT_EQ(south, 1);
  // The sampled area approximates the sphere's.
  double area = 0;
  for (float a : m->area_mm2) area += a;
  EXPECT_NEAR(area, 4 * M_PI * r * r, 4 * M_PI * r * r * 2e-3);
}

TEST(WorkpieceModel, ApproximationErrorShrinksLinearlyWithSpacing) {
  // Distance from exact sphere points to the nearest surfel: the point set is a piecewise
  // constant approximant, so it is O(h) (paper, "Surface discretization").
  const double r = 10;
  std::mt19937 rng(5);
  std::normal_distribution<double> g;
  std::vector<Eigen::Vector3f> probes;
  for (int k = 0; k < 1500; ++k) {
    probes.push_back((r * Eigen::Vector3d(g(rng), g(rng), g(rng)).normalized()).cast<float>());
  }
  std::vector<double> err;
  for (double h : {2.0, 1.0, 0.5}) {
    const auto m = Build(testing::Sphere(r), h, Uniform(0.1));
    double worst = 0;
    for (const auto& q : probes) {
      float best = INFINITY;
      for (const auto& p : m->p_WB) best = std::min(best, (p - q).squaredNorm());
      worst = std::max(worst, std::sqrt(static_cast<double>(best)));
    }
    err.push_back(worst);
    EXPECT_LT(worst, h) << "no point of the surface is a whole spacing from a surfel";
  }
  for (size_t k = 1; k < err.size(); ++k) {
    const double order = std::log2(err[k - 1] / err[k]);
    EXPECT_GT(order, 0.75) << "h=" << k;
    EXPECT_LT(order, 1.35);
  }
}

TEST(WorkpieceModel, SpacesSamplesByArcLengthUnderANonUniformParametrization) {
  // x(u) = 100 u^3: equal parameter steps would be 0.0003 mm apart at one end and 3 mm at the
  // other.
  NurbsSurface s;
  s.degree_u = 3;
  s.degree_v = 1;
  s.count_u = 4;
  s.count_v = 2;
  s.knots_u = {0, 0, 0, 0, 1, 1, 1, 1};
  s.knots_v = {0, 0, 1, 1};
  s.control_points = {{0, 0, 0},  {0, 0, 0},  {0, 0, 0},  {100, 0, 0},
                      {0, 10, 0}, {0, 10, 0}, {0, 10, 0}, {100, 10, 0}};
  // A cubic with three coincident control points is still a valid surface (no zero area).
  const double h = 1.0;
  const auto m = Build(s, h, Uniform(0.1));
  double lo = 1e9, hi = 0;
  for (size_t i = 0; i < m->grid_surfel_count; ++i) {
    const int32_t j = m->neighbours[i][1];  // +u
    if (j < 0) continue;
    const double d = (m->p_WB[j] - m->p_WB[i]).norm();
    lo = std::min(lo, d);
    hi = std::max(hi, d);
  }
  EXPECT_LE(hi, 1.1 * h);
  EXPECT_GE(lo, 0.5 * h);
}

TEST(WorkpieceModel, FlagsAndCountsSurfelsWithNoStockNeverAsZero) {
  // Stock covers only x < 50 of the 100 mm plate.
  const TriangleMesh stock = testing::PlaneMesh(0.2, 0, 0, -10, 50.0, -10, 60);
  const auto m = Build(testing::Plate(), 1.0, Mesh(stock));
  size_t expected = 0;
  for (size_t i = 0; i < m->size(); ++i) {
    if (m->p_WB[i].x() > 50.0f + 1e-4f) {
      ++expected;
      EXPECT_TRUE(std::isnan(m->d0_mm[i]));
    } else if (m->p_WB[i].x() < 50.0f - 1e-4f) {
      EXPECT_NEAR(m->d0_mm[i], 0.2, kFloatTol);
    }
  }
  EXPECT_GE(m->no_hit_count, expected);
  EXPECT_LE(m->no_hit_count, expected + 60);  // the x = 50 column may go either way
  const SurfelState s = MakeSurfelState(*m);
  size_t flagged = 0;
  for (uint8_t f : s.flags) flagged += (f & kFlagNoStock) != 0;
  EXPECT_EQ(flagged, m->no_hit_count);
}

TEST(WorkpieceModel, IgnoresStockBeyondTheMaximumAllowance) {
  const TriangleMesh stock = testing::PlaneMesh(6.0, 0, 0);
  const auto m = Build(testing::Plate(), 2.0, Mesh(stock, 5.0));
  EXPECT_EQ(m->no_hit_count, m->size());
  const auto wider = Build(testing::Plate(), 2.0, Mesh(stock, 7.0));
  EXPECT_EQ(wider->no_hit_count, 0u);
}

TEST(WorkpieceModel, StockBelowTheDesignGivesANegativeDisplacement) {
  const TriangleMesh stock = testing::PlaneMesh(-0.1, 0, 0);
  const auto m = Build(testing::Plate(), 2.0, Mesh(stock));
  for (float d : m->d0_mm) EXPECT_NEAR(d, -0.1, kFloatTol);
}

TEST(WorkpieceModel, NearestStockWinsAndATieGoesToTheStockSide) {
  TriangleMesh two = testing::PlaneMesh(0.3, 0, 0);
  const TriangleMesh below = testing::PlaneMesh(-0.2, 0, 0);
  for (auto t : below.triangles) {
    for (auto& k : t) k += 4;
    two.triangles.push_back(t);
  }
  two.vertices_mm.insert(two.vertices_mm.end(), below.vertices_mm.begin(), below.vertices_mm.end());
  const auto m = Build(testing::Plate(), 2.0, Mesh(two));
  for (float d : m->d0_mm) EXPECT_NEAR(d, -0.2, kFloatTol);
  TriangleMesh tie = testing::PlaneMesh(0.25, 0, 0);
  const TriangleMesh tie_below = testing::PlaneMesh(-0.25, 0, 0);
  for (auto t : tie_below.triangles) {
    for (auto& k : t) k += 4;
    tie.triangles.push_back(t);
  }
  tie.vertices_mm.insert(tie.vertices_mm.end(), tie_below.vertices_mm.begin(),
                         tie_below.vertices_mm.end());
  const auto mt = Build(testing::Plate(), 2.0, Mesh(tie));
  for (float d : mt->d0_mm) EXPECT_NEAR(d, 0.25, kFloatTol);
}

// Dents the model's state by `depth` (mm, a paraboloid of radius r about `centre`), updates the
// displaced normals of the dented surfels locally (with stamps or without), and requires every
// normal to equal a full recompute's; returns how many surfels were dented.
size_t DentAndCompareWithAFullRecompute(const WorkpieceModel& m, const Eigen::Vector3f& centre,
                                        float r, float depth, bool stamped) {
  SurfelState local = MakeSurfelState(m);
  std::vector<uint32_t> changed;
  for (uint32_t i = 0; i < m.size(); ++i) {
    const float r2 = (m.p_WB[i] - centre).squaredNorm() / (r * r);
    if (r2 < 1) {
      local.d_mm[i] -= depth * (1 - r2);
      changed.push_back(i);
    }
  }
  std::vector<uint32_t> scratch;
  NormalStamps stamps;
  if (stamped) {
    UpdateDisplacedNormals(m, local, changed, scratch, stamps);
  } else {
    UpdateDisplacedNormals(m, local, changed, scratch);
  }
  SurfelState full = local;
  ComputeDisplacedNormals(m, full);
  size_t tilted = 0;
  for (size_t i = 0; i < m.size(); ++i) {
    EXPECT_EQ(local.n_WD[i], full.n_WD[i]) << "surfel " << i;
    tilted += full.n_WD[i].z() < 0.99999f;
  }
  EXPECT_GT(tilted, changed.size() / 2);  // the dent really tilts the normals
  return changed.size();
}

TEST(WorkpieceModel, LocalNormalUpdateEqualsAFullRecompute) {
  const auto m = Build(testing::Plate(20, 10), 0.5, Uniform(0.2), 0.2);
  // Touches the x = 0 edge.
  EXPECT_GT(DentAndCompareWithAFullRecompute(*m, {2, 3, 0}, 3, 0.05f, false), 0u);
}

TEST(WorkpieceModel, StampedNormalUpdateOfALongListEqualsAFullRecompute) {
  // The stamped update (each surfel once) hands a long list to every core: the result must be
  // the full recompute's, bit for bit. 100 x 50 mm at 0.25 mm, a dent over 20,000 surfels, past
  // the serial path's limit.
  const auto m = Build(testing::Plate(100, 50), 0.25, Uniform(0.2), 0.25);
  EXPECT_GT(DentAndCompareWithAFullRecompute(*m, {40, 25, 0}, 20, 0.15f, true), 20000u);
}

// A disc of radius 10 in the plane z = 0, given as a trimmed square (test-only patch).
class DiscPatch final : public SurfacePatch {
 public:
  ParamBox Domain() const override { return {-10, 10, -10, 10}; }
  void Evaluate(std::span<const Eigen::Vector2d> uv, std::span<SurfaceFrame> out) const override {
    testing::EvaluateXyPlane(uv, out);
  }
  bool IsTrimmed() const override { return true; }
  bool Contains(double u, double v) const override { return u * u + v * v <= 100.0; }
  std::vector<std::vector<Eigen::Vector2d>> BoundaryPolylines(double step) const override {
    const int n = static_cast<int>(std::ceil(2 * M_PI * 10 / step));
    std::vector<Eigen::Vector2d> loop;
    for (int k = 0; k <= n; ++k) {
      loop.emplace_back(10 * std::cos(2 * M_PI * k / n), 10 * std::sin(2 * M_PI * k / n));
    }
    return {loop};
  }
  std::string Name() const override { return "disc"; }
};

TEST(WorkpieceModel, TrimmedFaceKeepsNoSampleOutsideItsTrim) {
  const DiscPatch disc;
  const SurfacePatch* p = &disc;
  const double e = 0.2;
  const auto m = BuildWorkpieceModel(std::span(&p, 1), {0.5, e}, Uniform(0.1));
  size_t boundary = 0;
  for (size_t i = 0; i < m->size(); ++i) {
    const double rad = m->p_WB[i].head<2>().norm();
    EXPECT_LE(rad, 10.0 + kFloatTol);
    if (m->kind[i] == SurfelKind::kBoundary) {
      ++boundary;
      EXPECT_NEAR(rad, 10.0, 1e-3);  // on the circle (the polyline's chord error is e/4 ...)
    } else {
      EXPECT_LE(m->radius_mm[i], std::max(e, 10.0 - rad) + 0.05);  // shrunk near the trim
    }
  }
  // 2 pi 10 / e placements, a few coinciding with grid samples.
  EXPECT_NEAR(static_cast<double>(boundary), 2 * M_PI * 10 / e, 10);
  double area = 0;
  for (float a : m->area_mm2) area += a;
  EXPECT_NEAR(area, M_PI * 100, M_PI * 100 * 0.05);  // the grid cells that lie inside
}

// A 20 x 20 mm square plate with a round hole of radius 4 (test-only, exact Contains).
class HolePatch final : public SurfacePatch {
 public:
  ParamBox Domain() const override { return {-10, 10, -10, 10}; }
  void Evaluate(std::span<const Eigen::Vector2d> uv, std::span<SurfaceFrame> out) const override {
    DiscPatch().Evaluate(uv, out);
  }
  bool IsTrimmed() const override { return true; }
  bool Contains(double u, double v) const override {
    ++calls;
    return u * u + v * v >= 16.0;
  }
  std::vector<std::vector<Eigen::Vector2d>> BoundaryPolylines(double step) const override {
    std::vector<std::vector<Eigen::Vector2d>> lines;
    const Eigen::Vector2d c[5] = {{-10, -10}, {10, -10}, {10, 10}, {-10, 10}, {-10, -10}};
    for (int k = 0; k < 4; ++k) lines.push_back({c[k], c[k + 1]});
    const int n = static_cast<int>(std::ceil(2 * M_PI * 4 / step));
    std::vector<Eigen::Vector2d> hole;
    for (int k = 0; k <= n; ++k) {
      hole.emplace_back(4 * std::cos(-2 * M_PI * k / n), 4 * std::sin(-2 * M_PI * k / n));
    }
    lines.push_back(hole);
    return lines;
  }
  std::string Name() const override { return "holed plate"; }
  mutable std::atomic<int> calls{0};
};

TEST(WorkpieceModel, KeepsExactlyTheGridSamplesOutsideAHole) {
  const HolePatch plate;
  const SurfacePatch* p = &plate;
  const double h = 0.25;
  const auto m = BuildWorkpieceModel(std::span(&p, 1), {h, 0.1}, Uniform(0.1));
  // A flat, uniformly parametrised square: the arc-length grid is the uniform 81 x 81 grid.
  ASSERT_EQ(m->patches[0].grid_nu, 81);
  size_t expected = 0;
  for (int j = 0; j < 81; ++j) {
    for (int i = 0; i < 81; ++i) {
      const double u = -10 + 20.0 * i / 80, v = -10 + 20.0 * j / 80;
      expected += u * u + v * v >= 16.0;
    }
  }
  EXPECT_EQ(m->grid_surfel_count, expected);
  for (int j = 0; j < 81; ++j) {
    for (int i = 0; i < 81; ++i) {
      const double u = -10 + 20.0 * i / 80, v = -10 + 20.0 * j / 80;
      if (u * u + v * v < 16.0) continue;
      bool found = false;
      for (size_t k = 0; k < m->grid_surfel_count && !found; ++k) {
        found = (m->p_WB[k] - Eigen::Vector3f(u, v, 0)).norm() < 1e-4f;
      }
      if (!found) ADD_FAILURE() << "missing " << u << " " << v;
    }
  }
  for (size_t i = 0; i < m->size(); ++i) {
    EXPECT_GE(m->p_WB[i].head<2>().norm(), 4.0 - 1e-3) << "no surfel in the hole";
  }
  // The classifier is asked near the trim and once per run, not once per sample.
  EXPECT_LT(plate.calls.load(), 81 * 81 / 3);
}

// A patch whose every point is the same: a sliver face as CAD exports sometimes hold.
class PointPatch final : public SurfacePatch {
 public:
  ParamBox Domain() const override { return {0, 1, 0, 1}; }
  void Evaluate(std::span<const Eigen::Vector2d> uv, std::span<SurfaceFrame> out) const override {
    for (size_t k = 0; k < uv.size(); ++k) out[k] = SurfaceFrame{};
  }
  std::vector<std::vector<Eigen::Vector2d>> BoundaryPolylines(double) const override { return {}; }
  std::string Name() const override { return "face 7 (sliver)"; }
};

TEST(WorkpieceModel, LeavesOutAndReportsAPatchWithoutArea) {
  const NurbsPatch plate(testing::Plate(10, 10), "patches[0]");
  const PointPatch sliver;
  const SurfacePatch* both[] = {&plate, &sliver};
  const auto m = BuildWorkpieceModel(both, {1.0, 0.5}, Uniform(0.1));
  ASSERT_EQ(m->skipped_patches.size(), 1u);
  EXPECT_NE(m->skipped_patches[0].find("face 7 (sliver): is degenerate"), std::string::npos)
      << m->skipped_patches[0];
  EXPECT_EQ(m->patches[1].grid_count, 0u);
  EXPECT_EQ(m->grid_surfel_count, 11u * 11u);
  const SurfacePatch* only[] = {&sliver};
  try {
    BuildWorkpieceModel(only, {1.0, 0.5}, Uniform(0.1));
    FAIL();
  } catch (const Error& e) {
    EXPECT_EQ(e.where(), "design");
    EXPECT_NE(e.reason().find("has no patch that can be sampled"), std::string::npos);
  }
}

TEST(WorkpieceModel, RefusesASpacingThatWouldMakeTooManySurfels) {
  const NurbsPatch patch(testing::Plate(), "patches[0]");
  const SurfacePatch* p = &patch;
  try {
    BuildWorkpieceModel(std::span(&p, 1), {0.001, 0.0005}, Uniform(0.1));
    FAIL();
  } catch (const Error& e) {
    EXPECT_EQ(e.code(), ErrorCode::kResourceExhausted);
    EXPECT_NE(std::string(e.what()).find("use a larger spacingMm"), std::string::npos);
  }
}

TEST(WorkpieceModel, ASpacingLargerThanThePartKeepsItsCorners) {
  // Neither a degenerate patch nor collapsed "poles": the corners, standing for the whole plate.
  const auto m = Build(testing::Plate(), 1e300, Uniform(0.1));
  EXPECT_EQ(m->grid_surfel_count, 4u);
  EXPECT_TRUE(m->skipped_patches.empty());
  double area = 0;
  for (float a : m->area_mm2) area += a;
  EXPECT_NEAR(area, 5000.0, 5000.0 * 1e-5);
}

TEST(WorkpieceModel, RejectsNonPositiveSpacing) {
  const NurbsPatch patch(testing::Plate(), "patches[0]");
  const SurfacePatch* p = &patch;
  for (double h : {0.0, -1.0, std::nan("")}) {
    try {
      BuildWorkpieceModel(std::span(&p, 1), {h, 0.1}, Uniform(0.1));
      FAIL();
    } catch (const Error& e) {
      EXPECT_EQ(e.code(), ErrorCode::kInvalidArgument);
      EXPECT_EQ(e.where(), "sampling.spacingMm");
      EXPECT_NE(e.reason().find("expected > 0"), std::string::npos);
    }
  }
}

}  // namespace
}  // namespace surfgrind::sim
