// Displacement of surfels to a stock mesh by ray casting into an Embree BVH (internal).
#pragma once

#include <Eigen/Core>
#include <cstddef>
#include <span>

#include "surfgrind/sim/mesh/triangle_mesh.h"

namespace surfgrind::sim::internal {

// The rules (docs/NOTATION.md, "Stock displacement"):
//  - From each base point p, rays go along +n and -n, each up to max_allowance_mm.
//  - The nearest hit wins; on a tie the +n hit wins. d = +t for a +n hit (stock above the design:
//    material to remove) and d = -t for a -n hit (stock below the design: already a gouge).
//  - No hit within the maximum allowance: d = NaN, and the surfel is counted as a no-hit. It is
//    never silently 0.
// Triangles are hit from either side; mesh orientation does not matter.
class StockCaster {
 public:
  explicit StockCaster(const TriangleMesh& mesh);  // builds the BVH once
  ~StockCaster();
  StockCaster(const StockCaster&) = delete;
  StockCaster& operator=(const StockCaster&) = delete;

  // d_mm[i] for rays from p[i] along +-n[i]. Runs on all cores; returns the number of no-hits.
  size_t Cast(std::span<const Eigen::Vector3f> p, std::span<const Eigen::Vector3f> n,
              float max_allowance_mm, std::span<float> d_mm) const;

 private:
  struct Impl;
  Impl* impl_;
};

}  // namespace surfgrind::sim::internal
