// The elastic contact-wheel solver: Polonsky-Keer constrained conjugate gradients (position
// control) on a DC-FFT (zero-padded, non-periodic) convolution, with a bracketed root find on the
// approach for force control. See contact_solver.h for the contract.
//
// Kernels (u = K * p, the wheel surface's deflection toward the wheel centre):
//  * kHalfSpace: Love's (1929) influence coefficients of a uniformly loaded dx * dy cell on an
//    elastic half-space, E* = E / (1 - nu^2) (the workpiece is rigid).
//  * kElasticLayer: a layer of thickness t bonded to a rigid hub. Its surface compliance in
//    Fourier space is the half-space compliance 2 / (E* k) divided by the correction factor
//      corr(Q) = ((3-4nu) cosh 2Q + 2Q^2 + 5 + 4nu(2nu-3)) / ((3-4nu) sinh 2Q - 2Q),  Q = k t
//    (ContactMechanics FFTElasticHalfSpace; limits corr -> 1 for Q -> inf and stiffness
//    E* k corr / 2 -> E(1-nu)/((1+nu)(1-2nu)t), the oedometric modulus over t, for Q -> 0).
//    We do NOT sample this compliance on the FFT lattice (that periodises the kernel and makes the
//    q = 0 term ambiguous: the half-space part diverges there). Instead we write
//      K_layer = K_love - D,   D(k) = (2 / (E* k)) (1 - 1/corr(k t)),
//    and evaluate the real-space correction by an exact axisymmetric Hankel transform:
//      d(r) = 1/(pi E* t) * int_0^inf f(Q) J0(Q r / t) dQ,   f = 1 - 1/corr.
//    f(0) = 1, so d's far field is exactly the half-space tail 1/(pi E* r), which cancels Love's
//    tail: the layer kernel decays exponentially (its compliance is analytic in k^2; the q = 0
//    term is the finite Winkler compliance t (1+nu)(1-2nu)/(E(1-nu)), reproduced exactly because no
//    lattice sampling is involved). f decays like Q^2 exp(-2Q), so d is smooth (no singularity at
//    r = 0): Love keeps the cell-integrated near-field singularity exact and the smooth correction
//    is integrated over the source cell with 4 x 4 Gauss points from a finely tabulated d(r)
//    (cubic interpolation). Beyond r = 30 t the layer kernel is set to 0 (it is below 1e-12 of
//    its peak there). The kernel is then zero-padded exactly like the half-space one.
//  * kWinkler: p = k max(I, 0) per cell with the oedometric layer stiffness
//    k = E (1 - nu) / ((1 + nu)(1 - 2 nu) t), the q -> 0 limit of the layer. No solve.
#include "surfgrind/sim/contact/contact_solver.h"

#include "surfgrind/sim/vector_isa.h"

#include <fftw3.h>
#include <immintrin.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#include <mutex>
#include <numbers>
#include <stdexcept>
#include <vector>

namespace surfgrind::sim {
namespace {

constexpr double kInf = std::numeric_limits<double>::infinity();
constexpr double kPi = std::numbers::pi;

// FFTW's planner (plan creation and destruction) is not thread-safe; fftw_execute is. Solvers are
// used one per thread, so their constructors and destructors may run concurrently: serialise.
std::mutex& FftwPlannerMutex() {
  static std::mutex mutex;
  return mutex;
}

// Bessel J0 (rational / asymptotic approximations of Hart, as in Numerical Recipes; |error| about
// 1e-8), several times faster than std::cyl_bessel_j.
double BesselJ0(double x) {
  const double ax = std::fabs(x);
  if (ax < 8.0) {
    const double y = x * x;
    const double a1 =
        57568490574.0 +
        y * (-13362590354.0 +
             y * (651619640.7 + y * (-11214424.18 + y * (77392.33017 + y * (-184.9052456)))));
    const double a2 =
        57568490411.0 +
        y * (1029532985.0 + y * (9494680.718 + y * (59272.64853 + y * (267.8532712 + y))));
    return a1 / a2;
  }
  const double z = 8.0 / ax;
  const double y = z * z;
  const double xx = ax - 0.785398164;
  const double a1 =
      1.0 +
      y * (-0.1098628627e-2 + y * (0.2734510407e-4 + y * (-0.2073370639e-5 + y * 0.2093887211e-6)));
  const double a2 =
      -0.1562499995e-1 +
      y * (0.1430488765e-3 + y * (-0.6911147651e-5 + y * (0.7621095161e-6 - y * 0.934935152e-7)));
  return std::sqrt(0.636619772 / ax) * (std::cos(xx) * a1 - z * std::sin(xx) * a2);
}

// Love's displacement at (x, y) from unit pressure on the cell [-a, a] x [-b, b], times pi E*.
double LoveTimesPiEstar(double x, double y, double a, double b) {
  x = std::fabs(x);
  y = std::fabs(y);
  const double xp = x + a, xm = x - a, yp = y + b, ym = y - b;
  const double rpp = std::hypot(xp, yp), rpm = std::hypot(xp, ym);
  const double rmp = std::hypot(xm, yp), rmm = std::hypot(xm, ym);
  return xp * std::log((yp + rpp) / (ym + rpm)) + yp * std::log((xp + rpp) / (xm + rmp)) +
         xm * std::log((ym + rmm) / (yp + rmp)) + ym * std::log((xm + rmm) / (xp + rpm));
}

// 1 - 1/corr(Q), written without cancellation (num - den computed analytically).
double LayerF(double q, double nu) {
  if (q > 300) return 0;
  const double c = 3 - 4 * nu;
  const double num = c * std::cosh(2 * q) + 2 * q * q + 5 + 4 * nu * (2 * nu - 3);
  const double diff = c * std::exp(-2 * q) + 2 * q * q + 2 * q + 5 + 8 * nu * nu - 12 * nu;
  return diff / num;
}

// The Winkler model's passes over the grid. The cells are independent springs, so each pass is a
// plain reduction over the cells, in GCC's vector types (GCC 12 leaves the max reductions scalar
// even under `omp simd`). Masked cells carry base = -inf, which no finite approach makes
// positive. Sums change only by rounding with the lane order.
using V4d = double __attribute__((vector_size(32)));
using V4l = int64_t __attribute__((vector_size(32)));
using V4f = float __attribute__((vector_size(16)));
using V4u8 = uint8_t __attribute__((vector_size(4)));

// By reference: a 32-byte vector by value would have a different ABI in the AVX2 clone.
inline void Load4(const double* p, V4d& v) { std::memcpy(&v, p, sizeof v); }
inline double HorizontalMax(const V4d& v) {
  return std::max(std::max(v[0], v[1]), std::max(v[2], v[3]));
}

// Eight doubles in one vector, for the AVX-512 versions of the sum and the pressures below.
using V8d = double __attribute__((vector_size(64)));
using V8f = float __attribute__((vector_size(32)));
inline void Load8(const double* p, V8d& v) { std::memcpy(&v, p, sizeof v); }
inline double HorizontalMax8(const V8d& v) {
  double m = v[0];
  for (int q = 1; q < 8; ++q) m = std::max(m, v[q]);  // any order: the same largest
  return m;
}
inline double HorizontalSum8(const V8d& v) {
  return ((v[0] + v[4]) + (v[1] + v[5])) + ((v[2] + v[6]) + (v[3] + v[7]));
}

// The cells past the last whole group of lanes, one at a time, for every version of the passes.
inline void WinklerBaseTail(const float* h, const uint8_t* mask, const double* gap, int c, int n,
                            double* base, double& best, int& count) {
  for (; c < n; ++c) {
    const double b = static_cast<double>(h[c]) - gap[c];
    const bool good = mask[c] != 0 && std::fabs(b) < kInf;
    base[c] = good ? b : -kInf;
    best = std::max(best, base[c]);
    count += good;
  }
}
inline void WinklerSumTail(const double* base, int c, int n, double delta, double& s, int& m) {
  for (; c < n; ++c) {
    const double ic = base[c] + delta;
    if (ic > 0) {
      s += ic;
      ++m;
    }
  }
}
inline void WinklerPressuresTail(const double* base, int c, int n, double delta, double k,
                                 float* out, double& s, double& pmax, int& m) {
  for (; c < n; ++c) {
    const double ic = base[c] + delta;
    const double pc = ic > 0 ? k * ic : 0.0;
    out[c] = static_cast<float>(pc);
    s += pc;
    pmax = std::max(pmax, pc);
    m += pc > 0;
  }
}

// base[c] = h[c] - gap[c] where the cell may carry pressure (mask set, height and gap finite: then
// and only then is the difference finite), else -inf. Returns the number of such cells and their
// largest base in *max_base (-inf if none).
__attribute__((target_clones("avx2", "default"))) int WinklerBaseLanes(
    const float* h, const uint8_t* mask, const double* gap, int n, double* base, double* max_base) {
  const V4d neg_inf = V4d{} - kInf;
  V4d best = neg_inf;
  V4l count = V4l{};
  int c = 0;
  for (; c + 4 <= n; c += 4) {
    V4f hf;
    V4u8 m8;
    V4d g;
    std::memcpy(&hf, h + c, sizeof hf);
    std::memcpy(&m8, mask + c, sizeof m8);
    Load4(gap + c, g);
    const V4d b = __builtin_convertvector(hf, V4d) - g;
    const V4d abs_b = reinterpret_cast<V4d>(reinterpret_cast<V4l>(b) & INT64_MAX);
    const V4l good = (__builtin_convertvector(m8, V4l) != 0) & (abs_b < kInf);
    const V4d bc = good ? b : neg_inf;
    std::memcpy(base + c, &bc, sizeof bc);
    best = bc > best ? bc : best;
    count -= good;  // a true comparison is -1
  }
  double best_s = HorizontalMax(best);
  int count_s = static_cast<int>(count[0] + count[1] + count[2] + count[3]);
  WinklerBaseTail(h, mask, gap, c, n, base, best_s, count_s);
  *max_base = best_s;
  return count_s;
}

// The same eight cells at a time with AVX-512 (the max and the count do not depend on the order).
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"  // GCC bug 105593: its own placeholders
__attribute__((target("avx512f,avx512dq,avx512vl,avx512bw"))) int WinklerBase8(
    const float* h, const uint8_t* mask, const double* gap, int n, double* base, double* max_base) {
  const __m512d neg_inf = _mm512_set1_pd(-kInf), inf = _mm512_set1_pd(kInf);
  __m512d best = neg_inf;
  int count = 0;
  int c = 0;
  for (; c + 8 <= n; c += 8) {
    const __m512d b =
        _mm512_sub_pd(_mm512_cvtps_pd(_mm256_loadu_ps(h + c)), _mm512_loadu_pd(gap + c));
    uint64_t m64;
    std::memcpy(&m64, mask + c, sizeof m64);
    const __mmask8 set =
        _mm_test_epi8_mask(_mm_cvtsi64_si128(static_cast<int64_t>(m64)), _mm_set1_epi8(-1));
    const __mmask8 good = set & _mm512_cmp_pd_mask(_mm512_abs_pd(b), inf, _CMP_LT_OQ);
    const __m512d bc = _mm512_mask_blend_pd(good, neg_inf, b);
    _mm512_storeu_pd(base + c, bc);
    best = _mm512_max_pd(bc, best);
    count += __builtin_popcount(good);
  }
  alignas(64) double lanes[8];
  _mm512_store_pd(lanes, best);
  double best_s = -kInf;
  for (double v : lanes) best_s = std::max(best_s, v);
  WinklerBaseTail(h, mask, gap, c, n, base, best_s, count);
  *max_base = best_s;
  return count;
}
#pragma GCC diagnostic pop

// The sum of the positive interferences base + delta, and how many cells have one; the
// pressures k max(base + delta, 0) into out, with their sum, maximum (0 if none) and count.
// Eight lanes: one AVX-512 register, or the two four-lane halves (lanes q and q + 4) elsewhere
// (GCC 12 lowers a 64-byte vector to AVX2 with stack spills), the same sums in each: lane q
// adds cells c = q mod 8, and the lanes are added in the order of HorizontalSum8.
constexpr V8d kOne = {1, 1, 1, 1, 1, 1, 1, 1};
constexpr V4d kOne4 = {1, 1, 1, 1};
inline int HorizontalTotal8(const V8d& v) {
  double c = 0;  // the counts in doubles: exact, and GCC selects them well
  for (int q = 0; q < 8; ++q) c += v[q];
  return static_cast<int>(c);
}
#define SURFGRIND_V4 __attribute__((target("avx512f,avx512dq,avx512vl,avx512bw")))
SURFGRIND_V4 double WinklerSum8(const double* base, int n, double delta, int* active) {
  V8d sum = V8d{}, count = V8d{};
  int c = 0;
  for (; c + 8 <= n; c += 8) {
    V8d b;
    Load8(base + c, b);
    const V8d ic = b + delta;
    sum += ic > 0 ? ic : V8d{};
    count += ic > 0 ? kOne : V8d{};
  }
  double s = HorizontalSum8(sum);
  int m = HorizontalTotal8(count);
  WinklerSumTail(base, c, n, delta, s, m);
  *active = m;
  return s;
}
__attribute__((target_clones("avx2", "default"))) double WinklerSumHalves(const double* base, int n,
                                                                          double delta,
                                                                          int* active) {
  V4d sum_a = V4d{}, sum_b = V4d{}, count_a = V4d{}, count_b = V4d{};
  int c = 0;
  for (; c + 8 <= n; c += 8) {
    V4d a, b;
    Load4(base + c, a);
    Load4(base + c + 4, b);
    const V4d ia = a + delta, ib = b + delta;
    sum_a += ia > 0 ? ia : V4d{};
    sum_b += ib > 0 ? ib : V4d{};
    count_a += ia > 0 ? kOne4 : V4d{};
    count_b += ib > 0 ? kOne4 : V4d{};
  }
  const V4d t = sum_a + sum_b, k = count_a + count_b;
  double s = (t[0] + t[1]) + (t[2] + t[3]);
  int m = static_cast<int>((k[0] + k[1]) + (k[2] + k[3]));
  WinklerSumTail(base, c, n, delta, s, m);
  *active = m;
  return s;
}
SURFGRIND_V4 void WinklerPressures8(const double* base, int n, double delta, double k, float* out,
                                    double* sum, double* max, int* cells) {
  V8d s8 = V8d{}, pmax8 = V8d{}, count = V8d{};
  int c = 0;
  for (; c + 8 <= n; c += 8) {
    V8d b;
    Load8(base + c, b);
    const V8d ic = b + delta;
    const V8d pc = ic > 0 ? k * ic : V8d{};
    const V8f pf = __builtin_convertvector(pc, V8f);
    std::memcpy(out + c, &pf, sizeof pf);
    s8 += pc;
    pmax8 = pc > pmax8 ? pc : pmax8;
    count += pc > 0 ? kOne : V8d{};
  }
  double s = HorizontalSum8(s8);
  double pmax = HorizontalMax8(pmax8);
  int m = HorizontalTotal8(count);
  WinklerPressuresTail(base, c, n, delta, k, out, s, pmax, m);
  *sum = s;
  *max = pmax;
  *cells = m;
}
__attribute__((target_clones("avx2", "default"))) void WinklerPressuresHalves(
    const double* base, int n, double delta, double k, float* out, double* sum, double* max,
    int* cells) {
  V4d s_a = V4d{}, s_b = V4d{}, max_a = V4d{}, max_b = V4d{}, count_a = V4d{}, count_b = V4d{};
  int c = 0;
  for (; c + 8 <= n; c += 8) {
    V4d a, b;
    Load4(base + c, a);
    Load4(base + c + 4, b);
    const V4d ia = a + delta, ib = b + delta;
    const V4d pa = ia > 0 ? k * ia : V4d{}, pb = ib > 0 ? k * ib : V4d{};
    const V4f fa = __builtin_convertvector(pa, V4f), fb = __builtin_convertvector(pb, V4f);
    std::memcpy(out + c, &fa, sizeof fa);
    std::memcpy(out + c + 4, &fb, sizeof fb);
    s_a += pa;
    s_b += pb;
    max_a = pa > max_a ? pa : max_a;
    max_b = pb > max_b ? pb : max_b;
    count_a += pa > 0 ? kOne4 : V4d{};
    count_b += pb > 0 ? kOne4 : V4d{};
  }
  const V4d t = s_a + s_b, kc = count_a + count_b;
  double s = (t[0] + t[1]) + (t[2] + t[3]);
  double pmax = std::max(HorizontalMax(max_a), HorizontalMax(max_b));
  int m = static_cast<int>((kc[0] + kc[1]) + (kc[2] + kc[3]));
  WinklerPressuresTail(base, c, n, delta, k, out, s, pmax, m);
  *sum = s;
  *max = pmax;
  *cells = m;
}
// The AVX-512 versions also want BW (x86-64-v4): every AVX-512 CPU with DQ and VL has it.
bool HaveV4() {
  static const bool have = __builtin_cpu_supports("avx512bw");
  return have && VectorIsaInUse() == VectorIsa::kAvx512;
}
int WinklerBase(const float* h, const uint8_t* mask, const double* gap, int n, double* base,
                double* max_base) {
  return HaveV4() ? WinklerBase8(h, mask, gap, n, base, max_base)
                  : WinklerBaseLanes(h, mask, gap, n, base, max_base);
}
double WinklerSum(const double* base, int n, double delta, int* active) {
  return HaveV4() ? WinklerSum8(base, n, delta, active) : WinklerSumHalves(base, n, delta, active);
}
void WinklerPressures(const double* base, int n, double delta, double k, float* out, double* sum,
                      double* max, int* cells) {
  if (HaveV4()) {
    WinklerPressures8(base, n, delta, k, out, sum, max, cells);
  } else {
    WinklerPressuresHalves(base, n, delta, k, out, sum, max, cells);
  }
}

// --- The load-controlled CG's passes over the cells, four doubles at a time ---------------------
// Each is a pass of SolveCgLoad; "the contact set" is the cells with p > 0. n is a multiple of
// four: the solver's arrays are padded to it with cells that can carry nothing (p, u, r, t 0, base
// -inf, ok 0), which every pass leaves so. The default clone computes the same bits as the AVX2
// one (the same four-lane operations, in the same order).

inline void Store4(double* p, const V4d& v) { std::memcpy(p, &v, sizeof v); }
inline double HorizontalSum(const V4d& v) { return (v[0] + v[1]) + (v[2] + v[3]); }
inline int HorizontalCount(const V4l& v) { return static_cast<int>(-(v[0] + v[1] + v[2] + v[3])); }

// g = u - base everywhere; the sum of g over the contact set and the set's size.
__attribute__((target_clones("avx2", "default"))) double PkGap(const double* u, const double* base,
                                                               const double* p, int n, double* g,
                                                               int* count) {
  V4d s = V4d{};
  V4l m = V4l{};
  for (int c = 0; c < n; c += 4) {
    V4d uv, bv, pv;
    Load4(u + c, uv);
    Load4(base + c, bv);
    Load4(p + c, pv);
    const V4d gv = uv - bv;
    Store4(g + c, gv);
    const V4l in = pv > 0;
    s += in ? gv : V4d{};
    m += in;
  }
  *count = HorizontalCount(m);
  return HorizontalSum(s);
}

// The sum of (g - gbar)^2 over the contact set.
__attribute__((target_clones("avx2", "default"))) double PkNorm(const double* g, const double* p,
                                                                int n, double gbar) {
  V4d s = V4d{};
  for (int c = 0; c < n; c += 4) {
    V4d gv, pv;
    Load4(g + c, gv);
    Load4(p + c, pv);
    const V4d d = gv - gbar;
    s += pv > 0 ? d * d : V4d{};
  }
  return HorizontalSum(s);
}

// g -= gbar everywhere; the direction t = g + beta t on the contact set (0 off it); returns the
// sum of g t over the set.
__attribute__((target_clones("avx2", "default"))) double PkDirection(double* g, double* t,
                                                                     const double* p, int n,
                                                                     double gbar, double beta) {
  V4d s = V4d{};
  for (int c = 0; c < n; c += 4) {
    V4d gv, tv, pv;
    Load4(g + c, gv);
    Load4(t + c, tv);
    Load4(p + c, pv);
    gv -= gbar;
    const V4l in = pv > 0;
    tv = in ? gv + beta * tv : V4d{};
    Store4(g + c, gv);
    Store4(t + c, tv);
    s += in ? gv * tv : V4d{};
  }
  return HorizontalSum(s);
}

// The sum of r over the contact set.
__attribute__((target_clones("avx2", "default"))) double PkSetSum(const double* r, const double* p,
                                                                  int n) {
  V4d s = V4d{};
  for (int c = 0; c < n; c += 4) {
    V4d rv, pv;
    Load4(r + c, rv);
    Load4(p + c, pv);
    s += pv > 0 ? rv : V4d{};
  }
  return HorizontalSum(s);
}

// The sum of (r - rbar) t over the contact set.
__attribute__((target_clones("avx2", "default"))) double PkCurvature(const double* r,
                                                                     const double* t,
                                                                     const double* p, int n,
                                                                     double rbar) {
  V4d s = V4d{};
  for (int c = 0; c < n; c += 4) {
    V4d rv, tv, pv;
    Load4(r + c, rv);
    Load4(t + c, tv);
    Load4(p + c, pv);
    s += pv > 0 ? (rv - rbar) * tv : V4d{};
  }
  return HorizontalSum(s);
}

// The step p - tau t on the contact set, clipped at 0, and -tau g on the cells that may carry
// pressure, have none and penetrate (g < 0: added to the set); the old p into pold. Cells set
// off the linear step (clipped or added) are listed in cell / amount (what they differ from
// p - tau t by) while there are at most max_cells, and counted in *off; *added says whether
// any was added. Returns the sum of the new p.
__attribute__((target_clones("avx2", "default"))) double PkStep(
    double* p, double* pold, const double* t, const double* g, const uint8_t* ok, int n, double tau,
    int max_cells, int* cell, double* amount, int* off, bool* added) {
  V4d s = V4d{};
  int noff = 0;
  bool any_added = false;
  auto note = [&](int c, double a) {
    if (noff < max_cells) {
      cell[noff] = c;
      amount[noff] = a;
    }
    ++noff;
  };
  for (int c = 0; c < n; c += 4) {
    V4d pv, tv, gv;
    V4u8 ok8;
    Load4(p + c, pv);
    Load4(t + c, tv);
    Load4(g + c, gv);
    std::memcpy(&ok8, ok + c, sizeof ok8);
    Store4(pold + c, pv);
    const V4d lin = pv - tau * tv;
    const V4l in = pv > 0;
    const V4l clip = in & (lin < 0);
    const V4l add = ~in & (__builtin_convertvector(ok8, V4l) != 0) & (gv < 0);
    const V4d addv = -tau * gv;
    V4d pc = in ? lin : pv;
    pc = clip ? V4d{} : pc;
    pc = add ? addv : pc;
    Store4(p + c, pc);
    s += pc;
    const V4l odd = clip | add;
    if (odd[0] | odd[1] | odd[2] | odd[3]) {
      for (int k = 0; k < 4; ++k) {
        if (clip[k]) note(c + k, -lin[k]);
        if (add[k]) {
          note(c + k, addv[k]);
          any_added = true;
        }
      }
    }
  }
  *off = noff;
  *added = any_added;
  return HorizontalSum(s);
}

// p *= scale; returns the sum of |p - pold|.
__attribute__((target_clones("avx2", "default"))) double PkScale(double* p, const double* pold,
                                                                 int n, double scale) {
  V4d s = V4d{};
  for (int c = 0; c < n; c += 4) {
    V4d pv, ov;
    Load4(p + c, pv);
    Load4(pold + c, ov);
    pv *= scale;
    Store4(p + c, pv);
    const V4d d = pv - ov;
    s += d < 0 ? -d : d;
  }
  return HorizontalSum(s);
}

// u = scale (u - tau r).
__attribute__((target_clones("avx2", "default"))) void PkDisplacement(double* u, const double* r,
                                                                      int n, double tau,
                                                                      double scale) {
  for (int c = 0; c < n; c += 4) {
    V4d uv, rv;
    Load4(u + c, uv);
    Load4(r + c, rv);
    Store4(u + c, scale * (uv - tau * rv));
  }
}

}  // namespace

double WheelGap(const WheelSpec& wheel, double x_mm, double y_mm) {
  const double r = wheel.radius_mm;
  const double half_w = 0.5 * wheel.width_mm;
  const double ay = std::fabs(y_mm);
  const double ax = std::fabs(x_mm);
  if (!(ax < r) || !(ay < half_w)) return kInf;  // also NaN -> +inf
  double gap = r - std::sqrt(r * r - x_mm * x_mm);
  const double re = std::clamp(wheel.edge_radius_mm, 0.0, half_w);
  const double y_flat = half_w - re;
  if (re > 0 && ay > y_flat) {
    const double s = ay - y_flat;  // < re
    gap += re - std::sqrt(re * re - s * s);
  }
  return gap;
}

struct ContactSolver::Impl {
  WheelSpec wheel;
  ContactGrid grid;
  ContactSolverOptions opt;
  int nx = 0, ny = 0, n = 0;    // grid
  int nv = 0;                   // n padded to a multiple of four (the arrays' size)
  int px = 0, py = 0, ncx = 0;  // padded grid, complex row length px / 2 + 1
  double area = 0;
  double estar = 0;
  double k_winkler = 0;
  bool warm = false;
  bool have_prev = false;
  double prev_excess = 0;  // delta - delta_touch of the previous force-control solve

  std::vector<double> gap;   // WheelGap at the cell centres
  std::vector<double> base;  // height - gap (interference = base + delta)
  std::vector<uint8_t> ok;   // cell may carry pressure
  std::vector<double> p, u, g, t, r, pold, prev_p, prev_u;
  // u == K p (Convolve(p)) holds: kept through the CG's own updates and across solves (with
  // prev_u), so a solve that starts from the last pressure needs no convolution to begin.
  bool u_of_p = false;
  bool prev_u_of_p = false;
  std::vector<double> kspec;  // real kernel spectrum, scaled by 1 / (px py)
  // The real-space kernel unwrapped: K(di, dj) at kreal[(di + nx - 1) + (2 nx - 1)(dj + ny - 1)]
  // for |di| < nx, |dj| < ny (what Convolve applies, up to rounding).
  std::vector<double> kreal;
  // The cells whose pressure an iteration set off the CG's linear update (clipped to 0, or
  // added to the contact set), with the amount; up to kSparseCells, else a full convolution.
  static constexpr int kSparseCells = 24;
  int sparse_cell[kSparseCells];
  double sparse_amount[kSparseCells];
  // The convolution's transforms, pruned to the zero padding: the input has ny nonzero rows of
  // nx values (rows of px), and only ny rows of the output are read. So the forward transform
  // is ny real row transforms into spec (whose rows ny..py-1 stay zero) and ncx column
  // transforms into spec2; the inverse is ncx column transforms in spec2 and ny row
  // transforms. That skips py - ny = ny of the py row transforms each way.
  double* pad_in = nullptr;
  double* pad_out = nullptr;
  fftw_complex* spec = nullptr;
  fftw_complex* spec2 = nullptr;
  fftw_plan fwd_rows = nullptr, fwd_cols = nullptr, inv_cols = nullptr, inv_rows = nullptr;
  int ok_count = 0;
  double max_base = -kInf;  // Winkler: the largest base of a cell that may carry pressure

  Impl(const WheelSpec& w, const ContactGrid& gr, const ContactSolverOptions& o);
  ~Impl();
  void BuildKernel();
  void Convolve(const double* in, double* out);
  // out += amount K(. - cell): one cell's influence from the real-space kernel (n multiply-adds,
  // against two 4 n-point FFTs for a convolution).
  void AddInfluence(int cell, double amount, double* out) const;
  // After a CG update p' = scale (p - tau t + the off-update amounts of `off` cells), brings
  // u = K p up to date: r = K t is known, so u' = scale (u - tau r + the cells' influences);
  // a full convolution when more cells than kSparseCells changed.
  void UpdateU(double tau, int off, double scale);
  int Prepare(std::span<const float> h, std::span<const uint8_t> mask);
  double TouchApproach() const;
  double Force() const;
  // PK-CG at approach delta starting from p; returns converged, adds iterations.
  bool SolveCg(double delta, int* iterations);
  // Polonsky-Keer load-controlled CG (mean-gap Lagrange subtraction, load rescaling): the
  // first guess of force control. Starts from p; returns the approach (the mean gap).
  double SolveCgLoad(double force, double delta_guess, int* iterations);
  // Winkler: base (-inf where no pressure can act) and max_base, no ok[]; returns ok_count.
  int PrepareWinkler(std::span<const float> h, std::span<const uint8_t> mask);
  double WinklerForce(double delta, int* active) const;
  // Winkler: the pressures at delta straight into out (p, prev_p unused: no elastic warm start).
  ContactResult FinishWinkler(double delta, bool converged, std::span<float> out);
  ContactResult SolveForceWinkler(std::span<const float> h, std::span<const uint8_t> mask,
                                  double force_n, std::span<float> out);
  ContactResult Finish(double delta, bool converged, int iterations, std::span<float> out);
  // p (and u with it) from the previous solve when warm-starting, else 0.
  void StartFromPrevious();
};

void ContactSolver::Impl::StartFromPrevious() {
  if (warm && have_prev) {
    std::copy(prev_p.begin(), prev_p.end(), p.begin());
    if (prev_u_of_p) std::copy(prev_u.begin(), prev_u.end(), u.begin());
    u_of_p = prev_u_of_p;
  } else {
    std::fill(p.begin(), p.end(), 0.0);
    u_of_p = false;
  }
}

ContactSolver::Impl::Impl(const WheelSpec& w, const ContactGrid& gr, const ContactSolverOptions& o)
    : wheel(w), grid(gr), opt(o) {
  if (grid.nx <= 0 || grid.ny <= 0 || !(grid.dx_mm > 0) || !(grid.dy_mm > 0))
    throw std::invalid_argument("ContactSolver: bad grid");
  if (!(wheel.youngs_modulus_mpa > 0) || !(wheel.poisson_ratio >= 0) ||
      !(wheel.poisson_ratio < 0.5))
    throw std::invalid_argument("ContactSolver: bad elastic constants");
  if (wheel.model != ContactModel::kHalfSpace && !(wheel.rubber_thickness_mm > 0))
    throw std::invalid_argument("ContactSolver: rubber thickness must be > 0");
  nx = grid.nx;
  ny = grid.ny;
  n = nx * ny;
  area = grid.cell_area_mm2();
  const double nu = wheel.poisson_ratio;
  estar = wheel.youngs_modulus_mpa / (1 - nu * nu);
  if (wheel.model != ContactModel::kHalfSpace)
    k_winkler =
        wheel.youngs_modulus_mpa * (1 - nu) / ((1 + nu) * (1 - 2 * nu) * wheel.rubber_thickness_mm);
  // Padded to a multiple of four with cells that carry nothing (the load-controlled CG's passes).
  nv = (n + 3) / 4 * 4;
  gap.resize(n);
  base.assign(nv, -kInf);
  ok.assign(nv, 0);
  p.assign(nv, 0.0);
  prev_p.assign(nv, 0.0);
  for (int j = 0; j < ny; ++j)
    for (int i = 0; i < nx; ++i)
      gap[i + nx * j] =
          WheelGap(wheel, grid.x0_mm + (i + 0.5) * grid.dx_mm, grid.y0_mm + (j + 0.5) * grid.dy_mm);
  if (wheel.model == ContactModel::kWinkler) return;
  u.assign(nv, 0.0);
  g.assign(nv, 0.0);
  t.assign(nv, 0.0);
  r.assign(nv, 0.0);
  pold.assign(nv, 0.0);
  prev_u.assign(nv, 0.0);
  px = 2 * nx;
  py = 2 * ny;
  ncx = px / 2 + 1;
  pad_in = fftw_alloc_real(static_cast<size_t>(px) * py);
  pad_out = fftw_alloc_real(static_cast<size_t>(px) * py);
  spec = fftw_alloc_complex(static_cast<size_t>(ncx) * py);
  spec2 = fftw_alloc_complex(static_cast<size_t>(ncx) * py);
  if (!pad_in || !pad_out || !spec || !spec2)
    throw std::runtime_error("ContactSolver: FFTW buffers could not be allocated");
  // FFTW_MEASURE, measured on this 2-core machine (padded 64^2 / 128^2 / 256^2 grids, as whole
  // 2-D plans): planning 0.4 / 0.8 / 1.3 s the first time in a process (FFTW keeps the wisdom,
  // so later solvers of the same size plan in about 1 ms), runs 1.1-2.4x faster than
  // FFTW_ESTIMATE plans. Plans are made once per solver and run tens of thousands of times.
  {
    std::lock_guard<std::mutex> lock(FftwPlannerMutex());
    const int len_x = px, len_y = py;
    fwd_rows = fftw_plan_many_dft_r2c(1, &len_x, ny, pad_in, nullptr, 1, px, spec, nullptr, 1, ncx,
                                      FFTW_MEASURE);
    fwd_cols = fftw_plan_many_dft(1, &len_y, ncx, spec, nullptr, ncx, 1, spec2, nullptr, ncx, 1,
                                  FFTW_FORWARD, FFTW_MEASURE);
    inv_cols = fftw_plan_many_dft(1, &len_y, ncx, spec2, nullptr, ncx, 1, spec2, nullptr, ncx, 1,
                                  FFTW_BACKWARD, FFTW_MEASURE);
    inv_rows = fftw_plan_many_dft_c2r(1, &len_x, ny, spec2, nullptr, 1, ncx, pad_out, nullptr, 1,
                                      px, FFTW_MEASURE);
  }
  if (!fwd_rows || !fwd_cols || !inv_cols || !inv_rows)
    throw std::runtime_error("ContactSolver: FFTW planning failed");
  kspec.assign(static_cast<size_t>(ncx) * py, 0.0);
  BuildKernel();
  // Planning wrote into the buffers: the padding of pad_in and rows ny.. of spec must be zero.
  std::fill(pad_in, pad_in + static_cast<size_t>(px) * py, 0.0);
  std::fill(&spec[0][0], &spec[0][0] + 2 * static_cast<size_t>(ncx) * py, 0.0);
}

ContactSolver::Impl::~Impl() {
  {
    std::lock_guard<std::mutex> lock(FftwPlannerMutex());
    for (fftw_plan plan : {fwd_rows, fwd_cols, inv_cols, inv_rows})
      if (plan) fftw_destroy_plan(plan);
  }
  fftw_free(pad_in);
  fftw_free(pad_out);
  fftw_free(spec);
  fftw_free(spec2);
}

void ContactSolver::Impl::BuildKernel() {
  const double dx = grid.dx_mm, dy = grid.dy_mm;
  const double inv_pi_estar = 1.0 / (kPi * estar);
  // Real-space kernel on the padded grid, offsets -nx..nx-1 wrapped (offset nx is never used by
  // the linear convolution; it gets the symmetric value so the spectrum stays real).
  std::vector<double> kr(static_cast<size_t>(px) * py);
  auto offset = [](int idx, int np) { return idx <= np / 2 ? idx : idx - np; };
  for (int j = 0; j < py; ++j)
    for (int i = 0; i < px; ++i)
      kr[i + static_cast<size_t>(px) * j] =
          inv_pi_estar *
          LoveTimesPiEstar(offset(i, px) * dx, offset(j, py) * dy, 0.5 * dx, 0.5 * dy);

  if (wheel.model == ContactModel::kElasticLayer) {
    const double th = wheel.rubber_thickness_mm;
    const double nu = wheel.poisson_ratio;
    const double r_dom = std::hypot((nx + 1) * dx, (ny + 1) * dy);
    const double r_cut = 30 * th;
    const double r_tab = std::min(r_dom, r_cut);
    const double dr = std::min(th / 32, r_tab / 256);
    const int nr = static_cast<int>(std::ceil(r_tab / dr)) + 3;
    constexpr double kQmax = 40;
    double dq = std::min(0.02, 0.3 * th / r_tab);
    int nq = static_cast<int>(std::ceil(kQmax / dq));
    nq += nq % 2;
    dq = kQmax / nq;
    std::vector<double> fq(nq + 1), wq(nq + 1);
    for (int m = 0; m <= nq; ++m) {
      fq[m] = LayerF(m * dq, nu);
      wq[m] = (m == 0 || m == nq) ? 1.0 : (m % 2 ? 4.0 : 2.0);
    }
    std::vector<double> table(nr);
    for (int ir = 0; ir < nr; ++ir) {
      const double s = ir * dr / th;
      double sum = 0;
      for (int m = 0; m <= nq; ++m) sum += wq[m] * fq[m] * BesselJ0(m * dq * s);
      table[ir] = sum * dq / 3 * inv_pi_estar / th;
    }
    auto d_of_r = [&](double rr) {  // Catmull-Rom on the uniform table
      const double xr = rr / dr;
      int i1 = static_cast<int>(xr);
      if (i1 >= nr - 2) return inv_pi_estar / rr;  // not reached inside r_cut
      const double f = xr - i1;
      const double y1 = table[i1], y2 = table[i1 + 1];
      const double y0 = i1 > 0 ? table[i1 - 1] : table[1];  // d is even in r
      const double y3 = table[i1 + 2];
      return y1 +
             0.5 * f *
                 (y2 - y0 + f * (2 * y0 - 5 * y1 + 4 * y2 - y3 + f * (3 * (y1 - y2) + y3 - y0)));
    };
    static constexpr double kGx[4] = {-0.8611363115940526, -0.3399810435848563, 0.3399810435848563,
                                      0.8611363115940526};
    static constexpr double kGw[4] = {0.3478548451374538, 0.6521451548625461, 0.6521451548625461,
                                      0.3478548451374538};
    for (int j = 0; j < py; ++j)
      for (int i = 0; i < px; ++i) {
        const double xc = offset(i, px) * dx, yc = offset(j, py) * dy;
        double& k = kr[i + static_cast<size_t>(px) * j];
        if (std::hypot(xc, yc) > r_cut - std::hypot(dx, dy)) {
          k = 0;
          continue;
        }
        double sum = 0;
        for (int a = 0; a < 4; ++a)
          for (int b = 0; b < 4; ++b)
            sum += kGw[a] * kGw[b] *
                   d_of_r(std::hypot(xc + 0.5 * dx * kGx[a], yc + 0.5 * dy * kGx[b]));
        k -= 0.25 * dx * dy * sum;
      }
  }
  // The kernel as the convolution applies it: the even part (the spectrum's real part, below).
  const int kx = 2 * nx - 1, ky = 2 * ny - 1;
  kreal.assign(static_cast<size_t>(kx) * ky, 0.0);
  auto wrapped = [&](int di, int dj) {
    return kr[static_cast<size_t>((di + px) % px) + static_cast<size_t>(px) * ((dj + py) % py)];
  };
  for (int dj = -(ny - 1); dj < ny; ++dj)
    for (int di = -(nx - 1); di < nx; ++di)
      kreal[static_cast<size_t>(di + nx - 1) + static_cast<size_t>(kx) * (dj + ny - 1)] =
          0.5 * (wrapped(di, dj) + wrapped(-di, -dj));
  // Spectrum of the (even) kernel: real up to rounding; keep the real part, scaled for c2r. The
  // kernel fills the padded grid, so it takes a whole 2-D transform (made once, not measured);
  // its layout (py rows of ncx) is the one the pruned transforms produce.
  std::copy(kr.begin(), kr.end(), pad_in);
  fftw_plan whole;
  {
    std::lock_guard<std::mutex> lock(FftwPlannerMutex());
    whole = fftw_plan_dft_r2c_2d(py, px, pad_in, spec2, FFTW_ESTIMATE);
  }
  if (!whole) throw std::runtime_error("ContactSolver: FFTW planning failed");
  fftw_execute(whole);
  {
    std::lock_guard<std::mutex> lock(FftwPlannerMutex());
    fftw_destroy_plan(whole);
  }
  const double scale = 1.0 / (static_cast<double>(px) * py);
  for (size_t m = 0; m < kspec.size(); ++m) kspec[m] = spec2[m][0] * scale;
}

void ContactSolver::Impl::Convolve(const double* in, double* out) {
  for (int j = 0; j < ny; ++j)
    std::copy(in + static_cast<size_t>(nx) * j, in + static_cast<size_t>(nx) * (j + 1),
              pad_in + static_cast<size_t>(px) * j);
  fftw_execute(fwd_rows);
  fftw_execute(fwd_cols);
  const size_t nc = kspec.size();
  for (size_t m = 0; m < nc; ++m) {
    spec2[m][0] *= kspec[m];
    spec2[m][1] *= kspec[m];
  }
  fftw_execute(inv_cols);
  fftw_execute(inv_rows);
  for (int j = 0; j < ny; ++j)
    std::copy(pad_out + static_cast<size_t>(px) * j, pad_out + static_cast<size_t>(px) * j + nx,
              out + static_cast<size_t>(nx) * j);
}

void ContactSolver::Impl::AddInfluence(int cell, double amount, double* out) const {
  const int i0 = cell % nx, j0 = cell / nx;
  const size_t kx = 2 * static_cast<size_t>(nx) - 1;
  for (int j = 0; j < ny; ++j) {
    const double* k = kreal.data() + (nx - 1 - i0) + kx * (j - j0 + ny - 1);
    double* o = out + static_cast<size_t>(nx) * j;
    for (int i = 0; i < nx; ++i) o[i] += amount * k[i];
  }
}

void ContactSolver::Impl::UpdateU(double tau, int off, double scale) {
  if (off > kSparseCells) {
    Convolve(p.data(), u.data());
  } else {
    PkDisplacement(u.data(), r.data(), nv, tau, scale);
    for (int k = 0; k < off; ++k) AddInfluence(sparse_cell[k], scale * sparse_amount[k], u.data());
  }
  u_of_p = true;
}

int ContactSolver::Impl::Prepare(std::span<const float> h, std::span<const uint8_t> mask) {
  if (h.size() != static_cast<size_t>(n) || mask.size() != static_cast<size_t>(n))
    throw std::invalid_argument("ContactSolver: height/mask size != nx * ny");
  ok_count = 0;
  for (int c = 0; c < n; ++c) {
    const double hc = h[c];
    const bool good = mask[c] != 0 && std::isfinite(hc) && std::isfinite(gap[c]);
    ok[c] = good;
    base[c] = good ? hc - gap[c] : -kInf;
    ok_count += good;
  }
  return ok_count;
}

double ContactSolver::Impl::TouchApproach() const {
  double best = -kInf;
  for (int c = 0; c < n; ++c)
    if (ok[c]) best = std::max(best, base[c]);
  return -best;  // at delta = -max(base) the wheel just touches
}

double ContactSolver::Impl::Force() const {
  double s = 0;
  for (int c = 0; c < n; ++c) s += p[c];
  return s * area;
}

bool ContactSolver::Impl::SolveCg(double delta, int* iterations) {
  // Minimises 1/2 p.Kp - p.I over p >= 0 (I = base + delta): the gradient is the deformed gap
  // g = u - I, so the position-control PK iteration has no mean-gap (Lagrange) subtraction and no
  // load rescaling; the constraint is just p >= 0 on the cells that may carry pressure.
  double psum = 0;
  for (int c = 0; c < n; ++c) {
    if (!ok[c] && p[c] != 0) {
      p[c] = 0;
      u_of_p = false;
    }
    psum += p[c];
  }
  if (psum <= 0) {
    // Cold start: p = s max(I, 0) with the energy-minimising s = v.I / v.Kv.
    u_of_p = false;
    bool any = false;
    for (int c = 0; c < n; ++c) {
      const double ic = ok[c] ? base[c] + delta : 0;
      t[c] = ic > 0 ? ic : 0;
      any |= ic > 0;
    }
    if (!any) {
      std::fill(p.begin(), p.end(), 0.0);
      u_of_p = false;
      return true;
    }
    Convolve(t.data(), r.data());
    double num = 0, den = 0;
    for (int c = 0; c < n; ++c) {
      if (t[c] > 0) num += t[c] * (base[c] + delta);
      den += t[c] * r[c];
    }
    const double s = den > 0 ? num / den : 0;
    for (int c = 0; c < n; ++c) p[c] = s * t[c];
    for (int c = 0; c < n; ++c) u[c] = s * r[c];  // K (s t)
    u_of_p = true;
  }
  if (!u_of_p) Convolve(p.data(), u.data());
  u_of_p = true;
  bool restart = true;
  double g_old = 1;
  for (int it = 0; it < opt.max_iterations; ++it) {
    ++*iterations;
    double gg = 0;
    for (int c = 0; c < n; ++c) {
      g[c] = u[c] - (base[c] + delta);  // -inf base -> +inf, never used for masked cells
      if (p[c] > 0) gg += g[c] * g[c];
    }
    if (gg == 0) return true;  // exact solution (or no contact)
    const double beta = restart ? 0.0 : gg / g_old;
    g_old = gg;
    for (int c = 0; c < n; ++c) t[c] = p[c] > 0 ? g[c] + beta * t[c] : 0.0;
    Convolve(t.data(), r.data());
    double num = 0, den = 0;
    for (int c = 0; c < n; ++c)
      if (p[c] > 0) {
        num += g[c] * t[c];
        den += r[c] * t[c];
      }
    if (!(den > 0)) return false;
    const double tau = num / den;
    bool added = false;
    int off = 0;  // cells set off the linear update p - tau t (sparse_cell while <= kSparseCells)
    double dsum = 0, nsum = 0;
    for (int c = 0; c < n; ++c) {
      const double old = p[c];
      double pc = old;
      if (old > 0) {
        pc = old - tau * t[c];
        if (pc < 0) {
          if (off < kSparseCells) {
            sparse_cell[off] = c;
            sparse_amount[off] = -pc;
          }
          ++off;
          pc = 0;
        }
      } else if (ok[c] && g[c] < 0) {
        pc = -tau * g[c];  // penetrating cell outside the contact set: add it, restart CG
        if (off < kSparseCells) {
          sparse_cell[off] = c;
          sparse_amount[off] = pc;  // t = 0 here: all of it is off the linear update
        }
        ++off;
        added = true;
      }
      p[c] = pc;
      dsum += std::fabs(pc - old);
      nsum += pc;
    }
    if (nsum <= 0) {
      std::fill(u.begin(), u.end(), 0.0);
      restart = true;
      continue;
    }
    UpdateU(tau, off, 1.0);
    restart = added;
    const double err = dsum / nsum;
    if (err < opt.tolerance && !added) return true;
  }
  return false;
}

double ContactSolver::Impl::SolveCgLoad(double force, double delta_guess, int* iterations) {
  const double target_sum = force / area;
  double psum = 0;
  for (int c = 0; c < n; ++c) {
    if (!ok[c] && p[c] != 0) {
      p[c] = 0;
      u_of_p = false;
    }
    psum += p[c];
  }
  if (psum <= 0) {
    u_of_p = false;
    for (int c = 0; c < n; ++c) {
      const double ic = ok[c] ? base[c] + delta_guess : 0;
      p[c] = ic > 0 ? ic : 0;
      psum += p[c];
    }
    if (psum <= 0) return delta_guess;
  }
  const double start_scale = target_sum / psum;
  for (int c = 0; c < n; ++c) p[c] *= start_scale;
  if (u_of_p) {
    for (int c = 0; c < n; ++c) u[c] *= start_scale;
  } else {
    Convolve(p.data(), u.data());
    u_of_p = true;
  }
  bool restart = true;
  double g_old = 1, gbar = delta_guess;
  for (int it = 0; it < opt.max_iterations; ++it) {
    ++*iterations;
    int ns = 0;
    const double gs = PkGap(u.data(), base.data(), p.data(), nv, g.data(), &ns);  // gap + delta
    if (ns == 0) break;
    gbar = gs / ns;
    const double gg = PkNorm(g.data(), p.data(), nv, gbar);
    if (gg == 0) break;
    const double beta = restart ? 0.0 : gg / g_old;
    g_old = gg;
    const double num = PkDirection(g.data(), t.data(), p.data(), nv, gbar, beta);
    Convolve(t.data(), r.data());
    const double rbar = PkSetSum(r.data(), p.data(), nv) / ns;
    const double den = PkCurvature(r.data(), t.data(), p.data(), nv, rbar);
    if (!(den > 0)) break;
    const double tau = num / den;
    bool added = false;
    int off = 0;  // cells set off the linear step (as in SolveCg)
    const double nsum = PkStep(p.data(), pold.data(), t.data(), g.data(), ok.data(), nv, tau,
                               kSparseCells, sparse_cell, sparse_amount, &off, &added);
    if (!(nsum > 0)) {
      u_of_p = false;
      break;
    }
    const double scale = target_sum / nsum;
    const double dsum = PkScale(p.data(), pold.data(), nv, scale);
    UpdateU(tau, off, scale);
    restart = added;
    if (dsum / target_sum < opt.tolerance && !added) break;
  }
  return gbar;
}

int ContactSolver::Impl::PrepareWinkler(std::span<const float> h, std::span<const uint8_t> mask) {
  if (h.size() != static_cast<size_t>(n) || mask.size() != static_cast<size_t>(n))
    throw std::invalid_argument("ContactSolver: height/mask size != nx * ny");
  ok_count = WinklerBase(h.data(), mask.data(), gap.data(), n, base.data(), &max_base);
  return ok_count;
}

double ContactSolver::Impl::WinklerForce(double delta, int* active) const {
  int m = 0;
  const double s = WinklerSum(base.data(), n, delta, &m);
  if (active) *active = m;
  return k_winkler * area * s;
}

ContactResult ContactSolver::Impl::FinishWinkler(double delta, bool converged,
                                                 std::span<float> out) {
  ContactResult res;
  res.approach_mm = delta;
  res.converged = converged;
  double s = 0;
  WinklerPressures(base.data(), n, delta, k_winkler, out.data(), &s, &res.max_pressure_mpa,
                   &res.contact_cells);
  res.force_n = s * area;
  have_prev = true;
  return res;
}

ContactResult ContactSolver::Impl::Finish(double delta, bool converged, int iterations,
                                          std::span<float> out) {
  ContactResult res;
  res.approach_mm = delta;
  res.converged = converged;
  res.iterations = iterations;
  double s = 0, pmax = 0;
  int cells = 0;
  for (int c = 0; c < n; ++c) {
    const double pc = p[c];
    out[c] = static_cast<float>(pc);
    s += pc;
    pmax = std::max(pmax, pc);
    cells += pc > 0;
  }
  res.force_n = s * area;
  res.max_pressure_mpa = pmax;
  res.contact_cells = cells;
  std::copy(p.begin(), p.end(), prev_p.begin());
  if (!u.empty()) {
    if (u_of_p) std::copy(u.begin(), u.end(), prev_u.begin());
    prev_u_of_p = u_of_p;
  }
  have_prev = true;
  return res;
}

ContactResult ContactSolver::Impl::SolveForceWinkler(std::span<const float> h,
                                                     std::span<const uint8_t> mask, double force_n,
                                                     std::span<float> out) {
  PrepareWinkler(h, mask);
  // No cell can carry pressure (all base -inf): zero pressure whatever the approach.
  if (ok_count == 0) return FinishWinkler(0.0, true, out);
  const double d0 = -max_base;  // F(d0) = 0; F increases for delta > d0
  if (!(force_n > 0)) return FinishWinkler(d0, true, out);
  const double tol = opt.force_rel_tol * force_n;
  // F(delta) is convex and piecewise linear: Newton converges monotonically from the right and
  // terminates once the active set is stable; a first step from the left lands on the right.
  const double ka = k_winkler * area;
  double delta = d0 + (warm && have_prev ? prev_excess : force_n / ka);
  bool conv = false;
  for (int it = 0; it < 100; ++it) {
    int m = 0;
    const double f = WinklerForce(delta, &m);
    if (std::fabs(f - force_n) <= tol) {
      conv = true;
      break;
    }
    if (m == 0) {
      delta = d0 + force_n / ka;  // >= root: at least one cell carries ka (delta - d0)
      continue;
    }
    delta -= (f - force_n) / (ka * m);
  }
  prev_excess = delta - d0;
  return FinishWinkler(delta, conv, out);
}

ContactSolver::ContactSolver(const WheelSpec& wheel, const ContactGrid& grid,
                             const ContactSolverOptions& options)
    : impl_(std::make_unique<Impl>(wheel, grid, options)) {}
ContactSolver::~ContactSolver() = default;
const ContactGrid& ContactSolver::grid() const { return impl_->grid; }
const WheelSpec& ContactSolver::wheel() const { return impl_->wheel; }
void ContactSolver::set_warm_start(bool on) { impl_->warm = on; }

ContactResult ContactSolver::SolvePosition(std::span<const float> height_mm,
                                           std::span<const uint8_t> mask, double approach_mm,
                                           std::span<float> pressure_mpa) {
  Impl& s = *impl_;
  if (pressure_mpa.size() != static_cast<size_t>(s.n))
    throw std::invalid_argument("ContactSolver: pressure size != nx * ny");
  if (s.wheel.model == ContactModel::kWinkler) {
    // Masked cells have base -inf: any finite approach leaves them without pressure.
    s.PrepareWinkler(height_mm, mask);
    if (std::isfinite(approach_mm)) return s.FinishWinkler(approach_mm, true, pressure_mpa);
    ContactResult res = s.FinishWinkler(-kInf, true, pressure_mpa);  // no pressure anywhere
    res.approach_mm = 0;
    return res;
  }
  s.Prepare(height_mm, mask);
  if (!std::isfinite(approach_mm) || s.ok_count == 0) {
    std::fill(s.p.begin(), s.p.end(), 0.0);
    s.u_of_p = false;
    return s.Finish(std::isfinite(approach_mm) ? approach_mm : 0.0, true, 0, pressure_mpa);
  }
  s.StartFromPrevious();
  int iters = 0;
  const bool conv = s.SolveCg(approach_mm, &iters);
  return s.Finish(approach_mm, conv, iters, pressure_mpa);
}

ContactResult ContactSolver::SolveForce(std::span<const float> height_mm,
                                        std::span<const uint8_t> mask, double force_n,
                                        std::span<float> pressure_mpa) {
  Impl& s = *impl_;
  if (pressure_mpa.size() != static_cast<size_t>(s.n))
    throw std::invalid_argument("ContactSolver: pressure size != nx * ny");
  if (s.wheel.model == ContactModel::kWinkler)
    return s.SolveForceWinkler(height_mm, mask, force_n, pressure_mpa);
  s.Prepare(height_mm, mask);
  if (!(force_n > 0) || s.ok_count == 0) {
    std::fill(s.p.begin(), s.p.end(), 0.0);
    s.u_of_p = false;
    return s.Finish(s.ok_count ? s.TouchApproach() : 0.0, true, 0, pressure_mpa);
  }
  const double d0 = s.TouchApproach();  // F(d0) = 0; F increases for delta > d0
  const double tol = s.opt.force_rel_tol * force_n;

  // Elastic models: bracketed root find on psi(delta) = F^(2/3) - Ft^(2/3) (close to linear for a
  // Hertzian F ~ (delta - d0)^(3/2)), each evaluation a PK-CG solve started from the previous one.
  s.StartFromPrevious();
  int iters = 0;
  const double target = std::cbrt(force_n * force_n);
  auto psi = [&](double f) { return std::cbrt(f * f) - target; };
  double excess;
  if (s.warm && s.have_prev && s.prev_excess > 0) {
    excess = s.prev_excess;
  } else {
    // Cold guess: a Winkler foundation with the stiffness that matches Hertz, k = 0.6 E*/a_w
    // (a_w the Winkler contact radius), stiffened by the layer's oedometric modulus.
    double ell = 0.25 * std::min(s.nx * s.grid.dx_mm, s.ny * s.grid.dy_mm);
    excess = 0;
    for (int k = 0; k < 3; ++k) {
      const double kw = std::max(0.6 * s.estar / ell, s.k_winkler);
      // Winkler force control with stiffness kw (Newton from the right, as above).
      const double ka = kw * s.area;
      double delta = d0 + force_n / ka;
      int m = 0;
      for (int it = 0; it < 60; ++it) {
        double f = 0;
        m = 0;
        for (int c = 0; c < s.n; ++c) {
          const double ic = s.base[c] + delta;
          if (ic > 0) {
            f += ic;
            ++m;
          }
        }
        f *= ka;
        if (m == 0 || std::fabs(f - force_n) <= 1e-3 * force_n) break;
        delta -= (f - force_n) / (ka * m);
      }
      excess = delta - d0;
      ell = std::max(std::sqrt(m * s.area / kPi), std::min(s.grid.dx_mm, s.grid.dy_mm));
    }
  }
  // The load-controlled PK iteration solves the force-control problem directly; its mean gap is
  // the approach. The position-control root find below then only has to confirm (and, if the
  // CG tolerance left the force off by more than force_rel_tol, polish) it, each evaluation
  // warm-started from the previous pressure.
  double delta = s.SolveCgLoad(force_n, d0 + excess, &iters);
  if (!(delta > d0)) delta = d0 + excess;
  double lo = d0, psi_lo = -target;  // bracket [lo, hi]
  double hi = kInf, psi_hi = 0;
  int side = 0;  // Illinois: which end was kept last
  bool conv = false, cg_ok = true;
  for (int ev = 0; ev < 80; ++ev) {
    cg_ok = s.SolveCg(delta, &iters);
    const double f = s.Force();
    if (std::fabs(f - force_n) <= tol) {
      conv = cg_ok;
      break;
    }
    const double ps = psi(f);
    if (ps < 0) {
      lo = delta;
      psi_lo = ps;
    } else {
      hi = delta;
      psi_hi = ps;
    }
    if (!std::isfinite(hi)) {
      // Not bracketed yet: extrapolate the power law F ~ (delta - d0)^(3/2) through (d0, 0) and
      // (delta, F), aiming 0.1% past it; doubling (up to 4x) when there is no force yet.
      const double ex = delta - d0;
      double next = f > 0 ? 1.001 * ex * std::cbrt(force_n * force_n / (f * f)) : 2 * ex;
      next = std::clamp(next, 1.0001 * ex, 4 * ex);
      delta = d0 + next;
      continue;
    }
    // Regula falsi with the Illinois modification: when the same end moves twice in a row,
    // halve the value kept at the other end.
    if (ps < 0) {
      if (side == -1) psi_hi *= 0.5;
      side = -1;
    } else {
      if (side == 1) psi_lo *= 0.5;
      side = 1;
    }
    double next = lo - psi_lo * (hi - lo) / (psi_hi - psi_lo);
    if (!(next > lo && next < hi)) next = 0.5 * (lo + hi);
    if (hi - lo <= 1e-15 * std::max(1.0, std::fabs(hi))) break;
    delta = next;
  }
  s.prev_excess = delta - d0;
  return s.Finish(delta, conv, iters, pressure_mpa);
}

}  // namespace surfgrind::sim
