#include "surfgrind/sim/surfel/workpiece_model.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <limits>
#include <string>

#include "surfel/sampling.h"
#include "surfel/stock_caster.h"
#include "surfgrind/sim/error.h"

namespace surfgrind::sim {
namespace {

double MsSince(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
}

}  // namespace

std::shared_ptr<const WorkpieceModel> BuildWorkpieceModel(
    std::span<const SurfacePatch* const> patches, const SamplingSpec& sampling,
    const StockSpec& stock, const BuildOptions& options) {
  if (patches.empty()) ThrowInvalid("design", "has no patch");
  if (!(std::isfinite(sampling.spacing_mm) && sampling.spacing_mm > 0)) {
    ThrowInvalid("sampling.spacingMm",
                 "is " + FormatNumber(sampling.spacing_mm) + ", expected > 0");
  }
  if (!(std::isfinite(sampling.boundary_interval_mm) && sampling.boundary_interval_mm > 0)) {
    ThrowInvalid("sampling.boundaryIntervalMm",
                 "is " + FormatNumber(sampling.boundary_interval_mm) + ", expected > 0");
  }
  auto model = std::make_shared<WorkpieceModel>();
  auto t0 = std::chrono::steady_clock::now();
  internal::SamplePatches(patches, sampling, options.max_surfels, *model);
  if (model->size() == 0) {
    ThrowInvalid("design", model->skipped_patches.empty()
                               ? "has no surface to sample"
                               : "has no patch that can be sampled; the first: " +
                                     model->skipped_patches.front());
  }
  model->timings.sample_ms = MsSince(t0);

  t0 = std::chrono::steady_clock::now();
  model->d0_mm.resize(model->size());
  if (stock.kind == StockSpec::Kind::kUniformAllowance) {
    if (!std::isfinite(stock.uniform_allowance_mm)) {
      ThrowInvalid("stock.uniformAllowanceMm", "is not finite");
    }
    std::fill(model->d0_mm.begin(), model->d0_mm.end(),
              static_cast<float>(stock.uniform_allowance_mm));
  } else {
    if (stock.mesh == nullptr || stock.mesh->triangles.empty()) {
      ThrowInvalid("stock.meshFile", "holds no triangle");
    }
    if (!(std::isfinite(stock.max_allowance_mm) && stock.max_allowance_mm > 0)) {
      ThrowInvalid("stock.maxAllowanceMm",
                   "is " + FormatNumber(stock.max_allowance_mm) + ", expected > 0");
    }
    const internal::StockCaster caster(*stock.mesh);
    model->timings.bvh_ms = MsSince(t0);
    model->no_hit_count = caster.Cast(model->p_WB, model->n_W,
                                      static_cast<float>(stock.max_allowance_mm), model->d0_mm);
  }
  model->timings.stock_ms = MsSince(t0);
  return model;
}

double TypicalSpacingMm(const WorkpieceModel& model) {
  std::vector<float> r;
  const size_t step = std::max<size_t>(1, model.grid_surfel_count / 4096);
  for (size_t i = 0; i < model.grid_surfel_count; i += step) r.push_back(model.radius_mm[i]);
  if (r.empty()) return 0;
  std::nth_element(r.begin(), r.begin() + r.size() / 2, r.end());
  return std::sqrt(2.0) * r[r.size() / 2];
}

}  // namespace surfgrind::sim
