// Tests of the contact-wheel solver against closed forms (Hertz point and line contact, the
// oedometric thin-layer limit, Winkler) and against the measured layer table of
// shared/notes/process-models.md section 2.5.
#include "surfgrind/sim/contact/contact_solver.h"

#include "surfgrind/sim/vector_isa.h"

#include <gtest/gtest.h>

#include <atomic>
#include <bit>
#include <cmath>
#include <cstdlib>
#include <limits>
#include <new>
#include <numbers>
#include <string>
#include <utility>
#include <vector>

// Counting replacements of the global allocation functions (for the no-allocation test). g++
// cannot see that these new/delete pairs are matched (malloc/free inside).
#pragma GCC diagnostic ignored "-Wmismatched-new-delete"
namespace {
std::atomic<long> g_news{0};
}  // namespace

void* operator new(std::size_t size) {
  g_news.fetch_add(1, std::memory_order_relaxed);
  if (void* ptr = std::malloc(size ? size : 1)) return ptr;
  throw std::bad_alloc();
}
void* operator new[](std::size_t size) {
  g_news.fetch_add(1, std::memory_order_relaxed);
  if (void* ptr = std::malloc(size ? size : 1)) return ptr;
  throw std::bad_alloc();
}
void operator delete(void* ptr) noexcept { std::free(ptr); }
void operator delete[](void* ptr) noexcept { std::free(ptr); }
void operator delete(void* ptr, std::size_t) noexcept { std::free(ptr); }
void operator delete[](void* ptr, std::size_t) noexcept { std::free(ptr); }

namespace surfgrind::sim {
namespace {

constexpr double kPi = std::numbers::pi;

double Estar(const WheelSpec& w) {
  return w.youngs_modulus_mpa / (1 - w.poisson_ratio * w.poisson_ratio);
}

// A grid of n x m cells with a cell centred on the origin.
ContactGrid CenteredGrid(int nx, int ny, double dx, double dy) {
  ContactGrid g;
  g.nx = nx;
  g.ny = ny;
  g.dx_mm = dx;
  g.dy_mm = dy;
  g.x0_mm = -(nx / 2 + 0.5) * dx;
  g.y0_mm = -(ny / 2 + 0.5) * dy;
  return g;
}

double CellX(const ContactGrid& g, int i) { return g.x0_mm + (i + 0.5) * g.dx_mm; }
double CellY(const ContactGrid& g, int j) { return g.y0_mm + (j + 0.5) * g.dy_mm; }

// A flat, very wide wheel: the gap is then (x^2 / 2e6), negligible.
WheelSpec FlatWheel(ContactModel model, double e = 6, double nu = 0.45, double t = 20) {
  WheelSpec w;
  w.radius_mm = 1e6;
  w.width_mm = 1e4;
  w.edge_radius_mm = 0;
  w.youngs_modulus_mpa = e;
  w.poisson_ratio = nu;
  w.rubber_thickness_mm = t;
  w.model = model;
  return w;
}

// Height field of a sphere cap of radius rs (its top at z = 0).
std::vector<float> SphereCap(const ContactGrid& g, double rs) {
  std::vector<float> h(static_cast<size_t>(g.nx) * g.ny);
  for (int j = 0; j < g.ny; ++j)
    for (int i = 0; i < g.nx; ++i) {
      const double x = CellX(g, i), y = CellY(g, j);
      h[i + g.nx * j] = static_cast<float>(-(x * x + y * y) / (2 * rs));
    }
  return h;
}

// The edge of a square-root pressure profile by sub-cell interpolation: p^2 is linear in the
// distance near a smooth contact edge; extrapolate it from the last two loaded cells.
// p(k) is the profile at cell k = 0, 1, ... outward from the centre; returns the edge in cells.
template <typename F>
double EdgeInCells(F p, int count) {
  int last = 0;
  while (last + 1 < count && p(last + 1) > 0) ++last;
  if (last == 0) return 0.5;
  const double a = p(last - 1), b = p(last);
  return last + b * b / (a * a - b * b);
}

// Semi-axis along x and y of the contact around the centre cell (ic, jc), averaged over +- sides.
double ContactRadius(const std::vector<float>& p, const ContactGrid& g, int ic, int jc) {
  auto at = [&](int i, int j) -> double { return p[i + g.nx * j]; };
  const double xp = EdgeInCells([&](int k) { return at(ic + k, jc); }, g.nx - ic);
  const double xm = EdgeInCells([&](int k) { return at(ic - k, jc); }, ic + 1);
  const double yp = EdgeInCells([&](int k) { return at(ic, jc + k); }, g.ny - jc);
  const double ym = EdgeInCells([&](int k) { return at(ic, jc - k); }, jc + 1);
  return 0.25 * ((xp + xm) * g.dx_mm + (yp + ym) * g.dy_mm);
}

struct HertzPoint {
  double a, p0, delta;
};
HertzPoint Hertz(double force, double rs, double estar) {
  const double a = std::cbrt(3 * force * rs / (4 * estar));
  return {a, 3 * force / (2 * kPi * a * a), a * a / rs};
}

TEST(ContactSolver, WheelGapFollowsTheCylinderAndTheEdgeRound) {
  WheelSpec w;
  w.radius_mm = 50;
  w.width_mm = 20;
  w.edge_radius_mm = 3;
  EXPECT_DOUBLE_EQ(WheelGap(w, 0, 0), 0);
  EXPECT_NEAR(WheelGap(w, 3, 0), 50 - std::sqrt(2500.0 - 9), 1e-12);
  EXPECT_NEAR(WheelGap(w, 0, 8.5), 3 - std::sqrt(9 - 1.5 * 1.5), 1e-12);
  EXPECT_NEAR(WheelGap(w, 3, -8.5), 50 - std::sqrt(2500.0 - 9) + 3 - std::sqrt(9 - 2.25), 1e-12);
  EXPECT_TRUE(std::isinf(WheelGap(w, 0, 10)));
  EXPECT_TRUE(std::isinf(WheelGap(w, 50, 0)));
  EXPECT_TRUE(std::isinf(WheelGap(w, std::nan(""), 0)));
}

// On a 64 x 64 grid and on an odd one (63 x 61: a cell count that is no multiple of the
// solver's four-lane passes).
TEST(ContactSolver, HalfSpaceSphereMatchesHertzUnderForceAndPositionControl) {
  const WheelSpec w = FlatWheel(ContactModel::kHalfSpace);
  const double rs = 75, force = 20;
  const HertzPoint hz = Hertz(force, rs, Estar(w));  // a = 5.31 mm, p0 = 0.339 MPa
  for (const auto& [nx, ny] : {std::pair{64, 64}, std::pair{63, 61}}) {
    SCOPED_TRACE(std::to_string(nx) + " x " + std::to_string(ny));
    const ContactGrid g = CenteredGrid(nx, ny, 0.25, 0.25);
    const int ic = nx / 2, jc = ny / 2;  // the cell on the sphere's axis
    ContactSolver solver(w, g);
    const auto h = SphereCap(g, rs);
    const std::vector<uint8_t> mask(h.size(), 1);
    std::vector<float> p(h.size());

    const ContactResult fr = solver.SolveForce(h, mask, force, p);
    ASSERT_TRUE(fr.converged);
    EXPECT_NEAR(fr.force_n, force, 1e-6 * force);
    EXPECT_NEAR(fr.max_pressure_mpa / hz.p0, 1, 0.01);
    EXPECT_NEAR(ContactRadius(p, g, ic, jc) / hz.a, 1, 0.02);
    EXPECT_NEAR(std::sqrt(fr.contact_cells * g.cell_area_mm2() / kPi) / hz.a, 1, 0.02);
    EXPECT_NEAR(fr.approach_mm / hz.delta, 1, 0.01);
    double sum = 0;
    for (float v : p) sum += v;
    EXPECT_NEAR(sum * g.cell_area_mm2(), fr.force_n, 1e-5 * force);

    const ContactResult pr = solver.SolvePosition(h, mask, hz.delta, p);
    ASSERT_TRUE(pr.converged);
    EXPECT_NEAR(pr.force_n / force, 1, 0.01);
    EXPECT_DOUBLE_EQ(pr.approach_mm, hz.delta);
    std::printf(
        "[hertz sphere %d x %d] p0 err %+.3f%%  a err %+.3f%% (interp)  delta err %+.3f%%  "
        "F(delta_H) err %+.3f%%  iterations %d\n",
        nx, ny, 100 * (fr.max_pressure_mpa / hz.p0 - 1),
        100 * (ContactRadius(p, g, ic, jc) / hz.a - 1), 100 * (fr.approach_mm / hz.delta - 1),
        100 * (pr.force_n / force - 1), fr.iterations);
  }
}

// Mid-width profile of a long cylinder contact: p0 and a against 2-D Hertz with the load per
// length P' measured from the same profile.
void CheckLineContact(ContactModel model, double thickness) {
  WheelSpec w;
  w.radius_mm = 50;
  w.width_mm = 200;
  w.edge_radius_mm = 0;
  w.youngs_modulus_mpa = 6;
  w.poisson_ratio = 0.45;
  w.rubber_thickness_mm = thickness;
  w.model = model;
  const ContactGrid g = CenteredGrid(64, 128, 0.2, 0.5);  // 12.8 x 64 mm of a 200 mm face
  ContactSolver solver(w, g);
  const std::vector<float> h(static_cast<size_t>(g.nx) * g.ny, 0.0f);
  const std::vector<uint8_t> mask(h.size(), 1);
  std::vector<float> p(h.size());
  const ContactResult res = solver.SolveForce(h, mask, 64, p);
  ASSERT_TRUE(res.converged);
  const int jc = 64, ic = 32;
  double p_line = 0, p0 = 0;
  for (int i = 0; i < g.nx; ++i) {
    p_line += p[i + g.nx * jc] * g.dx_mm;
    p0 = std::max(p0, static_cast<double>(p[i + g.nx * jc]));
  }
  const double es = Estar(w);
  const double p0_h = std::sqrt(p_line * es / (kPi * w.radius_mm));
  const double a_h = std::sqrt(4 * p_line * w.radius_mm / (kPi * es));
  auto row = [&](int i) -> double { return p[i + g.nx * jc]; };
  const double a = 0.5 * g.dx_mm *
                   (EdgeInCells([&](int k) { return row(ic + k); }, g.nx - ic) +
                    EdgeInCells([&](int k) { return row(ic - k); }, ic + 1));
  EXPECT_NEAR(p0 / p0_h, 1, 0.03);
  EXPECT_NEAR(a / a_h, 1, 0.03);
  std::printf(
      "[hertz line, model %d, t %.0f] P' %.4f N/mm  p0 err %+.3f%%  a err %+.3f%%  "
      "iterations %d\n",
      static_cast<int>(model), thickness, p_line, 100 * (p0 / p0_h - 1), 100 * (a / a_h - 1),
      res.iterations);
}

TEST(ContactSolver, HalfSpaceCylinderMidWidthMatchesHertzLineContact) {
  CheckLineContact(ContactModel::kHalfSpace, 20);
}

TEST(ContactSolver, ThickLayerCylinderMidWidthMatchesHertzLineContact) {
  CheckLineContact(ContactModel::kElasticLayer, 200);
}

TEST(ContactSolver, LayerRaisesPeakPressureAsInTheMeasuredTable) {
  // process-models.md section 2.5: sphere R = 75, F = 20 N, E = 6 MPa, nu = 0.45.
  struct Row {
    double t, p0_ratio, a_ratio;
  };
  const Row rows[] = {
      {30, 1.003, 1.003}, {15, 1.018, 0.997}, {10, 1.055, 0.980}, {5, 1.264, 0.913}};
  const double rs = 75, force = 20;
  const ContactGrid g = CenteredGrid(64, 64, 0.25, 0.25);
  const auto h = SphereCap(g, rs);
  const std::vector<uint8_t> mask(h.size(), 1);
  std::vector<float> p(h.size());
  for (const Row& row : rows) {
    const WheelSpec w = FlatWheel(ContactModel::kElasticLayer, 6, 0.45, row.t);
    const HertzPoint hz = Hertz(force, rs, Estar(w));
    ContactSolver solver(w, g);
    const ContactResult res = solver.SolveForce(h, mask, force, p);
    ASSERT_TRUE(res.converged);
    const double p0r = res.max_pressure_mpa / hz.p0;
    const double ar = ContactRadius(p, g, 32, 32) / hz.a;
    EXPECT_NEAR(p0r, row.p0_ratio, 0.015 * row.p0_ratio) << "t = " << row.t;
    EXPECT_NEAR(ar, row.a_ratio, 0.015 * row.a_ratio) << "t = " << row.t;
    std::printf("[layer t %4.0f] p0/p0H %.4f (table %.3f)  a/aH %.4f (table %.3f)  iters %d\n",
                row.t, p0r, row.p0_ratio, ar, row.a_ratio, res.iterations);
  }
}

TEST(ContactSolver, LayerTendsToTheHalfSpaceWhenThickAndToTheOedometricModulusWhenThin) {
  // Thick: a 10 m layer under a Hertz sphere gives the half-space pressure.
  {
    const ContactGrid g = CenteredGrid(64, 64, 0.25, 0.25);
    const auto h = SphereCap(g, 75);
    const std::vector<uint8_t> mask(h.size(), 1);
    std::vector<float> p_layer(h.size()), p_hs(h.size());
    ContactSolver layer(FlatWheel(ContactModel::kElasticLayer, 6, 0.45, 1e4), g);
    ContactSolver half(FlatWheel(ContactModel::kHalfSpace, 6, 0.45), g);
    const ContactResult rl = layer.SolvePosition(h, mask, 0.3, p_layer);
    const ContactResult rh = half.SolvePosition(h, mask, 0.3, p_hs);
    EXPECT_NEAR(rl.force_n / rh.force_n, 1, 2e-3);
    EXPECT_NEAR(rl.max_pressure_mpa / rh.max_pressure_mpa, 1, 2e-3);
  }
  // Thin: a uniform interference over a region much wider than t gives, away from its border,
  // the oedometric (q = 0) stiffness E (1 - nu) / ((1 + nu)(1 - 2 nu) t) times the interference.
  for (double nu : {0.3, 0.45}) {
    const double t = 1, e = 6, delta = 0.01;
    const ContactGrid g = CenteredGrid(64, 64, 0.5, 0.5);
    const std::vector<float> h(static_cast<size_t>(g.nx) * g.ny, 0.0f);
    const std::vector<uint8_t> mask(h.size(), 1);
    std::vector<float> p(h.size());
    ContactSolver layer(FlatWheel(ContactModel::kElasticLayer, e, nu, t), g);
    const ContactResult res = layer.SolvePosition(h, mask, delta, p);
    ASSERT_TRUE(res.converged);
    const double k_oed = e * (1 - nu) / ((1 + nu) * (1 - 2 * nu) * t);
    EXPECT_NEAR(p[32 + 64 * 32] / (k_oed * delta), 1, 5e-3) << "nu = " << nu;
    std::printf("[thin layer nu %.2f] p_centre / (k_oed delta) = %.5f\n", nu,
                p[32 + 64 * 32] / (k_oed * delta));
  }
}

void EdgeProfile(double edge_radius, std::vector<float>* profile, ContactGrid* grid) {
  WheelSpec w;
  w.radius_mm = 50;
  w.width_mm = 20;
  w.edge_radius_mm = edge_radius;
  w.youngs_modulus_mpa = 6;
  w.poisson_ratio = 0.45;
  w.model = ContactModel::kHalfSpace;
  ContactGrid g = CenteredGrid(64, 64, 0.2, 0.375);  // y covers +-12 mm, beyond the face
  ContactSolver solver(w, g);
  const std::vector<float> h(static_cast<size_t>(g.nx) * g.ny, 0.0f);
  const std::vector<uint8_t> mask(h.size(), 1);
  std::vector<float> p(h.size());
  const ContactResult res = solver.SolveForce(h, mask, 40, p);
  EXPECT_TRUE(res.converged);
  profile->resize(g.ny);
  for (int j = 0; j < g.ny; ++j) (*profile)[j] = p[32 + g.nx * j];
  *grid = g;
}

TEST(ContactSolver, RoundedEdgesMakeThePressureFallOffTowardTheFaceEdges) {
  std::vector<float> prof;
  ContactGrid g;
  EdgeProfile(3, &prof, &g);
  const double centre = prof[g.ny / 2];
  // Over the last r_e (|y| from 7 to 10 mm) the pressure decreases monotonically outward.
  int checked = 0;
  for (int j = g.ny / 2; j + 1 < g.ny; ++j) {
    if (CellY(g, j) < 7) continue;
    EXPECT_LE(prof[j + 1], prof[j]) << "y = " << CellY(g, j);
    ++checked;
  }
  EXPECT_GT(checked, 5);
  double edge = 0;  // the outermost cell on the face, |y| < 10
  for (int j = 0; j < g.ny; ++j)
    if (std::fabs(CellY(g, j)) < 10 && std::fabs(CellY(g, j)) > 9)
      edge = std::max(edge, double(prof[j]));
  EXPECT_LT(edge, 0.5 * centre);
}

TEST(ContactSolver, SharpEdgesOnAHalfSpaceShowTheSingularEdgePeak) {
  // With r_e = 0 the face ends abruptly: the half-space solution has the (grid-dependent,
  // non-physical) edge singularity; the rounded edge above removes it.
  std::vector<float> prof;
  ContactGrid g;
  EdgeProfile(0, &prof, &g);
  const double centre = prof[g.ny / 2];
  double edge = 0;
  for (int j = 0; j < g.ny; ++j)
    if (std::fabs(CellY(g, j)) < 10) edge = std::max(edge, double(prof[j]));
  const int j_last = static_cast<int>((10 - g.y0_mm) / g.dy_mm - 0.5);  // last cell with y < 10
  EXPECT_GT(prof[j_last], centre);
  EXPECT_GT(edge, 1.5 * centre);
}

TEST(ContactSolver, WinklerIsTheOedometricSpringBedExactly) {
  WheelSpec w;
  w.radius_mm = 40;
  w.width_mm = 20;
  w.edge_radius_mm = 2;
  w.youngs_modulus_mpa = 8;
  w.poisson_ratio = 0.4;
  w.rubber_thickness_mm = 12;
  w.model = ContactModel::kWinkler;
  const ContactGrid g = CenteredGrid(48, 40, 0.3, 0.6);
  ContactSolver solver(w, g);
  std::vector<float> h(static_cast<size_t>(g.nx) * g.ny);
  for (size_t c = 0; c < h.size(); ++c) h[c] = static_cast<float>(0.05 * std::sin(0.37 * c));
  std::vector<uint8_t> mask(h.size(), 1);
  mask[100] = 0;
  std::vector<float> p(h.size());
  const double k = 8 * 0.6 / (1.4 * 0.2 * 12);
  const double delta = 0.2;
  const ContactResult res = solver.SolvePosition(h, mask, delta, p);
  double sum_i = 0;
  for (int j = 0; j < g.ny; ++j)
    for (int i = 0; i < g.nx; ++i) {
      const int c = i + g.nx * j;
      const double interference =
          mask[c] ? h[c] + delta - WheelGap(w, CellX(g, i), CellY(g, j)) : -1;
      const double expect = k * std::max(interference, 0.0);
      sum_i += std::max(interference, 0.0);
      EXPECT_NEAR(p[c], expect, 1e-6 * (1 + expect));
    }
  EXPECT_TRUE(res.converged);
  EXPECT_NEAR(res.force_n, k * sum_i * g.cell_area_mm2(), 1e-9 * res.force_n);

  const ContactResult fr = solver.SolveForce(h, mask, 25, p);
  EXPECT_TRUE(fr.converged);
  EXPECT_NEAR(fr.force_n, 25, 25e-6);
}

// A cylinder (sharp-edged face of width w) pressed on a flat by the Winkler bed: the interference
// is delta - x^2 / 2R over |x| < a = sqrt(2 R delta), so F = k w (4/3) a delta and the centre
// pressure is k delta. The grid spans the face exactly (1407 cells, not a multiple of the vector
// width, so the remainder cells are exercised too); the midpoint rule over 0.05 mm cells and the
// parabola for the circle (a / R = 0.06) leave well under 0.5 % on the force and the approach.
TEST(ContactSolver, WinklerCylinderOnAFlatMatchesTheClosedForm) {
  WheelSpec w;
  w.radius_mm = 50;
  w.width_mm = 21;
  w.edge_radius_mm = 0;
  w.youngs_modulus_mpa = 10;
  w.poisson_ratio = 0.45;
  w.rubber_thickness_mm = 20;
  w.model = ContactModel::kWinkler;
  ContactGrid g;
  g.nx = 201;
  g.ny = 7;
  g.dx_mm = 0.05;
  g.dy_mm = w.width_mm / g.ny;
  g.x0_mm = -0.5 * g.nx * g.dx_mm;
  g.y0_mm = -0.5 * w.width_mm;
  const double k = 10 * 0.55 / (1.45 * 0.1 * 20);
  const std::vector<float> h(static_cast<size_t>(g.nx) * g.ny, 0.0f);
  const std::vector<uint8_t> mask(h.size(), 1);
  std::vector<float> p(h.size());
  ContactSolver solver(w, g);
  solver.set_warm_start(true);
  for (double force : {20.0, 35.0, 12.0}) {  // warm starts from above and from below
    const ContactResult r = solver.SolveForce(h, mask, force, p);
    // F = k w (4/3) sqrt(2 R delta) delta, solved for delta.
    const double delta =
        std::pow(3 * force / (4 * k * w.width_mm * std::sqrt(2 * w.radius_mm)), 2.0 / 3);
    const double a = std::sqrt(2 * w.radius_mm * delta);
    ASSERT_LT(a, -g.x0_mm - 2 * g.dx_mm) << "the contact must fit on the grid";
    EXPECT_TRUE(r.converged);
    EXPECT_NEAR(r.force_n, force, 1e-6 * force);
    EXPECT_NEAR(r.approach_mm, delta, 5e-3 * delta) << "force " << force;
    EXPECT_NEAR(r.max_pressure_mpa, k * delta, 5e-3 * k * delta);
    for (int j = 0; j < g.ny; ++j) {
      for (int i = 0; i < g.nx; ++i) {
        const double x = CellX(g, i), pc = p[i + g.nx * j];
        if (std::abs(x) < a - g.dx_mm) {
          EXPECT_GT(pc, 0) << "x " << x;
        } else if (std::abs(x) > a + g.dx_mm) {
          EXPECT_EQ(pc, 0) << "x " << x;
        }
      }
    }
  }
}

TEST(ContactSolver, WinklerGivesTheSameBitsUnderEveryVectorCap) {
  // The Winkler passes have an AVX-512 version (eight lanes) and one in four-lane halves for
  // the others; both add the same cells in the same order. A rough, partly masked field on a
  // grid whose size is no multiple of eight (the tails), warm-started force-controlled solves.
  WheelSpec w;
  w.model = ContactModel::kWinkler;
  ContactGrid g;
  g.nx = 61;
  g.ny = 23;
  g.dx_mm = 0.2;
  g.dy_mm = w.width_mm / g.ny;
  g.x0_mm = -0.5 * g.nx * g.dx_mm;
  g.y0_mm = -0.5 * w.width_mm;
  std::vector<float> h(static_cast<size_t>(g.nx) * g.ny);
  std::vector<uint8_t> mask(h.size());
  uint32_t state = 12345;
  auto next = [&] { return (state = state * 1664525u + 1013904223u) >> 8; };
  for (size_t c = 0; c < h.size(); ++c) {
    h[c] = 0.05f * static_cast<float>(next() % 1000) / 1000.0f;
    mask[c] = next() % 7 != 0;
  }
  struct Run {
    std::vector<float> p;
    std::vector<double> force, approach;
  };
  auto run = [&](VectorIsa cap) {
    const VectorIsa before = LimitVectorIsa(cap);
    Run r;
    r.p.resize(h.size());
    ContactSolver solver(w, g);
    solver.set_warm_start(true);
    for (double force : {20.0, 35.0, 12.0, 80.0}) {
      const ContactResult c = solver.SolveForce(h, mask, force, r.p);
      EXPECT_NEAR(c.force_n, force, 1e-6 * force);
      r.force.push_back(c.force_n);
      r.approach.push_back(c.approach_mm);
    }
    LimitVectorIsa(before);
    return r;
  };
  const Run best = run(VectorIsa::kAvx512);
  for (VectorIsa cap : {VectorIsa::kAvx2, VectorIsa::kBaseline}) {
    const Run r = run(cap);
    for (size_t k = 0; k < best.force.size(); ++k) {
      EXPECT_EQ(std::bit_cast<uint64_t>(r.force[k]), std::bit_cast<uint64_t>(best.force[k]));
      EXPECT_EQ(std::bit_cast<uint64_t>(r.approach[k]), std::bit_cast<uint64_t>(best.approach[k]));
    }
    for (size_t c = 0; c < h.size(); ++c) {
      ASSERT_EQ(std::bit_cast<uint32_t>(r.p[c]), std::bit_cast<uint32_t>(best.p[c]))
          << "cell " << c;
    }
  }
}

TEST(ContactSolver, PositionControlForceIsMonotoneInTheApproachAndForceControlInvertsIt) {
  const ContactGrid g = CenteredGrid(48, 48, 0.3, 0.3);
  const auto h = SphereCap(g, 60);
  const std::vector<uint8_t> mask(h.size(), 1);
  std::vector<float> p(h.size());
  for (ContactModel model : {ContactModel::kHalfSpace, ContactModel::kElasticLayer}) {
    ContactSolver solver(FlatWheel(model, 6, 0.45, 8), g);
    double last = 0;
    for (double delta : {-0.01, 0.02, 0.05, 0.1, 0.2, 0.3}) {
      const ContactResult r = solver.SolvePosition(h, mask, delta, p);
      ASSERT_TRUE(r.converged);
      if (delta <= 0) {
        EXPECT_EQ(r.force_n, 0);
      } else {
        EXPECT_GT(r.force_n, last);
      }
      last = r.force_n;
      const ContactResult f = solver.SolveForce(h, mask, r.force_n > 0 ? r.force_n : 1, p);
      ASSERT_TRUE(f.converged);
      EXPECT_NEAR(f.force_n, r.force_n > 0 ? r.force_n : 1, 1e-6 * (r.force_n > 0 ? r.force_n : 1));
      if (r.force_n > 0) {
        EXPECT_NEAR(f.approach_mm, delta, 1e-4 * delta);
      }
    }
  }
}

TEST(ContactSolver, ZeroForceAllMaskedAndNoContactGiveZeroPressure) {
  const ContactGrid g = CenteredGrid(32, 32, 0.4, 0.4);
  const auto h = SphereCap(g, 60);
  std::vector<uint8_t> mask(h.size(), 1);
  std::vector<float> p(h.size(), 7.0f);
  for (ContactModel model :
       {ContactModel::kHalfSpace, ContactModel::kElasticLayer, ContactModel::kWinkler}) {
    ContactSolver solver(FlatWheel(model), g);
    for (double f : {0.0, -5.0}) {
      const ContactResult r = solver.SolveForce(h, mask, f, p);
      EXPECT_TRUE(r.converged);
      EXPECT_EQ(r.force_n, 0);
      for (float v : p) EXPECT_EQ(v, 0.0f);
    }
    std::vector<uint8_t> none(h.size(), 0);
    const ContactResult r1 = solver.SolveForce(h, none, 10, p);
    EXPECT_TRUE(r1.converged);
    EXPECT_EQ(r1.force_n, 0);
    const ContactResult r2 = solver.SolvePosition(h, none, 1, p);
    EXPECT_TRUE(r2.converged);
    EXPECT_EQ(r2.force_n, 0);
    const ContactResult r3 = solver.SolvePosition(h, mask, -0.5, p);  // not touching
    EXPECT_TRUE(r3.converged);
    EXPECT_EQ(r3.force_n, 0);
  }
  // A grid entirely beyond the wheel face: no interference at any approach.
  WheelSpec narrow = FlatWheel(ContactModel::kHalfSpace);
  narrow.width_mm = 2;
  ContactGrid off = g;
  off.y0_mm = 5;
  ContactSolver solver(narrow, off);
  const ContactResult r = solver.SolveForce(h, mask, 10, p);
  EXPECT_TRUE(r.converged);
  EXPECT_EQ(r.force_n, 0);
  EXPECT_FALSE(std::isnan(r.approach_mm));
}

TEST(ContactSolver, NanHeightsAreTreatedAsMasked) {
  const ContactGrid g = CenteredGrid(32, 32, 0.4, 0.4);
  auto h = SphereCap(g, 60);
  std::vector<uint8_t> mask(h.size(), 1);
  for (size_t c = 0; c < h.size(); c += 7) h[c] = std::numeric_limits<float>::quiet_NaN();
  std::vector<float> p(h.size());
  for (ContactModel model :
       {ContactModel::kHalfSpace, ContactModel::kElasticLayer, ContactModel::kWinkler}) {
    ContactSolver solver(FlatWheel(model), g);
    const ContactResult r = solver.SolveForce(h, mask, 10, p);
    EXPECT_TRUE(r.converged);
    EXPECT_NEAR(r.force_n, 10, 1e-5);
    for (size_t c = 0; c < h.size(); ++c) {
      ASSERT_FALSE(std::isnan(p[c]));
      if (c % 7 == 0) {
        EXPECT_EQ(p[c], 0.0f);
      }
    }
  }
}

TEST(ContactSolver, ReportsNonConvergenceWithTheBestPressureSoFar) {
  const ContactGrid g = CenteredGrid(64, 64, 0.25, 0.25);
  const auto h = SphereCap(g, 75);
  const std::vector<uint8_t> mask(h.size(), 1);
  std::vector<float> p(h.size());
  ContactSolverOptions opt;
  opt.max_iterations = 2;
  ContactSolver solver(FlatWheel(ContactModel::kHalfSpace), g, opt);
  const ContactResult r = solver.SolvePosition(h, mask, 0.37, p);
  EXPECT_FALSE(r.converged);
  EXPECT_GT(r.force_n, 0);
  EXPECT_LE(r.iterations, 2);
  for (float v : p) {
    ASSERT_TRUE(std::isfinite(v));
    EXPECT_GE(v, 0.0f);
  }
  const ContactResult f = solver.SolveForce(h, mask, 20, p);
  EXPECT_FALSE(f.converged);
  EXPECT_TRUE(std::isfinite(f.force_n));
}

// A warm-started solver carries the last pressure and its displacements (u = K p) from solve to
// solve, and updates u cell by cell when a few cells join or leave the contact. Against a solver
// that starts every solve from nothing: a sphere cap moving across the grid (the contact set
// changes every step), the force changing, a strip of cells masked and unmasked, position and
// force control interleaved. A stale or wrongly updated u would show as a different pressure.
TEST(ContactSolver, WarmStartedSolvesAgreeWithColdOnesAsTheContactMoves) {
  // An odd grid: its cell count is no multiple of the solver's four-lane passes.
  const ContactGrid g = CenteredGrid(63, 61, 0.25, 0.25);
  for (ContactModel model : {ContactModel::kHalfSpace, ContactModel::kElasticLayer}) {
    const WheelSpec w = FlatWheel(model, 6, 0.45, 4);
    ContactSolver warm(w, g), cold(w, g);
    warm.set_warm_start(true);
    cold.set_warm_start(false);
    std::vector<float> h(static_cast<size_t>(g.nx) * g.ny), pw(h.size()), pc(h.size());
    std::vector<uint8_t> mask(h.size(), 1);
    for (int step = 0; step < 24; ++step) {
      const double cx = -1.0 + 0.03 * step, rs = 60;  // mm: an eighth of a cell per step
      for (int j = 0; j < g.ny; ++j)
        for (int i = 0; i < g.nx; ++i) {
          const double x = CellX(g, i) - cx, y = CellY(g, j);
          h[i + g.nx * j] = static_cast<float>(-(x * x + y * y) / (2 * rs));
          mask[i + g.nx * j] = (step % 5 == 3 && (i == 31 || i == 32) && j == 32) ? 0 : 1;
        }
      const bool position = step % 4 == 2;
      const double force = 15 + 3 * (step % 3);
      const ContactResult rw =
          position ? warm.SolvePosition(h, mask, 0.35, pw) : warm.SolveForce(h, mask, force, pw);
      const ContactResult rc =
          position ? cold.SolvePosition(h, mask, 0.35, pc) : cold.SolveForce(h, mask, force, pc);
      ASSERT_TRUE(rw.converged && rc.converged) << "step " << step;
      if (!position) {
        EXPECT_NEAR(rw.force_n, force, 1e-6 * force) << "step " << step;
      }
      double worst = 0;
      for (size_t c = 0; c < h.size(); ++c)
        worst = std::max(worst, std::fabs(static_cast<double>(pw[c]) - pc[c]));
      EXPECT_LT(worst, 1e-5 * rc.max_pressure_mpa)
          << "model " << static_cast<int>(model) << " step " << step;
      EXPECT_NEAR(rw.approach_mm, rc.approach_mm, 1e-6) << "step " << step;
      EXPECT_EQ(rw.contact_cells, rc.contact_cells) << "step " << step;
    }
  }
}

TEST(ContactSolver, SolvesAllocateNothingAfterConstruction) {
#if defined(__SANITIZE_ADDRESS__)
  GTEST_SKIP() << "allocation counting is not meaningful under AddressSanitizer";
#endif
  const ContactGrid g = CenteredGrid(64, 64, 0.25, 0.25);
  const auto h = SphereCap(g, 75);
  const std::vector<uint8_t> mask(h.size(), 1);
  std::vector<float> p(h.size());
  for (ContactModel model :
       {ContactModel::kHalfSpace, ContactModel::kElasticLayer, ContactModel::kWinkler}) {
    for (bool warm : {false, true}) {
      ContactSolver solver(FlatWheel(model, 6, 0.45, 10), g);
      solver.set_warm_start(warm);
      solver.SolveForce(h, mask, 20, p);  // warm-up
      const long before = g_news.load();
      solver.SolveForce(h, mask, 21, p);
      solver.SolvePosition(h, mask, 0.3, p);
      solver.SolveForce(h, mask, 0, p);
      EXPECT_EQ(g_news.load(), before) << "model " << static_cast<int>(model);
    }
  }
}

}  // namespace
}  // namespace surfgrind::sim
