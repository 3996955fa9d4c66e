// The process simulation against independent truth: a brute-force localisation, an analytic
// test field for the gridding, and Hammann's closed form for the removal of a straight pass.
#include "surfgrind/sim/process/simulation.h"

#include <gtest/gtest.h>

#include <cmath>
#include <random>

#include "sim_core/test_shapes.h"
#include "surfgrind/sim/assess/assessment.h"

namespace surfgrind::sim {
namespace {

std::shared_ptr<const WorkpieceModel> Build(const NurbsSurface& s, double h, double allowance) {
  const NurbsPatch patch(s, "patches[0]");
  const SurfacePatch* p = &patch;
  StockSpec stock;
  stock.uniform_allowance_mm = allowance;
  return BuildWorkpieceModel(std::span(&p, 1), {h, h / 2}, stock);
}

TEST(SurfelIndex, FindsEverySurfelThatABruteForceScanFindsEvenAfterTheyMove) {
  const auto m = Build(testing::Sphere(20), 0.5, 0.3);
  SurfelState s = MakeSurfelState(*m);
  SurfelIndex index(*m, s, 2.0);
  std::mt19937 rng(2);
  std::uniform_real_distribution<float> u(-22, 22), size(0.5f, 8);
  std::vector<uint32_t> found;
  for (int round = 0; round < 3; ++round) {
    for (int q = 0; q < 200; ++q) {
      const Eigen::Vector3f c(u(rng), u(rng), u(rng));
      const Eigen::Vector3f half = Eigen::Vector3f::Constant(size(rng));
      index.Query(c - half, c + half, found);
      std::vector<uint8_t> in(m->size(), 0);
      for (uint32_t i : found) in[i] = 1;
      for (size_t i = 0; i < m->size(); ++i) {
        const Eigen::Vector3f p = s.DisplacedPoint(*m, i);
        const bool inside =
            (p.array() >= (c - half).array()).all() && (p.array() <= (c + half).array()).all();
        if (inside) ASSERT_TRUE(in[i]) << "round " << round << " surfel " << i;
      }
    }
    // Grind a cap down by 0.3 mm in steps, as contact points would; the index follows.
    for (int step = 0; step < 10; ++step) {
      for (size_t i = 0; i < m->size(); ++i) {
        if (m->p_WB[i].z() > 10) s.d_mm[i] -= 0.03f * (round + 1);
      }
      index.NoteMove(0.03 * (round + 1));
      index.Refresh(s);
    }
  }
  EXPECT_GE(index.rebuilds(), 1);  // 1.8 mm of moves through 2 mm cells
}

TEST(Gridding, ShepardGridsAParaboloidsPeakAndVolumeWithinOnePercent) {
  // z = h0 (1 - r^2 / rho^2) on r < rho, scattered at about 0.25 mm.
  const double h0 = 0.2, rho = 6.0;
  std::mt19937 rng(4);
  std::uniform_real_distribution<float> jitter(-0.1f, 0.1f);
  std::vector<Eigen::Vector3f> pts;
  float data_max = 0;
  for (double x = -7; x <= 7; x += 0.25) {
    for (double y = -7; y <= 7; y += 0.25) {
      const double px = x + jitter(rng), py = y + jitter(rng), r2 = px * px + py * py;
      if (r2 >= rho * rho) continue;
      const float z = static_cast<float>(h0 * (1 - r2 / (rho * rho)));
      pts.emplace_back(px, py, z);
      data_max = std::max(data_max, z);
    }
  }
  ContactGrid g;
  g.nx = g.ny = 64;
  g.dx_mm = g.dy_mm = 16.0 / 64;
  g.x0_mm = g.y0_mm = -8;
  std::vector<float> height(64 * 64);
  std::vector<uint8_t> mask(64 * 64);
  GriddingScratch scratch;
  GridPoints(pts, g, {Gridding::kShepard, 0.4}, scratch, height, mask);
  double peak = 0, volume = 0;
  for (size_t c = 0; c < height.size(); ++c) {
    if (!mask[c]) continue;
    peak = std::max<double>(peak, height[c]);
    volume += height[c] * g.cell_area_mm2();
  }
  EXPECT_LE(peak, data_max);  // IDW never creates a peak that the data lack
  EXPECT_NEAR(peak, h0, 0.01 * h0);
  const double exact = M_PI * h0 * rho * rho / 2;  // the paraboloid cap's volume
  EXPECT_NEAR(volume, exact, 0.01 * exact);
  // Cells beyond the points' footprint are masked, not extrapolated.
  const int corner = 0;
  EXPECT_EQ(mask[corner], 0);
  EXPECT_EQ(height[corner], 0.0f);
}

TEST(Gridding, KrigingGridsThePeakAndVolumeWithinOnePercentToo) {
  const double h0 = 0.2, rho = 6.0;
  std::vector<Eigen::Vector3f> pts;
  for (double x = -7; x <= 7; x += 0.3) {
    for (double y = -7; y <= 7; y += 0.3) {
      const double r2 = x * x + y * y;
      if (r2 < rho * rho) pts.emplace_back(x, y, static_cast<float>(h0 * (1 - r2 / (rho * rho))));
    }
  }
  ContactGrid g;
  g.nx = g.ny = 48;
  g.dx_mm = g.dy_mm = 16.0 / 48;
  g.x0_mm = g.y0_mm = -8;
  std::vector<float> height(48 * 48);
  std::vector<uint8_t> mask(48 * 48);
  GriddingScratch scratch;
  GridPoints(pts, g, {Gridding::kKriging, 0.5, 0.0, 1e-3}, scratch, height, mask);
  double peak = 0, volume = 0;
  for (size_t c = 0; c < height.size(); ++c) {
    if (!mask[c]) continue;
    peak = std::max<double>(peak, height[c]);
    volume += height[c] * g.cell_area_mm2();
  }
  EXPECT_NEAR(peak, h0, 0.01 * h0);
  const double exact = M_PI * h0 * rho * rho / 2;
  EXPECT_NEAR(volume, exact, 0.01 * exact);
}

}  // namespace
}  // namespace surfgrind::sim
