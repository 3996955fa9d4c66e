// The colour scale of the grinding error, shared by the PLY colours and the error-map image.
#pragma once

#include <array>
#include <cstdint>

#include "surfgrind/sim/assess/assessment.h"

namespace surfgrind::sim {

using Rgb = std::array<uint8_t, 3>;

// The range that the colour scale spans: the band always, widened to the data's min and max.
struct ColorScale {
  ToleranceBand band;
  double min_mm = 0;  // <= band.lower_mm
  double max_mm = 0;  // >= band.upper_mm
};

ColorScale MakeColorScale(const ToleranceBand& band, double data_min_mm, double data_max_mm);

// Gouge (below the band): deep blue at min_mm to cyan at the band; ok: greens (darker toward the
// band's middle); undercut: yellow at the band to red at max_mm; no stock (NaN): grey.
Rgb ErrorColor(const ColorScale& scale, float d_mm);

}  // namespace surfgrind::sim
