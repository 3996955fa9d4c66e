// A spatial index over the displaced points of the surfels, for finding those under the wheel
// without scanning all of them. A uniform grid of cubic cells, hashed (a part's surface occupies
// few cells of its bounding box); each surfel sits in the cell of its displaced point.
//
// Updating as points move: grinding moves displaced points only along their normals, and only
// by the removed depth. The index records the largest such move since it was built; queries are
// inflated by it, so a moved surfel is still found, and the index rebuilds itself (into its own
// buffers, allocating nothing) once the move exceeds half a cell. A rebuild is O(n), but moves are
// bounded by the depth ground away, so it is rare (never, on a finishing pass).
#pragma once

#include <Eigen/Core>
#include <cstdint>
#include <vector>

#include "surfgrind/sim/surfel/surfel_state.h"

namespace surfgrind::sim {

class SurfelIndex {
 public:
  // cell_mm: the cell edge; a few times the surfel spacing works well.
  SurfelIndex(const WorkpieceModel& model, const SurfelState& state, double cell_mm);

  // Call after surfel i was lowered to d_mm: the index keeps the largest move of any surfel
  // since it was built (grinding removes tenths of a millimetre, so this stays small).
  void NoteMove(uint32_t i, float d_mm) {
    const double moved = static_cast<double>(d_build_[i]) - d_mm;
    if (moved > moved_mm_) moved_mm_ = moved;
  }
  // Rebuilds if a surfel moved more than half a cell since the last build. Allocates nothing.
  void Refresh(const SurfelState& state);

  // Appends to `out` the ids of all surfels whose displaced point may lie in the box [lo, hi]
  // (workpiece frame, mm), a superset that the caller filters exactly. `out` is cleared first;
  // it allocates only if its capacity is too small.
  void Query(const Eigen::Vector3f& lo, const Eigen::Vector3f& hi,
             std::vector<uint32_t>& out) const;

  double cell_mm() const { return cell_mm_; }
  int rebuilds() const { return rebuilds_; }

 private:
  void Build(const SurfelState& state);
  uint64_t Key(int64_t ix, int64_t iy, int64_t iz) const;
  int64_t Find(uint64_t key) const;  // slot of key in the table, or -1

  const WorkpieceModel& model_;
  double cell_mm_;
  double moved_mm_ = 0;
  int rebuilds_ = 0;
  Eigen::Vector3d origin_;
  // Open-addressing table from cell key to the range [begin, end) of `ids_`.
  std::vector<uint64_t> keys_;
  std::vector<uint32_t> begin_, end_;
  std::vector<uint32_t> ids_;
  std::vector<uint64_t> surfel_key_;  // scratch for the build
  std::vector<float> d_build_;        // each surfel's displacement when the index was built
  uint64_t mask_ = 0;
};

}  // namespace surfgrind::sim
