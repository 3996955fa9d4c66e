#include "surfgrind/sim/process/surfel_index.h"

#include <algorithm>
#include <cmath>

namespace surfgrind::sim {

SurfelIndex::SurfelIndex(const WorkpieceModel& model, const SurfelState& state, double cell_mm)
    : model_(model), cell_mm_(cell_mm) {
  Eigen::Vector3f lo = Eigen::Vector3f::Constant(INFINITY);
  Eigen::Vector3f reach = Eigen::Vector3f::Zero();
  float largest = 0;
  for (size_t i = 0; i < model.size(); ++i) {
    const Eigen::Vector3f q = state.DisplacedPoint(model, i);
    lo = lo.cwiseMin(q);
    reach = reach.cwiseMax(model.n_W[i].cwiseAbs());
    const float size = q.cwiseAbs().maxCoeff();
    if (std::isfinite(size)) largest = std::max(largest, size);
  }
  // NaN normals (none in a valid model) would give no reach: then every axis moves fully.
  for (int axis = 0; axis < 3; ++axis) {
    normal_reach_[axis] = std::isfinite(reach[axis]) ? std::min(1.0f, reach[axis]) : 1.0;
  }
  // A coordinate's float rounding is half an ulp of the largest (2^-24 relative); a moved point
  // is a few roundings from the one built: eight ulps, and 0.1 um at least.
  rounding_mm_ = std::max(1e-4, 8.0 * std::ldexp(static_cast<double>(largest), -23));
  // The origin sits well below every point, so cell coordinates stay non-negative even after
  // points move; 21 bits per axis cover 2 million cells, 2 km at 1 mm cells.
  origin_ = lo.cast<double>() - Eigen::Vector3d::Constant(64 * cell_mm_);
  size_t slots = 64;
  while (slots < 2 * model.size() + 64) slots *= 2;  // at most one occupied cell per surfel
  keys_.assign(slots, kEmpty);
  begin_.assign(slots, 0);
  end_.assign(slots, 0);
  mask_ = slots - 1;
  // The cell-order arrays carry kCellOrderPad zeros past the end: vector lanes read that far.
  ids_.assign(model.size() + kCellOrderPad, 0);
  surfel_key_.resize(model.size());
  d_build_.resize(model.size());
  for (auto* a : {&p_x_, &p_y_, &p_z_, &n_x_, &n_y_, &n_z_, &d_}) {
    a->resize(model.size() + kCellOrderPad);
    std::fill(a->begin() + model.size(), a->end(), 0.0f);
  }
  Build(state);
  // The column grid over the occupied cells' x and y, four cells wider on every side (points
  // move inward by their allowance at most, a few cells), and room for twice the first build's
  // layers, so that rebuilds fit without allocating; should one not, queries probe the table.
  // A part whose grid would pass 4 M columns (8 m square at 2 mm cells) goes without.
  constexpr int64_t kMargin = 4, kMaxColumns = int64_t{1} << 22;
  if (model.size() > 0) {
    const int64_t nx = occupied_hi_[0] - occupied_lo_[0] + 1 + 2 * kMargin;
    const int64_t ny = occupied_hi_[1] - occupied_lo_[1] + 1 + 2 * kMargin;
    if (nx * ny <= kMaxColumns) {
      col_x0_ = occupied_lo_[0] - kMargin;
      col_y0_ = occupied_lo_[1] - kMargin;
      col_nx_ = nx;
      col_ny_ = ny;
      col_first_.assign(nx * ny, -1);
      col_z0_.assign(nx * ny, 0);
      col_z1_.assign(nx * ny, 0);
      columns_grow_ = true;
      BuildColumns();
      columns_grow_ = false;
      layer_slot_.reserve(2 * layer_slot_.size() + 4096);
    }
  }
}

void SurfelIndex::BuildColumns() {
  columns_ok_ = false;
  if (col_first_.empty()) return;
  if (occupied_lo_[0] < col_x0_ || occupied_lo_[1] < col_y0_ ||
      occupied_hi_[0] >= col_x0_ + col_nx_ || occupied_hi_[1] >= col_y0_ + col_ny_) {
    return;  // the cells left the grid
  }
  std::fill(col_first_.begin(), col_first_.end(), -1);
  const uint64_t m = (1u << 21) - 1;
  auto column_of = [&](uint64_t key) {
    const int64_t ix = static_cast<int64_t>(key & m), iy = static_cast<int64_t>((key >> 21) & m);
    return static_cast<size_t>((iy - col_y0_) * col_nx_ + (ix - col_x0_));
  };
  for (uint64_t key : keys_) {  // each column's layers (col_first_ >= 0: seen)
    if (key == kEmpty) continue;
    const size_t c = column_of(key);
    const int32_t iz = static_cast<int32_t>(key >> 42);
    if (col_first_[c] < 0) {
      col_first_[c] = 0;
      col_z0_[c] = col_z1_[c] = iz;
    } else {
      col_z0_[c] = std::min(col_z0_[c], iz);
      col_z1_[c] = std::max(col_z1_[c], iz);
    }
  }
  size_t layers = 0;
  for (size_t c = 0; c < col_first_.size(); ++c) {
    if (col_first_[c] < 0) continue;
    col_first_[c] = static_cast<int32_t>(layers);
    layers += static_cast<size_t>(col_z1_[c] - col_z0_[c]) + 1;
    if (layers > INT32_MAX) return;
  }
  // After the first build, within the room reserved for rebuilds only (no allocation).
  if (!columns_grow_ && layers > layer_slot_.capacity()) return;
  layer_slot_.assign(layers, -1);
  for (size_t slot = 0; slot < keys_.size(); ++slot) {
    if (keys_[slot] == kEmpty) continue;
    const size_t c = column_of(keys_[slot]);
    const int32_t iz = static_cast<int32_t>(keys_[slot] >> 42);
    layer_slot_[static_cast<size_t>(col_first_[c]) + (iz - col_z0_[c])] =
        static_cast<int32_t>(slot);
  }
  columns_ok_ = true;
}

void SurfelIndex::Build(const SurfelState& state) {
  const size_t n = model_.size();
  std::fill(keys_.begin(), keys_.end(), kEmpty);
  occupied_lo_ = {INT64_MAX, INT64_MAX, INT64_MAX};
  occupied_hi_ = {-1, -1, -1};
  for (size_t i = 0; i < n; ++i) {
    const Eigen::Vector3d c = (state.DisplacedPoint(model_, i).cast<double>() - origin_) / cell_mm_;
    const std::array<int64_t, 3> cell{static_cast<int64_t>(std::floor(c.x())),
                                      static_cast<int64_t>(std::floor(c.y())),
                                      static_cast<int64_t>(std::floor(c.z()))};
    surfel_key_[i] = Key(cell[0], cell[1], cell[2]);
    for (int axis = 0; axis < 3; ++axis) {
      occupied_lo_[axis] = std::min(occupied_lo_[axis], cell[axis]);
      occupied_hi_[axis] = std::max(occupied_hi_[axis], cell[axis]);
    }
  }
  if (n == 0) occupied_lo_ = {0, 0, 0};  // no cells: every box is empty (hi < lo)
  // Count per cell (end_ holds the count), then prefix sums, then place the ids.
  for (size_t i = 0; i < n; ++i) {
    uint64_t slot = Mix(surfel_key_[i]) & mask_;
    while (keys_[slot] != kEmpty && keys_[slot] != surfel_key_[i]) slot = (slot + 1) & mask_;
    if (keys_[slot] == kEmpty) {
      keys_[slot] = surfel_key_[i];
      end_[slot] = 0;
    }
    ++end_[slot];
    surfel_key_[i] = slot;  // the key is in the table now: keep where, for the placement
  }
  // The cells laid out in key order, (z, y, x) as Query visits them: neighbours along x are
  // neighbours in memory, so a query's row of cells streams as one range (the hash table's
  // order would scatter them over the arrays). Room for rebuilds, as for the hierarchy.
  slot_order_.clear();
  for (size_t slot = 0; slot < keys_.size(); ++slot) {
    if (keys_[slot] != kEmpty) slot_order_.push_back(static_cast<uint32_t>(slot));
  }
  if (slot_order_.capacity() < 2 * slot_order_.size()) slot_order_.reserve(2 * slot_order_.size());
  std::sort(slot_order_.begin(), slot_order_.end(),
            [this](uint32_t a, uint32_t b) { return keys_[a] < keys_[b]; });
  uint32_t at = 0;
  for (const uint32_t slot : slot_order_) {
    begin_[slot] = at;
    at += end_[slot];
    end_[slot] = begin_[slot];  // the fill cursor; ends at begin + count
  }
  for (size_t i = 0; i < n; ++i) ids_[end_[surfel_key_[i]]++] = static_cast<uint32_t>(i);
  for (size_t k = 0; k < n; ++k) {
    const uint32_t i = ids_[k];
    p_x_[k] = model_.p_WB[i].x();
    p_y_[k] = model_.p_WB[i].y();
    p_z_[k] = model_.p_WB[i].z();
    n_x_[k] = model_.n_W[i].x();
    n_y_[k] = model_.n_W[i].y();
    n_z_[k] = model_.n_W[i].z();
    d_[k] = state.d_mm[i];
  }
  std::copy(state.d_mm.begin(), state.d_mm.end(), d_build_.begin());
  moved_mm_ = 0;
  cached_box_ = {0, 0, 0, -1, -1, -1};  // the cells' ranges changed; this box is empty
  cached_ranges_.clear();
  BuildHierarchy(state);
}

void SurfelIndex::BuildHierarchy(const SurfelState& state) {
  hier_cells_.clear();
  for (size_t slot = 0; slot < keys_.size(); ++slot) {
    if (keys_[slot] == kEmpty) continue;
    Box b{Eigen::Vector3f::Constant(INFINITY), Eigen::Vector3f::Constant(-INFINITY)};
    Eigen::Vector3f down = Eigen::Vector3f::Zero(), up = Eigen::Vector3f::Zero();
    for (uint32_t k = begin_[slot]; k < end_[slot]; ++k) {
      const Eigen::Vector3f p = state.DisplacedPoint(model_, ids_[k]);
      b.lo = b.lo.cwiseMin(p);
      b.hi = b.hi.cwiseMax(p);
      const Eigen::Vector3f n = model_.n_W[ids_[k]];
      down = down.cwiseMax(n);
      up = up.cwiseMax(-n);
    }
    // The leaf bound: the mean normal, and the points' reach from the box's centre, along it
    // and in all.
    Eigen::Vector3f mean = Eigen::Vector3f::Zero();
    for (uint32_t k = begin_[slot]; k < end_[slot]; ++k) mean += model_.n_W[ids_[k]];
    const float norm = mean.norm();
    mean =
        norm > 0 && std::isfinite(norm) ? Eigen::Vector3f(mean / norm) : Eigen::Vector3f::UnitZ();
    const Eigen::Vector3f centre = 0.5f * (b.lo + b.hi);
    float r = 0, h = 0;
    for (uint32_t k = begin_[slot]; k < end_[slot]; ++k) {
      const Eigen::Vector3f t = state.DisplacedPoint(model_, ids_[k]) - centre;
      r = std::max(r, t.norm());
      h = std::max(h, std::abs(t.dot(mean)));
    }
    PlaneBound bound{{centre.x(), centre.y(), centre.z()}, {mean.x(), mean.y(), mean.z()}, r, h};
    if (!std::isfinite(r) || !std::isfinite(h)) bound.r = bound.h = INFINITY;  // no bound
    hier_cells_.push_back({b, down, up, begin_[slot], end_[slot], bound});
  }
  // Room for rebuilds, whose cells barely change, without allocating (as the column table).
  if (nodes_.capacity() == 0) {
    nodes_.reserve(4 * hier_cells_.size() + 64);
    hier_cells_.reserve(2 * hier_cells_.size() + 32);
  }
  nodes_.clear();
  wide_.clear();
  if (hier_cells_.empty()) return;
  BuildNode(0, static_cast<uint32_t>(hier_cells_.size()));
  if (wide_.capacity() == 0) {  // (as above)
    wide_.reserve(nodes_.capacity() / 4 + 16);
  }
  BuildWide(0);
}

// Collapses the binary subtree at `node` into one wide node: its children are the subtree's
// nodes about three levels down (a leaf stays where it comes first), each a leaf or the wide
// node over its own subtree, built after.
uint32_t SurfelIndex::BuildWide(uint32_t node) {
  uint32_t kids[kLanes];
  int count = 1;
  kids[0] = node;
  // Split the inner kid with the most area (it is the likeliest to be entered) until the lanes
  // are full or every kid is a leaf; a lone leaf at the root stays a child of the root.
  while (count < kLanes) {
    int widest = -1;
    float most = -1;
    for (int j = 0; j < count; ++j) {
      const Node& k = nodes_[kids[j]];
      if (k.leaf) continue;
      const Eigen::Vector3f e = k.box.hi - k.box.lo;
      const float area = e.x() * e.y() + e.y() * e.z() + e.z() * e.x();
      if (area > most) {
        most = area;
        widest = j;
      }
    }
    if (widest < 0) break;
    const Node& split = nodes_[kids[widest]];
    kids[count++] = split.last;
    kids[widest] = split.first;
  }
  const uint32_t at = static_cast<uint32_t>(wide_.size());
  wide_.emplace_back();
  for (int j = 0; j < kLanes; ++j) {
    const bool used = j < count;
    const Node& k = nodes_[kids[used ? j : 0]];
    WideNode& w = wide_[at];
    for (int a = 0; a < 3; ++a) {  // unused lanes hold zeros: finite, and masked off
      w.lo[a][j] = used ? k.box.lo[a] : 0.0f;
      w.hi[a][j] = used ? k.box.hi[a] : 0.0f;
      w.down[a][j] = used ? k.down[a] : 0.0f;
      w.up[a][j] = used ? k.up[a] : 0.0f;
    }
    for (int a = 0; a < 3; ++a) {
      w.bound.c[a][j] = used ? k.bound.c[a] : 0.0f;
      w.bound.n[a][j] = used ? k.bound.n[a] : 0.0f;
    }
    w.bound.r[j] = used ? k.bound.r : 0.0f;
    w.bound.h[j] = used ? k.bound.h : 0.0f;
    w.first[j] = used && k.leaf ? k.first : 0;
    w.last[j] = used && k.leaf ? k.last : 0;
    w.used |= static_cast<uint32_t>(used) << j;
    w.leaf |= static_cast<uint32_t>(used && k.leaf) << j;
  }
  for (int j = 0; j < count; ++j) {
    if (nodes_[kids[j]].leaf) continue;
    const uint32_t child = BuildWide(kids[j]);  // (wide_ grows: index it afresh)
    wide_[at].first[j] = child;
  }
  return at;
}

namespace {

// The plane bound of two children's points (each within its own bound) in their box: centred
// on the box, normal to the children's mean normal. A child's points lie within its r of its
// centre, so within |c_k - c| + r_k of c, and within its reach along n (Reach, exact in double)
// of its centre, so within |(c_k - c).n| + that of the plane; all lie in the box, within half
// its diagonal of c, and no point is farther from the plane than from c. In double, rounded up
// to float.
SurfelIndex::PlaneBound MergeBounds(const SurfelIndex::PlaneBound& a,
                                    const SurfelIndex::PlaneBound& b, const SurfelIndex::Box& box) {
  const Eigen::Vector3d lo = box.lo.cast<double>(), hi = box.hi.cast<double>();
  const Eigen::Vector3d c = 0.5 * (lo + hi);
  auto vec = [](const float v[3]) { return Eigen::Vector3d(v[0], v[1], v[2]); };
  Eigen::Vector3d n = vec(a.n) + vec(b.n);
  n = n.norm() > 1e-3 ? Eigen::Vector3d(n.normalized()) : vec(a.n).normalized();
  double r = 0, h = 0;
  for (const SurfelIndex::PlaneBound* k : {&a, &b}) {
    const Eigen::Vector3d d = vec(k->c) - c, nk = vec(k->n);
    const double along = std::min(1.0, std::abs(n.dot(nk)) / nk.norm());
    const double across = std::sqrt(std::max(0.0, 1.0 - along * along));
    const double reach = std::min<double>(k->r, along * k->h + across * k->r);
    r = std::max(r, d.norm() + k->r);
    h = std::max(h, std::abs(d.dot(n)) + reach);
  }
  r = std::min(r, 0.5 * (hi - lo).norm());
  h = std::min(h, r);
  SurfelIndex::PlaneBound out;
  for (int i = 0; i < 3; ++i) {
    out.c[i] = static_cast<float>(c[i]);
    out.n[i] = static_cast<float>(n[i]);
  }
  // Up by a millionth, and the centre's and the normal's rounding to float (at most 1e-7 of
  // the coordinates and of r).
  const double slack = 1e-6 * (r + c.cwiseAbs().maxCoeff());
  out.r = static_cast<float>(r + slack) * (1 + 1e-6f);
  out.h = static_cast<float>(h + slack) * (1 + 1e-6f);
  if (!std::isfinite(out.r) || !std::isfinite(out.h) || !n.allFinite()) {
    out.r = out.h = INFINITY;  // no bound (as a child without one)
    out.n[0] = out.n[1] = 0;
    out.n[2] = 1;
  }
  return out;
}

}  // namespace

// Median splits along the longest axis of the cells' centres: a balanced tree (depth about
// log2 of the cell count), so a traversal's stack stays short.
uint32_t SurfelIndex::BuildNode(uint32_t begin, uint32_t end) {
  const uint32_t at = static_cast<uint32_t>(nodes_.size());
  nodes_.emplace_back();
  if (end - begin == 1) {
    const HierCell& c = hier_cells_[begin];
    nodes_[at] = {c.box, c.down, c.up, c.begin, c.end, true, c.bound};
    return at;
  }
  Eigen::Vector3f lo = Eigen::Vector3f::Constant(INFINITY), hi = -lo;
  for (uint32_t k = begin; k < end; ++k) {
    const Eigen::Vector3f centre = 0.5f * (hier_cells_[k].box.lo + hier_cells_[k].box.hi);
    lo = lo.cwiseMin(centre);
    hi = hi.cwiseMax(centre);
  }
  int axis = 0;
  (hi - lo).maxCoeff(&axis);
  const uint32_t mid = begin + (end - begin) / 2;
  std::nth_element(hier_cells_.begin() + begin, hier_cells_.begin() + mid,
                   hier_cells_.begin() + end, [axis](const HierCell& a, const HierCell& b) {
                     return a.box.lo[axis] + a.box.hi[axis] < b.box.lo[axis] + b.box.hi[axis];
                   });
  const uint32_t left = BuildNode(begin, mid);
  const uint32_t right = BuildNode(mid, end);
  const Box& a = nodes_[left].box;
  const Box& b = nodes_[right].box;
  const Node& na = nodes_[left];
  const Node& nb = nodes_[right];
  const Box box{a.lo.cwiseMin(b.lo), a.hi.cwiseMax(b.hi)};
  nodes_[at] = {box,   na.down.cwiseMax(nb.down),           na.up.cwiseMax(nb.up), left, right,
                false, MergeBounds(na.bound, nb.bound, box)};
  return at;
}

std::array<int64_t, 6> SurfelIndex::CellBox(const Eigen::Vector3f& lo,
                                            const Eigen::Vector3f& hi) const {
  // Points moved since the build (along -n) may have left their cells by this much per axis.
  const Eigen::Vector3d pad =
      moved_mm_ > 0 ? Eigen::Vector3d(moved_mm_ * normal_reach_.array() + rounding_mm_)
                    : Eigen::Vector3d::Zero();
  const Eigen::Vector3d a = (lo.cast<double>() - origin_ - pad) / cell_mm_;
  const Eigen::Vector3d b = (hi.cast<double>() - origin_ + pad) / cell_mm_;
  std::array<int64_t, 6> box;
  for (int axis = 0; axis < 3; ++axis) {
    // In double until cut to the bounds, so that no huge or NaN value is cast to an integer.
    const double first = static_cast<double>(occupied_lo_[axis]);
    const double last = static_cast<double>(occupied_hi_[axis]);
    double c0 = std::floor(a[axis]), c1 = std::floor(b[axis]);
    if (!(c0 >= first)) c0 = first;
    if (!(c1 <= last)) c1 = last;
    box[axis] = static_cast<int64_t>(std::min(c0, last + 1));
    box[axis + 3] = static_cast<int64_t>(std::max(c1, first - 1));
  }
  return box;
}

void SurfelIndex::Refresh(const SurfelState& state) {
  if (moved_mm_ > 0.5 * cell_mm_) {
    Build(state);
    BuildColumns();
    ++rebuilds_;
  }
}

std::span<const SurfelIndex::Range> SurfelIndex::CandidateRanges(const Eigen::Vector3f& lo,
                                                                 const Eigen::Vector3f& hi) {
  const std::array<int64_t, 6> box = CellBox(lo, hi);
  const auto [x0, y0, z0, x1, y1, z1] = box;
  if (box != cached_box_) {
    cached_ranges_.clear();
    cached_cells_.clear();
    cached_cx_.clear();
    cached_cy_.clear();
    cached_cz_.clear();
    // Each column's occupied layers first, then the cells in Query's order (z, y, x).
    // The columns that have layers in the box, in (y, x) order: {ix, iy, z0, z1, first}.
    box_columns_.clear();
    for (int64_t iy = y0; iy <= y1; ++iy) {
      for (int64_t ix = x0; ix <= x1; ++ix) {
        if (!columns_ok_) {  // every column, probing the table for every layer (first -1)
          box_columns_.push_back(
              {static_cast<int32_t>(ix), static_cast<int32_t>(iy), INT32_MIN, INT32_MAX, -1});
          continue;
        }
        if (ix < col_x0_ || ix >= col_x0_ + col_nx_ || iy < col_y0_ || iy >= col_y0_ + col_ny_) {
          continue;
        }
        const size_t c = static_cast<size_t>((iy - col_y0_) * col_nx_ + (ix - col_x0_));
        if (col_first_[c] < 0 || col_z1_[c] < z0 || col_z0_[c] > z1) continue;
        box_columns_.push_back({static_cast<int32_t>(ix), static_cast<int32_t>(iy), col_z0_[c],
                                col_z1_[c], col_first_[c]});
      }
    }
    for (int64_t iz = z0; iz <= z1; ++iz) {
      for (const auto& [ix, iy, layer0, layer1, first] : box_columns_) {
        if (iz < layer0 || iz > layer1) continue;
        const int64_t slot = first >= 0 ? layer_slot_[static_cast<size_t>(first) + (iz - layer0)]
                                        : Find(Key(ix, iy, iz));
        if (slot < 0) continue;
        cached_cells_.emplace_back(begin_[slot], end_[slot]);
        cached_cx_.push_back(static_cast<float>(origin_.x() + (ix + 0.5) * cell_mm_));
        cached_cy_.push_back(static_cast<float>(origin_.y() + (iy + 0.5) * cell_mm_));
        cached_cz_.push_back(static_cast<float>(origin_.z() + (iz + 0.5) * cell_mm_));
        if (!cached_ranges_.empty() && cached_ranges_.back().second == begin_[slot]) {
          cached_ranges_.back().second = end_[slot];  // the next cell in memory: one range
        } else {
          cached_ranges_.emplace_back(begin_[slot], end_[slot]);
        }
      }
    }
    cached_box_ = box;
  }
  return cached_ranges_;
}

std::span<const SurfelIndex::Range> SurfelIndex::CandidateRanges(const Eigen::Vector3f& lo,
                                                                 const Eigen::Vector3f& hi,
                                                                 const OrientedBox& box) {
  CandidateRanges(lo, hi);
  // A cell's cube, grown as CellBox grows a query (points moved since the build may have left
  // their cells by that much), against each face pair of the box: separated along axis k if
  // the centres' distance along it exceeds the box's half extent plus the cube's radius there.
  // In float, with the rounding of a coordinate as margin.
  const Eigen::Vector3d pad =
      moved_mm_ > 0 ? Eigen::Vector3d(moved_mm_ * normal_reach_.array() + rounding_mm_)
                    : Eigen::Vector3d::Zero();
  const Eigen::Vector3f h = (0.5 * Eigen::Vector3d::Constant(cell_mm_) + pad).cast<float>();
  const float margin = static_cast<float>(rounding_mm_);
  float r[3][3], limit[3], at[3];
  for (int k = 0; k < 3; ++k) {
    for (int j = 0; j < 3; ++j) r[k][j] = box.R(k, j);
    limit[k] = box.half[k] + std::abs(r[k][0]) * h.x() + std::abs(r[k][1]) * h.y() +
               std::abs(r[k][2]) * h.z() + margin;
    at[k] = r[k][0] * box.centre.x() + r[k][1] * box.centre.y() + r[k][2] * box.centre.z();
  }
  const size_t n = cached_cells_.size();
  if (cell_keep_.size() < n) cell_keep_.resize(n);
  const float *cx = cached_cx_.data(), *cy = cached_cy_.data(), *cz = cached_cz_.data();
  uint8_t* keep = cell_keep_.data();
  for (size_t c = 0; c < n; ++c) {  // (lanes: GCC vectorises this)
    bool in = true;
    for (int k = 0; k < 3; ++k) {
      const float along = r[k][0] * cx[c] + r[k][1] * cy[c] + r[k][2] * cz[c] - at[k];
      in &= std::abs(along) <= limit[k];
    }
    keep[c] = in;
  }
  turned_ranges_.clear();
  for (size_t c = 0; c < n; ++c) {
    if (!keep[c]) continue;
    const auto [begin, end] = cached_cells_[c];
    if (!turned_ranges_.empty() && turned_ranges_.back().second == begin) {
      turned_ranges_.back().second = end;
    } else {
      turned_ranges_.emplace_back(begin, end);
    }
  }
  return turned_ranges_;
}

void SurfelIndex::Query(const Eigen::Vector3f& lo, const Eigen::Vector3f& hi,
                        std::vector<uint32_t>& out) const {
  out.clear();
  const auto [x0, y0, z0, x1, y1, z1] = CellBox(lo, hi);
  for (int64_t iz = z0; iz <= z1; ++iz) {
    for (int64_t iy = y0; iy <= y1; ++iy) {
      for (int64_t ix = x0; ix <= x1; ++ix) {
        const int64_t slot = Find(Key(ix, iy, iz));
        if (slot < 0) continue;
        out.insert(out.end(), ids_.begin() + begin_[slot], ids_.begin() + end_[slot]);
      }
    }
  }
}

}  // namespace surfgrind::sim
