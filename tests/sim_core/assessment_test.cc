// Error assessment against a hand-worked case and an obviously correct scalar reference.
#include "surfgrind/sim/assess/assessment.h"

#include <gtest/gtest.h>

#include <cmath>
#include <limits>
#include <random>

namespace surfgrind::sim {
namespace {

const float kNaN = std::numeric_limits<float>::quiet_NaN();

TEST(Assessment, ClassifiesAgainstTheToleranceBand) {
  const ToleranceBand band{-0.02, 0.02};
  EXPECT_EQ(Classify(0.0f, band), ErrorClass::kOk);
  EXPECT_EQ(Classify(0.02f, band), ErrorClass::kOk);  // the band is closed
  EXPECT_EQ(Classify(-0.02f, band), ErrorClass::kOk);
  EXPECT_EQ(Classify(0.0201f, band), ErrorClass::kUndercut);
  EXPECT_EQ(Classify(-0.0201f, band), ErrorClass::kGouge);
  EXPECT_EQ(Classify(kNaN, band), ErrorClass::kNoStock);
}

TEST(Assessment, CountsSharesAndStatisticsOfAHandWorkedCase) {
  const std::vector<float> d = {0.1f, -0.1f, 0.0f, kNaN};
  const std::vector<float> a = {1, 2, 3, 4};
  const Assessment r = Assess(d, a, {-0.02, 0.02});
  EXPECT_EQ(r.count[0], 1u);
  EXPECT_EQ(r.count[1], 1u);
  EXPECT_EQ(r.count[2], 1u);
  EXPECT_EQ(r.count[3], 1u);
  EXPECT_DOUBLE_EQ(r.area_share(ErrorClass::kOk), 0.3);
  EXPECT_DOUBLE_EQ(r.area_share(ErrorClass::kUndercut), 0.1);
  EXPECT_DOUBLE_EQ(r.area_share(ErrorClass::kGouge), 0.2);
  EXPECT_DOUBLE_EQ(r.area_share(ErrorClass::kNoStock), 0.4);
  EXPECT_FLOAT_EQ(r.min_mm, -0.1f);
  EXPECT_FLOAT_EQ(r.max_mm, 0.1f);
  EXPECT_NEAR(r.mean_mm, 0.0, 1e-8);  // float inputs: a few ulps of 0.1 mm
  EXPECT_NEAR(r.rms_mm, std::sqrt(0.02 / 3), 1e-7);
}

TEST(Assessment, MatchesAScalarReferenceOnRandomFields) {
  std::mt19937 rng(1);
  std::normal_distribution<float> g(0.01f, 0.03f);
  std::uniform_real_distribution<float> area(0.01f, 0.1f), u(0, 1);
  for (size_t n : {size_t{1}, size_t{2047}, size_t{2049}, size_t{100003}, size_t{1} << 20}) {
    std::vector<float> d(n), a(n);
    for (size_t i = 0; i < n; ++i) {
      d[i] = u(rng) < 0.01f ? kNaN : g(rng);
      a[i] = area(rng);
    }
    const ToleranceBand band{-0.02, 0.03};
    uint64_t count[4] = {0, 0, 0, 0};
    double ar[4] = {0, 0, 0, 0}, sum = 0, sq = 0, mn = INFINITY, mx = -INFINITY;
    for (size_t i = 0; i < n; ++i) {
      const int c = static_cast<int>(Classify(d[i], band));
      ++count[c];
      ar[c] += a[i];
      if (c != 3) {
        sum += d[i];
        sq += static_cast<double>(d[i]) * d[i];
        mn = std::min<double>(mn, d[i]);
        mx = std::max<double>(mx, d[i]);
      }
    }
    const Assessment r = Assess(d, a, band);
    const uint64_t valid = count[0] + count[1] + count[2];
    for (int c = 0; c < 4; ++c) {
      EXPECT_EQ(r.count[c], count[c]) << "n=" << n << " class " << c;
      EXPECT_NEAR(r.area_mm2[c], ar[c], 1e-5 * (1 + ar[c])) << "n=" << n;
    }
    if (valid > 0) {
      EXPECT_EQ(r.min_mm, mn);
      EXPECT_EQ(r.max_mm, mx);
      EXPECT_NEAR(r.mean_mm, sum / valid, 1e-6);
      EXPECT_NEAR(r.rms_mm, std::sqrt(sq / valid), 1e-6);
    }
    // Deterministic: the same input gives bit-identical sums.
    const Assessment again = Assess(d, a, band);
    EXPECT_EQ(again.mean_mm, r.mean_mm);
    EXPECT_EQ(again.area_mm2[0], r.area_mm2[0]);
  }
}

TEST(Assessment, ReportsNoStatisticsWhenNoSurfelHasStock) {
  const std::vector<float> d = {kNaN, kNaN};
  const std::vector<float> a = {1, 1};
  const Assessment r = Assess(d, a, {-0.02, 0.02});
  EXPECT_EQ(r.count[3], 2u);
  EXPECT_TRUE(std::isnan(r.mean_mm));
  EXPECT_DOUBLE_EQ(r.area_share(ErrorClass::kNoStock), 1.0);
}

TEST(Assessment, HistogramPutsEachValueInItsBin) {
  const std::vector<float> d = {0.0f, 0.05f, 0.1f, 0.15f, 0.2f, kNaN, 0.2f};
  const ErrorHistogram h = Histogram(d, 0.0, 0.2, 4);
  ASSERT_EQ(h.counts.size(), 4u);
  EXPECT_DOUBLE_EQ(h.bin_width_mm, 0.05);
  EXPECT_EQ(h.counts[0], 1u);  // 0.0
  EXPECT_EQ(h.counts[1], 1u);  // 0.05
  EXPECT_EQ(h.counts[2], 1u);  // 0.1
  EXPECT_EQ(h.counts[3], 3u);  // 0.15 and the two values on max
  std::vector<float> many(300000);
  for (size_t i = 0; i < many.size(); ++i) many[i] = static_cast<float>(i % 10) + 0.5f;
  const ErrorHistogram hm = Histogram(many, 0.0, 10.0, 10);
  for (uint64_t c : hm.counts) EXPECT_EQ(c, 30000u);
}

}  // namespace
}  // namespace surfgrind::sim
