#include "surfgrind/sim/assess/assessment.h"

#include <tbb/blocked_range.h>
#include <tbb/parallel_reduce.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>

namespace surfgrind::sim {
namespace {

// Partial sums of one block. Per-element work is branch-free float arithmetic in independent
// lanes so that it vectorises; blocks are short and sums are taken relative to a reference, so
// float partial sums lose nothing that matters (they are added up in double).
struct Partial {
  double sum = 0, sum_sq = 0;
  float min = std::numeric_limits<float>::infinity();
  float max = -std::numeric_limits<float>::infinity();
  uint64_t count[4] = {0, 0, 0, 0};
  double area[4] = {0, 0, 0, 0};

  void Merge(const Partial& o) {
    sum += o.sum;
    sum_sq += o.sum_sq;
    min = std::min(min, o.min);
    max = std::max(max, o.max);
    for (int c = 0; c < 4; ++c) {
      count[c] += o.count[c];
      area[c] += o.area[c];
    }
  }
};

constexpr size_t kBlock = 2048;

// The clones let one binary use AVX2 where the CPU has it (chosen at load time by the loader).
__attribute__((target_clones("avx2", "default"))) void AccumulateBlock(const float* __restrict d,
                                                                       const float* __restrict a,
                                                                       size_t n, float lo, float hi,
                                                                       Partial& out) {
  // Sums are taken of x - ref, ref the block's first value with stock: neighbouring surfels have
  // similar errors, so the float partial sums stay small and exact to a few ulps of the spread.
  float ref = 0.0f;
  for (size_t k = 0; k < n; ++k) {
    if (d[k] == d[k]) {
      ref = d[k];
      break;
    }
  }
  // Eight lanes in GCC vector types (one AVX2 register, two SSE ones): each lane adds only to
  // itself, so nothing is reassociated and no -ffast-math is needed.
  typedef float V __attribute__((vector_size(32)));
  typedef int32_t Vi __attribute__((vector_size(32)));
  constexpr size_t kLanes = 8;
  const V ref_v = V{} + ref, hi_v = V{} + hi, lo_v = V{} + lo;
  const V inf_v = V{} + INFINITY, ninf_v = V{} - INFINITY;
  V s = {}, s2 = {}, a_under = {}, a_gouge = {}, a_nan = {}, a_all = {};
  V mn_v = inf_v, mx_v = ninf_v;
  Vi c_under_v = {}, c_gouge_v = {}, c_nan_v = {};
  size_t k = 0;
  for (; k + kLanes <= n; k += kLanes) {
    V x, area;
    std::memcpy(&x, d + k, sizeof x);
    std::memcpy(&area, a + k, sizeof area);
    const Vi valid = x == x;    // all ones where x is not NaN
    const Vi under = x > hi_v;  // comparisons with NaN are false
    const Vi gouge = x < lo_v;
    const V v = reinterpret_cast<V>(reinterpret_cast<Vi>(x - ref_v) & valid);
    s += v;
    s2 += v * v;
    const V xmin = valid ? x : inf_v, xmax = valid ? x : ninf_v;
    mn_v = xmin < mn_v ? xmin : mn_v;
    mx_v = xmax > mx_v ? xmax : mx_v;
    a_under += reinterpret_cast<V>(reinterpret_cast<Vi>(area) & under);
    a_gouge += reinterpret_cast<V>(reinterpret_cast<Vi>(area) & gouge);
    a_nan += reinterpret_cast<V>(reinterpret_cast<Vi>(area) & ~valid);
    a_all += area;
    c_under_v -= under;  // true is -1
    c_gouge_v -= gouge;
    c_nan_v -= ~valid;
  }
  float mn = INFINITY, mx = -INFINITY;
  double sum_s = 0, sum_s2 = 0, area_under = 0, area_gouge = 0, area_nan = 0, area_all = 0;
  uint64_t n_under = 0, n_gouge = 0, n_nan = 0;
  for (size_t j = 0; j < kLanes; ++j) {
    mn = std::min(mn, mn_v[j]);
    mx = std::max(mx, mx_v[j]);
    sum_s += s[j];
    sum_s2 += s2[j];
    area_under += a_under[j];
    area_gouge += a_gouge[j];
    area_nan += a_nan[j];
    area_all += a_all[j];
    n_under += static_cast<uint32_t>(c_under_v[j]);
    n_gouge += static_cast<uint32_t>(c_gouge_v[j]);
    n_nan += static_cast<uint32_t>(c_nan_v[j]);
  }
  for (; k < n; ++k) {  // the tail, one by one
    const float x = d[k];
    const bool valid = x == x;
    if (valid) {
      mn = std::min(mn, x);
      mx = std::max(mx, x);
      sum_s += x - ref;
      sum_s2 += static_cast<double>(x - ref) * (x - ref);
    }
    area_all += a[k];
    if (!valid) {
      ++n_nan;
      area_nan += a[k];
    } else if (x > hi) {
      ++n_under;
      area_under += a[k];
    } else if (x < lo) {
      ++n_gouge;
      area_gouge += a[k];
    }
  }
  const uint64_t ok = n - n_under - n_gouge - n_nan;
  const double valid_n = static_cast<double>(n - n_nan);
  out.sum += sum_s + valid_n * ref;
  out.sum_sq += sum_s2 + 2.0 * ref * sum_s + valid_n * ref * ref;
  out.min = std::min(out.min, mn);
  out.max = std::max(out.max, mx);

  out.count[static_cast<int>(ErrorClass::kOk)] += ok;
  out.count[static_cast<int>(ErrorClass::kUndercut)] += n_under;
  out.count[static_cast<int>(ErrorClass::kGouge)] += n_gouge;
  out.count[static_cast<int>(ErrorClass::kNoStock)] += n_nan;
  out.area[static_cast<int>(ErrorClass::kOk)] += area_all - area_under - area_gouge - area_nan;
  out.area[static_cast<int>(ErrorClass::kUndercut)] += area_under;
  out.area[static_cast<int>(ErrorClass::kGouge)] += area_gouge;
  out.area[static_cast<int>(ErrorClass::kNoStock)] += area_nan;
}

}  // namespace

double Assessment::area_share(ErrorClass c) const {
  const double total = total_area_mm2();
  return total > 0 ? area_mm2[static_cast<int>(c)] / total : 0.0;
}

Assessment Assess(std::span<const float> d_mm, std::span<const float> area_mm2,
                  const ToleranceBand& band) {
  const size_t n = std::min(d_mm.size(), area_mm2.size());
  const float lo = static_cast<float>(band.lower_mm), hi = static_cast<float>(band.upper_mm);
  // Fixed block boundaries and a deterministic reduction: the same input gives the same sums.
  const Partial total = tbb::parallel_deterministic_reduce(
      tbb::blocked_range<size_t>(0, (n + kBlock - 1) / kBlock, 64), Partial{},
      [&](const tbb::blocked_range<size_t>& r, Partial acc) {
        for (size_t b = r.begin(); b < r.end(); ++b) {
          const size_t begin = b * kBlock, len = std::min(kBlock, n - begin);
          AccumulateBlock(d_mm.data() + begin, area_mm2.data() + begin, len, lo, hi, acc);
        }
        return acc;
      },
      [](Partial x, const Partial& y) {
        x.Merge(y);
        return x;
      });
  Assessment out;
  for (int c = 0; c < 4; ++c) {
    out.count[c] = total.count[c];
    out.area_mm2[c] = total.area[c];
  }
  const uint64_t valid = out.with_stock();
  if (valid > 0) {
    out.min_mm = total.min;
    out.max_mm = total.max;
    out.mean_mm = total.sum / valid;
    out.rms_mm = std::sqrt(total.sum_sq / valid);
  } else {
    out.min_mm = out.max_mm = out.mean_mm = out.rms_mm = std::numeric_limits<double>::quiet_NaN();
  }
  return out;
}

ErrorHistogram Histogram(std::span<const float> d_mm, double min_mm, double max_mm, int bins) {
  ErrorHistogram h;
  bins = std::max(1, bins);
  h.min_mm = min_mm;
  h.max_mm = max_mm;
  h.counts.assign(bins, 0);
  const double width = max_mm > min_mm ? (max_mm - min_mm) / bins : 0.0;
  h.bin_width_mm = width;
  if (!(std::isfinite(min_mm) && std::isfinite(max_mm))) return h;
  const double inv = width > 0 ? 1.0 / width : 0.0;
  using Counts = std::vector<uint64_t>;
  h.counts = tbb::parallel_deterministic_reduce(
      tbb::blocked_range<size_t>(0, d_mm.size(), 1 << 16), Counts(bins, 0),
      [&](const tbb::blocked_range<size_t>& r, Counts acc) {
        // Four interleaved sub-histograms break the store-to-load chain on equal bins.
        std::vector<uint32_t> sub(4 * static_cast<size_t>(bins), 0);
        for (size_t k = r.begin(); k < r.end(); ++k) {
          const float x = d_mm[k];
          if (!(x == x)) continue;
          const int b = std::clamp(static_cast<int>((x - min_mm) * inv), 0, bins - 1);
          ++sub[(k & 3) * bins + b];
        }
        for (int b = 0; b < bins; ++b) {
          acc[b] += uint64_t{sub[b]} + sub[bins + b] + sub[2 * bins + b] + sub[3 * bins + b];
        }
        return acc;
      },
      [](Counts x, const Counts& y) {
        for (size_t b = 0; b < x.size(); ++b) x[b] += y[b];
        return x;
      });
  return h;
}

}  // namespace surfgrind::sim
