#include "surfgrind/sim/process/simulation.h"

#include <immintrin.h>

#include <Eigen/Dense>
#include <Eigen/Geometry>
#include <algorithm>
#include <array>
#include <atomic>
#include <cmath>
#include <cstring>
#include <deque>
#include <stdexcept>

#include "process/scatter_kernel.h"

namespace surfgrind::sim {
namespace {

ContactGrid MakeGrid(const WheelSpec& wheel, const ProcessSpec& p) {
  ContactGrid g;
  g.nx = p.grid_nx;
  g.ny = p.grid_ny;
  const double half = p.half_length_mm > 0
                          ? p.half_length_mm
                          : std::sqrt(2.0 * wheel.radius_mm * 0.5);  // cylinder within 0.5 mm
  g.dx_mm = 2 * half / g.nx;
  g.dy_mm = wheel.width_mm / g.ny;
  g.x0_mm = -half;
  g.y0_mm = -0.5 * wheel.width_mm;
  return g;
}

// A relative pressure change of 1e-6 per iteration is far below what the removal resolves (the
// force is still met to 1e-6 by the root find); it saves about a quarter of the CG iterations
// against the solver's 1e-8 default (docs/PERFORMANCE.md).
ContactSolverOptions SolverOptions() {
  ContactSolverOptions o;
  o.tolerance = 1e-6;
  return o;
}

// The Shepard accumulators' row length for nx columns: a multiple of eight floats with room for
// a sixteen-lane window at any multiple of eight below nx (the narrow scatter's windows).
size_t ScatterStride(int nx) { return (static_cast<size_t>(std::max(nx, 1)) - 1) / 8 * 8 + 16; }

// The typical surfel spacing (1 mm for a model without grid surfels, which no step can touch).
double SpacingEstimate(const WorkpieceModel& m) {
  const double h = TypicalSpacingMm(m);
  return h > 0 ? h : 1.0;
}

// Points (each with a tag) that find those of them within `link_mm` of a point: sorted by the
// cube of side link_mm they fall in, so a search looks in the 27 cubes around it. For the links
// across the seams where faces meet (free edges, problem regions).
class NearPoints {
 public:
  explicit NearPoints(double link_mm) : link_mm_(link_mm) {}
  void Add(const Eigen::Vector3f& p, uint32_t tag) { entries_.push_back({Key(Cell(p)), tag, p}); }
  void Sort() {
    std::sort(entries_.begin(), entries_.end(), [](const Entry& a, const Entry& b) {
      return a.key != b.key ? a.key < b.key : a.tag < b.tag;
    });
  }
  bool empty() const { return entries_.empty(); }
  // f(tag) for each point within link_mm of p (p itself too, if it was added), in a fixed order.
  template <class F>
  void ForEachWithin(const Eigen::Vector3f& p, F&& f) const {
    const Eigen::Matrix<int64_t, 3, 1> c = Cell(p);
    for (int64_t dz = -1; dz <= 1; ++dz) {
      for (int64_t dy = -1; dy <= 1; ++dy) {
        for (int64_t dx = -1; dx <= 1; ++dx) {
          const uint64_t key = Key(c + Eigen::Matrix<int64_t, 3, 1>(dx, dy, dz));
          auto at = std::lower_bound(entries_.begin(), entries_.end(), key,
                                     [](const Entry& e, uint64_t k) { return e.key < k; });
          for (; at != entries_.end() && at->key == key; ++at) {
            if ((at->p - p).norm() <= link_mm_) f(at->tag);
          }
        }
      }
    }
  }

 private:
  struct Entry {
    uint64_t key;
    uint32_t tag;
    Eigen::Vector3f p;
  };
  Eigen::Matrix<int64_t, 3, 1> Cell(const Eigen::Vector3f& p) const {
    return Eigen::Vector3d((p.cast<double>() / link_mm_).array().floor()).cast<int64_t>();
  }
  static uint64_t Key(const Eigen::Matrix<int64_t, 3, 1>& c) {
    const uint64_t m = (1u << 21) - 1;
    return (static_cast<uint64_t>(c.x()) & m) | ((static_cast<uint64_t>(c.y()) & m) << 21) |
           ((static_cast<uint64_t>(c.z()) & m) << 42);
  }
  double link_mm_;
  std::vector<Entry> entries_;
};

}  // namespace

ProcessSimulation::ProcessSimulation(const WorkpieceModel& model, SurfelState& state,
                                     const WheelSpec& wheel, const ProcessSpec& process)
    : model_(model),
      state_(state),
      wheel_(wheel),
      process_(process),
      grid_(MakeGrid(wheel, process)),
      spacing_mm_(SpacingEstimate(model)),
      solver_(wheel, grid_, SolverOptions()),
      index_(model, state, std::max(2.0, 8 * spacing_mm_)) {
  // Consecutive contact points are alike: start each solve from the last one (measured to save
  // 5-25 % of the solve time, docs/PERFORMANCE.md).
  solver_.set_warm_start(true);
  const double h = spacing_mm_;
  gridding_radius_mm_ = std::max({grid_.dx_mm, grid_.dy_mm, 1.5 * h});
  const size_t cells = static_cast<size_t>(grid_.nx) * grid_.ny;
  height_.assign(cells, 0.0f);
  pressure_.assign(cells, 0.0f);
  removal_.assign(cells, 0.0f);
  removal_read_.assign(cells, 0.0f);
  // One row and sixteen floats past the padded grid: the 16-lane scan's row loads (whose lanes
  // past the rows it needs are never used).
  removal_padded_.assign(static_cast<size_t>(grid_.nx + 2) * (grid_.ny + 3) + 16, 0.0f);
  mask_.assign(cells, 0);
  gridding_.cell_start.assign(cells + 1, 0);
  gridding_.cursor.reserve(cells);
  first_touch_.assign(model.size(), -1);
  last_touch_.assign(model.size(), -1);
  trace_.grid = grid_;
  // Room for the surfels under a wheel footprint: its area over the surfel area, twice.
  const size_t expected =
      static_cast<size_t>(2.0 * (2 * -grid_.x0_mm + 2 * gridding_radius_mm_) *
                          (wheel.width_mm + 2 * gridding_radius_mm_) / (h * h)) +
      1024;
  GrowLocal(expected);
  gridding_.cell_ids.reserve(expected);
  const size_t padded = ScatterStride(grid_.nx) * (grid_.ny + 1);  // the Shepard scatter's layout
  gridding_.wsum.reserve(padded);
  gridding_.zsum.reserve(padded);
  gridding_.centre_x.reserve(ScatterStride(grid_.nx));
  gridding_.centre_y.reserve(grid_.ny + 1);
  dirty_flag_.assign(model.size(), 0);
  // Each surfel is listed at most once between flushes (its flag), and a flush recomputes each
  // affected surfel once (stamped): both lists are bounded by the surfel count.
  dirty_.assign(model.size(), 0);
  normal_scratch_.reserve(model.size() + 64);
  normal_stamp_.stamp.assign(model.size(), 0);
  FindFreeEdges();
}

ProcessSimulation::~ProcessSimulation() = default;

void ProcessSimulation::FindFreeEdges() {
  if (!(spacing_mm_ > 0)) return;
  // The edge points: every boundary surfel, with its inward tangent; and the grid surfels along
  // the edges of an untrimmed face's (u, v) domain, which lie on its edge (a boundary point that
  // falls on a grid sample is not inserted: with an interval of a spacing, a straight edge along
  // the grid has no boundary surfels at all). In runs along each edge, for the chunks below.
  std::vector<uint32_t> ids;
  std::vector<Eigen::Vector3f> inward;
  for (size_t i = model_.grid_surfel_count; i < model_.size(); ++i) {
    ids.push_back(static_cast<uint32_t>(i));
    inward.push_back(model_.t_v[i]);
  }
  for (const PatchInfo& patch : model_.patches) {
    const int nu = patch.grid_nu, nv = patch.grid_nv;
    if (nu < 2 || nv < 2 || static_cast<size_t>(patch.grid_count) != static_cast<size_t>(nu) * nv) {
      continue;  // trimmed, or poles merged: its boundary surfels are its edges
    }
    auto add_run = [&](int i0, int j0, int di, int dj, int count, float su, float sv) {
      for (int k = 0; k < count; ++k) {
        const uint32_t g =
            patch.grid_first + static_cast<uint32_t>((i0 + k * di) + nu * (j0 + k * dj));
        const Eigen::Vector3f in = su * model_.t_u[g] + sv * model_.t_v[g];
        if (!(in.squaredNorm() > 0.25f)) continue;
        ids.push_back(g);
        inward.push_back(in.normalized());
      }
    };
    add_run(0, 0, 1, 0, nu, 0, 1);        // v = v0: inward +v
    add_run(0, nv - 1, 1, 0, nu, 0, -1);  // v = v1: inward -v
    add_run(0, 0, 0, 1, nv, 1, 0);        // u = u0: inward +u
    add_run(nu - 1, 0, 0, 1, nv, -1, 0);  // u = u1: inward -u
  }
  if (ids.empty()) return;
  // Edge points of any faces (or of one face closing on itself) within 0.75 spacings of each
  // other, on opposite inward sides (a fold under 60 degrees), form a seam: the surface runs on.
  // The others are on a free edge: a hole, or the part's rim, or a fold as sharp as a box's
  // edge, past which the surface does not go on in the contact's plane.
  NearPoints near(0.75 * spacing_mm_);
  for (size_t e = 0; e < ids.size(); ++e) near.Add(model_.p_WB[ids[e]], static_cast<uint32_t>(e));
  near.Sort();
  for (size_t e = 0; e < ids.size(); ++e) {
    bool seam = false;
    near.ForEachWithin(model_.p_WB[ids[e]],
                       [&](uint32_t f) { seam |= f != e && inward[f].dot(inward[e]) < -0.5f; });
    if (seam) continue;
    edge_id_.push_back(ids[e]);
    edge_inward_.push_back(inward[e]);
  }
  if (edge_id_.empty()) return;
  // Chunks of consecutive edge points, each with the box of its base points and the largest
  // displacement at the build: a displaced point lies within that plus the index's largest move
  // of its base point. A chunk follows one run along an edge: a jump of more than two spacings
  // to the next point (the next edge, or another piece of boundary) ends it, else its box could
  // span the part and meet every step's search box.
  const float jump2 = static_cast<float>(4 * spacing_mm_ * spacing_mm_);
  for (size_t k0 = 0; k0 < edge_id_.size();) {
    EdgeChunk chunk;
    chunk.lo = chunk.hi = model_.p_WB[edge_id_[k0]];
    size_t k = k0;
    for (; k < std::min(edge_id_.size(), k0 + kEdgeChunk); ++k) {
      const uint32_t i = edge_id_[k];
      if (k > k0 && (model_.p_WB[i] - model_.p_WB[edge_id_[k - 1]]).squaredNorm() > jump2) break;
      chunk.lo = chunk.lo.cwiseMin(model_.p_WB[i]);
      chunk.hi = chunk.hi.cwiseMax(model_.p_WB[i]);
      const float d0 = model_.d0_mm[i];
      if (std::isfinite(d0)) chunk.reach_mm = std::max(chunk.reach_mm, std::abs(d0));
    }
    chunk.begin = static_cast<uint32_t>(k0);
    chunk.end = static_cast<uint32_t>(k);
    k0 = k;
    edge_chunks_.push_back(chunk);
    for (int a = 0; a < 3; ++a) {
      edge_lo_[a].push_back(chunk.lo[a] - chunk.reach_mm);
      edge_hi_[a].push_back(chunk.hi[a] + chunk.reach_mm);
    }
  }
  edge_meets_.assign(edge_chunks_.size(), 0);
  // A cell the radius reaches from a point at the edge lies within the radius of the edge line,
  // and so within the radius plus half their interval (at most a spacing) of an edge point.
  edge_reach_mm_ = gridding_radius_mm_ + spacing_mm_;
  const size_t cells_n = static_cast<size_t>(grid_.nx) * grid_.ny;
  edge_x_.reserve(edge_id_.size());
  edge_y_.reserve(edge_id_.size());
  edge_ux_.reserve(edge_id_.size());
  edge_uy_.reserve(edge_id_.size());
  edge_d2_.assign(cells_n, INFINITY);
  edge_inside_.assign(cells_n, 1);
  edge_cells_.reserve(cells_n);
}

void ProcessSimulation::CollectFreeEdges(const Eigen::Matrix3f& R_CW, const Eigen::Vector3f& p_WC,
                                         const Eigen::Vector3f& lo_W, const Eigen::Vector3f& hi_W,
                                         const SearchBox& box) {
  edge_x_.clear();
  edge_y_.clear();
  edge_ux_.clear();
  edge_uy_.clear();
  const float moved = static_cast<float>(index_.moved_mm()) + 1e-3f;
  const Eigen::Vector3f z_C = R_CW.row(2).transpose();
  // Which chunks' boxes, grown by the move, meet the search box: all of them at once, in lanes.
  const size_t chunks = edge_chunks_.size();
  {
    const float* lo[3] = {edge_lo_[0].data(), edge_lo_[1].data(), edge_lo_[2].data()};
    const float* hi[3] = {edge_hi_[0].data(), edge_hi_[1].data(), edge_hi_[2].data()};
    uint8_t* meets = edge_meets_.data();
    const float x0 = lo_W.x() - moved, y0 = lo_W.y() - moved, z0 = lo_W.z() - moved;
    const float x1 = hi_W.x() + moved, y1 = hi_W.y() + moved, z1 = hi_W.z() + moved;
    for (size_t c = 0; c < chunks; ++c) {
      // As negations: a NaN bound keeps the chunk (the points' exact test decides).
      meets[c] = !(lo[0][c] > x1) & !(hi[0][c] < x0) & !(lo[1][c] > y1) & !(hi[1][c] < y0) &
                 !(lo[2][c] > z1) & !(hi[2][c] < z0);
    }
  }
  for (size_t c = 0; c < chunks; ++c) {
    if (!edge_meets_[c]) continue;
    for (size_t k = edge_chunks_[c].begin; k < edge_chunks_[c].end; ++k) {
      const uint32_t i = edge_id_[k];
      const float d = state_.d_mm[i];
      if (!std::isfinite(d) || model_.n_W[i].dot(z_C) < 0.2f) continue;  // as the localisation
      const Eigen::Vector3f q = R_CW * (model_.p_WB[i] + d * model_.n_W[i] - p_WC);
      if (std::abs(q.x()) > box.hx || std::abs(q.y()) > box.hy || q.z() < -box.hz ||
          q.z() > box.hz_up) {
        continue;
      }
      // The inward direction in the contact plane; an edge whose inward direction is along the
      // contact normal (a wall's rim seen from above) says nothing about the plane.
      const Eigen::Vector3f in_C = R_CW * edge_inward_[k];
      const float in_norm = std::hypot(in_C.x(), in_C.y());
      if (!(in_norm >= 0.3f)) continue;
      edge_x_.push_back(q.x());
      edge_y_.push_back(q.y());
      edge_ux_.push_back(in_C.x() / in_norm);
      edge_uy_.push_back(in_C.y() / in_norm);
    }
  }
}

void ProcessSimulation::MaskBeyondFreeEdges() {
  const int nx = grid_.nx, ny = grid_.ny;
  const double reach = edge_reach_mm_, reach2 = reach * reach;
  for (size_t k = 0; k < edge_x_.size(); ++k) {
    const double ux = edge_ux_[k], uy = edge_uy_[k];
    const double ex = edge_x_[k], ey = edge_y_[k];
    const int i0 =
        std::max(0, static_cast<int>(std::ceil((ex - reach - grid_.x0_mm) / grid_.dx_mm - 0.5)));
    const int i1 = std::min(
        nx - 1, static_cast<int>(std::floor((ex + reach - grid_.x0_mm) / grid_.dx_mm - 0.5)));
    const int j0 =
        std::max(0, static_cast<int>(std::ceil((ey - reach - grid_.y0_mm) / grid_.dy_mm - 0.5)));
    const int j1 = std::min(
        ny - 1, static_cast<int>(std::floor((ey + reach - grid_.y0_mm) / grid_.dy_mm - 0.5)));
    for (int j = j0; j <= j1; ++j) {
      const double cy = grid_.y0_mm + (j + 0.5) * grid_.dy_mm - ey;
      for (int i = i0; i <= i1; ++i) {
        const double cx = grid_.x0_mm + (i + 0.5) * grid_.dx_mm - ex;
        const double d2 = cx * cx + cy * cy;
        const size_t c = static_cast<size_t>(nx) * j + i;
        if (d2 > reach2 || !(d2 < edge_d2_[c])) continue;
        if (!std::isfinite(edge_d2_[c])) edge_cells_.push_back(static_cast<uint32_t>(c));
        edge_d2_[c] = static_cast<float>(d2);
        // Inside the part: on the edge's inward side, or on the edge (a thousandth of a cell).
        edge_inside_[c] = cx * ux + cy * uy >= -1e-3 * std::min(grid_.dx_mm, grid_.dy_mm);
      }
    }
  }
  for (uint32_t c : edge_cells_) {
    if (!edge_inside_[c]) {
      mask_[c] = 0;
      height_[c] = 0;
    }
    edge_d2_[c] = INFINITY;
    edge_inside_[c] = 1;
  }
  edge_cells_.clear();
}

const float* ProcessSimulation::RemovalForReading() {
  const int nx = grid_.nx, ny = grid_.ny;
  // Common case: every cell has data (a face larger than the footprint).
  if (std::memchr(mask_.data(), 0, mask_.size()) == nullptr) return removal_.data();
  bool ghosts = false;
  std::copy(removal_.begin(), removal_.end(), removal_read_.begin());
  for (int j = 0; j < ny; ++j) {
    for (int i = 0; i < nx; ++i) {
      const size_t c = static_cast<size_t>(nx) * j + i;
      if (mask_[c]) continue;
      // The mean of the cell's neighbours with data (eight around), where any removes.
      double sum = 0;
      int count = 0;
      bool removes = false;
      for (int dj = -1; dj <= 1; ++dj) {
        for (int di = -1; di <= 1; ++di) {
          const int a = i + di, b = j + dj;
          if ((di == 0 && dj == 0) || a < 0 || b < 0 || a >= nx || b >= ny) continue;
          const size_t q = static_cast<size_t>(nx) * b + a;
          if (!mask_[q]) continue;
          sum += removal_[q];
          ++count;
          removes |= removal_[q] > 0;
        }
      }
      if (removes) {
        removal_read_[c] = static_cast<float>(sum / count);
        ghosts = true;
      }
    }
  }
  return ghosts ? removal_read_.data() : removal_.data();
}

void ProcessSimulation::GrowLocal(size_t count) {
  // Every candidate is written before the filter decides, so the buffers hold all candidates.
  for (auto* v : {&local_x_, &local_y_, &local_z_, &local_cos_}) v->resize(count);
  local_pos_.resize(count);
  removal_candidates_.resize(count);
  lowered_at_.resize(count);
  lowered_mm_.resize(count);
  collide_candidates_.resize(count);
}

void ProcessSimulation::FlushNormals() {
  const std::span<const uint32_t> dirty(dirty_.data(), dirty_count_);
  UpdateDisplacedNormals(model_, state_, dirty, normal_scratch_, normal_stamp_);
  for (uint32_t i : dirty) dirty_flag_[i] = 0;
  dirty_count_ = 0;
}

double ProcessSimulation::belt_factor() const {
  double e = 0;
  if (std::isfinite(process_.wear_volume_mm3)) e += removed_mm3_ / process_.wear_volume_mm3;
  if (std::isfinite(process_.wear_time_s)) e += time_s_ / process_.wear_time_s;
  return std::exp(-e);
}

namespace {

std::atomic<int> vector_isa_cap{static_cast<int>(VectorIsa::kAvx512)};

VectorIsa BestVectorIsa() {
  static const VectorIsa best = [] {
    if (__builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512dq") &&
        __builtin_cpu_supports("avx512vl")) {
      return VectorIsa::kAvx512;
    }
    return __builtin_cpu_supports("avx2") ? VectorIsa::kAvx2 : VectorIsa::kBaseline;
  }();
  return best;
}

}  // namespace

VectorIsa LimitVectorIsa(VectorIsa cap) {
  return static_cast<VectorIsa>(vector_isa_cap.exchange(static_cast<int>(cap)));
}

VectorIsa VectorIsaInUse() {
  return static_cast<VectorIsa>(
      std::min(static_cast<int>(BestVectorIsa()), vector_isa_cap.load(std::memory_order_relaxed)));
}

namespace {

using namespace internal;  // the scatter kernel's layout, constants and vector types

// floor and ceil of x clamped to +-4e6 (exact there): SSE2 has no rounding instruction, and the
// libm calls cost more than the rest of a point's stencil setup.
inline int FloorClamped(float x) {
  x = x > -4e6f ? x : -4e6f;  // also NaN -> -4e6
  x = x < 4e6f ? x : 4e6f;
  const int t = static_cast<int>(x);
  return t - (x < static_cast<float>(t));
}
inline int CeilClamped(float x) {
  x = x > -4e6f ? x : -4e6f;
  x = x < 4e6f ? x : 4e6f;
  const int t = static_cast<int>(x);
  return t + (x > static_cast<float>(t));
}

// Any stencil: rows one by one, columns four at a time, lanes past the last column masked.
void ScatterWide(const float* xs, const float* ys, const float* zs, size_t stride, size_t n,
                 const ScatterLayout& g, float* wsum, float* zsum) {
  const V4i lane = {0, 1, 2, 3};
  for (size_t k = 0; k < n; ++k) {
    const float qx = xs[k * stride], qy = ys[k * stride], qz = zs[k * stride];
    const int i0 = std::max(0, CeilClamped((qx - g.r - g.x0) * g.inv_dx - 0.5f));
    const int i1 = std::min(g.nx - 1, FloorClamped((qx + g.r - g.x0) * g.inv_dx - 0.5f));
    const int j0 = std::max(0, CeilClamped((qy - g.r - g.y0) * g.inv_dy - 0.5f));
    const int j1 = std::min(g.ny - 1, FloorClamped((qy + g.r - g.y0) * g.inv_dy - 0.5f));
    if (i0 > i1) continue;
    for (int j = j0; j <= j1; ++j) {
      const float ddy = qy - g.cy[j];
      const float ddy2 = ddy * ddy;
      float* ws = wsum + g.stride * j;
      float* zsr = zsum + g.stride * j;
      for (int i = i0; i <= i1; i += 4) {
        const V4f ddx = qx - Load4(g.cx + i);
        const V4f d2 = ddx * ddx + ddy2;
        const V4i in = (d2 <= g.r2) & ((lane + i) <= i1);
        const V4f w =
            reinterpret_cast<V4f>(reinterpret_cast<V4i>(1.0f / (d2 + kShepardFloorMm2)) & in);
        const V4f wz = reinterpret_cast<V4f>(reinterpret_cast<V4i>(w * qz) & in);
        Store4(ws + i, Load4(ws + i) + w);
        Store4(zsr + i, Load4(zsr + i) + wz);
      }
    }
  }
}

// The heights zsum / wsum of the padded accumulator rows into the grid, eight cells at a time;
// a cell with no point near (wsum 0) is masked, never extrapolated.
__attribute__((target_clones("avx2", "default"))) void ShepardNormalise(const float* wsum,
                                                                        const float* zsum,
                                                                        size_t stride, int nx,
                                                                        int ny, float* height,
                                                                        uint8_t* mask) {
  using V8u8 = uint8_t __attribute__((vector_size(8)));
  for (int j = 0; j < ny; ++j) {
    const float* ws = wsum + stride * j;
    const float* zsr = zsum + stride * j;
    const size_t c0 = static_cast<size_t>(nx) * j;
    int i = 0;
    for (; i + 8 <= nx; i += 8) {
      V8f w, z;
      Load8(ws + i, w);
      Load8(zsr + i, z);
      const V8i any = w > 0;
      const V8f h = reinterpret_cast<V8f>(reinterpret_cast<V8i>(z / w) & any);
      Store8(height + c0 + i, h);
      // The low byte of each lane (GCC 12 leaves a vector conversion to bytes scalar).
      using V32u8 = uint8_t __attribute__((vector_size(32)));
      const V32u8 bytes = reinterpret_cast<V32u8>(any & 1);
      const V8u8 m = __builtin_shufflevector(bytes, bytes, 0, 4, 8, 12, 16, 20, 24, 28);
      std::memcpy(mask + c0 + i, &m, sizeof m);
    }
    for (; i < nx; ++i) {
      const bool any = ws[i] > 0;
      mask[c0 + i] = any ? 1 : 0;
      height[c0 + i] = any ? zsr[i] / ws[i] : 0.0f;
    }
  }
}

// Shepard scatter (power 2): each point adds its weight to the cells whose centre lies within
// the radius (about pi r^2 / (dx dy) cells), rather than each cell gathering from its
// neighbourhood. Point k is (x[k s], y[k s], z[k s]) for stride s.
void ShepardScatter(const float* xs, const float* ys, const float* zs, size_t stride, size_t n,
                    const ContactGrid& grid, double radius_mm, GriddingScratch& scratch,
                    std::span<float> height, std::span<uint8_t> mask) {
  ScatterLayout g;
  g.nx = grid.nx;
  g.ny = grid.ny;
  g.stride = ScatterStride(grid.nx);
  g.r = static_cast<float>(radius_mm);
  g.r2 = g.r * g.r;
  g.inv_dx = static_cast<float>(1.0 / grid.dx_mm);
  g.inv_dy = static_cast<float>(1.0 / grid.dy_mm);
  g.x0 = static_cast<float>(grid.x0_mm);
  g.y0 = static_cast<float>(grid.y0_mm);
  const float dx = static_cast<float>(grid.dx_mm), dy = static_cast<float>(grid.dy_mm);
  g.dx = dx;
  g.dy = dy;
  const size_t padded = g.stride * (static_cast<size_t>(grid.ny) + 1);
  scratch.wsum.assign(padded, 0.0f);
  scratch.zsum.assign(padded, 0.0f);
  scratch.centre_x.resize(g.stride);
  scratch.centre_y.resize(static_cast<size_t>(grid.ny) + 1);
  for (size_t i = 0; i < g.stride; ++i) {
    scratch.centre_x[i] = g.x0 + (static_cast<float>(i) + 0.5f) * dx;
  }
  for (int j = 0; j <= grid.ny; ++j) {
    scratch.centre_y[j] = g.y0 + (static_cast<float>(j) + 0.5f) * dy;
  }
  g.cx = scratch.centre_x.data();
  g.cy = scratch.centre_y.data();
  float* const wsum = scratch.wsum.data();
  float* const zsum = scratch.zsum.data();
  // Four columns hold every stencil row if 2 r < 4 dx (a row spans at most floor(2 r / dx) + 1
  // columns); the margin keeps float rounding of the first column on the safe side.
  if (2 * radius_mm < 3.99 * grid.dx_mm) {
    if (scratch.slots.size() != kScatterSlots) scratch.slots.assign(kScatterSlots, 0.0f);
    float* const slots = scratch.slots.data();
    const VectorIsa isa = VectorIsaInUse();
    if (isa == VectorIsa::kAvx512) {
      internal::ScatterNarrowAvx512(xs, ys, zs, stride, n, g, wsum, zsum, slots);
    } else if (isa == VectorIsa::kAvx2) {
      internal::ScatterNarrowAvx2(xs, ys, zs, stride, n, g, wsum, zsum, slots);
    } else {
      ScatterNarrowT<8>(xs, ys, zs, stride, n, g, wsum, zsum, slots);
    }
  } else {
    ScatterWide(xs, ys, zs, stride, n, g, wsum, zsum);
  }
  ShepardNormalise(wsum, zsum, g.stride, grid.nx, grid.ny, height.data(), mask.data());
}

// Shepard's gather form with the exact-hit rule, and ordinary kriging: bins the points by cell,
// then each cell gathers from the cells within the radius.
void GatherPoints(const float* xs, const float* ys, const float* zs, size_t stride, size_t n,
                  const ContactGrid& grid_, const GriddingParams& params, GriddingScratch& scratch,
                  std::span<float> height_, std::span<uint8_t> mask_) {
  auto point = [&](uint32_t k) {
    return Eigen::Vector3f(xs[k * stride], ys[k * stride], zs[k * stride]);
  };
  std::vector<uint32_t>& cell_start_ = scratch.cell_start;
  std::vector<uint32_t>& cell_ids_ = scratch.cell_ids;
  const int nx = grid_.nx, ny = grid_.ny;
  const size_t cells = static_cast<size_t>(nx) * ny;
  // Bin the local surfels by grid cell (counting sort).
  cell_start_.assign(cells + 1, 0);
  auto cell_of = [&](const Eigen::Vector3f& q, int& ix, int& iy) {
    const double fx = std::floor((q.x() - grid_.x0_mm) / grid_.dx_mm);
    const double fy = std::floor((q.y() - grid_.y0_mm) / grid_.dy_mm);
    if (!(fx >= 0 && fy >= 0 && fx < nx && fy < ny)) return false;  // also NaN, far off
    ix = static_cast<int>(fx);
    iy = static_cast<int>(fy);
    return true;
  };
  for (uint32_t k = 0; k < n; ++k) {
    int ix, iy;
    if (cell_of(point(k), ix, iy)) ++cell_start_[ix + nx * iy + 1];
  }
  for (size_t c = 0; c < cells; ++c) cell_start_[c + 1] += cell_start_[c];
  cell_ids_.resize(cell_start_[cells]);
  {
    std::vector<uint32_t>& cursor = scratch.cursor;  // the next free place of each cell
    cursor.assign(cell_start_.begin(), cell_start_.end() - 1);
    for (uint32_t k = 0; k < n; ++k) {
      int ix, iy;
      if (cell_of(point(k), ix, iy)) cell_ids_[cursor[ix + nx * iy]++] = k;
    }
  }
  const double r = params.radius_mm, r2 = r * r;
  const int kx = static_cast<int>(std::ceil(r / grid_.dx_mm));
  const int ky = static_cast<int>(std::ceil(r / grid_.dy_mm));
  const bool kriging = params.method == Gridding::kKriging;
  constexpr int kMaxK = 12;
  for (int iy = 0; iy < ny; ++iy) {
    for (int ix = 0; ix < nx; ++ix) {
      const double cx = grid_.x0_mm + (ix + 0.5) * grid_.dx_mm;
      const double cy = grid_.y0_mm + (iy + 0.5) * grid_.dy_mm;
      double wsum = 0, zsum = 0, exact = NAN;
      // The kMaxK nearest for kriging (distance, value, x, y).
      std::array<std::array<double, 4>, kMaxK> near;
      int nnear = 0;
      for (int jy = std::max(0, iy - ky); jy <= std::min(ny - 1, iy + ky); ++jy) {
        for (int jx = std::max(0, ix - kx); jx <= std::min(nx - 1, ix + kx); ++jx) {
          const size_t c = jx + static_cast<size_t>(nx) * jy;
          for (uint32_t s = cell_start_[c]; s < cell_start_[c + 1]; ++s) {
            const Eigen::Vector3f q = point(cell_ids_[s]);
            const double ddx = q.x() - cx, ddy = q.y() - cy, d2 = ddx * ddx + ddy * ddy;
            if (d2 > r2) continue;
            if (d2 < 1e-12) exact = q.z();
            const double w = 1.0 / (d2 + 1e-12);  // Shepard, power 2
            wsum += w;
            zsum += w * q.z();
            if (kriging) {
              std::array<double, 4> e{std::sqrt(d2), q.z(), q.x(), q.y()};
              if (nnear < kMaxK) {
                near[nnear++] = e;
              } else {
                auto far =
                    std::max_element(near.begin(), near.end(),
                                     [](const auto& a, const auto& b) { return a[0] < b[0]; });
                if (e[0] < (*far)[0]) *far = e;
              }
            }
          }
        }
      }
      const size_t c = ix + static_cast<size_t>(nx) * iy;
      if (wsum == 0) {  // no surfel near: masked, never extrapolated
        mask_[c] = 0;
        height_[c] = 0;
        continue;
      }
      mask_[c] = 1;
      double z = std::isnan(exact) ? zsum / wsum : exact;
      if (kriging && nnear >= 3) {
        // Ordinary kriging, linear variogram gamma(h) = nugget + slope h (h > 0), gamma(0) = 0.
        Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, 0, kMaxK + 1, kMaxK + 1> a(nnear + 1,
                                                                                         nnear + 1);
        Eigen::Matrix<double, Eigen::Dynamic, 1, 0, kMaxK + 1, 1> b(nnear + 1);
        auto gamma = [&](double hh) {
          return hh > 0 ? params.kriging_nugget_mm2 + params.kriging_slope_mm * hh : 0.0;
        };
        for (int i = 0; i < nnear; ++i) {
          for (int j = 0; j < nnear; ++j) {
            a(i, j) = gamma(std::hypot(near[i][2] - near[j][2], near[i][3] - near[j][3]));
          }
          a(i, nnear) = a(nnear, i) = 1.0;
          b(i) = gamma(near[i][0]);
        }
        a(nnear, nnear) = 0.0;
        b(nnear) = 1.0;
        // A concrete vector: `auto` would keep an expression that refers to the LU temporary.
        const Eigen::Matrix<double, Eigen::Dynamic, 1, 0, kMaxK + 1, 1> x =
            a.partialPivLu().solve(b);
        double zk = 0;
        for (int i = 0; i < nnear; ++i) zk += x(i) * near[i][1];
        if (std::isfinite(zk)) z = zk;
      }
      height_[c] = static_cast<float>(z);
    }
  }
}

// --- Localisation -------------------------------------------------------------------------

// The candidate filter's frame and bounds (contact frame C, mm): keep a surfel with stock whose
// displaced point q = R_CW (p_WB + d n_W - p_WC) has |x| <= hx, |y| <= hy, -hz <= z <= hz_up and
// whose design normal faces the wheel (n_W . z_C >= 0.2).
struct LocaliseParams {
  float r_CW[9];  // row-major
  float p_WC[3], z_C[3];
  float hx, hy, hz, hz_up;
};
struct LocalBuffers {
  uint32_t* pos;              // the surfel's position in the index's cell order (its id: c.id)
  float *x, *y, *z, *cosine;  // q in C; n_W . z_C
};

// The displaced point of cell-order position k (displacement d) in C: q = R_CW (p_WB + d n_W -
// p_WC), as every version computes it (ToContactFrame16: sixteen at once).
inline void ToContactFrame(const SurfelIndex::CellOrder& c, size_t k, float d,
                           const LocaliseParams& p, float& qx, float& qy, float& qz) {
  const float* r = p.r_CW;
  const float vx = (c.p_x[k] + d * c.n_x[k]) - p.p_WC[0];
  const float vy = (c.p_y[k] + d * c.n_y[k]) - p.p_WC[1];
  const float vz = (c.p_z[k] + d * c.n_z[k]) - p.p_WC[2];
  qx = r[0] * vx + r[1] * vy + r[2] * vz;
  qy = r[3] * vx + r[4] * vy + r[5] * vz;
  qz = r[6] * vx + r[7] * vy + r[8] * vz;
}

// Appends the kept candidates among cell-order positions [begin, end) at out[n...]; returns
// the new count. Branch-free: every candidate is written, the count advances only for those
// kept. The vector path below computes the same operations in the same order (no FMA), so
// both keep the same surfels with the same bits. (The index's arrays and the buffers come by
// value: pointers in a struct behind a reference would be reloaded after every store.)
size_t LocaliseScalar(const SurfelIndex::CellOrder c, std::span<const SurfelIndex::Range> ranges,
                      const LocaliseParams& p, const LocalBuffers out) {
  size_t n = 0;
  for (const auto& [begin, end] : ranges) {
    for (size_t k = begin; k < end; ++k) {
      const float d = c.d[k];
      float qx, qy, qz;
      ToContactFrame(c, k, d, p, qx, qy, qz);
      const float cosine = c.n_x[k] * p.z_C[0] + c.n_y[k] * p.z_C[1] + c.n_z[k] * p.z_C[2];
      // No stock (d NaN): nothing to grind. Facing away from the wheel: not under it.
      const bool drop = !std::isfinite(d) | (std::abs(qx) > p.hx) | (std::abs(qy) > p.hy) |
                        (qz < -p.hz) | (qz > p.hz_up) | (cosine < 0.2f);
      out.pos[n] = static_cast<uint32_t>(k);
      out.x[n] = qx;
      out.y[n] = qy;
      out.z[n] = qz;
      out.cosine[n] = cosine;
      n += !drop;
    }
  }
  return n;
}

// For each 8-bit keep mask, the lanes to keep packed to the front (one byte per lane).
constexpr std::array<uint64_t, 256> MakePackTable() {
  std::array<uint64_t, 256> t{};
  for (int m = 0; m < 256; ++m) {
    int at = 0;
    for (int lane = 0; lane < 8; ++lane) {
      if (m & (1 << lane)) t[m] |= static_cast<uint64_t>(lane) << (8 * at++);
    }
  }
  return t;
}
constexpr std::array<uint64_t, 256> kPackTable = MakePackTable();

// Eight candidates at a time (AVX2): streamed from the cell order, the kept lanes packed to the
// front and stored whole (up to 8 lanes past the count). A last partial group masks its lanes;
// it reads past `end` into the index's padding.
__attribute__((target("avx2"))) size_t LocaliseAvx2(const SurfelIndex::CellOrder c,
                                                    std::span<const SurfelIndex::Range> ranges,
                                                    const LocaliseParams& p,
                                                    const LocalBuffers out) {
  const __m256 r0 = _mm256_set1_ps(p.r_CW[0]), r1 = _mm256_set1_ps(p.r_CW[1]);
  const __m256 r2 = _mm256_set1_ps(p.r_CW[2]), r3 = _mm256_set1_ps(p.r_CW[3]);
  const __m256 r4 = _mm256_set1_ps(p.r_CW[4]), r5 = _mm256_set1_ps(p.r_CW[5]);
  const __m256 r6 = _mm256_set1_ps(p.r_CW[6]), r7 = _mm256_set1_ps(p.r_CW[7]);
  const __m256 r8 = _mm256_set1_ps(p.r_CW[8]);
  const __m256 ox = _mm256_set1_ps(p.p_WC[0]), oy = _mm256_set1_ps(p.p_WC[1]);
  const __m256 oz = _mm256_set1_ps(p.p_WC[2]);
  const __m256 zx = _mm256_set1_ps(p.z_C[0]), zy = _mm256_set1_ps(p.z_C[1]);
  const __m256 zz = _mm256_set1_ps(p.z_C[2]);
  const __m256 hx = _mm256_set1_ps(p.hx), hy = _mm256_set1_ps(p.hy);
  const __m256 lo_z = _mm256_set1_ps(-p.hz), hi_z = _mm256_set1_ps(p.hz_up);
  const __m256 min_cos = _mm256_set1_ps(0.2f);
  const __m256 abs_mask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fffffff));
  const __m256 inf = _mm256_set1_ps(INFINITY);
  const __m256i lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
  size_t n = 0;
  for (const auto& [begin, end] : ranges) {
    for (size_t k = begin; k < end; k += 8) {
      const __m256i pos = _mm256_add_epi32(_mm256_set1_epi32(static_cast<int>(k)), lane);
      const __m256 d = _mm256_loadu_ps(c.d + k);
      const __m256 nx = _mm256_loadu_ps(c.n_x + k), ny = _mm256_loadu_ps(c.n_y + k);
      const __m256 nz = _mm256_loadu_ps(c.n_z + k);
      const __m256 vx =
          _mm256_sub_ps(_mm256_add_ps(_mm256_loadu_ps(c.p_x + k), _mm256_mul_ps(d, nx)), ox);
      const __m256 vy =
          _mm256_sub_ps(_mm256_add_ps(_mm256_loadu_ps(c.p_y + k), _mm256_mul_ps(d, ny)), oy);
      const __m256 vz =
          _mm256_sub_ps(_mm256_add_ps(_mm256_loadu_ps(c.p_z + k), _mm256_mul_ps(d, nz)), oz);
      const __m256 qx = _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(r0, vx), _mm256_mul_ps(r1, vy)),
                                      _mm256_mul_ps(r2, vz));
      const __m256 qy = _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(r3, vx), _mm256_mul_ps(r4, vy)),
                                      _mm256_mul_ps(r5, vz));
      const __m256 qz = _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(r6, vx), _mm256_mul_ps(r7, vy)),
                                      _mm256_mul_ps(r8, vz));
      const __m256 cosine = _mm256_add_ps(
          _mm256_add_ps(_mm256_mul_ps(nx, zx), _mm256_mul_ps(ny, zy)), _mm256_mul_ps(nz, zz));
      // The scalar test's negation, NaN-exact: "not greater" and "not less" are true for NaN.
      __m256 keep = _mm256_cmp_ps(_mm256_and_ps(d, abs_mask), inf, _CMP_LT_OQ);  // finite
      keep = _mm256_and_ps(keep, _mm256_cmp_ps(_mm256_and_ps(qx, abs_mask), hx, _CMP_NGT_UQ));
      keep = _mm256_and_ps(keep, _mm256_cmp_ps(_mm256_and_ps(qy, abs_mask), hy, _CMP_NGT_UQ));
      keep = _mm256_and_ps(keep, _mm256_cmp_ps(qz, lo_z, _CMP_NLT_UQ));
      keep = _mm256_and_ps(keep, _mm256_cmp_ps(qz, hi_z, _CMP_NGT_UQ));
      keep = _mm256_and_ps(keep, _mm256_cmp_ps(cosine, min_cos, _CMP_NLT_UQ));
      const __m256i valid = _mm256_cmpgt_epi32(_mm256_set1_epi32(static_cast<int>(end - k)), lane);
      keep = _mm256_and_ps(keep, _mm256_castsi256_ps(valid));
      const int mask = _mm256_movemask_ps(keep);
      const __m256i perm = _mm256_cvtepu8_epi32(
          _mm_loadl_epi64(reinterpret_cast<const __m128i*>(&kPackTable[mask])));
      _mm256_storeu_si256(reinterpret_cast<__m256i*>(out.pos + n),
                          _mm256_permutevar8x32_epi32(pos, perm));
      _mm256_storeu_ps(out.x + n, _mm256_permutevar8x32_ps(qx, perm));
      _mm256_storeu_ps(out.y + n, _mm256_permutevar8x32_ps(qy, perm));
      _mm256_storeu_ps(out.z + n, _mm256_permutevar8x32_ps(qz, perm));
      _mm256_storeu_ps(out.cosine + n, _mm256_permutevar8x32_ps(cosine, perm));
      n += static_cast<size_t>(__builtin_popcount(static_cast<unsigned>(mask)));
    }
  }
  return n;
}

// GCC 12's AVX-512 headers warn of their own _mm512_undefined_* placeholders once inlined (GCC
// bug 105593, fixed in 13).
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
// The AVX-512 functions' target (the file is compiled for the baseline).
#define SURFGRIND_AVX512 __attribute__((target("avx512f,avx512dq,avx512vl")))
// The frame of ToContactFrame in sixteen lanes.
struct Frame16 {
  __m512 r[9], o[3];
};
SURFGRIND_AVX512 inline __attribute__((always_inline)) Frame16 MakeFrame16(
    const LocaliseParams& p) {
  Frame16 f;
  for (int i = 0; i < 9; ++i) f.r[i] = _mm512_set1_ps(p.r_CW[i]);
  for (int i = 0; i < 3; ++i) f.o[i] = _mm512_set1_ps(p.p_WC[i]);
  return f;
}
SURFGRIND_AVX512 inline __attribute__((always_inline)) void ToContactFrame16(
    const SurfelIndex::CellOrder& c, size_t k, __m512 d, const Frame16& f, __m512& qx, __m512& qy,
    __m512& qz) {
  const __m512 vx = _mm512_sub_ps(
      _mm512_add_ps(_mm512_loadu_ps(c.p_x + k), _mm512_mul_ps(d, _mm512_loadu_ps(c.n_x + k))),
      f.o[0]);
  const __m512 vy = _mm512_sub_ps(
      _mm512_add_ps(_mm512_loadu_ps(c.p_y + k), _mm512_mul_ps(d, _mm512_loadu_ps(c.n_y + k))),
      f.o[1]);
  const __m512 vz = _mm512_sub_ps(
      _mm512_add_ps(_mm512_loadu_ps(c.p_z + k), _mm512_mul_ps(d, _mm512_loadu_ps(c.n_z + k))),
      f.o[2]);
  qx = _mm512_add_ps(_mm512_add_ps(_mm512_mul_ps(f.r[0], vx), _mm512_mul_ps(f.r[1], vy)),
                     _mm512_mul_ps(f.r[2], vz));
  qy = _mm512_add_ps(_mm512_add_ps(_mm512_mul_ps(f.r[3], vx), _mm512_mul_ps(f.r[4], vy)),
                     _mm512_mul_ps(f.r[5], vz));
  qz = _mm512_add_ps(_mm512_add_ps(_mm512_mul_ps(f.r[6], vx), _mm512_mul_ps(f.r[7], vy)),
                     _mm512_mul_ps(f.r[8], vz));
}

// Sixteen at a time (AVX-512): the same operations in the same order, the kept lanes packed by
// a compress and stored whole (up to 16 lanes past the count; reads up to 15 past `end`).
SURFGRIND_AVX512 size_t LocaliseAvx512(const SurfelIndex::CellOrder c,
                                       std::span<const SurfelIndex::Range> ranges,
                                       const LocaliseParams& p, const LocalBuffers out) {
  const Frame16 frame = MakeFrame16(p);
  const __m512 zx = _mm512_set1_ps(p.z_C[0]), zy = _mm512_set1_ps(p.z_C[1]);
  const __m512 zz = _mm512_set1_ps(p.z_C[2]);
  const __m512 hx = _mm512_set1_ps(p.hx), hy = _mm512_set1_ps(p.hy);
  const __m512 lo_z = _mm512_set1_ps(-p.hz), hi_z = _mm512_set1_ps(p.hz_up);
  const __m512 min_cos = _mm512_set1_ps(0.2f), inf = _mm512_set1_ps(INFINITY);
  const __m512i lane = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
  size_t n = 0;
  for (const auto& [begin, end] : ranges) {
    for (size_t k = begin; k < end; k += 16) {
      const __m512i pos = _mm512_add_epi32(_mm512_set1_epi32(static_cast<int>(k)), lane);
      const __m512 d = _mm512_loadu_ps(c.d + k);
      __m512 qx, qy, qz;
      ToContactFrame16(c, k, d, frame, qx, qy, qz);
      const __m512 nx = _mm512_loadu_ps(c.n_x + k), ny = _mm512_loadu_ps(c.n_y + k);
      const __m512 nz = _mm512_loadu_ps(c.n_z + k);
      const __m512 cosine = _mm512_add_ps(
          _mm512_add_ps(_mm512_mul_ps(nx, zx), _mm512_mul_ps(ny, zy)), _mm512_mul_ps(nz, zz));
      const size_t left = end - k;
      __mmask16 keep = left >= 16 ? __mmask16{0xffff} : static_cast<__mmask16>((1u << left) - 1);
      keep &= _mm512_cmp_ps_mask(_mm512_abs_ps(d), inf, _CMP_LT_OQ);  // finite
      keep &= _mm512_cmp_ps_mask(_mm512_abs_ps(qx), hx, _CMP_NGT_UQ);
      keep &= _mm512_cmp_ps_mask(_mm512_abs_ps(qy), hy, _CMP_NGT_UQ);
      keep &= _mm512_cmp_ps_mask(qz, lo_z, _CMP_NLT_UQ);
      keep &= _mm512_cmp_ps_mask(qz, hi_z, _CMP_NGT_UQ);
      keep &= _mm512_cmp_ps_mask(cosine, min_cos, _CMP_NLT_UQ);
      _mm512_storeu_si512(out.pos + n, _mm512_maskz_compress_epi32(keep, pos));
      _mm512_storeu_ps(out.x + n, _mm512_maskz_compress_ps(keep, qx));
      _mm512_storeu_ps(out.y + n, _mm512_maskz_compress_ps(keep, qy));
      _mm512_storeu_ps(out.z + n, _mm512_maskz_compress_ps(keep, qz));
      _mm512_storeu_ps(out.cosine + n, _mm512_maskz_compress_ps(keep, cosine));
      n += static_cast<size_t>(__builtin_popcount(keep));
    }
  }
  return n;
}

#pragma GCC diagnostic pop

// Localises the candidates of every range, in order, into out; returns the count.
size_t Localise(const SurfelIndex::CellOrder c, std::span<const SurfelIndex::Range> ranges,
                const LocaliseParams& p, const LocalBuffers out) {
  switch (VectorIsaInUse()) {
    case VectorIsa::kAvx512:
      return LocaliseAvx512(c, ranges, p, out);
    case VectorIsa::kAvx2:
      return LocaliseAvx2(c, ranges, p, out);
    case VectorIsa::kBaseline:
      break;
  }
  return LocaliseScalar(c, ranges, p, out);
}

// The wheel-body check's preselection among cell-order positions [begin, end): the surfels with
// stock outside the search box (the same q and the same box test as the localisation's, so
// the two are complements) whose height above the parabola z = c2 x^2 - approach (below the
// cylinder's gap, in float with a margin) exceeds `floor`. Appends their positions at out[n...]
// and returns the new count; the exact tests, in double, follow for those few.
struct WheelBodyParams {
  LocaliseParams box;
  float approach, c2, floor;
};
inline bool WheelBodyKeepScalar(const SurfelIndex::CellOrder& c, size_t k, const WheelBodyParams& w,
                                float& qx, float& qy, float& qz) {
  const LocaliseParams& p = w.box;
  const float d = c.d[k];
  ToContactFrame(c, k, d, p, qx, qy, qz);
  const bool inside =
      (std::abs(qx) <= p.hx) & (std::abs(qy) <= p.hy) & (qz >= -p.hz) & (qz <= p.hz_up);
  return std::isfinite(d) & !inside & ((qz + w.approach) - w.c2 * (qx * qx) > w.floor);
}
size_t WheelBodyScalar(const SurfelIndex::CellOrder c, size_t begin, size_t end,
                       const WheelBodyParams& w, uint32_t* out, size_t n) {
  for (size_t k = begin; k < end; ++k) {
    float qx, qy, qz;
    out[n] = static_cast<uint32_t>(k);
    n += WheelBodyKeepScalar(c, k, w, qx, qy, qz);
  }
  return n;
}
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"  // GCC bug 105593, as above
SURFGRIND_AVX512 size_t WheelBodyAvx512(const SurfelIndex::CellOrder c, size_t begin, size_t end,
                                        const WheelBodyParams& w, uint32_t* out, size_t n) {
  const LocaliseParams& p = w.box;
  const Frame16 frame = MakeFrame16(p);
  const __m512 hx = _mm512_set1_ps(p.hx), hy = _mm512_set1_ps(p.hy);
  const __m512 lo_z = _mm512_set1_ps(-p.hz), hi_z = _mm512_set1_ps(p.hz_up);
  const __m512 approach = _mm512_set1_ps(w.approach), c2 = _mm512_set1_ps(w.c2);
  const __m512 floor = _mm512_set1_ps(w.floor), inf = _mm512_set1_ps(INFINITY);
  const __m512i lane = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
  for (size_t k = begin; k < end; k += 16) {
    const __m512 d = _mm512_loadu_ps(c.d + k);
    __m512 qx, qy, qz;
    ToContactFrame16(c, k, d, frame, qx, qy, qz);
    const size_t left = end - k;
    __mmask16 valid = left >= 16 ? __mmask16{0xffff} : static_cast<__mmask16>((1u << left) - 1);
    valid &= _mm512_cmp_ps_mask(_mm512_abs_ps(d), inf, _CMP_LT_OQ);  // finite
    __mmask16 inside = _mm512_cmp_ps_mask(_mm512_abs_ps(qx), hx, _CMP_LE_OQ);
    inside &= _mm512_cmp_ps_mask(_mm512_abs_ps(qy), hy, _CMP_LE_OQ);
    inside &= _mm512_cmp_ps_mask(qz, lo_z, _CMP_GE_OQ);
    inside &= _mm512_cmp_ps_mask(qz, hi_z, _CMP_LE_OQ);
    const __m512 above =
        _mm512_sub_ps(_mm512_add_ps(qz, approach), _mm512_mul_ps(c2, _mm512_mul_ps(qx, qx)));
    const __mmask16 keep = valid & ~inside & _mm512_cmp_ps_mask(above, floor, _CMP_GT_OQ);
    const __m512i pos = _mm512_add_epi32(_mm512_set1_epi32(static_cast<int>(k)), lane);
    _mm512_storeu_si512(out + n, _mm512_maskz_compress_epi32(keep, pos));
    n += static_cast<size_t>(__builtin_popcount(keep));
  }
  return n;
}
#pragma GCC diagnostic pop

// The wheel-body check's node test, for the eight boxes (in W) of a node's children at once: may
// a box hold material inside the undeformed wheel, outside the search box? Only if its bounds
// in C (conservative: the rotated box's bounding box, cut to its plane bound's reach), cut to
// the wheel's width, reach out of the search box (whose y range holds the wheel's width:
// hy >= W / 2) and into the cylinder's disc: the slabs beyond the search box's x and z faces.
// Returns the lanes' bit mask.
struct WheelBodyNodeTest {
  float r[9], p[3];          // R_CW (row-major) and p_WC
  float half_w, axis_z, r2;  // the wheel's half width, its axis's z in C, R^2
  float hx, hz, hz_up;       // the search box
};
using Lanes8f = float __attribute__((vector_size(32)));
using Lanes8i = int32_t __attribute__((vector_size(32)));
// The test of eight boxes already in C, [lo, hi] per axis.
__attribute__((always_inline)) inline uint32_t WheelBodyMaskInC(const Lanes8f lo[3],
                                                                const Lanes8f hi[3],
                                                                const WheelBodyNodeTest& t) {
  // The slabs' rectangles [x0, x1] x [z0, z1] (in the plane y = const); one meets the wheel's
  // disc if its point nearest the axis is inside. (No helper returns a vector: GCC's -Wpsabi
  // would warn of the baseline version's ABI.)
  const Lanes8f zero = {}, axis_z = zero + t.axis_z, hx = zero + t.hx;
  const Lanes8f beyond_x = lo[0] > hx ? lo[0] : hx, before_x = hi[0] < -hx ? hi[0] : -hx;
  const Lanes8f above_z = lo[2] > t.hz_up ? lo[2] : zero + t.hz_up;
  const Lanes8f below_z = hi[2] < -t.hz ? hi[2] : zero - t.hz;
  const Lanes8f x0[4] = {beyond_x, lo[0], lo[0], lo[0]}, x1[4] = {hi[0], before_x, hi[0], hi[0]};
  const Lanes8f z0[4] = {lo[2], lo[2], above_z, lo[2]}, z1[4] = {hi[2], hi[2], hi[2], below_z};
  Lanes8i meets = {};
  for (int k = 0; k < 4; ++k) {
    const Lanes8f near_x = x1[k] < zero ? x1[k] : zero;
    const Lanes8f cx = x0[k] > near_x ? x0[k] : near_x;
    const Lanes8f near_z = z1[k] < axis_z ? z1[k] : axis_z;
    const Lanes8f dz = (z0[k] > near_z ? z0[k] : near_z) - axis_z;
    meets |= (x0[k] <= x1[k]) & (z0[k] <= z1[k]) & (cx * cx + dz * dz < t.r2);
  }
  const Lanes8i keep = (hi[1] >= -t.half_w) & (lo[1] <= t.half_w) & meets;
  uint32_t mask = 0;
  for (int j = 0; j < 8; ++j) mask |= static_cast<uint32_t>(keep[j] & 1) << j;
  return mask;
}
// Square roots of eight lanes, as two SSE halves (baseline x86-64 has them).
__attribute__((always_inline)) inline void SqrtLanes(Lanes8f& v) {
  using Half = float __attribute__((vector_size(16)));
  const Half lo = __builtin_ia32_sqrtps(Half{v[0], v[1], v[2], v[3]});
  const Half hi = __builtin_ia32_sqrtps(Half{v[4], v[5], v[6], v[7]});
  v = __builtin_shufflevector(lo, hi, 0, 1, 2, 3, 4, 5, 6, 7);
}
// The boxes' bounds in C, cut to the children's plane bounds' reach along each axis of C
// (SurfelIndex::Reach, lane by lane: both hold every point), then the test in C.
__attribute__((always_inline)) inline uint32_t WheelBodyNodeMask(const SurfelIndex::LaneBoxes& b,
                                                                 const SurfelIndex::LaneBounds& pb,
                                                                 float moved,
                                                                 const WheelBodyNodeTest& t) {
  static_assert(SurfelIndex::kLanes == 8);
  Lanes8f c[3], h[3], bc[3], bn[3];
  for (int a = 0; a < 3; ++a) {
    Lanes8f lo, hi;
    std::memcpy(&lo, b.lo[a], sizeof lo);
    std::memcpy(&hi, b.hi[a], sizeof hi);
    c[a] = 0.5f * (lo + hi) - t.p[a];
    h[a] = 0.5f * (hi - lo);
    std::memcpy(&bc[a], pb.c[a], sizeof bc[a]);
    std::memcpy(&bn[a], pb.n[a], sizeof bn[a]);
    bc[a] -= t.p[a];
  }
  Lanes8f br, bh;
  std::memcpy(&br, pb.r, sizeof br);
  std::memcpy(&bh, pb.h, sizeof bh);
  br += moved + 1e-4f;
  bh += moved + 1e-4f;
  const Lanes8f zero = {};
  Lanes8f lo[3], hi[3];
  for (int i = 0; i < 3; ++i) {
    const float* r = t.r + 3 * i;
    const Lanes8f m = r[0] * c[0] + r[1] * c[1] + r[2] * c[2];
    const Lanes8f e = std::abs(r[0]) * h[0] + std::abs(r[1]) * h[1] + std::abs(r[2]) * h[2];
    // The plane bound's reach along this axis, as Reach has it (a lane with no bound, r = inf,
    // reaches inf: the comparisons fall to r where a product is NaN).
    const Lanes8f dot = r[0] * bn[0] + r[1] * bn[1] + r[2] * bn[2];
    const Lanes8f along = dot < zero ? -dot : dot;
    Lanes8f across = 1.0f - along * along;
    across = across > zero ? across : zero;
    SqrtLanes(across);
    const Lanes8f tilted = along * bh + across * br;
    const Lanes8f reach = (tilted < br ? tilted : br) * 1.0001f;
    const Lanes8f mb = r[0] * bc[0] + r[1] * bc[1] + r[2] * bc[2];
    const Lanes8f box_lo = m - e, box_hi = m + e, bound_lo = mb - reach, bound_hi = mb + reach;
    lo[i] = box_lo > bound_lo ? box_lo : bound_lo;
    hi[i] = box_hi < bound_hi ? box_hi : bound_hi;
  }
  return WheelBodyMaskInC(lo, hi, t);
}
__attribute__((target("avx2"))) uint32_t WheelBodyNodeMaskAvx2(const SurfelIndex::LaneBoxes& b,
                                                               const SurfelIndex::LaneBounds& pb,
                                                               float moved,
                                                               const WheelBodyNodeTest& t) {
  return WheelBodyNodeMask(b, pb, moved, t);
}
uint32_t WheelBodyNodeMaskBaseline(const SurfelIndex::LaneBoxes& b,
                                   const SurfelIndex::LaneBounds& pb, float moved,
                                   const WheelBodyNodeTest& t) {
  return WheelBodyNodeMask(b, pb, moved, t);
}

// --- Removal ----------------------------------------------------------------------------

// removal[c] = k p[c] where p[c] > 0, else 0 (the product in double, as the general power law
// has it), in lanes (GCC 12 left the plain loop scalar); every version gives the same bits.
__attribute__((target_clones("avx2", "default"))) void RemovalLinearLanes(
    const float* __restrict p, size_t n, double k, float* __restrict removal) {
  using V4d = double __attribute__((vector_size(32)));
  using V4l = int64_t __attribute__((vector_size(32)));
  size_t c = 0;
  for (; c + 4 <= n; c += 4) {
    const V4d pc = __builtin_convertvector(Load4(p + c), V4d);
    const V4f r = __builtin_convertvector(k * pc, V4f);
    const V4l pos = pc > 0;
    Store4(removal + c,
           pos[0] | pos[1] | pos[2] | pos[3]
               ? reinterpret_cast<V4f>(reinterpret_cast<V4i>(r) & __builtin_convertvector(pos, V4i))
               : V4f{});
  }
  for (; c < n; ++c) {
    const double pc = p[c];
    removal[c] = pc > 0 ? static_cast<float>(k * pc) : 0.0f;
  }
}
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"  // GCC bug 105593, as above
SURFGRIND_AVX512 void RemovalLinearAvx512(const float* __restrict p, size_t n, double k,
                                          float* __restrict removal) {
  const __m512d kk = _mm512_set1_pd(k);
  const __m512 zero = _mm512_setzero_ps();
  size_t c = 0;
  for (; c + 16 <= n; c += 16) {
    const __m512 pc = _mm512_loadu_ps(p + c);
    const __mmask16 pos = _mm512_cmp_ps_mask(pc, zero, _CMP_GT_OQ);
    const __m256 lo =
        _mm512_cvtpd_ps(_mm512_mul_pd(kk, _mm512_cvtps_pd(_mm512_castps512_ps256(pc))));
    const __m256 hi = _mm512_cvtpd_ps(_mm512_mul_pd(
        kk, _mm512_cvtps_pd(_mm512_castps512_ps256(_mm512_shuffle_f32x4(pc, pc, 0xee)))));
    const __m512 r = _mm512_insertf32x8(_mm512_insertf32x8(zero, lo, 0), hi, 1);
    _mm512_storeu_ps(removal + c, _mm512_maskz_mov_ps(pos, r));
  }
  for (; c < n; ++c) {
    const double pc = p[c];
    removal[c] = pc > 0 ? static_cast<float>(k * pc) : 0.0f;
  }
}
#pragma GCC diagnostic pop
void RemovalLinear(const float* p, size_t n, double k, float* removal) {
  if (VectorIsaInUse() == VectorIsa::kAvx512) {
    RemovalLinearAvx512(p, n, k, removal);
  } else {
    RemovalLinearLanes(p, n, k, removal);
  }
}

// The box of the cells that remove (removal > 0): columns [imin, imax], rows [jmin, jmax];
// imax = jmax = -1 when none does.
struct RemovingCells {
  int imin, imax, jmin, jmax;
};
RemovingCells FindRemovingCellsScalar(const float* removal, int nx, int ny) {
  RemovingCells b{nx, -1, ny, -1};
  for (int jc = 0; jc < ny; ++jc) {
    const float* row = removal + static_cast<size_t>(nx) * jc;
    int any = 0;
    for (int ic = 0; ic < nx; ++ic) any |= row[ic] > 0;
    if (!any) continue;
    b.jmin = std::min(b.jmin, jc);
    b.jmax = jc;
    int first = 0, last = nx - 1;
    while (!(row[first] > 0)) ++first;
    while (!(row[last] > 0)) --last;
    b.imin = std::min(b.imin, first);
    b.imax = std::max(b.imax, last);
  }
  return b;
}
// Sixteen cells at a time: each row's first and last removing cell from the compare masks.
SURFGRIND_AVX512 RemovingCells FindRemovingCellsAvx512(const float* removal, int nx, int ny) {
  RemovingCells b{nx, -1, ny, -1};
  const __m512 zero = _mm512_setzero_ps();
  for (int jc = 0; jc < ny; ++jc) {
    const float* row = removal + static_cast<size_t>(nx) * jc;
    int first = nx, last = -1;
    for (int ic = 0; ic < nx; ic += 16) {
      const __mmask16 lanes =
          nx - ic >= 16 ? __mmask16{0xffff} : static_cast<__mmask16>((1u << (nx - ic)) - 1);
      const unsigned pos =
          _mm512_mask_cmp_ps_mask(lanes, _mm512_maskz_loadu_ps(lanes, row + ic), zero, _CMP_GT_OQ);
      if (pos == 0) continue;
      first = std::min(first, ic + __builtin_ctz(pos));
      last = ic + 31 - __builtin_clz(pos);
    }
    if (last < 0) continue;
    b.jmin = std::min(b.jmin, jc);
    b.jmax = jc;
    b.imin = std::min(b.imin, first);
    b.imax = std::max(b.imax, last);
  }
  return b;
}
RemovingCells FindRemovingCells(const float* removal, int nx, int ny) {
  return VectorIsaInUse() == VectorIsa::kAvx512 ? FindRemovingCellsAvx512(removal, nx, ny)
                                                : FindRemovingCellsScalar(removal, nx, ny);
}

// The removal's scan over the local surfels. Lowering needs the bilinear read of the removal
// grid, which is non-zero only for surfels next to a removing cell (in the removing cells' box)
// and on the grid; the collision tests only for surfels that may collide (above hub_z, or off
// the grid within the wheel's width and above the parabola z = c2 x^2 + c0 that bounds the
// cylinder's gap from below) or be off the grid after all (within a hair of its edge).
struct RemovalScan {
  float box_x_lo, box_x_hi, box_y_lo, box_y_hi;
  float x0, y0, inv_dx, inv_dy;  // u = (x - x0) inv_dx - 0.5, v likewise
  float inside_u_max, inside_v_max;
  float u_max, v_max;  // on the grid: u, v in [-0.5, u_max] x [-0.5, v_max]
  float hub_z, coll_c2, coll_c0;
  float half_width;      // the wheel's half width, rounded up: beside it nothing collides
  const float* removal;  // the removal grid, nx * ny, cell (i, j) at i + nx j
  // The same with its edge cells repeated around it, (nx + 2) x (ny + 2), cell (i, j) at
  // (i + 1) + (nx + 2) (j + 1), valid in the removing cells' rows (the 16-lane scan reads it
  // with no clamping: sixteen columns of three rows, or two columns of a row pair as one 64-bit
  // lane). One more row and sixteen floats are allocated for the row reads' unused lanes.
  const float* removal_padded;
  int nx, ny;
  const uint32_t* local_pos;  // each local surfel's position in the index's cell order
};
struct RemovalLists {
  uint32_t* lowered;     // positions of the surfels to lower, ascending
  uint32_t* lowered_at;  // their positions in the index's cell order
  float* lowered_mm;     // and how far, along their design normal
  size_t n_lowered;
  uint32_t* collide;  // positions of the surfels that may collide, ascending
  size_t n_collide;
};

// One surfel's scan. The vector path computes the same operations in the same order (no FMA),
// so both lower the same surfels by the same bits.
inline void ScanOne(const RemovalScan& f, uint32_t s, float qx, float qy, float qz, float cosine,
                    RemovalLists& out) {
  const bool in_box =
      (qx >= f.box_x_lo) & (qx <= f.box_x_hi) & (qy >= f.box_y_lo) & (qy <= f.box_y_hi);
  const float u = (qx - f.x0) * f.inv_dx - 0.5f;
  const float v = (qy - f.y0) * f.inv_dy - 0.5f;
  // Surely on the grid (a thousandth of a cell inside): only the hub can be hit there.
  const bool inside =
      (u >= -0.499f) & (v >= -0.499f) & (u <= f.inside_u_max) & (v <= f.inside_v_max);
  const bool on_grid = (u >= -0.5f) & (v >= -0.5f) & (u <= f.u_max) & (v <= f.v_max);
  // Off the grid, only material within the wheel's width can be in it; and a surfel within a
  // hair of the grid's edge may be off it after all, in double (then not lowered).
  const bool beside = (std::abs(qy) <= f.half_width) & (qz > qx * qx * f.coll_c2 + f.coll_c0);
  const bool may = (qz > f.hub_z) | ((!inside) & (on_grid | beside));
  out.collide[out.n_collide] = s;
  out.n_collide += may;
  if (!(in_box & on_grid)) return;
  // u, v >= -0.5 here: truncation plus a correction is floor (no libm call on SSE2).
  const int i0 = static_cast<int>(u) - (u < 0), j0 = static_cast<int>(v) - (v < 0);
  const float fu = u - static_cast<float>(i0), fv = v - static_cast<float>(j0);
  // Cell centres beyond the grid's edge take the edge cell's removal (clamped).
  const int ia = std::max(i0, 0), ib = std::min(i0 + 1, f.nx - 1);
  const int ja = std::max(j0, 0) * f.nx, jb = std::min(j0 + 1, f.ny - 1) * f.nx;
  const float* r = f.removal;
  const float dh = (1 - fu) * (1 - fv) * r[ia + ja] + fu * (1 - fv) * r[ib + ja] +
                   (1 - fu) * fv * r[ia + jb] + fu * fv * r[ib + jb];
  if (!(dh > 0)) return;
  // The depth is along the contact normal; the surfel moves along its design normal.
  out.lowered[out.n_lowered] = s;
  out.lowered_at[out.n_lowered] = f.local_pos[s];
  out.lowered_mm[out.n_lowered] = dh / std::max(0.2f, cosine);
  ++out.n_lowered;
}

void ScanRemovalScalar(const float* xs, const float* ys, const float* zs, const float* cs, size_t n,
                       const RemovalScan& f, RemovalLists& out) {
  for (size_t s = 0; s < n; ++s)
    ScanOne(f, static_cast<uint32_t>(s), xs[s], ys[s], zs[s], cs[s], out);
}

// Eight surfels at a time (AVX2): the tests in lanes, the four removal values by gathers, the
// kept lanes packed to the front with the localisation's permutation table and stored whole
// (up to 8 past the count). Reads up to 7 lanes past n (the local buffers have that room).
__attribute__((target("avx2"))) void ScanRemovalAvx2(const float* xs, const float* ys,
                                                     const float* zs, const float* cs, size_t n,
                                                     const RemovalScan& f, RemovalLists& out) {
  const __m256 box_x_lo = _mm256_set1_ps(f.box_x_lo), box_x_hi = _mm256_set1_ps(f.box_x_hi);
  const __m256 box_y_lo = _mm256_set1_ps(f.box_y_lo), box_y_hi = _mm256_set1_ps(f.box_y_hi);
  const __m256 x0 = _mm256_set1_ps(f.x0), y0 = _mm256_set1_ps(f.y0);
  const __m256 inv_dx = _mm256_set1_ps(f.inv_dx), inv_dy = _mm256_set1_ps(f.inv_dy);
  const __m256 half = _mm256_set1_ps(0.5f), one = _mm256_set1_ps(1.0f);
  const __m256 in_lo = _mm256_set1_ps(-0.499f), on_lo = _mm256_set1_ps(-0.5f);
  const __m256 in_u = _mm256_set1_ps(f.inside_u_max), in_v = _mm256_set1_ps(f.inside_v_max);
  const __m256 u_max = _mm256_set1_ps(f.u_max), v_max = _mm256_set1_ps(f.v_max);
  const __m256 hub_z = _mm256_set1_ps(f.hub_z), c2 = _mm256_set1_ps(f.coll_c2);
  const __m256 c0 = _mm256_set1_ps(f.coll_c0), min_cos = _mm256_set1_ps(0.2f);
  const __m256 half_width = _mm256_set1_ps(f.half_width);
  const __m256 abs_mask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fffffff));
  const __m256 zero = _mm256_setzero_ps();
  const __m256i izero = _mm256_setzero_si256(), ione = _mm256_set1_epi32(1);
  const __m256i last_i = _mm256_set1_epi32(f.nx - 1), last_j = _mm256_set1_epi32(f.ny - 1);
  const __m256i row = _mm256_set1_epi32(f.nx);
  const __m256i lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
  for (size_t s = 0; s < n; s += 8) {
    const __m256 qx = _mm256_loadu_ps(xs + s), qy = _mm256_loadu_ps(ys + s);
    const __m256 qz = _mm256_loadu_ps(zs + s);
    const __m256 valid = _mm256_castsi256_ps(
        _mm256_cmpgt_epi32(_mm256_set1_epi32(static_cast<int>(std::min<size_t>(8, n - s))), lane));
    __m256 in_box = _mm256_and_ps(_mm256_cmp_ps(qx, box_x_lo, _CMP_GE_OQ),
                                  _mm256_cmp_ps(qx, box_x_hi, _CMP_LE_OQ));
    in_box = _mm256_and_ps(in_box, _mm256_cmp_ps(qy, box_y_lo, _CMP_GE_OQ));
    in_box = _mm256_and_ps(in_box, _mm256_cmp_ps(qy, box_y_hi, _CMP_LE_OQ));
    const __m256 u = _mm256_sub_ps(_mm256_mul_ps(_mm256_sub_ps(qx, x0), inv_dx), half);
    const __m256 v = _mm256_sub_ps(_mm256_mul_ps(_mm256_sub_ps(qy, y0), inv_dy), half);
    __m256 inside =
        _mm256_and_ps(_mm256_cmp_ps(u, in_lo, _CMP_GE_OQ), _mm256_cmp_ps(v, in_lo, _CMP_GE_OQ));
    inside = _mm256_and_ps(inside, _mm256_cmp_ps(u, in_u, _CMP_LE_OQ));
    inside = _mm256_and_ps(inside, _mm256_cmp_ps(v, in_v, _CMP_LE_OQ));
    const __m256 parabola = _mm256_add_ps(_mm256_mul_ps(_mm256_mul_ps(qx, qx), c2), c0);
    __m256 on_grid =
        _mm256_and_ps(_mm256_cmp_ps(u, on_lo, _CMP_GE_OQ), _mm256_cmp_ps(v, on_lo, _CMP_GE_OQ));
    on_grid = _mm256_and_ps(on_grid, _mm256_cmp_ps(u, u_max, _CMP_LE_OQ));
    on_grid = _mm256_and_ps(on_grid, _mm256_cmp_ps(v, v_max, _CMP_LE_OQ));
    const __m256 beside =
        _mm256_and_ps(_mm256_cmp_ps(_mm256_and_ps(qy, abs_mask), half_width, _CMP_LE_OQ),
                      _mm256_cmp_ps(qz, parabola, _CMP_GT_OQ));
    const __m256 may =
        _mm256_and_ps(valid, _mm256_or_ps(_mm256_cmp_ps(qz, hub_z, _CMP_GT_OQ),
                                          _mm256_andnot_ps(inside, _mm256_or_ps(on_grid, beside))));
    const __m256 sel = _mm256_and_ps(_mm256_and_ps(in_box, on_grid), valid);
    const int may_mask = _mm256_movemask_ps(may);
    const int sel_mask = _mm256_movemask_ps(sel);
    if ((may_mask | sel_mask) == 0) continue;  // the common case away from the contact
    for (int m = may_mask; m != 0; m &= m - 1) {
      out.collide[out.n_collide++] = static_cast<uint32_t>(s) + __builtin_ctz(m);
    }
    if (sel_mask == 0) continue;
    // floor: truncation, minus one where negative (u, v >= -0.5 on the grid).
    const __m256i i0 = _mm256_add_epi32(_mm256_cvttps_epi32(u),
                                        _mm256_castps_si256(_mm256_cmp_ps(u, zero, _CMP_LT_OQ)));
    const __m256i j0 = _mm256_add_epi32(_mm256_cvttps_epi32(v),
                                        _mm256_castps_si256(_mm256_cmp_ps(v, zero, _CMP_LT_OQ)));
    const __m256 fu = _mm256_sub_ps(u, _mm256_cvtepi32_ps(i0));
    const __m256 fv = _mm256_sub_ps(v, _mm256_cvtepi32_ps(j0));
    const __m256i ia = _mm256_max_epi32(i0, izero);
    const __m256i ib = _mm256_min_epi32(_mm256_add_epi32(i0, ione), last_i);
    const __m256i ja = _mm256_mullo_epi32(_mm256_max_epi32(j0, izero), row);
    const __m256i jb =
        _mm256_mullo_epi32(_mm256_min_epi32(_mm256_add_epi32(j0, ione), last_j), row);
    // Lanes off the grid or out of the box read cell 0 and are dropped.
    const __m256i keep_i = _mm256_castps_si256(sel);
    const __m256i k00 = _mm256_and_si256(_mm256_add_epi32(ia, ja), keep_i);
    const __m256i k10 = _mm256_and_si256(_mm256_add_epi32(ib, ja), keep_i);
    const __m256i k01 = _mm256_and_si256(_mm256_add_epi32(ia, jb), keep_i);
    const __m256i k11 = _mm256_and_si256(_mm256_add_epi32(ib, jb), keep_i);
    const __m256 r00 = _mm256_i32gather_ps(f.removal, k00, 4);
    const __m256 r10 = _mm256_i32gather_ps(f.removal, k10, 4);
    const __m256 r01 = _mm256_i32gather_ps(f.removal, k01, 4);
    const __m256 r11 = _mm256_i32gather_ps(f.removal, k11, 4);
    const __m256 gu = _mm256_sub_ps(one, fu), gv = _mm256_sub_ps(one, fv);
    __m256 dh = _mm256_mul_ps(_mm256_mul_ps(gu, gv), r00);
    dh = _mm256_add_ps(dh, _mm256_mul_ps(_mm256_mul_ps(fu, gv), r10));
    dh = _mm256_add_ps(dh, _mm256_mul_ps(_mm256_mul_ps(gu, fv), r01));
    dh = _mm256_add_ps(dh, _mm256_mul_ps(_mm256_mul_ps(fu, fv), r11));
    const int low_mask =
        _mm256_movemask_ps(_mm256_and_ps(sel, _mm256_cmp_ps(dh, zero, _CMP_GT_OQ)));
    if (low_mask == 0) continue;
    // max(cos, 0.2) as std::max(0.2f, cos) has it: cos where cos > 0.2, else 0.2 (also NaN).
    const __m256 dd = _mm256_div_ps(dh, _mm256_max_ps(_mm256_loadu_ps(cs + s), min_cos));
    const __m256i perm = _mm256_cvtepu8_epi32(
        _mm_loadl_epi64(reinterpret_cast<const __m128i*>(&kPackTable[low_mask])));
    const __m256i pos = _mm256_add_epi32(_mm256_set1_epi32(static_cast<int>(s)), lane);
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(out.lowered + out.n_lowered),
                        _mm256_permutevar8x32_epi32(pos, perm));
    const __m256i cell_pos = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(f.local_pos + s));
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(out.lowered_at + out.n_lowered),
                        _mm256_permutevar8x32_epi32(cell_pos, perm));
    _mm256_storeu_ps(out.lowered_mm + out.n_lowered, _mm256_permutevar8x32_ps(dd, perm));
    out.n_lowered += static_cast<size_t>(__builtin_popcount(static_cast<unsigned>(low_mask)));
  }
}

#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"  // GCC bug 105593, as above
// The removal values of cells (pi - 1, pj - 1), (pi, pj - 1), (pi - 1, pj) and (pi, pj) of the
// lanes (padded indices, RemovalScan::removal_padded with rows of `row` floats) that fit the
// window of the first of `lanes`: sixteen columns from three left of its own, and its row and the
// two below. Returns the lanes that fit (of `lanes`); the others' values are meaningless. Every
// read lies in the padded grid's allocation; rows no fitting lane reads may be stale.
struct RemovalQuad {
  __m512 r00, r10, r01, r11;
};
SURFGRIND_AVX512 inline __attribute__((always_inline)) __mmask16 RemovalWindow(
    const float* padded, int row, __m512i pi, __m512i pj, __mmask16 lanes, RemovalQuad& q) {
  const __m512i one = _mm512_set1_epi32(1);
  const __m512i first = _mm512_set1_epi32(static_cast<int>(__builtin_ctz(lanes)));
  const __m512i base_i =
      _mm512_max_epi32(_mm512_sub_epi32(_mm512_permutexvar_epi32(first, pi), _mm512_set1_epi32(3)),
                       _mm512_setzero_si512());
  const __m512i base_j = _mm512_permutexvar_epi32(first, pj);
  const __m512i off_i = _mm512_sub_epi32(pi, base_i), off_j = _mm512_sub_epi32(pj, base_j);
  // Unsigned: a lane left of or above the window is out too.
  const __mmask16 out = _mm512_mask_cmpgt_epu32_mask(lanes, off_i, _mm512_set1_epi32(14)) |
                        _mm512_mask_cmpgt_epu32_mask(lanes, off_j, one);
  const float* top =
      padded + static_cast<ptrdiff_t>(_mm_cvtsi128_si32(_mm512_castsi512_si128(base_j))) * row +
      _mm_cvtsi128_si32(_mm512_castsi512_si128(base_i));
  const __m512 row_a = _mm512_loadu_ps(top), row_b = _mm512_loadu_ps(top + row);
  const __m512 row_c = _mm512_loadu_ps(top + 2 * row);
  // Index bit 4 picks the second table: the lane's own row (or the one below) of the two.
  const __m512i idx = _mm512_add_epi32(off_i, _mm512_slli_epi32(off_j, 4));
  const __m512i idx1 = _mm512_add_epi32(idx, one);
  q.r00 = _mm512_permutex2var_ps(row_a, idx, row_b);
  q.r10 = _mm512_permutex2var_ps(row_a, idx1, row_b);
  q.r01 = _mm512_permutex2var_ps(row_b, idx, row_c);
  q.r11 = _mm512_permutex2var_ps(row_b, idx1, row_c);
  return lanes & static_cast<__mmask16>(~out);
}

// Sixteen at a time (AVX-512): the same operations in the same order, packed by compresses
// (stored whole: up to 16 lanes past the counts). Reads up to 15 lanes past n.
SURFGRIND_AVX512 void ScanRemovalAvx512(const float* xs, const float* ys, const float* zs,
                                        const float* cs, size_t n, const RemovalScan& f,
                                        RemovalLists& out) {
  const __m512 box_x_lo = _mm512_set1_ps(f.box_x_lo), box_x_hi = _mm512_set1_ps(f.box_x_hi);
  const __m512 box_y_lo = _mm512_set1_ps(f.box_y_lo), box_y_hi = _mm512_set1_ps(f.box_y_hi);
  const __m512 x0 = _mm512_set1_ps(f.x0), y0 = _mm512_set1_ps(f.y0);
  const __m512 inv_dx = _mm512_set1_ps(f.inv_dx), inv_dy = _mm512_set1_ps(f.inv_dy);
  const __m512 half = _mm512_set1_ps(0.5f), one = _mm512_set1_ps(1.0f);
  const __m512 in_lo = _mm512_set1_ps(-0.499f), on_lo = _mm512_set1_ps(-0.5f);
  const __m512 in_u = _mm512_set1_ps(f.inside_u_max), in_v = _mm512_set1_ps(f.inside_v_max);
  const __m512 u_max = _mm512_set1_ps(f.u_max), v_max = _mm512_set1_ps(f.v_max);
  const __m512 hub_z = _mm512_set1_ps(f.hub_z), c2 = _mm512_set1_ps(f.coll_c2);
  const __m512 c0 = _mm512_set1_ps(f.coll_c0), min_cos = _mm512_set1_ps(0.2f);
  const __m512 half_width = _mm512_set1_ps(f.half_width);
  const __m512 zero = _mm512_setzero_ps();
  const __m512i izero = _mm512_setzero_si512(), ione = _mm512_set1_epi32(1);
  const __m512i pad_row = _mm512_set1_epi32(f.nx + 2);
  const __m256i pad_row8 = _mm256_set1_epi32(f.nx + 2);
  const __m512i evens =
      _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
  const __m512i odds = _mm512_setr_epi32(1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31);
  const __m512i lane = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
  for (size_t s = 0; s < n; s += 16) {
    const __m512 qx = _mm512_loadu_ps(xs + s), qy = _mm512_loadu_ps(ys + s);
    const __m512 qz = _mm512_loadu_ps(zs + s);
    const size_t left = n - s;
    const __mmask16 valid =
        left >= 16 ? __mmask16{0xffff} : static_cast<__mmask16>((1u << left) - 1);
    const __mmask16 in_box = _mm512_cmp_ps_mask(qx, box_x_lo, _CMP_GE_OQ) &
                             _mm512_cmp_ps_mask(qx, box_x_hi, _CMP_LE_OQ) &
                             _mm512_cmp_ps_mask(qy, box_y_lo, _CMP_GE_OQ) &
                             _mm512_cmp_ps_mask(qy, box_y_hi, _CMP_LE_OQ);
    const __m512 u = _mm512_sub_ps(_mm512_mul_ps(_mm512_sub_ps(qx, x0), inv_dx), half);
    const __m512 v = _mm512_sub_ps(_mm512_mul_ps(_mm512_sub_ps(qy, y0), inv_dy), half);
    const __mmask16 inside =
        _mm512_cmp_ps_mask(u, in_lo, _CMP_GE_OQ) & _mm512_cmp_ps_mask(v, in_lo, _CMP_GE_OQ) &
        _mm512_cmp_ps_mask(u, in_u, _CMP_LE_OQ) & _mm512_cmp_ps_mask(v, in_v, _CMP_LE_OQ);
    const __m512 parabola = _mm512_add_ps(_mm512_mul_ps(_mm512_mul_ps(qx, qx), c2), c0);
    const __mmask16 on_grid =
        _mm512_cmp_ps_mask(u, on_lo, _CMP_GE_OQ) & _mm512_cmp_ps_mask(v, on_lo, _CMP_GE_OQ) &
        _mm512_cmp_ps_mask(u, u_max, _CMP_LE_OQ) & _mm512_cmp_ps_mask(v, v_max, _CMP_LE_OQ);
    const __mmask16 beside = _mm512_cmp_ps_mask(_mm512_abs_ps(qy), half_width, _CMP_LE_OQ) &
                             _mm512_cmp_ps_mask(qz, parabola, _CMP_GT_OQ);
    const __mmask16 may = valid & (_mm512_cmp_ps_mask(qz, hub_z, _CMP_GT_OQ) |
                                   (static_cast<__mmask16>(~inside) & (on_grid | beside)));
    const __mmask16 sel = in_box & on_grid & valid;
    if ((may | sel) == 0) continue;  // the common case away from the contact
    const __m512i pos = _mm512_add_epi32(_mm512_set1_epi32(static_cast<int>(s)), lane);
    _mm512_storeu_si512(out.collide + out.n_collide, _mm512_maskz_compress_epi32(may, pos));
    out.n_collide += static_cast<size_t>(__builtin_popcount(may));
    if (sel == 0) continue;
    // floor: truncation, minus one where negative (u, v >= -0.5 on the grid).
    __m512i i0 = _mm512_cvttps_epi32(u), j0 = _mm512_cvttps_epi32(v);
    i0 = _mm512_mask_sub_epi32(i0, _mm512_cmp_ps_mask(u, zero, _CMP_LT_OQ), i0, ione);
    j0 = _mm512_mask_sub_epi32(j0, _mm512_cmp_ps_mask(v, zero, _CMP_LT_OQ), j0, ione);
    const __m512 fu = _mm512_sub_ps(u, _mm512_cvtepi32_ps(i0));
    const __m512 fv = _mm512_sub_ps(v, _mm512_cvtepi32_ps(j0));
    // The padded grid holds what the clamped indices read (the scalar scan's): cell (i0, j0) of
    // a lane is padded column i0 + 1 of padded row j0 + 1. Lanes off the grid or out of the box
    // read nothing (or what no lane uses) and are dropped.
    const __m512i pi = _mm512_add_epi32(i0, ione), pj = _mm512_add_epi32(j0, ione);
    __m512 r00, r10, r01, r11;
    // Sixteen surfels in cell order mostly lie in two rows of one index cell, or of two: each
    // cell's lanes then fit a window of sixteen columns of three rows, and the four values are
    // permutes of its three row loads. Otherwise gathers.
    RemovalQuad a, b;
    const __mmask16 fits_a = RemovalWindow(f.removal_padded, f.nx + 2, pi, pj, sel, a);
    const __mmask16 rest = sel & static_cast<__mmask16>(~fits_a);
    if (rest == 0) {
      r00 = a.r00;
      r10 = a.r10;
      r01 = a.r01;
      r11 = a.r11;
    } else if (RemovalWindow(f.removal_padded, f.nx + 2, pi, pj, rest, b) == rest) {
      r00 = _mm512_mask_mov_ps(a.r00, rest, b.r00);
      r10 = _mm512_mask_mov_ps(a.r10, rest, b.r10);
      r01 = _mm512_mask_mov_ps(a.r01, rest, b.r01);
      r11 = _mm512_mask_mov_ps(a.r11, rest, b.r11);
    } else {
      // The pair of columns i0, i0 + 1 of each row is one 64-bit read: half the elements.
      const __m512i at = _mm512_add_epi32(_mm512_mullo_epi32(pj, pad_row), pi);
      const __m256i at_lo = _mm512_castsi512_si256(at), at_hi = _mm512_extracti32x8_epi32(at, 1);
      const __m256i at_lo_b = _mm256_add_epi32(at_lo, pad_row8);
      const __m256i at_hi_b = _mm256_add_epi32(at_hi, pad_row8);
      const __mmask8 sel_lo = static_cast<__mmask8>(sel);
      const __mmask8 sel_hi = static_cast<__mmask8>(sel >> 8);
      const float* g = f.removal_padded;
      const __m512 a_lo =
          _mm512_castsi512_ps(_mm512_mask_i32gather_epi64(izero, sel_lo, at_lo, g, 4));
      const __m512 a_hi =
          _mm512_castsi512_ps(_mm512_mask_i32gather_epi64(izero, sel_hi, at_hi, g, 4));
      const __m512 b_lo =
          _mm512_castsi512_ps(_mm512_mask_i32gather_epi64(izero, sel_lo, at_lo_b, g, 4));
      const __m512 b_hi =
          _mm512_castsi512_ps(_mm512_mask_i32gather_epi64(izero, sel_hi, at_hi_b, g, 4));
      r00 = _mm512_permutex2var_ps(a_lo, evens, a_hi);
      r10 = _mm512_permutex2var_ps(a_lo, odds, a_hi);
      r01 = _mm512_permutex2var_ps(b_lo, evens, b_hi);
      r11 = _mm512_permutex2var_ps(b_lo, odds, b_hi);
    }
    const __m512 gu = _mm512_sub_ps(one, fu), gv = _mm512_sub_ps(one, fv);
    __m512 dh = _mm512_mul_ps(_mm512_mul_ps(gu, gv), r00);
    dh = _mm512_add_ps(dh, _mm512_mul_ps(_mm512_mul_ps(fu, gv), r10));
    dh = _mm512_add_ps(dh, _mm512_mul_ps(_mm512_mul_ps(gu, fv), r01));
    dh = _mm512_add_ps(dh, _mm512_mul_ps(_mm512_mul_ps(fu, fv), r11));
    const __mmask16 low = sel & _mm512_cmp_ps_mask(dh, zero, _CMP_GT_OQ);
    if (low == 0) continue;
    // max(cos, 0.2) as std::max(0.2f, cos) has it: cos where cos > 0.2, else 0.2 (also NaN).
    const __m512 dd = _mm512_div_ps(dh, _mm512_max_ps(_mm512_loadu_ps(cs + s), min_cos));
    _mm512_storeu_si512(out.lowered + out.n_lowered, _mm512_maskz_compress_epi32(low, pos));
    _mm512_storeu_si512(out.lowered_at + out.n_lowered,
                        _mm512_maskz_compress_epi32(low, _mm512_loadu_si512(f.local_pos + s)));
    _mm512_storeu_ps(out.lowered_mm + out.n_lowered, _mm512_maskz_compress_ps(low, dd));
    out.n_lowered += static_cast<size_t>(__builtin_popcount(low));
  }
}

#pragma GCC diagnostic pop

void ScanRemoval(const float* xs, const float* ys, const float* zs, const float* cs, size_t n,
                 const RemovalScan& f, RemovalLists& out) {
  out.n_lowered = out.n_collide = 0;
  switch (VectorIsaInUse()) {
    case VectorIsa::kAvx512:
      return ScanRemovalAvx512(xs, ys, zs, cs, n, f, out);
    case VectorIsa::kAvx2:
      return ScanRemovalAvx2(xs, ys, zs, cs, n, f, out);
    case VectorIsa::kBaseline:
      break;
  }
  ScanRemovalScalar(xs, ys, zs, cs, n, f, out);
}

// The lowering of the scan's listed surfels, in list order: each one's displacement falls by
// its depth (in the state, by id, and in the index's cell order, by position), its removed
// volume is summed, its last touch set, and it is listed for FlushNormals. Local pointers: the
// uint8_t stores may alias anything reached through `this`.
struct Lowering {
  const float* lowered_mm;
  const uint32_t* lowered_at;
  size_t n;
  const uint32_t* cell_id;  // the id of each cell-order position
  float* d_cell;
  const float* area;
  float* d_state;
  const float* d_build;
  int32_t *first_touch, *last_touch;
  uint8_t* dirty_flag;
  uint32_t* dirty;
  size_t dirty_count;
  int32_t index;
  // The volume in four running sums, entry c to sum c mod 4 (one would be a chain of dependent
  // adds through every lowered surfel), added in a fixed order by the caller; the largest move
  // since the index's build.
  double volume[4] = {0, 0, 0, 0};
  double moved = 0;
};

// Displaced normals are not needed inside a step (it works with the design normals); the surfel
// is listed once, and FlushNormals brings it up to date once however many steps lowered it
// before (a surfel stays under the wheel for tens of steps, and passes overlap). A branch, not a
// branch-free append: the surfels under the wheel were mostly listed by earlier steps, and the
// count would chain every iteration through a load. A listed surfel was lowered since the last
// flush, so its first touch is set: only an unlisted one can be touched for the first time.
inline void ListDirty(Lowering& w, uint32_t i) {
  if (!w.dirty_flag[i]) {
    w.dirty_flag[i] = 1;
    w.dirty[w.dirty_count++] = i;
    if (w.first_touch[i] < 0) w.first_touch[i] = w.index;
  }
}
// Entry c: false if it is not lowered after all (off the grid: a depth of 0), else its removed
// volume and its move since the build.
inline bool LowerOne(Lowering& w, size_t c, double& volume, double& move) {
  const float dd = w.lowered_mm[c];
  if (!(dd > 0)) return false;
  const uint32_t at = w.lowered_at[c];
  const uint32_t i = w.cell_id[at];
  const float d_new = w.d_state[i] - dd;
  w.d_state[i] = d_new;
  w.d_cell[at] = d_new;
  volume = static_cast<double>(dd) * w.area[i];
  move = static_cast<double>(w.d_build[i]) - d_new;
  w.last_touch[i] = w.index;
  ListDirty(w, i);
  return true;
}
void LowerSurfelsScalar(Lowering& w) {
  for (size_t c = 0; c < w.n; ++c) {
    double volume, move;
    if (!LowerOne(w, c, volume, move)) continue;
    w.volume[c & 3] += volume;
    w.moved = std::max(w.moved, move);
  }
}
// Four lowered entries c .. c + 3 into the running sums: their volumes dd * area (in double) to
// sum (c + k) mod 4 each, in entry order (the products rotated into the sums' lanes by
// `rotate`, the row of kRotate for c mod 4), and their moves d_build - d_new to the largest.
__attribute__((target("avx2"), always_inline)) inline void AddLowered4(__m256d& volume,
                                                                       __m256d& moved,
                                                                       __m256i rotate, __m128 dd,
                                                                       __m128 area, __m128 d_build,
                                                                       __m128 d_new) {
  const __m256d v = _mm256_mul_pd(_mm256_cvtps_pd(dd), _mm256_cvtps_pd(area));
  volume = _mm256_add_pd(volume,
                         _mm256_castps_pd(_mm256_permutevar8x32_ps(_mm256_castpd_ps(v), rotate)));
  moved = _mm256_max_pd(_mm256_sub_pd(_mm256_cvtps_pd(d_build), _mm256_cvtps_pd(d_new)), moved);
}
// Eight entries at a time where they are eight consecutive positions of eight consecutive ids
// (a row of surfels in an index cell: most of them), all lowered; else entry by entry. The
// same operations on each entry, and each volume sum adds its entries in the same order (the
// eight products rotated into the sums' lanes), so the bits are the scalar loop's.
__attribute__((target("avx2"))) void LowerSurfelsAvx2(Lowering& w) {
  const __m256i iota = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
  // Rotation r: sum lane L takes product (L - r) mod 4, as float lanes of a permute.
  alignas(32) static constexpr int32_t kRotate[4][8] = {{0, 1, 2, 3, 4, 5, 6, 7},
                                                        {6, 7, 0, 1, 2, 3, 4, 5},
                                                        {4, 5, 6, 7, 0, 1, 2, 3},
                                                        {2, 3, 4, 5, 6, 7, 0, 1}};
  __m256d volume = _mm256_setzero_pd(), moved = _mm256_set1_pd(w.moved);
  const __m256 zero = _mm256_setzero_ps();
  const __m256i index = _mm256_set1_epi32(w.index);
  constexpr uint64_t kAllListed = 0x0101010101010101ULL;
  size_t c = 0;
  while (c < w.n) {
    bool run = c + 8 <= w.n;
    uint32_t at0 = 0, i0 = 0;
    __m256 dd = zero;
    if (run) {
      at0 = w.lowered_at[c];
      const __m256i at = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(w.lowered_at + c));
      dd = _mm256_loadu_ps(w.lowered_mm + c);
      run = _mm256_movemask_epi8(_mm256_cmpeq_epi32(
                at, _mm256_add_epi32(_mm256_set1_epi32(static_cast<int>(at0)), iota))) == -1 &&
            _mm256_movemask_ps(_mm256_cmp_ps(dd, zero, _CMP_GT_OQ)) == 0xff;
    }
    if (run) {
      i0 = w.cell_id[at0];
      const __m256i ids = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(w.cell_id + at0));
      run = _mm256_movemask_epi8(_mm256_cmpeq_epi32(
                ids, _mm256_add_epi32(_mm256_set1_epi32(static_cast<int>(i0)), iota))) == -1;
    }
    if (!run && c + 4 <= w.n) {
      // Four, where a row of the cell is shorter than eight or starts out of step with the
      // entries (a curved face's rows cross the index's cells at a slant): the same operations
      // as eight, in half the lanes.
      const uint32_t a0 = w.lowered_at[c];
      const __m128i at = _mm_loadu_si128(reinterpret_cast<const __m128i*>(w.lowered_at + c));
      const __m128 d4 = _mm_loadu_ps(w.lowered_mm + c);
      const __m128i iota4 = _mm256_castsi256_si128(iota);
      bool four = _mm_movemask_epi8(_mm_cmpeq_epi32(
                      at, _mm_add_epi32(_mm_set1_epi32(static_cast<int>(a0)), iota4))) == 0xffff &&
                  _mm_movemask_ps(_mm_cmpgt_ps(d4, _mm_setzero_ps())) == 0xf;
      uint32_t j0 = 0;
      if (four) {
        j0 = w.cell_id[a0];
        const __m128i ids = _mm_loadu_si128(reinterpret_cast<const __m128i*>(w.cell_id + a0));
        four = _mm_movemask_epi8(_mm_cmpeq_epi32(
                   ids, _mm_add_epi32(_mm_set1_epi32(static_cast<int>(j0)), iota4))) == 0xffff;
      }
      if (four) {
        const __m128 d_new = _mm_sub_ps(_mm_loadu_ps(w.d_state + j0), d4);
        _mm_storeu_ps(w.d_state + j0, d_new);
        _mm_storeu_ps(w.d_cell + a0, d_new);
        AddLowered4(volume, moved,
                    _mm256_load_si256(reinterpret_cast<const __m256i*>(kRotate[c & 3])), d4,
                    _mm_loadu_ps(w.area + j0), _mm_loadu_ps(w.d_build + j0), d_new);
        _mm_storeu_si128(reinterpret_cast<__m128i*>(w.last_touch + j0), _mm_set1_epi32(w.index));
        uint32_t listed;
        std::memcpy(&listed, w.dirty_flag + j0, sizeof listed);
        if (listed != 0x01010101u) {
          for (uint32_t k = 0; k < 4; ++k) ListDirty(w, j0 + k);
        }
        c += 4;
        continue;
      }
    }
    if (!run) {
      double v, move;
      if (LowerOne(w, c, v, move)) {
        // Into sum c mod 4 alone (+0 leaves the others' bits as they are).
        const __m256d lane = _mm256_castsi256_pd(_mm256_cmpeq_epi64(
            _mm256_setr_epi64x(0, 1, 2, 3), _mm256_set1_epi64x(static_cast<int64_t>(c & 3))));
        volume = _mm256_add_pd(volume, _mm256_and_pd(_mm256_set1_pd(v), lane));
        moved = _mm256_max_pd(_mm256_set1_pd(move), moved);  // std::max(moved, move)
      }
      ++c;
      continue;
    }
    const __m256 d_new = _mm256_sub_ps(_mm256_loadu_ps(w.d_state + i0), dd);
    _mm256_storeu_ps(w.d_state + i0, d_new);
    _mm256_storeu_ps(w.d_cell + at0, d_new);
    const __m256 area = _mm256_loadu_ps(w.area + i0), d_build = _mm256_loadu_ps(w.d_build + i0);
    // Entries c + 4 .. c + 7 go to the same sums as c .. c + 3: the same rotation.
    const __m256i rotate = _mm256_load_si256(reinterpret_cast<const __m256i*>(kRotate[c & 3]));
    AddLowered4(volume, moved, rotate, _mm256_castps256_ps128(dd), _mm256_castps256_ps128(area),
                _mm256_castps256_ps128(d_build), _mm256_castps256_ps128(d_new));
    AddLowered4(volume, moved, rotate, _mm256_extractf128_ps(dd, 1), _mm256_extractf128_ps(area, 1),
                _mm256_extractf128_ps(d_build, 1), _mm256_extractf128_ps(d_new, 1));
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(w.last_touch + i0), index);
    uint64_t listed;
    std::memcpy(&listed, w.dirty_flag + i0, sizeof listed);
    if (listed != kAllListed) {
      for (uint32_t k = 0; k < 8; ++k) ListDirty(w, i0 + k);
    }
    c += 8;
  }
  _mm256_storeu_pd(w.volume, volume);
  alignas(32) double m[4];
  _mm256_store_pd(m, moved);
  for (double x : m) w.moved = std::max(w.moved, x);
}
void LowerSurfels(Lowering& w) {
  if (VectorIsaInUse() == VectorIsa::kBaseline) return LowerSurfelsScalar(w);
  LowerSurfelsAvx2(w);
}

}  // namespace

void GridPoints(std::span<const Eigen::Vector3f> points_C, const ContactGrid& grid,
                const GriddingParams& params, GriddingScratch& scratch, std::span<float> height_mm,
                std::span<uint8_t> mask) {
  static_assert(sizeof(Eigen::Vector3f) == 3 * sizeof(float), "Vector3f must be packed");
  const float* p = points_C.empty() ? nullptr : points_C.data()->data();
  const size_t n = points_C.size();
  if (params.method == Gridding::kShepard) {
    ShepardScatter(p, p + 1, p + 2, 3, n, grid, params.radius_mm, scratch, height_mm, mask);
  } else {
    GatherPoints(p, p + 1, p + 2, 3, n, grid, params, scratch, height_mm, mask);
  }
}

void GridPoints(std::span<const float> x_mm, std::span<const float> y_mm,
                std::span<const float> z_mm, const ContactGrid& grid, const GriddingParams& params,
                GriddingScratch& scratch, std::span<float> height_mm, std::span<uint8_t> mask) {
  if (y_mm.size() != x_mm.size() || z_mm.size() != x_mm.size()) {
    throw std::invalid_argument("GridPoints: x, y and z differ in size");
  }
  if (params.method == Gridding::kShepard) {
    ShepardScatter(x_mm.data(), y_mm.data(), z_mm.data(), 1, x_mm.size(), grid, params.radius_mm,
                   scratch, height_mm, mask);
  } else {
    GatherPoints(x_mm.data(), y_mm.data(), z_mm.data(), 1, x_mm.size(), grid, params, scratch,
                 height_mm, mask);
  }
}

ContactPointResult ProcessSimulation::Step(const ContactPoint& cp, int index,
                                           const StepOptions& options) {
  ContactPointResult out;
  const Eigen::Matrix3f R_WC = cp.q_WC.toRotationMatrix().cast<float>();
  const Eigen::Matrix3f R_CW = R_WC.transpose();
  const Eigen::Vector3f p_WC = cp.p_WC.cast<float>();
  const Eigen::Vector3f z_C = R_WC.col(2);
  // The footprint box in C, widened by the gridding radius, and its bounding box in W.
  const float hx = static_cast<float>(-grid_.x0_mm + gridding_radius_mm_);
  const float hy = static_cast<float>(0.5 * wheel_.width_mm + gridding_radius_mm_);
  // Surfels down to the deepest the wheel can press are candidates: the configured depth, or
  // more for a deep infeed, or for an approach that the last force-controlled points needed.
  const float hz = static_cast<float>(
      std::max({process_.contact_depth_mm, cp.force_control ? 0.0 : cp.infeed_mm + 0.5,
                2.0 * last_approach_mm_ + 0.5}));
  // Above the plane, material up to the rubber's thickness is in the wheel (deep contact, or a
  // collision with the hub beyond it), so it is found too.
  const float hz_up = static_cast<float>(
      std::max<double>(hz, std::min(wheel_.radius_mm, std::isfinite(wheel_.rubber_thickness_mm)
                                                          ? wheel_.rubber_thickness_mm + 0.5
                                                          : 0.5 * wheel_.radius_mm)));
  const Eigen::Vector3f centre_W = p_WC + 0.5f * (hz_up - hz) * z_C;
  const Eigen::Vector3f half_W = R_WC.cwiseAbs() * Eigen::Vector3f(hx, hy, 0.5f * (hz_up + hz));
  // Localisation, fused: each candidate's displaced point goes straight into C and through the
  // exact filter, and the survivors are stored structure-of-arrays.
  LocaliseParams lp;
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 3; ++c) lp.r_CW[3 * r + c] = R_CW(r, c);
    lp.p_WC[r] = p_WC[r];
    lp.z_C[r] = z_C[r];
  }
  lp.hx = hx;
  lp.hy = hy;
  lp.hz = hz;
  lp.hz_up = hz_up;
  const SurfelIndex::CellOrder cells_in_order = index_.cell_order();
  SurfelIndex::OrientedBox turned{R_CW, centre_W, {hx, hy, 0.5f * (hz_up + hz)}};
  const std::span<const SurfelIndex::Range> ranges =
      index_.CandidateRanges(centre_W - half_W, centre_W + half_W, turned);
  size_t candidates = 0;
  for (const auto& [begin, end] : ranges) candidates += end - begin;
  // The vector paths write up to 16 lanes past the count (and the scan reads that far).
  if (candidates + 16 > local_pos_.size()) GrowLocal(candidates + 16);  // first steps only
  const LocalBuffers buffers{local_pos_.data(), local_x_.data(), local_y_.data(), local_z_.data(),
                             local_cos_.data()};
  const size_t n = Localise(cells_in_order, ranges, lp, buffers);
  out.surfels = static_cast<int>(n);
  const SearchBox search{hx, hy, hz, hz_up};
  if (n == 0) {
    out.no_contact = true;
    // Nothing to press against here, but the wheel may still be in the part elsewhere (a pose
    // below the surface, or the wheel turned into it): at the programmed pose, or infeed.
    CheckWheelBody(R_CW, p_WC, search, cp.force_control ? 0.0 : cp.infeed_mm, out);
    return out;
  }
  GridPoints(std::span(local_x_.data(), n), std::span(local_y_.data(), n),
             std::span(local_z_.data(), n), grid_,
             {process_.gridding, gridding_radius_mm_, process_.kriging_nugget_mm2,
              process_.kriging_slope_mm},
             gridding_, height_, mask_);
  if (!edge_chunks_.empty()) {
    CollectFreeEdges(R_CW, p_WC, centre_W - half_W, centre_W + half_W, search);
    if (!edge_x_.empty()) MaskBeyondFreeEdges();
  }
  ContactResult cr = cp.force_control
                         ? solver_.SolveForce(height_, mask_, cp.force_n, pressure_)
                         : solver_.SolvePosition(height_, mask_, cp.infeed_mm, pressure_);
  out.force_n = cr.force_n;
  out.approach_mm = cr.approach_mm;
  last_approach_mm_ = std::isfinite(cr.approach_mm) ? cr.approach_mm : 0.0;
  out.max_pressure_mpa = cr.max_pressure_mpa;
  out.contact_cells = cr.contact_cells;
  out.iterations = cr.iterations;
  out.converged = cr.converged;
  out.no_contact = cr.contact_cells == 0;

  // Hammann's local model per cell: dh = C_A K_A k_t V_b p^alpha dt. The cells that remove
  // span [imin, imax] x [jmin, jmax]; only surfels next to them can be lowered.
  const double k = process_.removal_coefficient_mm2_per_n * process_.grit_factor * belt_factor() *
                   process_.belt_speed_mm_s * cp.dwell_s;
  const size_t cells = height_.size();
  const int nx = grid_.nx, ny = grid_.ny;
  if (process_.pressure_exponent == 1.0) {
    RemovalLinear(pressure_.data(), cells, k, removal_.data());
  } else {
    for (size_t c = 0; c < cells; ++c) {
      const double p = pressure_[c];
      removal_[c] = p > 0 ? static_cast<float>(k * std::pow(p, process_.pressure_exponent)) : 0.0f;
    }
  }
  const float* const removal_read = RemovalForReading();
  const RemovingCells removing = FindRemovingCells(removal_read, nx, ny);
  const int imin = removing.imin, imax = removing.imax, jmin = removing.jmin, jmax = removing.jmax;
  // Back to the surfels, by bilinear interpolation between cell centres: a surfel with
  // floor(u) in [imin - 1, imax] and floor(v) in [jmin - 1, jmax] reads a removing cell. The box
  // in C is widened by a hundredth of a cell against rounding; the exact test follows.
  const float box_x_lo = static_cast<float>(grid_.x0_mm + (imin - 0.51) * grid_.dx_mm);
  const float box_x_hi = static_cast<float>(grid_.x0_mm + (imax + 1.51) * grid_.dx_mm);
  const float box_y_lo = static_cast<float>(grid_.y0_mm + (jmin - 0.51) * grid_.dy_mm);
  const float box_y_hi = static_cast<float>(grid_.y0_mm + (jmax + 1.51) * grid_.dy_mm);
  // Collisions need material deeper in the cylinder than min(1e-3 mm, the rubber), and the
  // cylinder's gap R - sqrt(R^2 - x^2) is at least x^2 / 2R: surfels below that parabola (with a
  // margin for float rounding) cannot collide; the others take the exact test.
  const double r_wheel = wheel_.radius_mm;
  const float coll_c2 = static_cast<float>(0.999 / (2 * r_wheel));
  const float coll_c0 = static_cast<float>(0.999 * std::min(1e-3, wheel_.rubber_thickness_mm) -
                                           cr.approach_mm - 1e-5);
  // Material deeper in the wheel than the rubber is only possible above this (with a margin).
  const float hub_z = static_cast<float>(wheel_.rubber_thickness_mm - cr.approach_mm -
                                         1e-4 * (1 + std::abs(wheel_.rubber_thickness_mm)));
  const double inv_dx = 1.0 / grid_.dx_mm, inv_dy = 1.0 / grid_.dy_mm;
  RemovalScan scan;
  scan.box_x_lo = box_x_lo;
  scan.box_x_hi = box_x_hi;
  scan.box_y_lo = box_y_lo;
  scan.box_y_hi = box_y_hi;
  scan.x0 = static_cast<float>(grid_.x0_mm);
  scan.y0 = static_cast<float>(grid_.y0_mm);
  scan.inv_dx = static_cast<float>(inv_dx);
  scan.inv_dy = static_cast<float>(inv_dy);
  scan.u_max = nx - 0.5f;
  scan.v_max = ny - 0.5f;
  scan.inside_u_max = scan.u_max - 1e-3f;
  scan.inside_v_max = scan.v_max - 1e-3f;
  scan.hub_z = hub_z;
  scan.coll_c2 = coll_c2;
  scan.coll_c0 = coll_c0;
  scan.half_width = std::nextafter(static_cast<float>(0.5 * wheel_.width_mm), INFINITY);
  scan.removal = removal_read;
  if (VectorIsaInUse() == VectorIsa::kAvx512 && jmax >= 0) {
    // The padded copy, in the rows the removing cells' box reads (edge cells repeated).
    const int px = nx + 2;
    for (int jp = std::max(jmin - 2, 0); jp <= std::min(jmax + 3, ny + 1); ++jp) {
      const float* src = removal_read + static_cast<size_t>(nx) * std::clamp(jp - 1, 0, ny - 1);
      float* dst = removal_padded_.data() + static_cast<size_t>(px) * jp;
      dst[0] = src[0];
      std::memcpy(dst + 1, src, sizeof(float) * nx);
      dst[nx + 1] = src[nx - 1];
    }
  }
  scan.removal_padded = removal_padded_.data();
  scan.nx = nx;
  scan.ny = ny;
  scan.local_pos = local_pos_.data();
  RemovalLists lists{removal_candidates_.data(), lowered_at_.data(),
                     lowered_mm_.data(),         0,
                     collide_candidates_.data(), 0};
  const float* lx = local_x_.data();
  const float* ly = local_y_.data();
  const float* lz = local_z_.data();
  ScanRemoval(lx, ly, lz, local_cos_.data(), n, scan, lists);
  // The exact collision tests, in double as ever.
  for (size_t c = 0; c < lists.n_collide; ++c) {
    const uint32_t s = lists.collide[c];
    const float qx = lx[s], qy = ly[s], qz = lz[s];
    const double ud = (qx - grid_.x0_mm) * inv_dx - 0.5;
    const double vd = (qy - grid_.y0_mm) * inv_dy - 0.5;
    // How far the material stands inside the undeformed wheel (<= 0: outside), its profile
    // as the contact has it, the rounded edges too (as the wheel-body check counts).
    auto depth_in_cylinder = [&] { return qz + cr.approach_mm - WheelGap(wheel_, qx, qy); };
    if (ud < -0.5 || vd < -0.5 || ud > nx - 0.5 || vd > ny - 0.5) {
      // Off the contact grid: beside the face there is no wheel, but material inside the
      // wheel's cylinder beyond the grid's length is in contact where none is modelled (in the
      // rubber: the grid is too short), or hits the hub.
      if (std::abs(qy) < 0.5 * wheel_.width_mm) {
        const double depth = depth_in_cylinder();
        if (depth > wheel_.rubber_thickness_mm) {
          ++out.collision_surfels;
        } else if (depth > 1e-3) {
          ++out.off_grid_surfels;
          out.off_grid_reach_mm =
              std::max(out.off_grid_reach_mm, std::abs(static_cast<double>(qx)));
        }
      }
      // Not lowered, as ever, even where the float test put it a hair inside the grid (then it
      // is in the lowered list, ascending: marked there by a depth of 0). The float u, v differ
      // from these by a few ulps, so only a surfel within a thousandth of a cell of the grid's
      // edge can be there.
      constexpr double kHair = 1e-3;
      if (ud >= -0.5 - kHair && vd >= -0.5 - kHair && ud <= nx - 0.5 + kHair &&
          vd <= ny - 0.5 + kHair) {
        uint32_t* const end = lists.lowered + lists.n_lowered;
        uint32_t* const at = std::lower_bound(lists.lowered, end, s);
        if (at != end && *at == s) lists.lowered_mm[at - lists.lowered] = 0;
      }
      continue;
    }
    // Deeper into the wheel than its rubber: the hub. (The cylinder's gap is >= 0, so only
    // material higher than the rubber above the plane can be that deep.)
    if (qz + cr.approach_mm > wheel_.rubber_thickness_mm &&
        depth_in_cylinder() > wheel_.rubber_thickness_mm) {
      ++out.collision_surfels;
    }
  }
  // Lowering, in position order.
  Lowering lower;
  lower.lowered_mm = lists.lowered_mm;
  lower.lowered_at = lists.lowered_at;
  lower.n = lists.n_lowered;
  lower.cell_id = cells_in_order.id;
  lower.d_cell = index_.cell_d();
  lower.area = model_.area_mm2.data();
  lower.d_state = state_.d_mm.data();
  lower.d_build = index_.d_build();
  lower.first_touch = first_touch_.data();
  lower.last_touch = last_touch_.data();
  lower.dirty_flag = dirty_flag_.data();
  lower.dirty = dirty_.data();
  lower.dirty_count = dirty_count_;
  lower.index = index;
  LowerSurfels(lower);
  dirty_count_ = lower.dirty_count;
  const double* volume = lower.volume;
  const double removed = (volume[0] + volume[1]) + (volume[2] + volume[3]);
  index_.NoteLargestMove(lower.moved);
  CheckWheelBody(R_CW, p_WC, search, cr.approach_mm, out);
  out.removed_mm3 = removed;
  removed_mm3_ += removed;
  time_s_ += cp.dwell_s;
  index_.Refresh(state_);
  if (options.trace) {
    trace_.penetration_mm.resize(cells);
    for (size_t c = 0; c < cells; ++c) {
      const int ix = static_cast<int>(c % nx), iy = static_cast<int>(c / nx);
      const double gap = WheelGap(wheel_, grid_.x0_mm + (ix + 0.5) * grid_.dx_mm,
                                  grid_.y0_mm + (iy + 0.5) * grid_.dy_mm);
      trace_.penetration_mm[c] =
          mask_[c] ? static_cast<float>(height_[c] + cr.approach_mm - gap) : NAN;
    }
    trace_.pressure_mpa = pressure_;
    trace_.removal_mm = removal_;
    trace_.mask = mask_;
  }
  return out;
}

void ProcessSimulation::CheckWheelBody(const Eigen::Matrix3f& R_CW, const Eigen::Vector3f& p_WC,
                                       const SearchBox& box, double approach_mm,
                                       ContactPointResult& out) const {
  if (!std::isfinite(approach_mm)) return;
  // The undeformed wheel at this approach: the cylinder about the axis (0, y, R - approach),
  // radius R, |y| <= W / 2 (see WheelBodyNodeMask).
  WheelBodyNodeTest node_test;
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) node_test.r[3 * i + j] = R_CW(i, j);
    node_test.p[i] = p_WC[i];
  }
  node_test.half_w = static_cast<float>(0.5 * wheel_.width_mm);
  node_test.axis_z = static_cast<float>(wheel_.radius_mm - approach_mm);
  node_test.r2 = static_cast<float>(wheel_.radius_mm * wheel_.radius_mm);
  node_test.hx = box.hx;
  node_test.hz = box.hz;
  node_test.hz_up = box.hz_up;
  const bool lanes = VectorIsaInUse() != VectorIsa::kBaseline;
  auto may_hold = [&](const SurfelIndex::LaneBoxes& b, const SurfelIndex::LaneBounds& pb,
                      float moved) {
    return lanes ? WheelBodyNodeMaskAvx2(b, pb, moved, node_test)
                 : WheelBodyNodeMaskBaseline(b, pb, moved, node_test);
  };
  const SurfelIndex::CellOrder c = index_.cell_order();
  // Only material deeper in the cylinder than the counts' least depth matters; the cylinder's
  // gap is at least x^2 / 2R (and the edge's adds to it), so the preselection's parabola keeps
  // every such surfel (a smaller coefficient and a lower floor than exact: float rounding).
  WheelBodyParams w;
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) w.box.r_CW[3 * i + j] = R_CW(i, j);
    w.box.p_WC[i] = p_WC[i];
    w.box.z_C[i] = 0;  // unused
  }
  w.box.hx = box.hx;
  w.box.hy = box.hy;
  w.box.hz = box.hz;
  w.box.hz_up = box.hz_up;
  w.approach = static_cast<float>(approach_mm);
  w.c2 = static_cast<float>(0.998 / (2 * wheel_.radius_mm));
  const double least_depth = std::min(1e-3, wheel_.rubber_thickness_mm);
  w.floor = static_cast<float>(0.9 * least_depth - 1e-4);
  const bool avx512 = VectorIsaInUse() == VectorIsa::kAvx512;
  uint32_t picked[64];
  // The node test cuts each child's box by its plane bound (for a leaf, its cell's), so a leaf
  // that passes has passed both.
  index_.ForEachCellWhereInLanes(may_hold, [&](size_t begin, size_t end) {
    for (size_t at = begin; at < end; at += 48) {
      const size_t stop = std::min(end, at + 48);  // 48 + 16 lanes of overhang fit `picked`
      const size_t m = avx512 ? WheelBodyAvx512(c, at, stop, w, picked, 0)
                              : WheelBodyScalar(c, at, stop, w, picked, 0);
      for (size_t j = 0; j < m; ++j) {
        float qx, qy, qz;
        if (!WheelBodyKeepScalar(c, picked[j], w, qx, qy, qz)) continue;  // (the same bits)
        const double x = qx;
        const double depth = qz + approach_mm - WheelGap(wheel_, x, qy);  // -inf outside
        if (depth > wheel_.rubber_thickness_mm || (depth > 1e-3 && std::abs(x) <= -grid_.x0_mm)) {
          ++out.collision_surfels;  // the hub, or on the grid's length yet out of reach
        } else if (depth > 1e-3) {
          ++out.off_grid_surfels;
          out.off_grid_reach_mm = std::max(out.off_grid_reach_mm, std::abs(x));
        }
      }
    }
  });
}

std::vector<ContactPointResult> RunProgram(ProcessSimulation& simulation,
                                           std::span<const ContactPoint> points,
                                           const RunOptions& options) {
  std::vector<ContactPointResult> results;
  results.reserve(points.size());
  const size_t every = std::max<size_t>(1, options.progress_every);
  for (size_t k = 0; k < points.size(); ++k) {
    StepOptions step;
    step.trace = k < options.trace.size() && options.trace[k] != 0;
    results.push_back(simulation.Step(points[k], static_cast<int>(k), step));
    if (options.on_point) options.on_point(k, results.back());
    if (options.on_progress && ((k + 1) % every == 0 || k + 1 == points.size())) {
      ProgramProgress progress;
      progress.done = k + 1;
      progress.total = points.size();
      progress.removed_volume_mm3 = simulation.removed_volume_mm3();
      progress.assessment =
          Assess(simulation.state().d_mm, simulation.model().area_mm2, options.band);
      if (!options.on_progress(progress)) break;
    }
  }
  simulation.FlushNormals();
  return results;
}

std::vector<ProblemRegion> FindProblemRegions(const WorkpieceModel& model, const SurfelState& state,
                                              const ToleranceBand& band,
                                              const std::vector<uint8_t>& patch_toleranced,
                                              const std::vector<int32_t>& first_touch,
                                              const std::vector<int32_t>& last_touch) {
  const size_t n = model.size();
  std::vector<uint8_t> seen(n, 0);
  std::vector<ProblemRegion> regions;
  std::vector<uint32_t> queue;
  auto cls = [&](size_t i) {
    if (!patch_toleranced.empty() && !patch_toleranced[model.patch_id[i]]) {
      return ErrorClass::kOk;
    }
    return Classify(state.d_mm[i], band);
  };
  // Patches meet at shared edges, where each has boundary surfels along the same curve but no
  // neighbour lists cross: problem boundary surfels of any patches within 0.75 of the grid
  // spacing of each other are linked, so a region runs on across the seam. A sorted hash of
  // their cells (of the link length) finds them.
  const double link_mm = 0.75 * TypicalSpacingMm(model);
  NearPoints seam(link_mm);  // the problem boundary surfels, by id
  if (link_mm > 0 && model.patches.size() > 1) {
    for (size_t i = model.grid_surfel_count; i < n; ++i) {
      const ErrorClass c = cls(i);
      if (c == ErrorClass::kUndercut || c == ErrorClass::kGouge) {
        seam.Add(model.p_WB[i], static_cast<uint32_t>(i));
      }
    }
    seam.Sort();
  }
  for (size_t s = 0; s < n; ++s) {
    const ErrorClass c = cls(s);
    if (seen[s] || (c != ErrorClass::kUndercut && c != ErrorClass::kGouge)) continue;
    ProblemRegion r;
    r.kind = c;
    queue.assign(1, static_cast<uint32_t>(s));
    seen[s] = 1;
    double weight = 0;
    Eigen::Vector3d sum = Eigen::Vector3d::Zero(), plain = Eigen::Vector3d::Zero();
    for (size_t head = 0; head < queue.size(); ++head) {
      const uint32_t i = queue[head];
      const double excess = c == ErrorClass::kUndercut ? state.d_mm[i] - band.upper_mm
                                                       : band.lower_mm - state.d_mm[i];
      r.worst_mm = std::max(r.worst_mm, excess);
      r.area_mm2 += model.area_mm2[i];
      const Eigen::Vector3d p = state.DisplacedPoint(model, i).cast<double>();
      sum += model.area_mm2[i] * p;
      plain += p;
      weight += model.area_mm2[i];
      ++r.surfels;
      if (first_touch[i] >= 0) {
        r.first_contact =
            r.first_contact < 0 ? first_touch[i] : std::min(r.first_contact, first_touch[i]);
        r.last_contact = std::max(r.last_contact, last_touch[i]);
      }
      auto visit = [&](int32_t j) {
        if (j < 0 || seen[j] || cls(j) != c) return;
        seen[j] = 1;
        queue.push_back(static_cast<uint32_t>(j));
      };
      for (int32_t j : model.neighbours[i]) visit(j);
      for (uint32_t k = model.extra_dependents_offset[i]; k < model.extra_dependents_offset[i + 1];
           ++k) {
        visit(static_cast<int32_t>(model.extra_dependents[k]));
      }
      if (i >= model.grid_surfel_count && !seam.empty()) {
        seam.ForEachWithin(model.p_WB[i], [&](uint32_t j) { visit(static_cast<int32_t>(j)); });
      }
    }
    r.centroid_mm = weight > 0 ? Eigen::Vector3d(sum / weight) : Eigen::Vector3d(plain / r.surfels);
    regions.push_back(r);
  }
  std::sort(regions.begin(), regions.end(),
            [](const ProblemRegion& a, const ProblemRegion& b) { return a.area_mm2 > b.area_mm2; });
  return regions;
}

}  // namespace surfgrind::sim
