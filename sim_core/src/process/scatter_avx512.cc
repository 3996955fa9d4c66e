// The narrow Shepard scatter with sixteen lanes, compiled for AVX-512 F, DQ and VL (this file's
// flags, sim_core/CMakeLists.txt); called only where the CPU has them.
//
// It computes the weights of two points per vector and moves each point's values into the
// window's lanes with a permute, in registers: no staging slots to store and load again
// (docs/PERFORMANCE.md, "seventh round"). The window's sixteen columns of two rows are held as
// two column groups of eight, each a vector of both rows (GroupAcc), so that one permute puts a
// point's eight values (four columns of two rows) in place for both groups and two masked adds
// take them: two permutes a point, not four ("tenth round"). The operations on each weight and
// each cell's sum are those of ScatterNarrowT, in the same order (a lane outside a point's
// stencil is left alone, where the baseline adds zero to it), so the bits are the baseline's.
#include <immintrin.h>

#include "process/scatter_kernel.h"

namespace surfgrind::sim::internal {
namespace {

// Two consecutive floats at p in every pair of lanes (p, p + 1, p, p + 1, ...).
inline __m512 BroadcastPair(const float* p) {
  double pair;
  std::memcpy(&pair, p, sizeof pair);
  return _mm512_castpd_ps(_mm512_set1_pd(pair));
}

// The window as two column groups: x holds columns col .. col + 7, y columns col + 8 .. col + 15,
// each with row j0 in lanes 0-7 and row j0 + 1 in lanes 8-15; weights (w) and weighted heights
// (z). Loaded and stored as the eight-lane halves WindowAcc uses, at the same addresses, so that
// a load is forwarded from the stores of the window before.
struct GroupAcc {
  __m512 xw = _mm512_setzero_ps(), yw = _mm512_setzero_ps();
  __m512 xz = _mm512_setzero_ps(), yz = _mm512_setzero_ps();
  static __m512 Load2(const float* a, const float* b) {
    V8f lo, hi;
    Load8(a, lo);
    Load8(b, hi);
    return __m512(
        __builtin_shufflevector(lo, hi, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15));
  }
  static void Store2(float* a, float* b, __m512 v) {
    const V16f u = v;
    Store8(a, __builtin_shufflevector(u, u, 0, 1, 2, 3, 4, 5, 6, 7));
    Store8(b, __builtin_shufflevector(u, u, 8, 9, 10, 11, 12, 13, 14, 15));
  }
  void Load(const float* w, const float* z, size_t row) {
    xw = Load2(w, w + row);
    yw = Load2(w + 8, w + row + 8);
    xz = Load2(z, z + row);
    yz = Load2(z + 8, z + row + 8);
  }
  void Store(float* w, float* z, size_t row) const {
    Store2(w, w + row, xw);
    Store2(w + 8, w + row + 8, yw);
    Store2(z, z + row, xz);
    Store2(z + 8, z + row + 8, yz);
  }
};

// For a point p (0, 1) of a pair whose first column is s columns past the window's (s mod 8 =
// m): the permute that puts the value of its place (c, r) (pair lane 8 r + 2 c + p) in group
// lane 8 r + (m + c) mod 8, the column's place in either group; and, per s, the lanes of each
// group that its four columns fall in (both rows).
struct GroupTables {
  alignas(64) int32_t index[16][16];  // [2 m + p]
  uint16_t x_lanes[13], y_lanes[13];  // [s]
};
constexpr GroupTables MakeGroupTables() {
  GroupTables t{};
  for (int m = 0; m < 8; ++m) {
    for (int p = 0; p < 2; ++p) {
      for (int lane = 0; lane < 16; ++lane) {
        const int r = lane / 8, c = (lane % 8 - m + 8) % 8;  // c > 3: not the point's, masked
        t.index[2 * m + p][lane] = 8 * r + 2 * c + p;
      }
    }
  }
  for (int s = 0; s <= 12; ++s) {
    const unsigned columns = 0xFu << s;  // bit i: window column i
    const unsigned x = columns & 0xFF, y = (columns >> 8) & 0xFF;
    t.x_lanes[s] = static_cast<uint16_t>(x | x << 8);
    t.y_lanes[s] = static_cast<uint16_t>(y | y << 8);
  }
  return t;
}
constexpr GroupTables kGroupTables = MakeGroupTables();

void ScatterNarrowPairs(const float* xs, const float* ys, const float* zs, size_t stride, size_t n,
                        const ScatterLayout& g, float* wsum, float* zsum, float* slots) {
  ScatterBlock b;
  const size_t row = g.stride;
  // Lane 8 r + 2 c + p: stencil place (column c, row r) of the pair's point p, c dx and r dy as
  // StencilWeights computes them.
  alignas(64) float column_dx[16], row_dy[16];
  for (int lane = 0; lane < 16; ++lane) {
    column_dx[lane] = static_cast<float>((lane >> 1) & 3) * g.dx;
    row_dy[lane] = lane >> 3 ? g.dy : 0.0f;
  }
  const __m512 col_dx = _mm512_load_ps(column_dx), row_dy_v = _mm512_load_ps(row_dy);
  const __m512 r2 = _mm512_set1_ps(g.r2);
  const __m512 floor = _mm512_set1_ps(kShepardFloorMm2), one = _mm512_set1_ps(1.0f);
  WindowAt window;
  GroupAcc acc;  // the window in the registers
  for (size_t k0 = 0; k0 < n; k0 += kScatterBlock) {
    const size_t m = n - k0 < kScatterBlock ? n - k0 : kScatterBlock;
    b.Points<16>(xs, ys, zs, stride, k0, m);
    V16i tall{};
    for (size_t l = 0; l < m; l += 16) {
      V16f ex, ey, qz;
      StencilSetup<V16f, V16i>(b, l, g, ex, ey, qz, tall);
    }
    bool any_tall = false;
    for (int q = 0; q < 16; ++q) any_tall |= tall[q] != 0;
    if (any_tall) {
      StoreWindow(acc, window, wsum, zsum, row);
      V16i unused{};
      for (size_t l = 0; l < m; l += 16) StencilWeights<V16f, V16i>(b, l, g, slots, unused);
      ScatterTallBlock(b, m, slots, g, wsum, zsum);
      continue;
    }
    for (size_t l = 0; l < m; l += 2) {
      // The weights of points l and l + 1, as StencilWeights computes them.
      const __m512 ex = BroadcastPair(b.ex + l), ey = BroadcastPair(b.ey + l);
      const __m512 qz = BroadcastPair(b.z + l);
      const __m512 ddx = _mm512_sub_ps(ex, col_dx), ddy = _mm512_sub_ps(ey, row_dy_v);
      const __m512 d2 = _mm512_add_ps(_mm512_mul_ps(ddx, ddx), _mm512_mul_ps(ddy, ddy));
      const __mmask16 in = _mm512_cmp_ps_mask(d2, r2, _CMP_LE_OQ);
      const __m512 w = _mm512_maskz_div_ps(in, one, _mm512_add_ps(d2, floor));
      const __m512 wz = _mm512_maskz_mul_ps(in, w, qz);
      for (size_t p = 0; p < 2 && l + p < m; ++p) {
        if (b.window[l + p] < 0) continue;
        const int32_t js = b.row0[l + p], is0 = b.first_col[l + p];
        ServePoint(acc, window, js, is0, wsum, zsum, row);
        const int s = is0 - window.col;  // 0 .. 12
        const __m512i index = _mm512_load_si512(kGroupTables.index[2 * (s & 7) + p]);
        const __mmask16 x_lanes = kGroupTables.x_lanes[s], y_lanes = kGroupTables.y_lanes[s];
        // (maskz with every lane: GCC 12 warns of the plain form's undefined source.)
        const __m512 pw = _mm512_maskz_permutexvar_ps(0xFFFF, index, w);
        const __m512 pz = _mm512_maskz_permutexvar_ps(0xFFFF, index, wz);
        acc.xw = _mm512_mask_add_ps(acc.xw, x_lanes, acc.xw, pw);
        acc.yw = _mm512_mask_add_ps(acc.yw, y_lanes, acc.yw, pw);
        acc.xz = _mm512_mask_add_ps(acc.xz, x_lanes, acc.xz, pz);
        acc.yz = _mm512_mask_add_ps(acc.yz, y_lanes, acc.yz, pz);
      }
    }
  }
  StoreWindow(acc, window, wsum, zsum, row);
}

}  // namespace

void ScatterNarrowAvx512(const float* xs, const float* ys, const float* zs, size_t stride, size_t n,
                         const ScatterLayout& g, float* wsum, float* zsum, float* slots) {
  ScatterNarrowPairs(xs, ys, zs, stride, n, g, wsum, zsum, slots);
}

}  // namespace surfgrind::sim::internal
