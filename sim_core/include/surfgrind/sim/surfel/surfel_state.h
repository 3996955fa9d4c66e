// The mutable state of a workpiece while it is ground (MuJoCo's mjData): allocated once from a
// model; contact steps change it in place and allocate nothing.
#pragma once

#include <Eigen/Core>
#include <cstdint>
#include <span>
#include <vector>

#include "surfgrind/sim/surfel/workpiece_model.h"

namespace surfgrind::sim {

enum SurfelFlags : uint8_t {
  kFlagNoStock = 1 << 0,  // no stock within the maximum allowance: d is NaN, error unknown
};

struct SurfelState {
  SurfelArray<float> d_mm;            // displacement along n_W from the design, mm (the error)
  SurfelArray<Eigen::Vector3f> n_WD;  // unit normal of the displaced surface (paper Eq. 4)
  SurfelArray<uint8_t> flags;         // SurfelFlags

  // The displaced point p_WB + d n_W (the base point where d is NaN).
  Eigen::Vector3f DisplacedPoint(const WorkpieceModel& model, size_t i) const;
};

// A state with d = d0 and all displaced normals computed.
SurfelState MakeSurfelState(const WorkpieceModel& model);

// Displaced normals by the paper's Eq. (4): N_n = N + D'_u (N^ x P'_v) - D'_v (N^ x P'_u).
// (The paper prints "+" before the last term; expanding Eq. (3) gives "-".) With the surface
// gradient g of D, D'_u = g . P'_u and D'_v = g . P'_v, this is N_n = |N| (N^ - g) exactly, which
// is what is computed: g is the least-squares gradient of d over the surfel's explicit neighbours
// in its tangent plane (central differences on the grid; exact for a linear d).
void ComputeDisplacedNormals(const WorkpieceModel& model, SurfelState& state);

// Recomputes the displaced normals that depend on the surfels in `changed` (their own, their
// neighbours' and their extra dependents'). Allocates nothing if `scratch` has capacity for the
// ids it collects (4 + extras per changed surfel).
void UpdateDisplacedNormals(const WorkpieceModel& model, SurfelState& state,
                            std::span<const uint32_t> changed, std::vector<uint32_t>& scratch);

// The same, computing each affected normal once: `stamps` marks the surfels done in this call
// (sized to the model on first use, then reused; allocation-free after that).
struct NormalStamps {
  std::vector<uint32_t> stamp;
  uint32_t epoch = 0;
};
void UpdateDisplacedNormals(const WorkpieceModel& model, SurfelState& state,
                            std::span<const uint32_t> changed, std::vector<uint32_t>& scratch,
                            NormalStamps& stamps);

}  // namespace surfgrind::sim
