#include "surfgrind/sim/io/error_colors.h"

#include <algorithm>
#include <cmath>

namespace surfgrind::sim {
namespace {

Rgb Lerp(const Rgb& a, const Rgb& b, double t) {
  t = std::clamp(t, 0.0, 1.0);
  Rgb c;
  for (int k = 0; k < 3; ++k) c[k] = static_cast<uint8_t>(std::lround(a[k] + (b[k] - a[k]) * t));
  return c;
}

constexpr Rgb kGougeDeep{30, 40, 160};   // far below the band
constexpr Rgb kGougeNear{70, 200, 230};  // just below the band
constexpr Rgb kOkEdge{150, 215, 110};    // at the band's edges
constexpr Rgb kOkMid{30, 130, 60};       // the band's middle: dark green, as in the paper's Fig. 8
constexpr Rgb kUnderNear{250, 220, 60};  // just above the band
constexpr Rgb kUnderFar{200, 30, 30};    // far above the band
constexpr Rgb kNoStock{128, 128, 128};

}  // namespace

ColorScale MakeColorScale(const ToleranceBand& band, double data_min_mm, double data_max_mm) {
  ColorScale s;
  s.band = band;
  s.min_mm = std::isfinite(data_min_mm) ? std::min(data_min_mm, band.lower_mm) : band.lower_mm;
  s.max_mm = std::isfinite(data_max_mm) ? std::max(data_max_mm, band.upper_mm) : band.upper_mm;
  return s;
}

Rgb ErrorColor(const ColorScale& s, float d_mm) {
  if (!std::isfinite(d_mm)) return kNoStock;
  const double d = d_mm;
  const double lo = s.band.lower_mm, hi = s.band.upper_mm;
  if (d < lo) {
    const double span = lo - s.min_mm;
    return Lerp(kGougeNear, kGougeDeep, span > 0 ? (lo - d) / span : 1.0);
  }
  if (d > hi) {
    const double span = s.max_mm - hi;
    return Lerp(kUnderNear, kUnderFar, span > 0 ? (d - hi) / span : 1.0);
  }
  const double mid = 0.5 * (lo + hi), half = 0.5 * (hi - lo);
  return Lerp(kOkMid, kOkEdge, half > 0 ? std::abs(d - mid) / half : 0.0);
}

}  // namespace surfgrind::sim
