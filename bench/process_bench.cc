#include <chrono>
// The contact step on plate workpieces of 0.1 M, 1 M and 4 M surfels, with WINKLER and
// ELASTIC_LAYER wheels at a 64 x 64 contact grid, on a curved part of 1 M surfels (half a
// cylinder, the wheel turning with its normal), and a 10,000-point program.
//   ./build/release/bench/process_bench --benchmark_counters_tabular=true
#include <benchmark/benchmark.h>

#include <algorithm>
#include <cmath>
#include <numbers>
#include <optional>
#include <vector>

#include "sim_core/test_shapes.h"
#include "surfgrind/sim/geometry/nurbs.h"
#include "surfgrind/sim/process/simulation.h"

namespace surfgrind::sim {
namespace {

struct Plate {
  std::shared_ptr<const WorkpieceModel> model;
  double width_mm = 0;
};

// A square plate of `side` mm at `spacing` mm, uniform 0.2 mm allowance.
Plate MakePlate(double side, double spacing) {
  NurbsSurface s;
  s.knots_u = s.knots_v = {0, 0, 1, 1};
  s.control_points = {{0, 0, 0}, {side, 0, 0}, {0, side, 0}, {side, side, 0}};
  const NurbsPatch patch(s, "plate");
  const SurfacePatch* p = &patch;
  StockSpec stock;
  stock.uniform_allowance_mm = 0.2;
  return {BuildWorkpieceModel(std::span(&p, 1), {spacing, spacing / 2}, stock), side};
}

const Plate& PlateOf(int64_t surfels_k) {
  static Plate p100 = MakePlate(79.0, 0.25), p1000 = MakePlate(250.0, 0.25),
               p4000 = MakePlate(500.0, 0.25);
  return surfels_k <= 100 ? p100 : surfels_k <= 1000 ? p1000 : p4000;
}

WheelSpec Wheel(ContactModel m) {
  WheelSpec w;
  w.radius_mm = 50;
  w.width_mm = 25;
  w.edge_radius_mm = 3;
  w.youngs_modulus_mpa = 10;
  w.poisson_ratio = 0.45;
  w.rubber_thickness_mm = 20;
  w.model = m;
  return w;
}

// Passes back and forth over the plate in the middle, at 20 N and 0.25 mm steps.
std::vector<ContactPoint> Program(double side, size_t count) {
  std::vector<PathPoint> path;
  const double lo = 20, hi = side - 20, y = side / 2;
  const size_t per_pass = static_cast<size_t>((hi - lo) / 0.25);
  size_t made = 0;
  for (int k = 0; made < count; ++k, made += per_pass) {
    PathPoint a, b;
    a.p_WC = {k % 2 ? hi : lo, y + (k % 8) * 2.0, 0.2};
    b.p_WC = {k % 2 ? lo : hi, y + (k % 8) * 2.0, 0.2};
    a.force_n = b.force_n = 20;
    path.push_back(a);
    path.push_back(b);
  }
  auto points = Densify(path, {0.25, 0.5});
  points.resize(std::min(points.size(), count));
  return points;
}

// Steps `points` over the workpiece, one step per iteration, as a job does: the program once
// over the fresh stock, the normals flushed at its end (timed), then again over fresh stock
// (untimed: a new state and simulation). Grinding the same passes again and again would cut
// ever deeper below the design, and the figure would grow with the iteration count the library
// picks (docs/PERFORMANCE.md, "tenth round").
void StepThePoints(benchmark::State& state, const WorkpieceModel& model,
                   const std::vector<ContactPoint>& points, ContactModel contact) {
  const SurfelState fresh = MakeSurfelState(model);
  SurfelState s = fresh;
  std::optional<ProcessSimulation> sim;
  sim.emplace(model, s, Wheel(contact), ProcessSpec{});
  size_t k = 0;
  double flush_s = 0;
  int rebuilds = 0;
  for (auto _ : state) {
    benchmark::DoNotOptimize(sim->Step(points[k % points.size()], static_cast<int>(k)));
    ++k;
    if (k % points.size() == 0) {
      auto t0 = std::chrono::steady_clock::now();
      sim->FlushNormals();  // as RunProgram does: once at the end of its program
      flush_s += std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
      state.PauseTiming();
      rebuilds += sim->index().rebuilds();
      sim.reset();
      s = fresh;
      sim.emplace(model, s, Wheel(contact), ProcessSpec{});
      state.ResumeTiming();
    }
  }
  state.counters["flush_us_per_step"] = 1e6 * flush_s / static_cast<double>(k);
  state.SetItemsProcessed(static_cast<int64_t>(k));
  state.counters["surfels"] = static_cast<double>(model.size());
  state.counters["rebuilds"] = rebuilds + sim->index().rebuilds();
}

// The 4,000-point program over the plate.
void StepTheProgram(benchmark::State& state, const Plate& plate, ContactModel model) {
  StepThePoints(state, *plate.model, Program(plate.width_mm, 4000), model);
}

void BM_ContactStep(benchmark::State& state) {
  StepTheProgram(state, PlateOf(state.range(1)), static_cast<ContactModel>(state.range(0)));
}
BENCHMARK(BM_ContactStep)
    ->ArgNames({"model", "kilosurfels"})
    ->Args({static_cast<int>(ContactModel::kWinkler), 100})
    ->Args({static_cast<int>(ContactModel::kWinkler), 1000})
    ->Args({static_cast<int>(ContactModel::kWinkler), 4000})
    ->Args({static_cast<int>(ContactModel::kElasticLayer), 100})
    ->Args({static_cast<int>(ContactModel::kElasticLayer), 1000})
    ->Args({static_cast<int>(ContactModel::kElasticLayer), 4000})
    ->Unit(benchmark::kMicrosecond)
    ->UseRealTime();

void BM_Program10k(benchmark::State& state) {
  const ContactModel model = static_cast<ContactModel>(state.range(0));
  const Plate& plate = PlateOf(1000);
  const auto points = Program(plate.width_mm, 10000);
  for (auto _ : state) {
    state.PauseTiming();
    SurfelState s = MakeSurfelState(*plate.model);
    state.ResumeTiming();
    ProcessSpec process;
    ProcessSimulation sim(*plate.model, s, Wheel(model), process);
    for (size_t k = 0; k < points.size(); ++k) sim.Step(points[k], static_cast<int>(k));
    sim.FlushNormals();  // as RunProgram does: the job's outputs read them
    benchmark::DoNotOptimize(sim.removed_volume_mm3());
  }
  state.counters["points"] = static_cast<double>(points.size());
}
BENCHMARK(BM_Program10k)
    ->ArgName("model")
    ->Arg(static_cast<int>(ContactModel::kWinkler))
    ->Arg(static_cast<int>(ContactModel::kElasticLayer))
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime()
    ->Iterations(1);

// A curved part: half a cylinder of radius 80 mm and 250 mm long at 0.25 mm spacing (1.0 M
// surfels, uniform 0.2 mm allowance), ground by passes around it from -60 to +60 degrees at
// 20 N, the wheel's axis along the cylinder's, the contact frame turning with the normal at
// every point (z out of the surface, x along the pass), 2 mm apart along the axis, as the plate's.
void BM_ContactStepCylinder(benchmark::State& state) {
  static const std::shared_ptr<const WorkpieceModel> model = [] {
    const NurbsPatch patch(testing::HalfCylinder(80.0, 250.0), "half-cylinder");
    const SurfacePatch* p = &patch;
    StockSpec stock;
    stock.uniform_allowance_mm = 0.2;
    return BuildWorkpieceModel(std::span(&p, 1), {0.25, 0.125}, stock);
  }();
  // Programmed a degree apart along the arc (the chords stray 3 um inside the stock).
  std::vector<PathPoint> path;
  for (int k = 0; k < 8; ++k) {
    for (int step = 0; step <= 120; ++step) {
      const double deg = k % 2 ? 60.0 - step : -60.0 + step;
      const double phi = deg * std::numbers::pi / 180;
      const Eigen::Vector3d n(std::cos(phi), std::sin(phi), 0);
      Eigen::Matrix3d R_WC;
      R_WC.col(0) = Eigen::Vector3d::UnitZ().cross(n);  // x = y x z, along the pass
      R_WC.col(1) = Eigen::Vector3d::UnitZ();
      R_WC.col(2) = n;
      PathPoint a;
      a.p_WC = 80.2 * n + Eigen::Vector3d(0, 0, 118 + 2.0 * k);
      a.q_WC = Eigen::Quaterniond(R_WC);
      a.force_n = 20;
      path.push_back(a);
    }
  }
  auto points = Densify(path, {0.25, 0.5});
  points.resize(std::min<size_t>(points.size(), 4000));
  StepThePoints(state, *model, points, ContactModel::kWinkler);
}
BENCHMARK(BM_ContactStepCylinder)->Unit(benchmark::kMicrosecond)->UseRealTime();

// One step with the vector kernels capped at isa (0 baseline SSE2, 1 AVX2, 2 AVX-512; a cap the
// CPU lacks runs the best it has, as the label says): the same plate and program as above.
void BM_ContactStepIsa(benchmark::State& state) {
  const VectorIsa before = LimitVectorIsa(static_cast<VectorIsa>(state.range(0)));
  state.SetLabel(VectorIsaInUse() == VectorIsa::kAvx512 ? "avx512"
                 : VectorIsaInUse() == VectorIsa::kAvx2 ? "avx2"
                                                        : "baseline");
  StepTheProgram(state, PlateOf(1000), ContactModel::kWinkler);
  LimitVectorIsa(before);
}
BENCHMARK(BM_ContactStepIsa)
    ->ArgName("isa")
    ->DenseRange(0, 2)
    ->Unit(benchmark::kMicrosecond)
    ->UseRealTime();

// The Shepard gridding alone, as the step grids the 1 M plate: points 0.25 mm apart over the
// footprint box of the default 64 x 64 grid (+-7.07 x +-12.5 mm, widened by the radius), in the
// index's order (2 mm cells, then rows), heights a shallow paraboloid.
void BM_ShepardGrid(benchmark::State& state) {
  const VectorIsa before = LimitVectorIsa(static_cast<VectorIsa>(state.range(0)));
  ContactGrid grid;
  grid.nx = grid.ny = 64;
  grid.x0_mm = -10.0 / std::sqrt(2.0);
  grid.dx_mm = -2 * grid.x0_mm / 64;
  grid.y0_mm = -12.5;
  grid.dy_mm = 25.0 / 64;
  const double r = std::max(grid.dx_mm, grid.dy_mm);
  const double hx = -grid.x0_mm + r, hy = 12.5 + r, h = 0.25;
  std::vector<float> x, y, z;
  for (double cy = -hy; cy < hy; cy += 2) {
    for (double cx = -hx; cx < hx; cx += 2) {
      for (double py = cy; py < std::min(cy + 2, hy); py += h) {
        for (double px = cx; px < std::min(cx + 2, hx); px += h) {
          x.push_back(static_cast<float>(px + 0.0123));  // off the cell centres
          y.push_back(static_cast<float>(py + 0.0371));
          z.push_back(static_cast<float>(0.1 - (px * px + py * py) / 1000));
        }
      }
    }
  }
  GriddingScratch scratch;
  std::vector<float> height(64 * 64);
  std::vector<uint8_t> mask(64 * 64);
  for (auto _ : state) {
    GridPoints(x, y, z, grid, {Gridding::kShepard, r}, scratch, height, mask);
    benchmark::DoNotOptimize(height.data());
  }
  state.SetItemsProcessed(static_cast<int64_t>(state.iterations() * x.size()));
  state.counters["points"] = static_cast<double>(x.size());
  LimitVectorIsa(before);
}
BENCHMARK(BM_ShepardGrid)->ArgName("isa")->DenseRange(0, 2)->Unit(benchmark::kMicrosecond);

}  // namespace
}  // namespace surfgrind::sim

BENCHMARK_MAIN();
