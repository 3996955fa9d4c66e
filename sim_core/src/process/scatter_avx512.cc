// The narrow Shepard scatter with sixteen lanes, compiled for AVX-512 F, DQ and VL (this file's
// flags, sim_core/CMakeLists.txt); called only where the CPU has them.
//
// It computes the weights of two points per vector and moves each point's values into the
// window's lanes with a permute, in registers: no staging slots to store and load again
// (docs/PERFORMANCE.md, "seventh round"). The operations on each weight and each cell's sum are
// those of ScatterNarrowT, in the same order, so the bits are the same as the baseline's.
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

void ScatterNarrowPairs(const float* xs, const float* ys, const float* zs, size_t stride, size_t n,
                        const ScatterLayout& g, float* wsum, float* zsum, float* slots) {
  ScatterBlock b;
  const size_t row = g.stride;
  // Lane 2 q + p: stencil place q (column c = q mod 4 of row r = q / 4) of the pair's point p,
  // c dx and r dy as StencilWeights computes them.
  alignas(64) float column_dx[16], row_dy[16];
  alignas(64) int32_t twice_lane[16];
  for (int lane = 0; lane < 16; ++lane) {
    column_dx[lane] = static_cast<float>((lane >> 1) & 3) * g.dx;
    row_dy[lane] = lane >> 3 ? g.dy : 0.0f;
    twice_lane[lane] = 2 * lane;
  }
  const __m512 col_dx = _mm512_load_ps(column_dx), row_dy_v = _mm512_load_ps(row_dy);
  const __m512i twice = _mm512_load_si512(twice_lane);
  const __m512 r2 = _mm512_set1_ps(g.r2);
  const __m512 floor = _mm512_set1_ps(kShepardFloorMm2), one = _mm512_set1_ps(1.0f);
  const __m512i eight = _mm512_set1_epi32(8);
  WindowAt window;
  WindowAcc<16> acc;  // the window in the registers, as ScatterNarrowT keeps it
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
        // Window lane s + c takes place c (row 0) and 4 + c (row 1) of point p.
        const int s = is0 - window.col;
        const __mmask16 lanes = static_cast<__mmask16>(0xFu << s);
        const __m512i idx0 =
            _mm512_sub_epi32(twice, _mm512_set1_epi32(2 * s - static_cast<int>(p)));
        const __m512i idx1 = _mm512_add_epi32(idx0, eight);
        acc.wa += _mm512_maskz_permutexvar_ps(lanes, idx0, w);
        acc.wb += _mm512_maskz_permutexvar_ps(lanes, idx1, w);
        acc.za += _mm512_maskz_permutexvar_ps(lanes, idx0, wz);
        acc.zb += _mm512_maskz_permutexvar_ps(lanes, idx1, wz);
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
