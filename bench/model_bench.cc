// Model build (sampling + ray casting) and error assessment on ~1 M-surfel workpieces.
//   ./build/release/bench/model_bench --benchmark_counters_tabular=true
#include <benchmark/benchmark.h>

#include <Eigen/Geometry>
#include <cmath>
#include <random>

#include "surfgrind/sim/assess/assessment.h"
#include "surfgrind/sim/geometry/nurbs.h"
#include "surfgrind/sim/surfel/surfel_state.h"
#include "surfgrind/sim/surfel/workpiece_model.h"

namespace surfgrind::sim {
namespace {

// A 250 x 200 mm bicubic B-spline with a 3 mm wave: a free-form part of plate size.
NurbsSurface WavyPanel() {
  NurbsSurface s;
  s.degree_u = s.degree_v = 3;
  s.count_u = s.count_v = 10;
  auto knots = [](int count) {
    std::vector<double> k(4, 0.0);
    for (int i = 1; i < count - 3; ++i) k.push_back(static_cast<double>(i) / (count - 3));
    k.insert(k.end(), 4, 1.0);
    return k;
  };
  s.knots_u = knots(s.count_u);
  s.knots_v = knots(s.count_v);
  for (int j = 0; j < s.count_v; ++j) {
    for (int i = 0; i < s.count_u; ++i) {
      const double x = 250.0 * i / (s.count_u - 1), y = 200.0 * j / (s.count_v - 1);
      s.control_points.emplace_back(x, y, 3.0 * std::sin(x / 40) * std::cos(y / 50));
    }
  }
  return s;
}

constexpr double kSpacing = 0.2236;  // 250 x 200 mm at this spacing: about 1.0 M grid surfels

// The stock: the panel offset by 0.2 mm along its normal, as a 512 x 410 grid mesh (420 k tris).
TriangleMesh OffsetMesh(const NurbsSurface& s, double offset) {
  TriangleMesh m;
  const int nu = 512, nv = 410;
  for (int j = 0; j < nv; ++j) {
    for (int i = 0; i < nu; ++i) {
      const SurfaceDerivatives d =
          EvaluateNurbs(s, static_cast<double>(i) / (nu - 1), static_cast<double>(j) / (nv - 1));
      const Eigen::Vector3d n = d.du.cross(d.dv).normalized();
      m.vertices_mm.push_back((d.p + offset * n).cast<float>());
    }
  }
  for (int j = 0; j + 1 < nv; ++j) {
    for (int i = 0; i + 1 < nu; ++i) {
      const uint32_t a = i + nu * j;
      m.triangles.push_back({a, a + 1, a + nu + 1});
      m.triangles.push_back({a, a + nu + 1, a + nu});
    }
  }
  return m;
}

void BM_BuildModel(benchmark::State& state) {
  const bool mesh = state.range(0) == 1;
  const NurbsPatch patch(WavyPanel(), "panel");
  const SurfacePatch* p = &patch;
  const TriangleMesh stock_mesh = mesh ? OffsetMesh(patch.surface(), 0.2) : TriangleMesh{};
  StockSpec stock;
  if (mesh) {
    stock.kind = StockSpec::Kind::kMesh;
    stock.mesh = &stock_mesh;
  } else {
    stock.uniform_allowance_mm = 0.2;
  }
  size_t surfels = 0;
  double sample_ms = 0, stock_ms = 0, bvh_ms = 0;
  for (auto _ : state) {
    auto model = BuildWorkpieceModel(std::span(&p, 1), {kSpacing, kSpacing / 2}, stock);
    surfels = model->size();
    sample_ms += model->timings.sample_ms;
    stock_ms += model->timings.stock_ms;
    bvh_ms += model->timings.bvh_ms;
    benchmark::DoNotOptimize(model);
  }
  state.SetItemsProcessed(static_cast<int64_t>(surfels) * state.iterations());
  state.counters["surfels"] = static_cast<double>(surfels);
  state.counters["triangles"] = static_cast<double>(stock_mesh.triangles.size());
  state.counters["sample_ms"] = sample_ms / state.iterations();
  state.counters["stock_ms"] = stock_ms / state.iterations();
  state.counters["bvh_ms"] = bvh_ms / state.iterations();
}
BENCHMARK(BM_BuildModel)
    ->Arg(0)
    ->Arg(1)
    ->ArgName("mesh")
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();

void BM_DisplacedNormals(benchmark::State& state) {
  const NurbsPatch patch(WavyPanel(), "panel");
  const SurfacePatch* p = &patch;
  StockSpec stock;
  stock.uniform_allowance_mm = 0.2;
  const auto model = BuildWorkpieceModel(std::span(&p, 1), {kSpacing, kSpacing / 2}, stock);
  SurfelState s = MakeSurfelState(*model);
  for (auto _ : state) {
    ComputeDisplacedNormals(*model, s);
    benchmark::ClobberMemory();
  }
  state.SetItemsProcessed(static_cast<int64_t>(model->size()) * state.iterations());
}
BENCHMARK(BM_DisplacedNormals)->Unit(benchmark::kMillisecond)->UseRealTime();

// An error field over n surfels: a smooth ripple with 1 % no-stock holes.
void MakeField(size_t n, std::vector<float>& d, std::vector<float>& a) {
  d.resize(n);
  a.assign(n, 0.05f);
  for (size_t i = 0; i < n; ++i) d[i] = 0.03f * std::sin(static_cast<float>(i) * 1e-3f);
  for (size_t i = 0; i < n; i += 100) d[i] = std::numeric_limits<float>::quiet_NaN();
}

void BM_Assess(benchmark::State& state) {
  std::vector<float> d, a;
  MakeField(static_cast<size_t>(state.range(0)), d, a);
  for (auto _ : state) benchmark::DoNotOptimize(Assess(d, a, {-0.02, 0.02}));
  state.SetItemsProcessed(state.range(0) * state.iterations());
  state.SetBytesProcessed(state.range(0) * state.iterations() * 8);
}
BENCHMARK(BM_Assess)->Arg(1 << 20)->Arg(10 << 20)->Unit(benchmark::kMicrosecond)->UseRealTime();

void BM_Histogram(benchmark::State& state) {
  std::vector<float> d, a;
  MakeField(static_cast<size_t>(state.range(0)), d, a);
  for (auto _ : state) benchmark::DoNotOptimize(Histogram(d, -0.03, 0.03, 40));
  state.SetItemsProcessed(state.range(0) * state.iterations());
}
BENCHMARK(BM_Histogram)->Arg(1 << 20)->Arg(10 << 20)->Unit(benchmark::kMicrosecond)->UseRealTime();

}  // namespace
}  // namespace surfgrind::sim

BENCHMARK_MAIN();
