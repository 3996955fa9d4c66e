// Discretization of the design into surfels (internal to sim_core).
#pragma once

#include <span>

#include "surfgrind/sim/surfel/workpiece_model.h"

namespace surfgrind::sim::internal {

// The (u,v) grid lines of one patch, placed by arc length so that neighbouring samples are at
// most about spacing_mm apart along the longest u and v lines.
struct GridLines {
  std::vector<double> us, vs;
};
GridLines PlanGridLines(const SurfacePatch& patch, double spacing_mm);

// Fills every per-surfel array of `model` except d0_mm: the grid surfels of all patches (trimmed,
// poles merged), then the boundary surfels of the boundary re-sampling, with explicit neighbours
// and radii, and the extra-dependents CSR.
void SamplePatches(std::span<const SurfacePatch* const> patches, const SamplingSpec& spec,
                   size_t max_surfels, WorkpieceModel& model);

}  // namespace surfgrind::sim::internal
