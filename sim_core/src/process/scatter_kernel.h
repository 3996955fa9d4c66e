// The contact step's Shepard scatter for stencils of at most four columns, written once for
// eight or sixteen vector lanes and compiled once per instruction set: in simulation.cc for the
// build's baseline (SSE2), in scatter_avx2.cc and scatter_avx512.cc with those instruction sets
// for the whole file (docs/PERFORMANCE.md). The simulation picks one at run time.
//
// Internal to sim_core. Everything with code is in an unnamed namespace, so each of those files
// has its own copy compiled for its own instructions: an inline function shared between them
// could be linked from the AVX-512 file into a baseline caller. For the same reason this header
// includes nothing that instantiates library templates.
#pragma once

#include <cstddef>
#include <cstdint>
#include <cstring>

namespace surfgrind::sim::internal {

// The Shepard scatter's accumulators: rows of `stride` >= nx + 3 floats (the vector overhang
// past the last column lands in the row's pad), ny + 1 rows (the second row of a pair may be the
// pad row below the grid). Cell centres cx[i] (i < stride) and cy[j] (j <= ny).
struct ScatterLayout {
  int nx = 0, ny = 0;
  size_t stride = 0;
  float r2 = 0, r = 0, inv_dx = 0, inv_dy = 0, x0 = 0, y0 = 0, dx = 0, dy = 0;
  const float* cx = nullptr;
  const float* cy = nullptr;
};

// The narrow scatter's staging slots: each point has four slots of kSlot floats (its weights of
// stencil row 0, of row 1, then its weighted heights of row 0 and of row 1), each twelve zeros
// and then the four values of columns is .. is + 3. An unaligned eight-lane load at slot + 12 - s
// (s = is mod 8) puts the four values in window lanes s .. s + 3 and zeros in the others, and
// one at slot + 20 - s the lanes past eight in the next eight lanes (a sixteen-lane load at
// slot + 12 - s does both); the loads reach at most twelve floats into the next slot, whose first
// twelve are zeros (the last point has a pad slot).
constexpr int kSlot = 16, kSlotsPerPoint = 4;
constexpr size_t kScatterBlock = 64;  // points per block
constexpr size_t kScatterSlots = (kScatterBlock + 1) * kSlotsPerPoint * kSlot;

// Shepard, power 2; the floor (1e-6 mm)^2 makes a point on a centre dominate it.
constexpr float kShepardFloorMm2 = 1e-12f;

// The narrow scatter (2 r < 4 dx) with eight lanes and AVX2, and with sixteen and AVX-512: the
// same bits as the baseline. `slots`: kScatterSlots floats, zero where no value is written.
void ScatterNarrowAvx2(const float* xs, const float* ys, const float* zs, size_t stride, size_t n,
                       const ScatterLayout& g, float* wsum, float* zsum, float* slots);
void ScatterNarrowAvx512(const float* xs, const float* ys, const float* zs, size_t stride, size_t n,
                         const ScatterLayout& g, float* wsum, float* zsum, float* slots);

namespace {

// Vector lanes in GCC's vector types, compiled to the file's instructions (GCC left the plain
// loops scalar).
using V4f = float __attribute__((vector_size(16)));
using V4i = int32_t __attribute__((vector_size(16)));
using V8f = float __attribute__((vector_size(32)));
using V8i = int32_t __attribute__((vector_size(32)));
using V16f = float __attribute__((vector_size(64)));
using V16i = int32_t __attribute__((vector_size(64)));

template <int L>
struct Lanes;
template <>
struct Lanes<8> {
  using F = V8f;
  using I = V8i;
};

inline V4f Load4(const float* p) {
  V4f v;
  std::memcpy(&v, p, sizeof v);
  return v;
}
inline void Store4(float* p, V4f v) { std::memcpy(p, &v, sizeof v); }
inline void Load8(const float* p, V8f& v) { std::memcpy(&v, p, sizeof v); }
inline void Store8(float* p, const V8f& v) { std::memcpy(p, &v, sizeof v); }

// floor and ceil for L lanes, clamped to +-4e6 (exact there; NaN -> -4e6): SSE2 has no rounding
// instruction, and the libm calls cost more than the rest of a point's stencil setup.
// (By reference: a wider vector by value would have a different ABI in the baseline file.)
template <class V, class VI>
inline void FloorClampedN(const V& v, VI& out) {
  V x = v > -4e6f ? v : -4e6f;
  x = x < 4e6f ? x : 4e6f;
  const VI t = __builtin_convertvector(x, VI);
  out = t + (x < __builtin_convertvector(t, V));  // a true comparison is -1
}
template <class V, class VI>
inline void CeilClampedN(const V& v, VI& out) {
  V x = v > -4e6f ? v : -4e6f;
  x = x < 4e6f ? x : 4e6f;
  const VI t = __builtin_convertvector(x, VI);
  out = t - (x > __builtin_convertvector(t, V));
}

// For eight points: v[c + 4 r] holds stencil place (c, r) (column is + c of row j0 + r) of the
// eight points (lane q = point q); writes each point's row r values (four columns) to its slot
// `first + r` (slots at `slots`, kSlotsPerPoint * kSlot floats per point), at offset 12.
inline void TransposeToSlots(const V8f* v, float* slots, int first) {
  for (int r = 0; r < 2; ++r) {
    const V8f* p = v + 4 * r;
    const V8f t0 = __builtin_shufflevector(p[0], p[1], 0, 8, 1, 9, 4, 12, 5, 13);
    const V8f t1 = __builtin_shufflevector(p[0], p[1], 2, 10, 3, 11, 6, 14, 7, 15);
    const V8f t2 = __builtin_shufflevector(p[2], p[3], 0, 8, 1, 9, 4, 12, 5, 13);
    const V8f t3 = __builtin_shufflevector(p[2], p[3], 2, 10, 3, 11, 6, 14, 7, 15);
    // s_k: row r's four places of point k (low half) and of point k + 4 (high half).
    const V8f s[4] = {__builtin_shufflevector(t0, t2, 0, 1, 8, 9, 4, 5, 12, 13),
                      __builtin_shufflevector(t0, t2, 2, 3, 10, 11, 6, 7, 14, 15),
                      __builtin_shufflevector(t1, t3, 0, 1, 8, 9, 4, 5, 12, 13),
                      __builtin_shufflevector(t1, t3, 2, 3, 10, 11, 6, 7, 14, 15)};
    for (int k = 0; k < 4; ++k) {
      float* lo = slots + (kSlotsPerPoint * k + first + r) * kSlot + 12;
      float* hi = slots + (kSlotsPerPoint * (k + 4) + first + r) * kSlot + 12;
      Store4(lo, __builtin_shufflevector(s[k], s[k], 0, 1, 2, 3));
      Store4(hi, __builtin_shufflevector(s[k], s[k], 4, 5, 6, 7));
    }
  }
}

// The same for sixteen points, both eight-point transposes at once (one per 256-bit half).
inline void TransposeToSlots16(const V16f* v, float* slots, int first) {
  for (int r = 0; r < 2; ++r) {
    const V16f* p = v + 4 * r;
    const V16f t0 = __builtin_shufflevector(p[0], p[1], 0, 16, 1, 17, 4, 20, 5, 21, 8, 24, 9, 25,
                                            12, 28, 13, 29);
    const V16f t1 = __builtin_shufflevector(p[0], p[1], 2, 18, 3, 19, 6, 22, 7, 23, 10, 26, 11, 27,
                                            14, 30, 15, 31);
    const V16f t2 = __builtin_shufflevector(p[2], p[3], 0, 16, 1, 17, 4, 20, 5, 21, 8, 24, 9, 25,
                                            12, 28, 13, 29);
    const V16f t3 = __builtin_shufflevector(p[2], p[3], 2, 18, 3, 19, 6, 22, 7, 23, 10, 26, 11, 27,
                                            14, 30, 15, 31);
    // s_k: row r's four places of points k, k + 4, k + 8 and k + 12.
    const V16f s[4] = {
        __builtin_shufflevector(t0, t2, 0, 1, 16, 17, 4, 5, 20, 21, 8, 9, 24, 25, 12, 13, 28, 29),
        __builtin_shufflevector(t0, t2, 2, 3, 18, 19, 6, 7, 22, 23, 10, 11, 26, 27, 14, 15, 30, 31),
        __builtin_shufflevector(t1, t3, 0, 1, 16, 17, 4, 5, 20, 21, 8, 9, 24, 25, 12, 13, 28, 29),
        __builtin_shufflevector(t1, t3, 2, 3, 18, 19, 6, 7, 22, 23, 10, 11, 26, 27, 14, 15, 30,
                                31)};
    for (int k = 0; k < 4; ++k) {
      float* at = slots + (kSlotsPerPoint * k + first + r) * kSlot + 12;
      constexpr int kNext = 4 * kSlotsPerPoint * kSlot;  // point k + 4
      Store4(at, __builtin_shufflevector(s[k], s[k], 0, 1, 2, 3));
      Store4(at + kNext, __builtin_shufflevector(s[k], s[k], 4, 5, 6, 7));
      Store4(at + 2 * kNext, __builtin_shufflevector(s[k], s[k], 8, 9, 10, 11));
      Store4(at + 3 * kNext, __builtin_shufflevector(s[k], s[k], 12, 13, 14, 15));
    }
  }
}

// Adds a point's staged values (p = its first slot + 12 - s) to the sixteen-lane windows of
// its two rows: weights of row 0 (low, high eight lanes), of row 1, then the weighted heights.
inline void AddSlots(const float* p, V8f* acc) {
  for (int q = 0; q < 8; ++q) {
    V8f v;
    Load8(p + (q / 2) * kSlot + (q % 2) * 8, v);
    acc[q] += v;
  }
}

// One block of points: their coordinates (the caller's arrays for a whole block of contiguous
// points, else copied, so that the last lanes of a partial block are zeros) and, per point, its
// first column, its rows, its window's first accumulator (row j0, the multiple of eight below
// its first column; -1: the stencil misses the grid) and the first column's place in it.
struct ScatterBlock {
  const float *x = nullptr, *y = nullptr, *z = nullptr;
  alignas(64) float x_copy[kScatterBlock], y_copy[kScatterBlock], z_copy[kScatterBlock];
  alignas(64) int32_t first_col[kScatterBlock], row0[kScatterBlock], row1[kScatterBlock];
  alignas(64) int32_t window[kScatterBlock], shift[kScatterBlock];
  // The point's offsets from the centre of its stencil's first column and first row.
  alignas(64) float ex[kScatterBlock], ey[kScatterBlock];

  // Points [k0, k0 + m) of (xs, ys, zs) with stride `stride`; lanes < L past m read zeros.
  template <int L>
  void Points(const float* xs, const float* ys, const float* zs, size_t stride, size_t k0,
              size_t m) {
    if (stride == 1 && m == kScatterBlock) {
      x = xs + k0;
      y = ys + k0;
      z = zs + k0;
      return;
    }
    for (size_t l = 0; l < m; ++l) {
      x_copy[l] = xs[(k0 + l) * stride];
      y_copy[l] = ys[(k0 + l) * stride];
      z_copy[l] = zs[(k0 + l) * stride];
    }
    for (size_t l = m; l < (m + L - 1) / L * L; ++l) x_copy[l] = y_copy[l] = z_copy[l] = 0;
    x = x_copy;
    y = y_copy;
    z = z_copy;
  }
};

// The stencil setup of points [l, l + L) of a block: each point's first column and rows, its
// window and the first column's place in it, and its offsets (ex, ey) from the centre of its
// stencil's first cell (the centres as the table has them, x0 + (i + 0.5) dx). Marks in `tall`
// the lanes whose stencil has more than two rows.
template <class V, class VI>
inline void StencilSetup(ScatterBlock& b, size_t l, const ScatterLayout& g, V& ex, V& ey, V& qz,
                         VI& tall) {
  V qx, qy;
  std::memcpy(&qx, b.x + l, sizeof qx);
  std::memcpy(&qy, b.y + l, sizeof qy);
  std::memcpy(&qz, b.z + l, sizeof qz);
  // The first column within the radius, and the rows within it.
  VI is, j0, j1;
  CeilClampedN<V, VI>((qx - g.r - g.x0) * g.inv_dx - 0.5f, is);
  CeilClampedN<V, VI>((qy - g.r - g.y0) * g.inv_dy - 0.5f, j0);
  FloorClampedN<V, VI>((qy + g.r - g.y0) * g.inv_dy - 0.5f, j1);
  const VI zero = VI{}, last_row = VI{} + (g.ny - 1);
  const VI js = j0 > zero ? j0 : zero;
  const VI is0 = is > zero ? is : zero;
  const VI je = j1 < last_row ? j1 : last_row;
  std::memcpy(b.first_col + l, &is0, sizeof is0);
  std::memcpy(b.row0 + l, &js, sizeof js);
  std::memcpy(b.row1 + l, &je, sizeof je);
  const VI hits = (is < g.nx) & (js <= je);
  const VI s = is0 & 7;
  const VI window = hits ? js * static_cast<int32_t>(g.stride) + (is0 - s) : VI{} - 1;
  std::memcpy(b.window + l, &window, sizeof window);
  std::memcpy(b.shift + l, &s, sizeof s);
  ex = qx - (g.x0 + (__builtin_convertvector(is0, V) + 0.5f) * g.dx);
  ey = qy - (g.y0 + (__builtin_convertvector(js, V) + 0.5f) * g.dy);
  std::memcpy(b.ex + l, &ex, sizeof ex);
  std::memcpy(b.ey + l, &ey, sizeof ey);
  tall |= hits & (je > js + 1);
}

// The stencil setup and the weights of points [l, l + L) of a block (V, VI: L float and int
// lanes), the same operations in the same order for either width: each point's first column
// and rows (StencilSetup), then for each of the eight stencil places (column c, row r) its
// squared distance from the offsets, (ex - c dx)^2 + (ey - r dy)^2, and its weight. A transpose
// writes each point's values to its staging slots. Marks in `tall` the lanes whose stencil has
// more than two rows.
template <class V, class VI>
inline void StencilWeights(ScatterBlock& b, size_t l, const ScatterLayout& g, float* slots,
                           VI& tall) {
  constexpr int L = sizeof(V) / sizeof(float);
  V ex, ey, qz;
  StencilSetup<V, VI>(b, l, g, ex, ey, qz, tall);
  const V dyb = ey - g.dy;
  const V dya2 = ey * ey, dyb2 = dyb * dyb;
  V w[8], wz[8];  // place c + 4 r: column is + c of row j0 + r
  for (int c = 0; c < 4; ++c) {
    const V ddx = ex - static_cast<float>(c) * g.dx;
    const V ddx2 = ddx * ddx;
    for (int r = 0; r < 2; ++r) {
      const V d2 = ddx2 + (r == 0 ? dya2 : dyb2);
      const VI in = d2 <= g.r2;
      w[c + 4 * r] = reinterpret_cast<V>(reinterpret_cast<VI>(1.0f / (d2 + kShepardFloorMm2)) & in);
      // Masked too, so that a non-finite z leaves the cells outside its stencil alone.
      wz[c + 4 * r] = reinterpret_cast<V>(reinterpret_cast<VI>(w[c + 4 * r] * qz) & in);
    }
  }
  // Eight points at a time to their slots.
  if constexpr (L == 8) {
    TransposeToSlots(w, slots + l * kSlotsPerPoint * kSlot, 0);
    TransposeToSlots(wz, slots + l * kSlotsPerPoint * kSlot, 2);
  } else {
    TransposeToSlots16(w, slots + l * kSlotsPerPoint * kSlot, 0);
    TransposeToSlots16(wz, slots + l * kSlotsPerPoint * kSlot, 2);
  }
}

// A block with a stencil of three rows or more (the radius reaches past two row pitches): point
// after point straight to memory, the rows past the second one pair at a time.
inline void ScatterTallBlock(const ScatterBlock& b, size_t m, const float* slots,
                             const ScatterLayout& g, float* wsum, float* zsum) {
  const size_t row = g.stride;
  for (size_t l = 0; l < m; ++l) {
    const int32_t wl = b.window[l];
    if (wl < 0) continue;
    float* const at[8] = {wsum + wl, wsum + wl + 8, wsum + wl + row, wsum + wl + row + 8,
                          zsum + wl, zsum + wl + 8, zsum + wl + row, zsum + wl + row + 8};
    V8f acc[8];
    for (int q = 0; q < 8; ++q) Load8(at[q], acc[q]);
    AddSlots(slots + l * kSlotsPerPoint * kSlot + 12 - b.shift[l], acc);
    for (int q = 0; q < 8; ++q) Store8(at[q], acc[q]);
    const int is = b.first_col[l], j0 = b.row0[l], j1 = b.row1[l];
    const float qx = b.x[l], qy = b.y[l], qz = b.z[l];
    const V4f ddx = qx - Load4(g.cx + is);
    const V4f ddx2 = ddx * ddx;
    for (int j = j0 + 2; j <= j1; j += 2) {
      const float da = qy - g.cy[j], db = qy - g.cy[j + 1];
      const float a2 = da * da, b2 = db * db;
      const V8f d2 = __builtin_shufflevector(ddx2 + a2, ddx2 + b2, 0, 1, 2, 3, 4, 5, 6, 7);
      const V8i in = d2 <= g.r2;
      const V8f wj =
          reinterpret_cast<V8f>(reinterpret_cast<V8i>(1.0f / (d2 + kShepardFloorMm2)) & in);
      const V8f wzj = reinterpret_cast<V8f>(reinterpret_cast<V8i>(wj * qz) & in);
      float* wsj = wsum + row * j + is;
      float* zsj = zsum + row * j + is;
      Store4(wsj, Load4(wsj) + __builtin_shufflevector(wj, wj, 0, 1, 2, 3));
      Store4(wsj + row, Load4(wsj + row) + __builtin_shufflevector(wj, wj, 4, 5, 6, 7));
      Store4(zsj, Load4(zsj) + __builtin_shufflevector(wzj, wzj, 0, 1, 2, 3));
      Store4(zsj + row, Load4(zsj + row) + __builtin_shufflevector(wzj, wzj, 4, 5, 6, 7));
    }
  }
}

// Stencils of at most four columns (2 r < 4 dx; the default 64 x 64 grid has 2 r = 3.5 dx): a
// point's stencil lies in a window of sixteen columns at the multiple of eight below its first
// column, in two rows. Points go in blocks; the weights are computed L points at a time with a
// point per lane (StencilWeights). The adds then go point after point into accumulators held in
// registers (two rows, weights and weighted heights, each row's window two vectors of eight)
// while consecutive points share a window, which they mostly do (the surfels come in the index's
// cell order); a change of window stores them and loads the next, as eight-lane halves, so the
// loads are forwarded from the stores (consecutive windows overlap by eight columns, and a
// sixteen-lane load across half of a sixteen-lane store would not be). Lanes outside the radius
// add exactly nothing, so each cell sums the same terms in the same order as a scalar loop would.
// The baseline and AVX2 versions run this with eight lanes; the AVX-512 one (scatter_avx512.cc)
// keeps its window as two column groups of both rows, at the same addresses and in the same
// order.
// A window's accumulators in registers (named: an array would live on the stack): the
// weights of rows j0 and j0 + 1, then the weighted heights, each row as two vectors.
template <int L>
struct WindowAcc;
template <>
struct WindowAcc<8> {
  V8f wa0{}, wa1{}, wb0{}, wb1{}, za0{}, za1{}, zb0{}, zb1{};
  void Load(const float* w, const float* z, size_t row) {
    Load8(w, wa0);
    Load8(w + 8, wa1);
    Load8(w + row, wb0);
    Load8(w + row + 8, wb1);
    Load8(z, za0);
    Load8(z + 8, za1);
    Load8(z + row, zb0);
    Load8(z + row + 8, zb1);
  }
  void Store(float* w, float* z, size_t row) const {
    Store8(w, wa0);
    Store8(w + 8, wa1);
    Store8(w + row, wb0);
    Store8(w + row + 8, wb1);
    Store8(z, za0);
    Store8(z + 8, za1);
    Store8(z + row, zb0);
    Store8(z + row + 8, zb1);
  }
  void Add(const float* p) {
    V8f v;
    Load8(p, v);
    wa0 += v;
    Load8(p + 8, v);
    wa1 += v;
    Load8(p + kSlot, v);
    wb0 += v;
    Load8(p + kSlot + 8, v);
    wb1 += v;
    Load8(p + 2 * kSlot, v);
    za0 += v;
    Load8(p + 2 * kSlot + 8, v);
    za1 += v;
    Load8(p + 3 * kSlot, v);
    zb0 += v;
    Load8(p + 3 * kSlot + 8, v);
    zb1 += v;
  }
};
// Where the window in the registers sits: its first accumulator (-1: none yet), row and column.
struct WindowAt {
  int32_t at = -1, row = -1, col = 0;
};
// Stores the window, if any, and leaves none in the registers. (Acc: a window's accumulators in
// some layout, with Load and Store as WindowAcc has them.)
template <class Acc>
inline void StoreWindow(Acc& acc, WindowAt& w, float* wsum, float* zsum, size_t row) {
  if (w.at >= 0) acc.Store(wsum + w.at, zsum + w.at, row);
  w = WindowAt{};
}

// Moves the window, if it must, to serve a point of rows js, js + 1 and first column is0: it
// serves while the point's rows are its rows and its four columns fall in its sixteen. A move
// stores the window and loads the next.
template <class Acc>
inline void ServePoint(Acc& acc, WindowAt& w, int32_t js, int32_t is0, float* wsum, float* zsum,
                       size_t row) {
  if (js == w.row && is0 >= w.col && is0 <= w.col + 12) return;
  StoreWindow(acc, w, wsum, zsum, row);
  w.row = js;
  w.col = is0 & ~7;
  w.at = js * static_cast<int32_t>(row) + w.col;
  acc.Load(wsum + w.at, zsum + w.at, row);
}

template <int L>
inline void ScatterNarrowT(const float* xs, const float* ys, const float* zs, size_t stride,
                           size_t n, const ScatterLayout& g, float* wsum, float* zsum,
                           float* slots) {
  using V = typename Lanes<L>::F;
  using VI = typename Lanes<L>::I;
  ScatterBlock b;
  const size_t row = g.stride;
  WindowAt w;
  WindowAcc<L> acc;
  for (size_t k0 = 0; k0 < n; k0 += kScatterBlock) {
    const size_t m = n - k0 < kScatterBlock ? n - k0 : kScatterBlock;
    b.Points<L>(xs, ys, zs, stride, k0, m);
    VI tall{};  // any stencil of more than two rows in the block
    for (size_t l = 0; l < m; l += L) StencilWeights<V, VI>(b, l, g, slots, tall);
    bool any_tall = false;
    for (int q = 0; q < L; ++q) any_tall |= tall[q] != 0;
    if (any_tall) {
      StoreWindow(acc, w, wsum, zsum, row);
      ScatterTallBlock(b, m, slots, g, wsum, zsum);
      continue;
    }
    for (size_t l = 0; l < m; ++l) {
      if (b.window[l] < 0) continue;
      const int32_t is0 = b.first_col[l];
      ServePoint(acc, w, b.row0[l], is0, wsum, zsum, row);
      // The slots hold up to twelve zeros before the values.
      acc.Add(slots + l * kSlotsPerPoint * kSlot + 12 - (is0 - w.col));
    }
  }
  StoreWindow(acc, w, wsum, zsum, row);
}

}  // namespace
}  // namespace surfgrind::sim::internal
