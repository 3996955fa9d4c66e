// Per-contact-point cost of the contact-wheel solver. A "pass" is a sequence of slightly shifted
// contacts (a sphere cap R = 75 mm moving 0.05 mm per point along x, force varying by +-1%), like
// consecutive points of a grinding pass; items/s is contact points per second.
#include <benchmark/benchmark.h>
#include <fftw3.h>

#include <chrono>
#include <cmath>
#include <vector>

#include "surfgrind/sim/contact/contact_solver.h"

namespace {

using surfgrind::sim::ContactGrid;
using surfgrind::sim::ContactModel;
using surfgrind::sim::ContactResult;
using surfgrind::sim::ContactSolver;
using surfgrind::sim::WheelSpec;

constexpr int kPoints = 32;  // contacts in one pass

struct Pass {
  ContactGrid grid;
  std::vector<std::vector<float>> heights;
  std::vector<double> forces;
  std::vector<uint8_t> mask;
};

// n x n cells over +-8 mm (the Hertz contact radius is 5.3 mm at 20 N on E = 6 MPa).
Pass MakePass(int n) {
  Pass pass;
  pass.grid.nx = pass.grid.ny = n;
  pass.grid.dx_mm = pass.grid.dy_mm = 16.0 / n;
  pass.grid.x0_mm = pass.grid.y0_mm = -8;
  pass.mask.assign(static_cast<size_t>(n) * n, 1);
  for (int k = 0; k < kPoints; ++k) {
    const double shift = 0.05 * (k - kPoints / 2);
    std::vector<float> h(static_cast<size_t>(n) * n);
    for (int j = 0; j < n; ++j)
      for (int i = 0; i < n; ++i) {
        const double x = pass.grid.x0_mm + (i + 0.5) * pass.grid.dx_mm - shift;
        const double y = pass.grid.y0_mm + (j + 0.5) * pass.grid.dy_mm;
        h[i + n * j] = static_cast<float>(-(x * x + y * y) / (2 * 75.0) + 0.002 * std::sin(x));
      }
    pass.heights.push_back(std::move(h));
    pass.forces.push_back(20 * (1 + 0.01 * std::sin(0.7 * k)));
  }
  return pass;
}

WheelSpec Wheel(ContactModel model) {
  WheelSpec w;
  w.radius_mm = 1e6;  // flat wheel: the gap is the sphere cap's
  w.width_mm = 1e4;
  w.edge_radius_mm = 0;
  w.youngs_modulus_mpa = 6;
  w.poisson_ratio = 0.45;
  w.rubber_thickness_mm = 10;
  w.model = model;
  return w;
}

// args: model, n, warm (0/1), force control (0/1), tolerance exponent (e.g. 8 -> 1e-8)
void BM_Contact(benchmark::State& state) {
  const auto model = static_cast<ContactModel>(state.range(0));
  const int n = static_cast<int>(state.range(1));
  const bool warm = state.range(2) != 0;
  const bool force_control = state.range(3) != 0;
  surfgrind::sim::ContactSolverOptions opt;
  opt.tolerance = std::pow(10.0, -static_cast<double>(state.range(4)));
  const Pass pass = MakePass(n);
  const auto t0 = std::chrono::steady_clock::now();
  ContactSolver solver(Wheel(model), pass.grid, opt);
  const double setup_ms =
      std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  solver.set_warm_start(warm);
  std::vector<float> p(static_cast<size_t>(n) * n);
  // Approaches matching the forces, for position control.
  std::vector<double> approach(kPoints);
  for (int k = 0; k < kPoints; ++k)
    approach[k] = solver.SolveForce(pass.heights[k], pass.mask, pass.forces[k], p).approach_mm;
  long iterations = 0, solves = 0, failures = 0;
  int k = 0;
  for (auto _ : state) {
    const ContactResult r = force_control
                                ? solver.SolveForce(pass.heights[k], pass.mask, pass.forces[k], p)
                                : solver.SolvePosition(pass.heights[k], pass.mask, approach[k], p);
    benchmark::DoNotOptimize(r.force_n);
    iterations += r.iterations;
    failures += !r.converged;
    ++solves;
    k = (k + 1) % kPoints;
  }
  state.SetItemsProcessed(solves);
  state.counters["cg_iters"] = static_cast<double>(iterations) / static_cast<double>(solves);
  state.counters["failures"] = static_cast<double>(failures);
  state.counters["setup_ms"] = setup_ms;
}

void ContactArgs(benchmark::internal::Benchmark* b) {
  b->ArgNames({"model", "n", "warm", "force", "tol"});
  const int64_t layer = static_cast<int64_t>(ContactModel::kElasticLayer);
  const int64_t half = static_cast<int64_t>(ContactModel::kHalfSpace);
  const int64_t winkler = static_cast<int64_t>(ContactModel::kWinkler);
  for (int64_t warm : {0, 1}) {
    b->Args({winkler, 64, warm, 1, 8});
    b->Args({winkler, 64, warm, 0, 8});
    for (int64_t model : {layer, half})
      for (int64_t force : {1, 0})
        for (int64_t tol : {8, 6}) b->Args({model, 64, warm, force, tol});
    for (int64_t n : {32, 128}) b->Args({layer, n, warm, 1, 8});
  }
  b->Unit(benchmark::kMicrosecond);
}
BENCHMARK(BM_Contact)->Apply(ContactArgs);

// FFTW plan flags for the padded 2n x 2n r2c + c2r pair: planning cost and per-pair run time.
void BM_FftwPair(benchmark::State& state) {
  const int np = 2 * static_cast<int>(state.range(0));
  const unsigned flags = state.range(1) ? FFTW_MEASURE : FFTW_ESTIMATE;
  double* in = fftw_alloc_real(static_cast<size_t>(np) * np);
  double* out = fftw_alloc_real(static_cast<size_t>(np) * np);
  fftw_complex* spec = fftw_alloc_complex(static_cast<size_t>(np) * (np / 2 + 1));
  fftw_forget_wisdom();  // the solvers above left MEASURE wisdom that ESTIMATE would reuse
  const auto t0 = std::chrono::steady_clock::now();
  fftw_plan fwd = fftw_plan_dft_r2c_2d(np, np, in, spec, flags);
  fftw_plan inv = fftw_plan_dft_c2r_2d(np, np, spec, out, flags);
  const double plan_ms =
      std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  for (int m = 0; m < np * np; ++m) in[m] = (m % 7) * 0.1;
  for (auto _ : state) {
    fftw_execute(fwd);
    fftw_execute(inv);
    benchmark::DoNotOptimize(out[0]);
  }
  state.counters["plan_ms"] = plan_ms;
  fftw_destroy_plan(fwd);
  fftw_destroy_plan(inv);
  fftw_free(in);
  fftw_free(out);
  fftw_free(spec);
}
BENCHMARK(BM_FftwPair)
    ->ArgNames({"n", "measure"})
    ->ArgsProduct({{32, 64, 128}, {0, 1}})
    ->Unit(benchmark::kMicrosecond);

}  // namespace

BENCHMARK_MAIN();
