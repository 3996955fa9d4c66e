// The surfel workpiece model: the designed surface sampled into surfels, each displaced along its
// design normal to the stock. Built once, then const (MuJoCo's mjModel); everything that changes
// while grinding lives in SurfelState (surfel_state.h).
//
// Per-surfel data is structure-of-arrays: one contiguous array per attribute, all of length
// size(), indexed by the surfel id. The grid surfels come first, patch by patch and row by row
// (u fastest), so nearby ids are nearby in space; the boundary surfels of all patches follow.
#pragma once

#include <Eigen/Core>
#include <array>
#include <cstdint>
#include <memory>
#include <span>
#include <string>
#include <vector>

#include "surfgrind/sim/geometry/patch.h"
#include "surfgrind/sim/mesh/triangle_mesh.h"
#include "surfgrind/sim/surfel/surfel_array.h"

namespace surfgrind::sim {

// What the stock is.
struct StockSpec {
  enum class Kind { kUniformAllowance, kMesh };
  Kind kind = Kind::kUniformAllowance;
  double uniform_allowance_mm = 0.0;   // kUniformAllowance: d = this for every surfel
  const TriangleMesh* mesh = nullptr;  // kMesh: not owned; only used during the build
  double max_allowance_mm = 5.0;       // kMesh: rays search [-max, +max] along the normal
};

struct SamplingSpec {
  double spacing_mm = 1.0;            // target neighbour distance, > 0
  double boundary_interval_mm = 0.5;  // boundary re-sampling interval e, > 0
};

// Surfel kinds.
enum class SurfelKind : uint8_t {
  kGrid = 0,      // a sample of the patch's regular (u,v) grid
  kBoundary = 1,  // inserted along a patch boundary curve by the boundary re-sampling
};

struct PatchInfo {
  std::string name;
  int grid_nu = 0, grid_nv = 0;  // the patch's (u,v) grid size before trimming
  uint32_t grid_first = 0;       // the patch's grid surfels are [grid_first, +grid_count)
  uint32_t grid_count = 0;       // grid surfels kept (inside the trim, poles merged)
  uint32_t boundary_first = 0;   // its boundary surfels are [boundary_first, +boundary_count)
  uint32_t boundary_count = 0;
};

struct BuildTimings {
  double sample_ms = 0;  // grids, trimming, boundary re-sampling, neighbours
  double stock_ms = 0;   // the stock displacement, BVH build included
  double bvh_ms = 0;     // of which the BVH build
};

class WorkpieceModel {
 public:
  size_t size() const { return p_WB.size(); }

  // --- Hot: read by every contact step (see kHotBytesPerSurfel) ---
  SurfelArray<Eigen::Vector3f> p_WB;  // base point on the design surface, mm
  SurfelArray<Eigen::Vector3f> n_W;   // unit design normal, pointing from the design to the stock
  SurfelArray<float> area_mm2;        // design area the surfel stands for (0 for boundary surfels)
  SurfelArray<uint32_t> patch_id;     // index into patches

  // --- Cold: build, normal updates, rendering ---
  SurfelArray<Eigen::Vector3f> t_u;  // unit tangent along the grid's u line (boundary: along it)
  SurfelArray<Eigen::Vector3f> t_v;  // unit tangent along the grid's v line (boundary: inward)
  // Grid neighbours, explicit: grid surfels [-u, +u, -v, +v]; boundary surfels [previous, next
  // along the boundary, nearest grid surfel inside, -1]. -1 means none.
  SurfelArray<std::array<int32_t, 4>> neighbours;
  SurfelArray<float> radius_mm;  // disc radius
  SurfelArray<float> d0_mm;      // displacement to the stock at build time; NaN: no stock hit
  SurfelArray<SurfelKind> kind;

  // Surfels whose displaced normal depends on surfel i although i does not list them as
  // neighbours (boundary surfels that name i as their inside neighbour): CSR over all surfels.
  std::vector<uint32_t> extra_dependents_offset;  // size() + 1
  std::vector<uint32_t> extra_dependents;

  std::vector<PatchInfo> patches;
  // Patches left out because they cannot be sampled (no area, a broken parametrisation), each
  // with the reason; typically sliver faces of a CAD export. They have no surfels.
  std::vector<std::string> skipped_patches;
  size_t grid_surfel_count = 0;  // ids [0, grid_surfel_count) are grid surfels
  size_t no_hit_count = 0;       // surfels with no stock within max_allowance_mm
  BuildTimings timings;
};

// Bytes per surfel of the hot arrays above plus SurfelState's (d, displaced normal, flags).
inline constexpr size_t kHotBytesPerSurfel =
    sizeof(Eigen::Vector3f) * 2 + sizeof(float) + sizeof(uint32_t)  // model: p, n, area, patch
    + sizeof(float) + sizeof(Eigen::Vector3f) + sizeof(uint8_t);    // state: d, n_WD, flags
// Bytes per surfel of every per-surfel array (model and state), excluding the CSR extras.
inline constexpr size_t kTotalBytesPerSurfel = kHotBytesPerSurfel + sizeof(Eigen::Vector3f) * 2 +
                                               sizeof(std::array<int32_t, 4>) + sizeof(float) * 2 +
                                               sizeof(SurfelKind);
static_assert(kHotBytesPerSurfel <= 64, "the hot surfel state must stay within 64 bytes");

// Builds the model: samples every patch (sampling.h), inserts boundary surfels, displaces each
// surfel to the stock (stock.h). Throws surfgrind::Error for bad input (a degenerate patch, a
// spacing that would make more than max_surfels surfels, ...). Patches are borrowed.
struct BuildOptions {
  size_t max_surfels = 200'000'000;  // refuse jobs that would not fit in memory
};
std::shared_ptr<const WorkpieceModel> BuildWorkpieceModel(
    std::span<const SurfacePatch* const> patches, const SamplingSpec& sampling,
    const StockSpec& stock, const BuildOptions& options = {});

// The typical spacing of the grid surfels, mm: sqrt(2) times the median disc radius (half a
// cell diagonal), from at most about 4,096 of them; 0 if the model has no grid surfels.
double TypicalSpacingMm(const WorkpieceModel& model);

}  // namespace surfgrind::sim
