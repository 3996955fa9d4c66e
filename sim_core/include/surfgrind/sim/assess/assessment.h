// Grinding-error assessment, O(n) over the surfels: each surfel's error is its displacement d;
// its class comes from the tolerance band [lower_mm, upper_mm].
#pragma once

#include <cstdint>
#include <span>
#include <vector>

namespace surfgrind::sim {

struct ToleranceBand {
  double lower_mm = 0.0;  // t_l: below is gouge
  double upper_mm = 0.0;  // t_h: above is undercut
};

enum class ErrorClass : uint8_t { kOk = 0, kUndercut = 1, kGouge = 2, kNoStock = 3 };

// Displacements are float, so the band is compared in float too (Assess does the same).
inline ErrorClass Classify(float d_mm, const ToleranceBand& band) {
  if (!(d_mm == d_mm)) return ErrorClass::kNoStock;  // NaN: no stock hit
  if (d_mm > static_cast<float>(band.upper_mm)) return ErrorClass::kUndercut;
  if (d_mm < static_cast<float>(band.lower_mm)) return ErrorClass::kGouge;
  return ErrorClass::kOk;
}

struct Assessment {
  uint64_t count[4] = {0, 0, 0, 0};                        // by ErrorClass
  double area_mm2[4] = {0, 0, 0, 0};                       // by ErrorClass
  double min_mm = 0, max_mm = 0, mean_mm = 0, rms_mm = 0;  // over surfels with stock

  uint64_t with_stock() const { return count[0] + count[1] + count[2]; }
  double total_area_mm2() const { return area_mm2[0] + area_mm2[1] + area_mm2[2] + area_mm2[3]; }
  double area_share(ErrorClass c) const;
};

// One pass, vectorised, on all cores; deterministic (the same sums for the same input).
// d_mm and area_mm2 have one entry per surfel; NaN in d_mm means no stock.
Assessment Assess(std::span<const float> d_mm, std::span<const float> area_mm2,
                  const ToleranceBand& band);

struct ErrorHistogram {
  double min_mm = 0, max_mm = 0, bin_width_mm = 0;
  std::vector<uint64_t> counts;
};

// Equal-width bins over [min_mm, max_mm] (NaN skipped; values on max_mm go to the last bin).
ErrorHistogram Histogram(std::span<const float> d_mm, double min_mm, double max_mm, int bins);

}  // namespace surfgrind::sim
