// A spatial index over the displaced points of the surfels, for finding those under the wheel
// without scanning all of them. A uniform grid of cubic cells, hashed (a part's surface occupies
// few cells of its bounding box); each surfel sits in the cell of its displaced point.
//
// Updating as points move: grinding moves displaced points only along their normals, and only
// by the removed depth. The index records the largest such move since it was built; queries are
// inflated by it along each axis times the largest normal component there (a flat face's points
// move along z only), so a moved surfel is still found, and the index rebuilds itself (into its own
// buffers, allocating nothing) once the move exceeds half a cell. A rebuild is O(n), but moves are
// bounded by the depth ground away, so it is rare (never, on a finishing pass).
//
// The index also keeps each surfel's base point, design normal and displacement in cell order,
// structure-of-arrays (28 bytes per surfel): the contact step streams a cell's surfels from there
// in vector lanes instead of gathering them from the model and the state by id
// (docs/PERFORMANCE.md).
//
// And a bounding-volume hierarchy over the occupied cells (the box of each cell's displaced
// points as built, grown by the largest move since), for questions about a large region that
// few cells reach into: which surfels are inside the wheel's body anywhere, not only under its
// face. Its nodes have eight children each, whose boxes a query tests in vector lanes.
#pragma once

#include <Eigen/Core>
#include <algorithm>
#include <array>
#include <climits>
#include <cmath>
#include <cstdint>
#include <span>
#include <type_traits>
#include <utility>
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
    NoteLargestMove(static_cast<double>(d_build_[i]) - d_mm);
  }
  // The same for many surfels at once: the largest d_build()[i] - d of those lowered.
  void NoteLargestMove(double moved_mm) {
    if (moved_mm > moved_mm_) moved_mm_ = moved_mm;
  }
  // Each surfel's displacement when the index was last built, by id (valid until Refresh).
  const float* d_build() const { return d_build_.data(); }
  // Rebuilds if a surfel moved more than half a cell since the last build. Allocates nothing.
  void Refresh(const SurfelState& state);

  // Appends to `out` the ids of all surfels whose displaced point may lie in the box [lo, hi]
  // (workpiece frame, mm), a superset that the caller filters exactly. `out` is cleared first;
  // it allocates only if its capacity is too small.
  void Query(const Eigen::Vector3f& lo, const Eigen::Vector3f& hi,
             std::vector<uint32_t>& out) const;

  // The surfels in cell order: position k holds surfel id[k], its base point p_WB (mm), its
  // unit design normal n_W and its displacement d (mm, as the state's at the last build, then
  // as whoever lowers it through cell_d() keeps it: the contact step lowers both, so its
  // localisation streams d instead of gathering it by id). Valid until the next rebuild
  // (Refresh). kCellOrderPad positions past the last surfel hold id 0 and zeros (vector lanes
  // may read them, never use them).
  static constexpr size_t kCellOrderPad = 16;
  struct CellOrder {
    const uint32_t* id;
    const float *p_x, *p_y, *p_z;
    const float *n_x, *n_y, *n_z;
    const float* d;
  };
  CellOrder cell_order() const {
    return {ids_.data(), p_x_.data(), p_y_.data(), p_z_.data(),
            n_x_.data(), n_y_.data(), n_z_.data(), d_.data()};
  }
  // The displacements in cell order, to lower a surfel at position k: set cell_d()[k] to the
  // value given to the state's d_mm[id[k]] (and note the move as ever).
  float* cell_d() { return d_.data(); }

  // The same superset as Query without copying it: the cell-order positions [begin, end) of
  // the occupied cells, in the order Query appends them (valid until the next call or rebuild).
  // The cell order lays the cells out by (z, y, x), as Query takes them: a run of cells along x
  // is one range.
  // Consecutive contact points mostly query the same cells: the occupied cells of the last cell
  // box are kept, which saves the hash probes (cache misses in a table of 2 slots per surfel).
  // Allocates only while that list grows to the largest box seen.
  using Range = std::pair<uint32_t, uint32_t>;
  std::span<const Range> CandidateRanges(const Eigen::Vector3f& lo, const Eigen::Vector3f& hi);
  // An oriented box in W: axis k (row k of R, unit) has half extent half[k] about the centre.
  struct OrientedBox {
    Eigen::Matrix3f R;
    Eigen::Vector3f centre, half;
  };
  // CandidateRanges(lo, hi) for [lo, hi] the bounds of `box` in W, less the cells that cannot
  // meet the box itself: those whose cube (grown by the moves since the build) a face plane of
  // the box separates from it. A turned box's bounds take in much that the box does not (on
  // a curved face, half as many surfels again); the cells that remain come in the same order.
  std::span<const Range> CandidateRanges(const Eigen::Vector3f& lo, const Eigen::Vector3f& hi,
                                         const OrientedBox& box);
  // The same, as f(begin, end) for each range.
  template <class F>
  void ForEachCandidateRange(const Eigen::Vector3f& lo, const Eigen::Vector3f& hi, F&& f) {
    for (const auto& [begin, end] : CandidateRanges(lo, hi)) f(size_t{begin}, size_t{end});
  }

  // An axis-aligned box in W, mm.
  struct Box {
    Eigen::Vector3f lo, hi;
  };
  // Calls f(begin, end) with the cell-order positions of each occupied cell whose box passes
  // keep(box). keep is asked of the boxes around groups of cells first and must be conservative:
  // true for a box whenever it would be true for any box inside it (an overlap test). The boxes
  // are grown by the largest move since the build, so every surfel's displaced point lies in its
  // cell's box.
  template <class Keep, class F>
  void ForEachCellWhere(Keep&& keep, F&& f) const;
  // The same, asking keep of eight boxes at once (the children of one node, in lanes):
  // keep(boxes) returns a bit mask, bit j set if boxes.lo[.][j], boxes.hi[.][j] passes. Bits of
  // lanes that hold no child are ignored. The boxes are grown as above. keep may instead take
  // (boxes, bounds, moved): the children's plane bounds too (below), and the largest move.
  static constexpr int kLanes = 8;
  struct LaneBoxes {
    float lo[3][kLanes], hi[3][kLanes];  // [axis][lane], W, mm
  };
  // A plane bound, of a cell or of a node's cells: their displaced points as built lie within r
  // of c and within h of the plane through c normal to n (a unit vector: a cell's mean normal,
  // a node's its children's mean), W, mm; a point moved by m since lies within r + m and h + m.
  // (A curved face is nearly flat over a cell, and not far from it over a node of a few cells:
  // the plane bounds their height in a turned frame far better than their box.) A node's bound
  // is built from its children's, so it holds whatever they hold.
  struct PlaneBound {
    float c[3], n[3], r, h;
  };
  // The plane bounds of a node's children, in lanes, as LaneBoxes.
  struct LaneBounds {
    float c[3][kLanes], n[3][kLanes], r[kLanes], h[kLanes];
    PlaneBound Lane(int j) const {
      return {{c[0][j], c[1][j], c[2][j]}, {n[0][j], n[1][j], n[2][j]}, r[j], h[j]};
    }
  };
  // (f may take a third argument, the cell's PlaneBound.)
  //
  // How far the points of a bound reach from its centre c along the unit direction e, moved by
  // up to `moved` mm since the build: |e.(p - c)| <= min(r, |e.n| h + |e x n| r), both grown by
  // the move (and a hair for float rounding).
  static float Reach(const PlaneBound& b, const float e[3], float moved) {
    const float r = b.r + moved + 1e-4f, h = b.h + moved + 1e-4f;
    const float along = std::abs(e[0] * b.n[0] + e[1] * b.n[1] + e[2] * b.n[2]);
    const float across = std::sqrt(std::max(0.0f, 1.0f - along * along));
    return std::min(r, along * h + across * r) * 1.0001f;
  }
  template <class Keep8, class F>
  void ForEachCellWhereInLanes(Keep8&& keep, F&& f) const;

  double cell_mm() const { return cell_mm_; }
  // The largest move of any surfel since the last build, mm.
  double moved_mm() const { return moved_mm_; }
  int rebuilds() const { return rebuilds_; }

 private:
  void Build(const SurfelState& state);
  void BuildColumns();
  void BuildHierarchy(const SurfelState& state);
  // The cells {x0, y0, z0, x1, y1, z1} of the box [lo, hi] grown by the largest move, cut to
  // the occupied cells' bounds (a box far larger than the part, from a wheel pressed absurdly
  // deep, costs no more than the part; NaN bounds give the whole part).
  std::array<int64_t, 6> CellBox(const Eigen::Vector3f& lo, const Eigen::Vector3f& hi) const;
  uint32_t BuildNode(uint32_t begin, uint32_t end);  // over hier_cells_[begin, end)
  uint32_t BuildWide(uint32_t node);                 // the wide node over binary `node`
  static uint64_t Mix(uint64_t k) {                  // splitmix64 finaliser
    k ^= k >> 30;
    k *= 0xbf58476d1ce4e5b9ULL;
    k ^= k >> 27;
    k *= 0x94d049bb133111ebULL;
    return k ^ (k >> 31);
  }
  static uint64_t Key(int64_t ix, int64_t iy, int64_t iz) {
    const uint64_t m = (1u << 21) - 1;
    return (static_cast<uint64_t>(ix) & m) | ((static_cast<uint64_t>(iy) & m) << 21) |
           ((static_cast<uint64_t>(iz) & m) << 42);
  }
  int64_t Find(uint64_t key) const {  // slot of key in the table, or -1
    for (uint64_t slot = Mix(key) & mask_;; slot = (slot + 1) & mask_) {
      if (keys_[slot] == key) return static_cast<int64_t>(slot);
      if (keys_[slot] == kEmpty) return -1;
    }
  }
  static constexpr uint64_t kEmpty = ~uint64_t{0};

  const WorkpieceModel& model_;
  double cell_mm_;
  double moved_mm_ = 0;
  int rebuilds_ = 0;
  Eigen::Vector3d origin_;
  // A surfel moves along -n only, so its displaced point moves along axis a by at most
  // |n_a| times its move: the largest |n_a| of any surfel, per axis (a plate's normals leave x
  // and y still), and what float rounding of a moved point can add (mm).
  Eigen::Vector3d normal_reach_ = Eigen::Vector3d::Ones();
  double rounding_mm_ = 1e-4;
  std::array<int64_t, 3> occupied_lo_{0, 0, 0}, occupied_hi_{-1, -1, -1};  // cells, inclusive
  // Open-addressing table from cell key to the range [begin, end) of `ids_`.
  std::vector<uint64_t> keys_;
  std::vector<uint32_t> begin_, end_;
  std::vector<uint32_t> slot_order_;  // scratch for the build: the occupied slots by key
  std::vector<uint32_t> ids_;
  std::vector<uint64_t> surfel_key_;  // scratch for the build: each surfel's cell key, then slot
  std::vector<float> d_build_;        // each surfel's displacement when the index was built
  SurfelArray<float> p_x_, p_y_, p_z_, n_x_, n_y_, n_z_, d_;  // in cell order (see CellOrder)
  uint64_t mask_ = 0;
  // The occupied layers [z0, z1] of each column (ix, iy), and each layer's slot: a query box is
  // much taller than the surface it meets (it takes in the wheel's rubber), and probing the
  // table for each of its cells would miss the cache. A dense grid of columns over the
  // occupied cells' x and y (with a margin for rebuilds: column (ix, iy) at
  // (iy - col_y0_) col_nx_ + ix - col_x0_); column c's layers are layer_slot_[col_first_[c] +
  // iz - col_z0_[c]] (the slot, or -1: none), col_first_[c] = -1 if it has none. Unused if
  // !columns_ok_ (a part too large for the grid, or a rebuild that outgrew it): then queries
  // probe the table for every cell.
  int64_t col_x0_ = 0, col_y0_ = 0, col_nx_ = 0, col_ny_ = 0;
  std::vector<int32_t> col_first_, col_z0_, col_z1_, layer_slot_;
  bool columns_ok_ = false, columns_grow_ = false;   // (grow: the first build may allocate)
  std::vector<std::array<int32_t, 5>> box_columns_;  // scratch: the query box's columns
  // The last cell box that ForEachCandidateRange probed ({x0, y0, z0, x1, y1, z1}; x1 < x0 when
  // none since the last build) and the id ranges [begin, end) of its occupied cells, in order.
  std::array<int64_t, 6> cached_box_{0, 0, 0, -1, -1, -1};
  std::vector<Range> cached_ranges_;
  // The cached box's occupied cells, in order: their centres (W, mm) and id ranges; and the
  // ranges of those that pass an oriented box's test (the last call's).
  std::vector<float> cached_cx_, cached_cy_, cached_cz_;
  std::vector<Range> cached_cells_, turned_ranges_;
  std::vector<uint8_t> cell_keep_;
  // The hierarchy: node 0 is the root (none if empty); a leaf is one occupied cell (its id range
  // [first, last)), an inner node has children first and last.
  // Grinding moves a point along -n only: by up to `moved` mm, its box grows by moved * down
  // below and moved * up above, per axis (down = max(0, n), up = max(0, -n) over its surfels'
  // normals), so a face ground flat stays as tight as it was built.
  struct Node {
    Box box;
    Eigen::Vector3f down, up;
    uint32_t first = 0, last = 0;
    bool leaf = false;
    PlaneBound bound{};
  };
  std::vector<Node> nodes_;  // scratch for the build: the binary tree, then collapsed
  // The hierarchy as traversed: the binary tree collapsed to up to kLanes children a node
  // (three levels, fewer where a leaf comes first), structure-of-arrays, so that one pass of
  // vector lanes tests a node's children. wide_[0] is the root. A child is a leaf (one occupied
  // cell, its cell-order range [first, last)) or a node (first: its index in wide_).
  struct WideNode {
    float lo[3][kLanes], hi[3][kLanes], down[3][kLanes], up[3][kLanes];
    uint32_t first[kLanes], last[kLanes];
    uint32_t used = 0, leaf = 0;  // bit masks over the lanes
    LaneBounds bound;
  };
  std::vector<WideNode> wide_;
  // Scratch for the build: the occupied cells' boxes and id ranges, reordered by the splits.
  struct HierCell {
    Box box;
    Eigen::Vector3f down, up;
    uint32_t begin, end;
    PlaneBound bound;
  };
  std::vector<HierCell> hier_cells_;
};

template <class Keep, class F>
void SurfelIndex::ForEachCellWhere(Keep&& keep, F&& f) const {
  ForEachCellWhereInLanes(
      [&keep](const LaneBoxes& b) {
        uint32_t mask = 0;
        for (int j = 0; j < kLanes; ++j) {
          const Box box{{b.lo[0][j], b.lo[1][j], b.lo[2][j]}, {b.hi[0][j], b.hi[1][j], b.hi[2][j]}};
          mask |= static_cast<uint32_t>(keep(box)) << j;
        }
        return mask;
      },
      std::forward<F>(f));
}

template <class Keep8, class F>
void SurfelIndex::ForEachCellWhereInLanes(Keep8&& keep, F&& f) const {
  if (wide_.empty()) return;
  const float moved = static_cast<float>(moved_mm_);
  constexpr float kRounding = 1e-4f;  // mm, float rounding of the boxes and the points
  // Each level pushes at most kLanes - 1 more than it pops; the binary tree's median splits keep
  // its depth near log2 of the cell count (under 33), and a wide level spans at least one.
  uint32_t stack[kLanes * 40];
  int top = 0;
  stack[top++] = 0;
  LaneBoxes grown;
  while (top > 0) {
    const uint32_t at = stack[--top];
    const WideNode& node = wide_[at];
    for (int a = 0; a < 3; ++a) {
      for (int j = 0; j < kLanes; ++j) {
        grown.lo[a][j] = node.lo[a][j] - moved * node.down[a][j] - kRounding;
        grown.hi[a][j] = node.hi[a][j] + moved * node.up[a][j] + kRounding;
      }
    }
    uint32_t pass;
    if constexpr (std::is_invocable_v<Keep8, const LaneBoxes&, const LaneBounds&, float>) {
      pass = static_cast<uint32_t>(keep(grown, node.bound, moved)) & node.used;
    } else {
      pass = static_cast<uint32_t>(keep(grown)) & node.used;
    }
    for (uint32_t m = pass & node.leaf; m != 0; m &= m - 1) {
      const int j = __builtin_ctz(m);
      if constexpr (std::is_invocable_v<F, size_t, size_t, const PlaneBound&>) {
        f(size_t{node.first[j]}, size_t{node.last[j]}, node.bound.Lane(j));
      } else {
        f(size_t{node.first[j]}, size_t{node.last[j]});
      }
    }
    for (uint32_t m = pass & ~node.leaf; m != 0; m &= m - 1) {
      const uint32_t child = node.first[__builtin_ctz(m)];
      const char* line_at = reinterpret_cast<const char*>(&wide_[child]);
      for (size_t line = 0; line < sizeof(WideNode); line += 64) __builtin_prefetch(line_at + line);
      stack[top++] = child;
    }
  }
}

}  // namespace surfgrind::sim
