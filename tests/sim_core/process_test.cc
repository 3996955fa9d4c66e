// The process simulation against independent truth: a brute-force localisation, an analytic
// test field for the gridding, and Hammann's closed form for the removal of a straight pass.
#include "surfgrind/sim/process/fixture_check.h"
#include "surfgrind/sim/process/simulation.h"

#include <gtest/gtest.h>

#include <bit>
#include <cmath>
#include <cstdio>
#include <numbers>
#include <random>

#include "sim_core/test_shapes.h"
#include "surfgrind/sim/assess/assessment.h"

#include <atomic>
#include <cstdlib>
#include <new>

// Counting allocator for the no-allocation check (this test binary only). GCC cannot see that
// these replace the global operators, and warns that malloc'ed memory is freed by delete.
#pragma GCC diagnostic ignored "-Wmismatched-new-delete"
static std::atomic<size_t> g_allocations{0};
void* operator new(size_t n) {
  ++g_allocations;
  if (void* p = std::malloc(n ? n : 1)) return p;
  throw std::bad_alloc();
}
void operator delete(void* p) noexcept { std::free(p); }
void operator delete(void* p, size_t) noexcept { std::free(p); }

namespace surfgrind::sim {
namespace {

std::shared_ptr<const WorkpieceModel> Build(const NurbsSurface& s, double h, double allowance) {
  const NurbsPatch patch(s, "patches[0]");
  const SurfacePatch* p = &patch;
  StockSpec stock;
  stock.uniform_allowance_mm = allowance;
  return BuildWorkpieceModel(std::span(&p, 1), {h, h / 2}, stock);
}

// Ten grinding steps: each lowers every surfel whose base point lies above z_mm by
// per_step(i) mm, and the index follows (NoteMove, Refresh: it rebuilds when moves pass half a
// cell).
template <class PerStep>
void GrindAbove(const WorkpieceModel& m, SurfelState& s, SurfelIndex& index, float z_mm,
                PerStep per_step) {
  for (int step = 0; step < 10; ++step) {
    for (size_t i = 0; i < m.size(); ++i) {
      if (m.p_WB[i].z() > z_mm) s.d_mm[i] -= per_step(i);
    }
    for (size_t i = 0; i < m.size(); ++i) index.NoteMove(static_cast<uint32_t>(i), s.d_mm[i]);
    index.Refresh(s);
  }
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
        if (inside) {
          ASSERT_TRUE(in[i]) << "round " << round << " surfel " << i;
        }
      }
    }
    // Grind a cap down by 0.3 mm in steps, as contact points would; the index follows.
    GrindAbove(*m, s, index, 10, [&](size_t) { return 0.03f * (round + 1); });
  }
  EXPECT_GE(index.rebuilds(), 1);  // 1.8 mm of moves through 2 mm cells: past half a cell
}

TEST(SurfelIndex, ABoxFarLargerThanThePartVisitsEachSurfelOnce) {
  // A wheel pressed absurdly deep asks for a box kilometres tall: the index walks only the
  // occupied cells' bounds (it used to walk every layer of the box, for hours), and a box with
  // NaN bounds is the whole part.
  const auto m = Build(testing::Sphere(20), 0.5, 0.3);
  SurfelState s = MakeSurfelState(*m);
  SurfelIndex index(*m, s, 2.0);
  using Box = std::pair<Eigen::Vector3f, Eigen::Vector3f>;
  const Eigen::Vector3f huge = Eigen::Vector3f::Constant(1e9f);
  const Eigen::Vector3f nan = Eigen::Vector3f::Constant(NAN);
  const Box boxes[] = {
      {-huge, huge}, {nan, nan}, {Eigen::Vector3f(-1, -1, -1e9f), Eigen::Vector3f(1, 1, 1e9f)}};
  for (const auto& [lo, hi] : boxes) {
    std::vector<int> visits(m->size(), 0);
    index.ForEachCandidateRange(lo, hi, [&](size_t begin, size_t end) {
      for (size_t k = begin; k < end; ++k) ++visits[index.cell_order().id[k]];
    });
    std::vector<uint32_t> queried;
    index.Query(lo, hi, queried);
    size_t inside = 0;
    for (size_t i = 0; i < m->size(); ++i) {
      const Eigen::Vector3f p = s.DisplacedPoint(*m, i);
      const bool in = std::isnan(lo.x()) ||
                      ((p.array() >= lo.array()).all() && (p.array() <= hi.array()).all());
      inside += in;
      if (in) {
        ASSERT_EQ(visits[i], 1) << "surfel " << i;
      }
      ASSERT_LE(visits[i], 1);
    }
    EXPECT_GT(inside, 100u);
    EXPECT_GE(queried.size(), inside);
  }
}

TEST(SurfelIndex, TheCellHierarchyFindsEverySurfelInABoxAsABruteForceScanDoes) {
  // A sphere ground down on its cap (displaced points move along -n, by different amounts), the
  // hierarchy asked for boxes (keep: the node's box overlaps the query box): every surfel whose
  // displaced point is in the query box must be in a visited cell, and no cell twice.
  const auto m = Build(testing::Sphere(20), 0.5, 0.3);
  SurfelState s = MakeSurfelState(*m);
  SurfelIndex index(*m, s, 2.0);
  const SurfelIndex::CellOrder order = index.cell_order();
  std::mt19937 rng(7);
  std::uniform_real_distribution<float> u(-22, 22), size(0.5f, 8);
  for (int round = 0; round < 4; ++round) {
    for (int q = 0; q < 100; ++q) {
      const Eigen::Vector3f c(u(rng), u(rng), u(rng));
      const Eigen::Vector3f lo = c - Eigen::Vector3f::Constant(size(rng));
      const Eigen::Vector3f hi = c + Eigen::Vector3f::Constant(size(rng));
      std::vector<uint8_t> visited(m->size(), 0);
      index.ForEachCellWhere(
          [&](const SurfelIndex::Box& b) {
            return (b.lo.array() <= hi.array()).all() && (b.hi.array() >= lo.array()).all();
          },
          [&](size_t begin, size_t end) {
            for (size_t k = begin; k < end; ++k) ++visited[order.id[k]];
          });
      for (size_t i = 0; i < m->size(); ++i) {
        ASSERT_LE(visited[i], 1);
        const Eigen::Vector3f p = s.DisplacedPoint(*m, i);
        if ((p.array() >= lo.array()).all() && (p.array() <= hi.array()).all()) {
          ASSERT_TRUE(visited[i]) << "round " << round << " surfel " << i;
        }
      }
    }
    // Grind: the cap by up to 0.3 mm, more toward the pole; the index follows (and rebuilds).
    GrindAbove(*m, s, index, 8,
               [&](size_t i) { return 0.003f * (round + 1) * (m->p_WB[i].z() - 8); });
  }
}

TEST(SurfelIndex, EveryNodesPlaneBoundHoldsItsCellsPointsInAThinSlabQuery) {
  // The hierarchy asked for thin slabs |e.p - t| <= w along random unit directions e, a lane
  // kept only if its plane bound reaches the slab (Reach along e, grown by the move): every
  // surfel whose displaced point is in the slab must be in a visited cell, on a sphere ground
  // on its cap between rounds (the bounds of nodes, built from their children's, must hold
  // what the cells hold). Most inner nodes' bounds must be much flatter than round, else they
  // would prune nothing.
  const auto m = Build(testing::Sphere(20), 0.5, 0.3);
  SurfelState s = MakeSurfelState(*m);
  SurfelIndex index(*m, s, 2.0);
  std::mt19937 rng(23);
  std::normal_distribution<float> g;
  std::uniform_real_distribution<float> offset(-19, 19), width(0.05f, 1.0f);
  size_t inner = 0, flat_inner = 0, pruned = 0;
  for (int round = 0; round < 3; ++round) {
    const SurfelIndex::CellOrder order = index.cell_order();
    for (int q = 0; q < 60; ++q) {
      Eigen::Vector3f e(g(rng), g(rng), g(rng));
      e.normalize();
      const float dir[3] = {e.x(), e.y(), e.z()};
      const float t = offset(rng), w = width(rng);
      std::vector<uint8_t> visited(m->size(), 0);
      index.ForEachCellWhereInLanes(
          [&](const SurfelIndex::LaneBoxes&, const SurfelIndex::LaneBounds& b, float moved) {
            uint32_t mask = 0;
            for (int j = 0; j < SurfelIndex::kLanes; ++j) {
              const SurfelIndex::PlaneBound lane = b.Lane(j);
              const float along = e.dot(Eigen::Vector3f(lane.c[0], lane.c[1], lane.c[2])) - t;
              const bool keep = std::abs(along) <= SurfelIndex::Reach(lane, dir, moved) + w;
              mask |= static_cast<uint32_t>(keep) << j;
              pruned += !keep;
              if (q == 0 && lane.r > 0 && lane.r > 3.0f) {  // wider than a cell: a node's
                ++inner;
                flat_inner += lane.h < 0.5f * lane.r;
              }
            }
            return mask;
          },
          [&](size_t begin, size_t end) {
            for (size_t k = begin; k < end; ++k) ++visited[order.id[k]];
          });
      for (size_t i = 0; i < m->size(); ++i) {
        if (std::abs(e.dot(s.DisplacedPoint(*m, i)) - t) <= w) {
          ASSERT_TRUE(visited[i]) << "round " << round << ", query " << q << ", surfel " << i;
        }
      }
    }
    GrindAbove(*m, s, index, 10,
               [&](size_t i) { return 0.01f * (round + 1) * (m->p_WB[i].z() - 10); });
  }
  EXPECT_GT(pruned, 1000u);
  EXPECT_GT(inner, 20u);
  EXPECT_GT(flat_inner, inner / 2);
}

TEST(SurfelIndex, EachCellsPointsLieWithinItsPlaneBoundAlongAnyDirection) {
  // A sphere (cells of a curved face) ground on its cap between rounds: along random unit
  // directions, no displaced point of a cell reaches farther from its bound's centre than
  // Reach says, and on the cells' nearly flat patches Reach is much less than the plain
  // radius for directions near the normal (what makes the bound worth having).
  const auto m = Build(testing::Sphere(20), 0.5, 0.3);
  SurfelState s = MakeSurfelState(*m);
  SurfelIndex index(*m, s, 2.0);
  std::mt19937 rng(17);
  std::normal_distribution<float> g;
  size_t cells = 0, flat = 0, tight = 0;  // (flat: cells of more than four, as built)
  for (int round = 0; round < 3; ++round) {
    const SurfelIndex::CellOrder order = index.cell_order();
    const float moved = static_cast<float>(index.moved_mm());
    index.ForEachCellWhere(
        [](const SurfelIndex::Box&) { return true; },
        [&](size_t begin, size_t end, const SurfelIndex::PlaneBound& b) {
          ++cells;
          for (int d = 0; d < 8; ++d) {
            Eigen::Vector3f e(g(rng), g(rng), g(rng));
            if (d == 0) e = Eigen::Vector3f(b.n[0], b.n[1], b.n[2]);  // the normal itself
            e.normalize();
            const float dir[3] = {e.x(), e.y(), e.z()};
            const float reach = SurfelIndex::Reach(b, dir, moved);
            const Eigen::Vector3f c(b.c[0], b.c[1], b.c[2]);
            for (size_t k = begin; k < end; ++k) {
              const float along = std::abs(e.dot(s.DisplacedPoint(*m, order.id[k]) - c));
              ASSERT_LE(along, reach) << "round " << round << ", cell at " << begin;
            }
            if (d == 0 && round == 0 && end - begin > 4) {
              ++flat;
              tight += reach < 0.25f * b.r;
            }
          }
        });
    GrindAbove(*m, s, index, 10,
               [&](size_t i) { return 0.01f * (round + 1) * (m->p_WB[i].z() - 10); });
  }
  EXPECT_GT(cells, 1000u);
  EXPECT_GT(tight, flat * 9 / 10);
}

TEST(SurfelIndex, CandidateRangesCoverABruteForceScanAndCarryTheModelInCellOrder) {
  // A sphere: columns of the index hold several layers, so the column table matters.
  const auto m = Build(testing::Sphere(20), 0.5, 0.3);
  SurfelState s = MakeSurfelState(*m);
  SurfelIndex index(*m, s, 2.0);
  std::mt19937 rng(5);
  std::uniform_real_distribution<float> u(-22, 22), size(0.5f, 12);
  std::vector<uint32_t> queried;
  for (int round = 0; round < 3; ++round) {
    const SurfelIndex::CellOrder order = index.cell_order();
    for (int q = 0; q < 200; ++q) {
      const Eigen::Vector3f c(u(rng), u(rng), u(rng));
      const Eigen::Vector3f half(size(rng), size(rng), size(rng));
      std::vector<uint8_t> in(m->size(), 0);
      std::vector<uint32_t> visited;  // in the ranges' order
      size_t visits = 0;
      index.ForEachCandidateRange(c - half, c + half, [&](size_t begin, size_t end) {
        for (size_t k = begin; k < end; ++k) {
          const uint32_t i = order.id[k];
          visited.push_back(i);
          ASSERT_LT(i, m->size());
          // The cell-order copy is the model's own data.
          ASSERT_EQ(order.p_x[k], m->p_WB[i].x());
          ASSERT_EQ(order.p_y[k], m->p_WB[i].y());
          ASSERT_EQ(order.p_z[k], m->p_WB[i].z());
          ASSERT_EQ(order.n_x[k], m->n_W[i].x());
          ASSERT_EQ(order.n_y[k], m->n_W[i].y());
          ASSERT_EQ(order.n_z[k], m->n_W[i].z());
          in[i] = 1;
          ++visits;
        }
      });
      // The same cells as Query, which probes every cell of the box, in its order (the step's
      // local surfels come in this order, whatever the ranges' layout in memory).
      index.Query(c - half, c + half, queried);
      ASSERT_EQ(visits, queried.size());
      ASSERT_EQ(visited, queried);
      for (size_t i = 0; i < m->size(); ++i) {
        const Eigen::Vector3f p = s.DisplacedPoint(*m, i);
        const bool inside =
            (p.array() >= (c - half).array()).all() && (p.array() <= (c + half).array()).all();
        if (inside) {
          ASSERT_TRUE(in[i]) << "round " << round << " surfel " << i;
        }
      }
    }
    // Grind a cap down (past half a cell by the last round): the index rebuilds.
    GrindAbove(*m, s, index, 10, [&](size_t) { return 0.03f * (round + 1); });
  }
  EXPECT_GE(index.rebuilds(), 1);
}

TEST(SurfelIndex, CandidateRangesOfATurnedBoxCoverABruteForceScanAndDropOnlyCellsOutsideIt) {
  // A sphere, ground on its cap between rounds (displaced points move along -n), queried with
  // turned boxes as the contact step makes them: the bounds in W of a box turned any way.
  // Every surfel inside the turned box must be a candidate; the candidates are those of the
  // bounds, in their order, less whole cells; and fewer, for a box turned well off the axes.
  const auto m = Build(testing::Sphere(20), 0.5, 0.3);
  SurfelState s = MakeSurfelState(*m);
  SurfelIndex index(*m, s, 2.0);
  std::mt19937 rng(13);
  std::uniform_real_distribution<float> u(-22, 22), size(0.5f, 10), angle(-3.2f, 3.2f);
  size_t inside_total = 0, fewer = 0;
  for (int round = 0; round < 3; ++round) {
    const SurfelIndex::CellOrder order = index.cell_order();
    for (int q = 0; q < 200; ++q) {
      SurfelIndex::OrientedBox box;
      const Eigen::Vector3f axis = Eigen::Vector3f(u(rng), u(rng), u(rng)).normalized();
      box.R = Eigen::AngleAxisf(angle(rng), axis).toRotationMatrix().transpose();  // rows: axes
      box.centre = Eigen::Vector3f(u(rng), u(rng), u(rng));
      box.half = Eigen::Vector3f(size(rng), size(rng), size(rng));
      const Eigen::Vector3f reach = box.R.transpose().cwiseAbs() * box.half;
      const Eigen::Vector3f lo = box.centre - reach, hi = box.centre + reach;
      std::vector<uint32_t> all, kept;
      index.ForEachCandidateRange(lo, hi, [&](size_t begin, size_t end) {
        for (size_t k = begin; k < end; ++k) all.push_back(order.id[k]);
      });
      std::vector<uint8_t> in(m->size(), 0);
      for (const auto& [begin, end] : index.CandidateRanges(lo, hi, box)) {
        for (size_t k = begin; k < end; ++k) {
          kept.push_back(order.id[k]);
          in[order.id[k]] = 1;
        }
      }
      // A subsequence of the bounds' candidates.
      size_t at = 0;
      for (const uint32_t i : kept) {
        while (at < all.size() && all[at] != i) ++at;
        ASSERT_LT(at, all.size()) << "surfel " << i << " is no candidate of the bounds";
        ++at;
      }
      fewer += kept.size() < all.size();
      for (size_t i = 0; i < m->size(); ++i) {
        const Eigen::Vector3f p = box.R * (s.DisplacedPoint(*m, i) - box.centre);
        if ((p.cwiseAbs().array() <= box.half.array()).all()) {
          ASSERT_TRUE(in[i]) << "round " << round << " query " << q << " surfel " << i;
          ++inside_total;
        }
      }
    }
    GrindAbove(*m, s, index, 10, [&](size_t) { return 0.03f * (round + 1); });
  }
  EXPECT_GT(inside_total, 10000u);
  EXPECT_GT(fewer, 300u);  // of 600 boxes turned at random
}

TEST(SurfelIndex, CandidateRangesFollowPointsGroundAlongNormalsOfAnyTilt) {
  // The index grows a query along each axis by the move times the largest normal component
  // there: none across a flat plate, a little for one tilted by 0.1 mrad (float rounding then
  // matters), fully for a steep one. Plates ground down by up to 0.9 mm (no rebuild at 2 mm
  // cells), then queried with boxes whose faces fall anywhere: every surfel whose displaced
  // point is in a box must be a candidate, against a brute-force scan.
  for (double tilt : {0.0, 1e-4, 0.3}) {
    NurbsSurface plate = testing::Plate(30, 30, 0);
    for (Eigen::Vector3d& c : plate.control_points) c.z() = std::tan(tilt) * c.x() + 500;
    const auto m = Build(plate, 0.25, 0.95);
    SurfelState s = MakeSurfelState(*m);
    SurfelIndex index(*m, s, 2.0);
    std::mt19937 rng(9);
    std::uniform_real_distribution<float> depth(0, 0.9f), u(-2, 32), size(0.3f, 6);
    for (size_t i = 0; i < m->size(); ++i) {
      s.d_mm[i] -= depth(rng);
      index.NoteMove(static_cast<uint32_t>(i), s.d_mm[i]);
    }
    index.Refresh(s);
    ASSERT_EQ(index.rebuilds(), 0) << "tilt " << tilt;
    const SurfelIndex::CellOrder order = index.cell_order();
    size_t found = 0;
    for (int q = 0; q < 300; ++q) {
      const Eigen::Vector3f lo(u(rng), u(rng), static_cast<float>(500 + std::tan(tilt) * 15 - 12));
      const Eigen::Vector3f hi = lo + Eigen::Vector3f(size(rng), size(rng), 24);
      std::vector<uint8_t> in(m->size(), 0);
      index.ForEachCandidateRange(lo, hi, [&](size_t begin, size_t end) {
        for (size_t k = begin; k < end; ++k) in[order.id[k]] = 1;
      });
      for (size_t i = 0; i < m->size(); ++i) {
        const Eigen::Vector3f p = s.DisplacedPoint(*m, i);
        if ((p.array() >= lo.array()).all() && (p.array() <= hi.array()).all()) {
          ASSERT_TRUE(in[i]) << "tilt " << tilt << ", surfel " << i;
          ++found;
        }
      }
    }
    EXPECT_GT(found, 1000u) << "tilt " << tilt;
  }
}

namespace {

// Shepard by definition: every point against every cell, in double. A point within a
// millionth of the radius of a cell's centre belongs to it or not by the gridding's float
// rounding, and with the cut-off its weight is 1 / r^2, not small: such cells are ambiguous and
// left out of the comparison. Returns heights (NaN where masked) and the ambiguous cells.
struct ShepardTruth {
  std::vector<double> height;
  std::vector<uint8_t> ambiguous;
};
ShepardTruth ShepardBruteForce(const std::vector<Eigen::Vector3f>& pts, const ContactGrid& g,
                               double r) {
  ShepardTruth t;
  t.height.assign(static_cast<size_t>(g.nx) * g.ny, NAN);
  t.ambiguous.assign(t.height.size(), 0);
  for (int j = 0; j < g.ny; ++j) {
    for (int i = 0; i < g.nx; ++i) {
      const double cx = g.x0_mm + (i + 0.5) * g.dx_mm, cy = g.y0_mm + (j + 0.5) * g.dy_mm;
      const size_t c = i + static_cast<size_t>(g.nx) * j;
      double ws = 0, zs = 0;
      for (const Eigen::Vector3f& q : pts) {
        const double ddx = q.x() - cx, ddy = q.y() - cy, d = std::sqrt(ddx * ddx + ddy * ddy);
        if (std::abs(d - r) <= 1e-6 * r) t.ambiguous[c] = 1;
        if (!(d <= r)) continue;
        const double w = 1.0 / (d * d + 1e-12);
        ws += w;
        zs += w * q.z();
      }
      if (ws > 0) t.height[c] = zs / ws;
    }
  }
  return t;
}

}  // namespace

TEST(Gridding, ShepardScatterMatchesTheDefinitionOnNarrowWideAndTallStencils) {
  std::mt19937 rng(11);
  std::uniform_real_distribution<float> xy(-9, 9), z(-0.3f, 0.3f);
  std::vector<Eigen::Vector3f> pts;
  for (int k = 0; k < 1500; ++k) pts.emplace_back(xy(rng), xy(rng), z(rng));
  std::vector<float> x, y, zz;
  for (const Eigen::Vector3f& q : pts) {
    x.push_back(q.x());
    y.push_back(q.y());
    zz.push_back(q.z());
  }
  struct Case {
    int nx, ny;
    double radius_mm;
    const char* why;
  };
  // dx = 16 / nx, dy = 14 / ny.
  const Case cases[] = {
      {64, 64, 0.30, "four columns, two or three rows (the step's default shape)"},
      {64, 36, 0.24, "four columns, one or two rows"},
      {40, 20, 0.90, "more than four columns: the general path"},
      {80, 90, 0.38, "four columns, four to six rows"},
  };
  for (const Case& c : cases) {
    ContactGrid g;
    g.nx = c.nx;
    g.ny = c.ny;
    g.dx_mm = 16.0 / c.nx;
    g.dy_mm = 14.0 / c.ny;
    g.x0_mm = -8;
    g.y0_mm = -7;
    const ShepardTruth t = ShepardBruteForce(pts, g, static_cast<float>(c.radius_mm));
    const std::vector<double>& truth = t.height;
    std::vector<float> height(truth.size()), height_soa(truth.size());
    std::vector<uint8_t> mask(truth.size()), mask_soa(truth.size());
    GriddingScratch scratch;
    GridPoints(pts, g, {Gridding::kShepard, c.radius_mm}, scratch, height, mask);
    GridPoints(x, y, zz, g, {Gridding::kShepard, c.radius_mm}, scratch, height_soa, mask_soa);
    int covered = 0, ambiguous = 0;
    double worst = 0;
    for (size_t k = 0; k < truth.size(); ++k) {
      // Both layouts run the same arithmetic in the same order.
      ASSERT_EQ(mask_soa[k], mask[k]);
      ASSERT_EQ(height_soa[k], height[k]);
      if (t.ambiguous[k]) {
        ++ambiguous;
        continue;
      }
      ASSERT_EQ(mask[k], std::isnan(truth[k]) ? 0 : 1) << c.why << ", cell " << k;
      // Float distances and sums against double ones. A point at d from a centre weighs
      // 1 / d^2 to a relative 2 e / d for a float error e of about 1e-6 mm at these
      // coordinates, so the height is good to about 1e-5 mm (a misplaced or missing point is
      // off by 1e-3 to 1e-1 mm).
      if (mask[k]) {
        ASSERT_NEAR(height[k], truth[k], 1e-5) << c.why << ", cell " << k;
        worst = std::max(worst, std::abs(height[k] - truth[k]));
        ++covered;
      }
    }
    std::printf("%s: worst height error %.2g mm, %d ambiguous cells\n", c.why, worst, ambiguous);
    EXPECT_GT(covered, static_cast<int>(truth.size() / 4)) << c.why;
    EXPECT_LT(ambiguous, static_cast<int>(truth.size() / 100)) << c.why;
    // So do the baseline, AVX2 and AVX-512 versions (those this CPU has): the same bits.
    for (VectorIsa cap : {VectorIsa::kBaseline, VectorIsa::kAvx2, VectorIsa::kAvx512}) {
      const VectorIsa before = LimitVectorIsa(cap);
      std::vector<float> height_cap(truth.size());
      std::vector<uint8_t> mask_cap(truth.size());
      GridPoints(x, y, zz, g, {Gridding::kShepard, c.radius_mm}, scratch, height_cap, mask_cap);
      LimitVectorIsa(before);
      for (size_t k = 0; k < truth.size(); ++k) {
        ASSERT_EQ(mask_cap[k], mask[k]) << c.why << ", cap " << static_cast<int>(cap);
        ASSERT_EQ(std::bit_cast<uint32_t>(height_cap[k]), std::bit_cast<uint32_t>(height[k]))
            << c.why << ", cap " << static_cast<int>(cap) << ", cell " << k;
      }
    }
  }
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

// --- the whole contact step on the plate pass ---------------------------------------------

// Two 50 x 50 mm plates side by side, sharing the edge x = 50 as two faces of a part do, sampled
// at spacing_mm (boundary points at half that) under a uniform allowance.
std::shared_ptr<const WorkpieceModel> TwoPlates(double spacing_mm, double allowance_mm) {
  NurbsSurface left = testing::Plate(50, 50), right = testing::Plate(50, 50);
  for (auto& cp : right.control_points) cp.x() += 50;
  const NurbsPatch a(left, "patches[0]"), b(right, "patches[1]");
  const SurfacePatch* patches[] = {&a, &b};
  StockSpec stock;
  stock.uniform_allowance_mm = allowance_mm;
  return BuildWorkpieceModel(std::span(patches, 2), {spacing_mm, spacing_mm / 2}, stock);
}

namespace pass {

struct PassSetup {
  double force_n = 20, feed_mm_s = 10, belt_m_s = 20, spacing_mm = 0.5, step_mm = 0.25;
  ContactModel model = ContactModel::kWinkler;
  double y_mm = 25;         // the pass line; near 0 or 50 the face hangs over the plate's edge
  bool two_plates = false;  // two 50 x 50 mm faces sharing the edge x = 50, not one plate
  double hole_mm = 0;       // > 0: the plate has a round hole of this radius at (50, 25)
  double boundary_interval_mm = 0;  // 0: half the spacing
};

// The 100 x 50 mm plate with a round hole of radius r at (50, 25), trimmed (exact Contains).
class HoledPlate final : public SurfacePatch {
 public:
  explicit HoledPlate(double r) : r_(r) {}
  ParamBox Domain() const override { return {0, 100, 0, 50}; }
  void Evaluate(std::span<const Eigen::Vector2d> uv, std::span<SurfaceFrame> out) const override {
    testing::EvaluateXyPlane(uv, out);
  }
  bool IsTrimmed() const override { return true; }
  bool Contains(double u, double v) const override {
    return (u - 50) * (u - 50) + (v - 25) * (v - 25) >= r_ * r_;
  }
  std::vector<std::vector<Eigen::Vector2d>> BoundaryPolylines(double step) const override {
    std::vector<std::vector<Eigen::Vector2d>> lines;
    const Eigen::Vector2d c[5] = {{0, 0}, {100, 0}, {100, 50}, {0, 50}, {0, 0}};
    for (int k = 0; k < 4; ++k) lines.push_back({c[k], c[k + 1]});
    const int n = static_cast<int>(std::ceil(2 * M_PI * r_ / step));
    std::vector<Eigen::Vector2d> hole;
    for (int k = 0; k <= n; ++k) {
      const double a = -2 * M_PI * k / n;
      hole.emplace_back(50 + r_ * std::cos(a), 25 + r_ * std::sin(a));
    }
    lines.push_back(hole);
    return lines;
  }
  std::string Name() const override { return "holed plate"; }

 private:
  double r_;
};

struct PassResult {
  double removed_mm3 = 0;
  double mid_depth_mm = 0;  // removal at the middle of the pass, on the pass line
  double force_min = 1e9, force_max = 0;
  int no_contact = 0, unconverged = 0;
  // At the middle point: unmasked cells whose centre lies off the part (y < 0 or y > 50), and
  // masked cells whose centre lies on it more than a cell from its edges.
  int cells_off_part = 0, cells_on_part_masked = 0;
  int cells_in_hole_edge_band = 0;  // masked cells on the part more than a cell from the hole
};

const double kCa = 2.5e-5, kKa = 1.0;

std::shared_ptr<const WorkpieceModel> PassModel(const PassSetup& s) {
  if (s.hole_mm > 0) {
    const HoledPlate plate(s.hole_mm);
    const SurfacePatch* p = &plate;
    StockSpec stock;
    stock.uniform_allowance_mm = 0.2;
    return BuildWorkpieceModel(std::span(&p, 1), {s.spacing_mm, s.spacing_mm / 2}, stock);
  }
  if (!s.two_plates) {
    const NurbsPatch patch(testing::Plate(), "patches[0]");
    const SurfacePatch* p = &patch;
    StockSpec stock;
    stock.uniform_allowance_mm = 0.2;
    const double e = s.boundary_interval_mm > 0 ? s.boundary_interval_mm : s.spacing_mm / 2;
    return BuildWorkpieceModel(std::span(&p, 1), {s.spacing_mm, e}, stock);
  }
  return TwoPlates(s.spacing_mm, 0.2);
}

PassResult RunPass(const PassSetup& s, size_t* allocations = nullptr) {
  const auto m = PassModel(s);
  SurfelState state = MakeSurfelState(*m);
  WheelSpec wheel;  // the plate_pass.json wheel
  wheel.radius_mm = 50;
  wheel.width_mm = 25;
  wheel.edge_radius_mm = 3;
  wheel.youngs_modulus_mpa = 10;
  wheel.poisson_ratio = 0.45;
  wheel.rubber_thickness_mm = 20;
  wheel.model = s.model;
  ProcessSpec process;
  process.removal_coefficient_mm2_per_n = kCa;
  process.grit_factor = kKa;
  process.belt_speed_mm_s = 1000 * s.belt_m_s;
  ProcessSimulation sim(*m, state, wheel, process);
  std::vector<PathPoint> path(2);
  for (int k = 0; k < 2; ++k) {
    path[k].p_WC = Eigen::Vector3d(20 + 60 * k, s.y_mm, 0.2);
    path[k].force_n = s.force_n;
    path[k].feed_mm_s = s.feed_mm_s;
  }
  const auto points = Densify(path, {s.step_mm, 0.5});
  PassResult r;
  for (size_t k = 0; k < points.size(); ++k) {
    if (k == 2 && allocations) *allocations = g_allocations.load();
    const bool middle = k == points.size() / 2 && !allocations;  // a trace allocates
    const ContactPointResult c = sim.Step(points[k], static_cast<int>(k), {.trace = middle});
    if (middle) {
      const ContactTrace& t = sim.last_trace();
      const ContactGrid& g = t.grid;
      for (int j = 0; j < g.ny; ++j) {
        for (int i = 0; i < g.nx; ++i) {
          // The contact frame is the workpiece frame moved to the contact point here.
          const double y = points[k].p_WC.y() + g.y0_mm + (j + 0.5) * g.dy_mm;
          const bool mask = t.mask[static_cast<size_t>(g.nx) * j + i] != 0;
          const double x = points[k].p_WC.x() + g.x0_mm + (i + 0.5) * g.dx_mm;
          const bool in_hole = std::hypot(x - 50, y - 25) < s.hole_mm;
          r.cells_off_part += mask && (y < 0 || y > 50 || in_hole);
          r.cells_in_hole_edge_band +=
              !mask && s.hole_mm > 0 && std::hypot(x - 50, y - 25) > s.hole_mm + g.dy_mm;
          r.cells_on_part_masked += !mask && y > g.dy_mm && y < 50 - g.dy_mm;
        }
      }
    }
    r.no_contact += c.no_contact;
    r.unconverged += !c.converged;
    r.force_min = std::min(r.force_min, c.force_n);
    r.force_max = std::max(r.force_max, c.force_n);
  }
  if (allocations) *allocations = g_allocations.load() - *allocations;
  r.removed_mm3 = sim.removed_volume_mm3();
  // The depth at the middle of the pass: the surfels nearest (50, 25).
  double best = 1e9;
  for (size_t i = 0; i < m->size(); ++i) {
    const double dist = (m->p_WB[i] - Eigen::Vector3f(50, 25, 0)).norm();
    if (dist < best) {
      best = dist;
      r.mid_depth_mm = 0.2 - state.d_mm[i];
    }
  }
  return r;
}

}  // namespace pass

TEST(Process, TheVectorVersionsGiveThePlatePassBitForBit) {
  // The step's localisation, gridding and removal scan under each cap (those this CPU has):
  // the removed volume is a sum over every lowered surfel, so one differing bit shows.
  pass::PassSetup s;
  s.spacing_mm = 0.25;  // surfels as dense as the grid's cells: the four-column scatter
  double best = 0;
  for (VectorIsa cap : {VectorIsa::kAvx512, VectorIsa::kAvx2, VectorIsa::kBaseline}) {
    const VectorIsa before = LimitVectorIsa(cap);
    const pass::PassResult r = pass::RunPass(s);
    LimitVectorIsa(before);
    if (cap == VectorIsa::kAvx512) {
      best = r.removed_mm3;
      ASSERT_NEAR(best, 60, 1);
    } else {
      EXPECT_EQ(std::bit_cast<uint64_t>(r.removed_mm3), std::bit_cast<uint64_t>(best))
          << "cap " << static_cast<int>(cap) << ": " << r.removed_mm3 << " against " << best;
    }
  }
}

// Runs grind(simulation, cap) on a fresh state of m under each vector cap (those this CPU has,
// the others run the best it has) and expects every surfel's displacement to be the same bits
// under each as under the first.
template <class Grind>
void ExpectTheSameDisplacementsUnderEveryCap(const WorkpieceModel& m, const WheelSpec& wheel,
                                             const ProcessSpec& process, Grind grind) {
  std::vector<float> first;
  double first_volume = 0;
  for (VectorIsa cap : {VectorIsa::kAvx512, VectorIsa::kAvx2, VectorIsa::kBaseline}) {
    const VectorIsa before = LimitVectorIsa(cap);
    SurfelState state = MakeSurfelState(m);
    ProcessSimulation sim(m, state, wheel, process);
    grind(sim, static_cast<int>(cap));
    LimitVectorIsa(before);
    if (first.empty()) {
      first.assign(state.d_mm.begin(), state.d_mm.end());
      first_volume = sim.removed_volume_mm3();
      continue;
    }
    size_t differ = 0;
    for (size_t i = 0; i < first.size(); ++i) {
      differ += std::bit_cast<uint32_t>(first[i]) != std::bit_cast<uint32_t>(state.d_mm[i]);
    }
    EXPECT_EQ(differ, 0u) << "cap " << static_cast<int>(cap);
    // The removed volume too: each step's sums take their entries in the same order.
    EXPECT_EQ(std::bit_cast<uint64_t>(sim.removed_volume_mm3()),
              std::bit_cast<uint64_t>(first_volume))
        << "cap " << static_cast<int>(cap);
  }
}

TEST(Process, TheVectorVersionsGrindACurvedPartWithATurningFrameBitForBit) {
  // Half a cylinder ground round its axis, the contact frame turning with the normal (as the
  // curved-part benchmark): the index's cells cut the surfel rows at a slant, so the lowering's
  // rows are short and out of step (fours and single entries more than eights), and the
  // scan's windows and gathers and the scatter's window moves see turned rows. Every
  // displacement and the removed volume must be the same bits under each cap.
  const auto m = Build(testing::HalfCylinder(80, 40), 0.25, 0.2);
  WheelSpec wheel;
  wheel.model = ContactModel::kWinkler;
  std::vector<PathPoint> path;
  for (int step = 0; step <= 30; ++step) {
    const double phi = (-15.0 + step) * std::numbers::pi / 180;
    const Eigen::Vector3d n(std::cos(phi), std::sin(phi), 0);
    Eigen::Matrix3d R_WC;
    R_WC.col(0) = Eigen::Vector3d::UnitZ().cross(n);
    R_WC.col(1) = Eigen::Vector3d::UnitZ();
    R_WC.col(2) = n;
    PathPoint a;
    a.p_WC = 80.2 * n + Eigen::Vector3d(0, 0, 20);
    a.q_WC = Eigen::Quaterniond(R_WC);
    a.force_n = 20;
    path.push_back(a);
  }
  const auto points = Densify(path, {0.25, 0.5});
  ExpectTheSameDisplacementsUnderEveryCap(
      *m, wheel, ProcessSpec{}, [&](ProcessSimulation& sim, int cap) {
        for (size_t k = 0; k < points.size(); ++k) sim.Step(points[k], static_cast<int>(k));
        EXPECT_GT(sim.removed_volume_mm3(), 1.0) << "cap " << cap;
      });
}

TEST(Process, TheVectorVersionsReadTheRemovalGridsEdgesBitForBit) {
  // A grid shorter than the contact and a face without rounded edges, the wheel set 0.1 mm into
  // the stock: every cell removes, the edge cells too, so surfels within half a cell of the
  // grid's ends read its clamped edges (the 16-lane scan from a padded copy). Every surfel's
  // displacement must be the same bits under each cap.
  const auto m = Build(testing::Plate(), 0.25, 0.2);
  WheelSpec wheel;
  wheel.model = ContactModel::kWinkler;
  wheel.edge_radius_mm = 0;
  ProcessSpec process;
  process.half_length_mm = 2;
  std::vector<PathPoint> path(2);
  for (int k = 0; k < 2; ++k) {
    path[k].p_WC = Eigen::Vector3d(30 + 40 * k, 25, 0.2);
    path[k].force_control = false;
    path[k].infeed_mm = 0.1;
  }
  const auto points = Densify(path, {0.25, 0.5});
  ExpectTheSameDisplacementsUnderEveryCap(*m, wheel, process, [&](ProcessSimulation& sim, int cap) {
    int edge_cells_removing = 0;
    for (size_t k = 0; k < points.size(); ++k) {
      sim.Step(points[k], static_cast<int>(k), {.trace = k == points.size() / 2});
      if (k != points.size() / 2) continue;
      const ContactTrace& t = sim.last_trace();
      for (int j = 0; j < t.grid.ny; ++j) {
        for (int i = 0; i < t.grid.nx; ++i) {
          const bool edge = i == 0 || j == 0 || i == t.grid.nx - 1 || j == t.grid.ny - 1;
          edge_cells_removing += edge && t.removal_mm[i + static_cast<size_t>(t.grid.nx) * j] > 0;
        }
      }
    }
    EXPECT_EQ(edge_cells_removing, 2 * (64 + 64) - 4) << "cap " << cap;
  });
}

TEST(Process, TheVectorVersionsLowerTheSameBitsUnderATurnedWheel) {
  // The 16-lane scan reads the removal of sixteen surfels from three grid rows when they fit
  // (two surfel rows of an index cell lie across the grid's rows), else by gathers. Turned
  // 35 degrees about its normal, the wheel's grid runs across the surfel rows: a row of eight
  // surfels spans three grid rows, so the gathers serve; the plate pass above, with the grid
  // along the rows, takes the row reads. Every surfel's displacement must be the same bits
  // under each cap.
  const auto m = Build(testing::Plate(), 0.25, 0.2);
  WheelSpec wheel;
  wheel.model = ContactModel::kWinkler;
  std::vector<PathPoint> path(2);
  const Eigen::Quaterniond turned(
      Eigen::AngleAxisd(35 * std::numbers::pi / 180, Eigen::Vector3d::UnitZ()));
  for (int k = 0; k < 2; ++k) {
    path[k].p_WC = Eigen::Vector3d(30 + 40 * k, 20 + 10 * k, 0.2);
    path[k].q_WC = turned;
    path[k].force_n = 20;
  }
  const auto points = Densify(path, {0.25, 0.5});
  ExpectTheSameDisplacementsUnderEveryCap(
      *m, wheel, ProcessSpec{}, [&](ProcessSimulation& sim, int cap) {
        for (size_t k = 0; k < points.size(); ++k) {
          sim.Step(points[k], static_cast<int>(k));
        }
        EXPECT_GT(sim.removed_volume_mm3(), 1.0) << "cap " << cap;
      });
}

TEST(Process, TheIndexKeepsTheDisplacementsInCellOrderAsTheStepsLowerThem) {
  // The localisation streams each surfel's displacement from the index's cell order, which the
  // steps lower along with the state's: after every pass, and across the rebuild that deep
  // grinding brings (moves past half a cell: 2 mm here), the two are the same bits.
  const auto m = Build(testing::Plate(), 0.5, 0.2);
  SurfelState state = MakeSurfelState(*m);
  WheelSpec wheel;
  wheel.model = ContactModel::kWinkler;
  ProcessSpec process;
  process.removal_coefficient_mm2_per_n = 5e-4;  // twenty times the default: 0.8 mm a pass
  ProcessSimulation sim(*m, state, wheel, process);
  std::vector<PathPoint> path(2);
  for (int k = 0; k < 2; ++k) {
    path[k].p_WC = Eigen::Vector3d(20 + 60 * k, 25, 0.2);
    path[k].force_n = 20;
  }
  const auto points = Densify(path, {0.5, 0.5});
  for (int pass = 0; pass < 4; ++pass) {
    for (size_t k = 0; k < points.size(); ++k) sim.Step(points[k], static_cast<int>(k));
    const SurfelIndex::CellOrder order = sim.index().cell_order();
    size_t lowered = 0;
    for (size_t k = 0; k < m->size(); ++k) {
      const uint32_t i = order.id[k];
      ASSERT_EQ(std::bit_cast<uint32_t>(order.d[k]), std::bit_cast<uint32_t>(state.d_mm[i]))
          << "pass " << pass << " surfel " << i;
      lowered += state.d_mm[i] < m->d0_mm[i];
    }
    EXPECT_GT(lowered, 1000u);
  }
  EXPECT_GE(sim.index().rebuilds(), 1);
}

TEST(Process, PlatePassRemovesHammannsVolume) {
  // Hammann integrated over a straight pass at constant force: V = C_A K_A k_t V_b F L / V_w.
  const pass::PassSetup s;
  const pass::PassResult r = pass::RunPass(s);
  EXPECT_EQ(r.no_contact, 0);
  EXPECT_EQ(r.unconverged, 0);
  EXPECT_NEAR(r.force_min, s.force_n, 1e-6 * s.force_n);
  EXPECT_NEAR(r.force_max, s.force_n, 1e-6 * s.force_n);
  const double expected =
      pass::kCa * pass::kKa * 1.0 * 1000 * s.belt_m_s * s.force_n * 60.0 / s.feed_mm_s;
  EXPECT_NEAR(r.removed_mm3, expected, 0.01 * expected);
}

TEST(Process, AFaceOverTheEdgeRemovesHammannsVolumeAndGridsNothingBeyondIt) {
  // The face half over the plate's edge (y = 0), three quarters (y = -6.25), a quarter
  // (y = 6.25): the part carries the whole force, so the volume is Hammann's still. The cells
  // the gridding radius reaches past the edge hold no material: masked, not extrapolated from
  // the edge's points (which carried part of the force and lost its removal: -4 to -6 %).
  for (ContactModel model : {ContactModel::kWinkler, ContactModel::kElasticLayer}) {
    for (double y : {0.0, -6.25, 6.25}) {
      pass::PassSetup s;
      s.model = model;
      s.spacing_mm = 0.25;
      s.y_mm = y;
      const pass::PassResult r = pass::RunPass(s);
      const double expected =
          pass::kCa * pass::kKa * 1.0 * 1000 * s.belt_m_s * s.force_n * 60.0 / s.feed_mm_s;
      // Cells count whole where their centre is on the part: up to half a cell (0.2 mm) of
      // the 6 to 19 mm of face on the part too much or too little.
      EXPECT_NEAR(r.removed_mm3, expected, 0.02 * expected)
          << "model " << static_cast<int>(model) << ", y " << y;
      EXPECT_EQ(r.cells_off_part, 0) << "model " << static_cast<int>(model) << ", y " << y;
      EXPECT_EQ(r.cells_on_part_masked, 0) << "model " << static_cast<int>(model) << ", y " << y;
      EXPECT_EQ(r.no_contact, 0);
    }
  }
  // With boundary points a spacing apart, all of them fall on grid samples and none is
  // inserted: the grid surfels along the plate's edge are its edge.
  pass::PassSetup s;
  s.spacing_mm = 0.25;
  s.boundary_interval_mm = 0.25;
  s.y_mm = 0;
  const pass::PassResult r = pass::RunPass(s);
  const double expected =
      pass::kCa * pass::kKa * 1.0 * 1000 * s.belt_m_s * s.force_n * 60.0 / s.feed_mm_s;
  EXPECT_NEAR(r.removed_mm3, expected, 0.02 * expected);
  EXPECT_EQ(r.cells_off_part, 0);
  EXPECT_EQ(r.cells_on_part_masked, 0);
}

TEST(Process, APassOverAHoleRemovesHammannsVolumeAndGridsNothingInIt) {
  // The plate with a hole of radius 6 mm in the pass's path: the material around it carries the
  // force, and the cells over the hole hold no material (at the middle point the wheel's centre
  // is over the hole's centre).
  for (ContactModel model : {ContactModel::kWinkler, ContactModel::kElasticLayer}) {
    pass::PassSetup s;
    s.model = model;
    s.spacing_mm = 0.25;
    s.hole_mm = 6;
    const pass::PassResult r = pass::RunPass(s);
    const double expected =
        pass::kCa * pass::kKa * 1.0 * 1000 * s.belt_m_s * s.force_n * 60.0 / s.feed_mm_s;
    EXPECT_NEAR(r.removed_mm3, expected, 0.02 * expected) << "model " << static_cast<int>(model);
    EXPECT_EQ(r.cells_off_part, 0) << "model " << static_cast<int>(model);
    EXPECT_EQ(r.cells_in_hole_edge_band, 0) << "model " << static_cast<int>(model);
    EXPECT_EQ(r.no_contact, 0);
  }
}

TEST(Process, ASeamBetweenTwoFacesIsNoEdge) {
  // Two faces sharing the edge x = 50: the pass across it grids the seam's cells and removes
  // Hammann's volume, as on one plate.
  pass::PassSetup s;
  s.spacing_mm = 0.25;
  s.two_plates = true;
  const pass::PassResult r = pass::RunPass(s);
  const double expected =
      pass::kCa * pass::kKa * 1.0 * 1000 * s.belt_m_s * s.force_n * 60.0 / s.feed_mm_s;
  EXPECT_NEAR(r.removed_mm3, expected, 0.01 * expected);
  EXPECT_EQ(r.cells_on_part_masked, 0);
}

TEST(Process, DepthRisesWithForceAndBeltSpeedAndFallsWithFeed) {
  const pass::PassSetup base;
  const double d0 = pass::RunPass(base).mid_depth_mm;
  pass::PassSetup s = base;
  s.force_n = 40;
  EXPECT_GT(pass::RunPass(s).mid_depth_mm, 1.2 * d0);
  s = base;
  s.belt_m_s = 30;
  EXPECT_NEAR(pass::RunPass(s).mid_depth_mm, 1.5 * d0, 0.02 * d0);  // linear in V_b
  s = base;
  s.feed_mm_s = 20;
  EXPECT_NEAR(pass::RunPass(s).mid_depth_mm, 0.5 * d0, 0.02 * d0);  // inverse in V_w
}

TEST(Process, HalvingTheStepAndTheSpacingChangesTheDepthByLessThanOnePercent) {
  pass::PassSetup s;
  s.spacing_mm = 0.5;
  s.step_mm = 0.5;
  const double coarse = pass::RunPass(s).mid_depth_mm;
  s.spacing_mm = 0.25;
  s.step_mm = 0.25;
  const double fine = pass::RunPass(s).mid_depth_mm;
  EXPECT_GT(fine, 0);
  EXPECT_NEAR(coarse, fine, 0.01 * fine);
}

TEST(Process, SteppingAContactPointAllocatesNothing) {
  size_t allocations = 0;
  pass::PassSetup s;
  pass::RunPass(s, &allocations);
  EXPECT_EQ(allocations, 0u);
}

namespace {

// A cylinder of radius r along x (x in [0, length]), its top line at z = r: the half facing +z.
NurbsSurface CylinderAlongX(double r, double length) {
  const testing::Arc a = testing::CircleArc(r, 2, 0);  // from +x around to -x in the (y, z) plane
  NurbsSurface s;
  s.degree_u = 1;
  s.degree_v = 2;
  s.count_u = 2;
  s.count_v = static_cast<int>(a.points.size());
  s.knots_u = {0, 0, 1, 1};
  s.knots_v = a.knots;
  for (size_t j = 0; j < a.points.size(); ++j) {
    for (double x : {0.0, length}) {
      // The arc's (x, y) become (y, z): from (r, 0) over (0, r) to (-r, 0).
      s.control_points.emplace_back(x, a.points[j].x(), a.points[j].y());
      s.weights.push_back(a.weights[j]);
    }
  }
  s.reverse_normal = false;
  return s;
}

}  // namespace

// Returns the largest deviation of the cross-profile from the closed form, relative to its peak.
double CrossProfileDeviation(Gridding gridding) {
  // A wheel of R = 50 on a cylinder of radius 50 across it: the gap is (x^2 + y^2) / (2 * 50), a
  // circular paraboloid, so the pressure is Hertz's p0 sqrt(1 - r^2/a^2). A straight pass at feed
  // V_w removes depth(y) = C_A K_A V_b / V_w * integral p dx = C V_b / V_w * p0 (pi / 2) (a^2 -
  // y^2) / a.
  const double R = 50, F = 20, E = 10, nu = 0.45, feed = 10, vb = 20000, ca = 2.5e-7;
  NurbsSurface cyl = CylinderAlongX(R, 100);
  // Make sure the normal points out of the cylinder (+z on the top line).
  {
    const SurfaceDerivatives d = EvaluateNurbs(cyl, 0.5, 0.5);
    if (d.du.cross(d.dv).z() < 0) cyl.reverse_normal = true;
  }
  const auto m = Build(cyl, 0.2, 0.2);
  SurfelState state = MakeSurfelState(*m);
  WheelSpec wheel;
  wheel.radius_mm = R;
  wheel.width_mm = 25;
  wheel.edge_radius_mm = 3;
  wheel.youngs_modulus_mpa = E;
  wheel.poisson_ratio = nu;
  wheel.model = ContactModel::kHalfSpace;
  ProcessSpec process;
  process.removal_coefficient_mm2_per_n = ca;  // tiny: the pass must not change the geometry
  process.belt_speed_mm_s = vb;
  process.grid_nx = 96;
  process.grid_ny = 96;
  process.gridding = gridding;
  process.half_length_mm = 8;
  ProcessSimulation sim(*m, state, wheel, process);
  std::vector<PathPoint> path(2);
  for (int k = 0; k < 2; ++k) {
    path[k].p_WC = Eigen::Vector3d(38 + 24 * k, 0, R + 0.2);
    path[k].force_n = F;
    path[k].feed_mm_s = feed;
  }
  for (const ContactPoint& cp : Densify(path, {0.2, 0.5})) sim.Step(cp, 0);
  sim.FlushNormals();
  const double es = E / (1 - nu * nu);
  const double a = std::cbrt(3 * F * R / (4 * es));  // the gap is (x^2 + y^2) / 2R: a sphere of R
  const double p0 = 3 * F / (2 * M_PI * a * a);
  const double k = ca * vb / feed;
  // Compare the profile across the pass at x = 50, on the surfels nearest that section.
  double worst = 0;
  int compared = 0;
  for (size_t i = 0; i < m->size(); ++i) {
    const Eigen::Vector3f p = m->p_WB[i];
    if (std::abs(p.x() - 50) > 0.11 || p.z() < 0) continue;
    const double y = p.y();
    if (std::abs(y) > 0.8 * a) continue;
    const double depth = 0.2 - state.d_mm[i];
    const double expected = k * p0 * M_PI / 2 * (a * a - y * y) / a;
    worst = std::max(worst, std::abs(depth - expected) / (k * p0 * M_PI / 2 * a));
    ++compared;
  }
  EXPECT_GT(compared, 10);
  return worst;
}

TEST(Process, CrossProfileOfAParaboloidContactMatchesHertzTimesHammann) {
  // Kriging (an exact interpolator with a linear variogram) follows the curved surface closely.
  EXPECT_LT(CrossProfileDeviation(Gridding::kKriging), 0.03);
  // Shepard's weights flatten the gridded height around each surfel (IDW's flat spots), and the
  // stiff contact turns that stair into a ripple of a few percent across the pass.
  EXPECT_LT(CrossProfileDeviation(Gridding::kShepard), 0.08);
}

// A box [x0, x1] x [y0, y1] x [z0, z1] as 12 triangles.
TriangleMesh Box(double x0, double x1, double y0, double y1, double z0, double z1) {
  TriangleMesh m;
  for (int k = 0; k < 8; ++k) {
    m.vertices_mm.emplace_back(k & 1 ? x1 : x0, k & 2 ? y1 : y0, k & 4 ? z1 : z0);
  }
  m.triangles = {{0, 1, 3}, {0, 3, 2}, {4, 6, 7}, {4, 7, 5}, {0, 4, 5}, {0, 5, 1},
                 {2, 3, 7}, {2, 7, 6}, {0, 2, 6}, {0, 6, 4}, {1, 5, 7}, {1, 7, 3}};
  return m;
}

TEST(FixtureCheck, FindsAClampInsideTheWheelAndNothingBesideIt) {
  WheelSpec wheel;  // R 50, width 25
  // The wheel on the plate at x = 80 (contact at z = 0.2, pressed 0.1 mm in: centre at z = 50.1)
  // reaches x = 80 +- sqrt(50^2 - 45.1^2) = 80 +- 21.6 mm at the height z = 5 of a clamp's top.
  const TriangleMesh fixtures[] = {Box(105, 115, 20, 30, 0, 5), Box(85, 95, 20, 30, 0, 5),
                                   Box(85, 95, 40, 50, 0, 5)};
  const Eigen::Quaterniond q = Eigen::Quaterniond::Identity();
  const FixtureCheck near_only(std::span(fixtures + 1, 1), 1.0);
  const FixtureCheck far_only(std::span(fixtures, 1), 1.0);
  const FixtureCheck beside_only(std::span(fixtures + 2, 1), 1.0);
  EXPECT_GT(near_only.Check(q, {80, 25, 0.2}, wheel, 0.1).points, 0);
  EXPECT_EQ(far_only.Check(q, {80, 25, 0.2}, wheel, 0.1).points, 0);  // starts past 101.6
  EXPECT_EQ(beside_only.Check(q, {80, 25, 0.2}, wheel, 0.1).points,
            0);  // y 40..50: beside the face
  const FixtureCheck all(fixtures, 1.0);
  const FixtureCheck::Hit hit = all.Check(q, {80, 25, 0.2}, wheel, 0.1);
  EXPECT_EQ(hit.fixture, 1);
}

TEST(Process, RunProgramReportsOnlineProgressAndStopsWhenAsked) {
  const auto m = Build(testing::Plate(), 0.5, 0.2);
  SurfelState state = MakeSurfelState(*m);
  WheelSpec wheel;
  wheel.model = ContactModel::kWinkler;
  ProcessSimulation sim(*m, state, wheel, ProcessSpec{});
  std::vector<PathPoint> path(2);
  for (int k = 0; k < 2; ++k) {
    path[k].p_WC = Eigen::Vector3d(20 + 60 * k, 25, 0.2);
    path[k].force_n = 20;
  }
  const auto points = Densify(path, {0.25, 0.5});
  ASSERT_EQ(points.size(), 241u);
  RunOptions run;
  run.band = {-0.02, 0.02};
  run.progress_every = 50;
  std::vector<ProgramProgress> seen;
  run.on_progress = [&](const ProgramProgress& p) {
    seen.push_back(p);
    return p.done < 150;  // cancel at the first report past 150 points
  };
  const auto results = RunProgram(sim, points, run);
  ASSERT_EQ(seen.size(), 3u);  // after 50, 100 and 150 points
  EXPECT_EQ(results.size(), 150u);
  for (size_t k = 0; k < seen.size(); ++k) {
    EXPECT_EQ(seen[k].done, 50 * (k + 1));
    EXPECT_EQ(seen[k].total, 241u);
    if (k > 0) {
      EXPECT_GT(seen[k].removed_volume_mm3, seen[k - 1].removed_volume_mm3);
    }
    // The online assessment sees the groove: the minimum error falls below the allowance.
    EXPECT_LT(seen[k].assessment.min_mm, 0.2);
  }
}

TEST(Process, MaterialPressedPastTheGridsEndIsOffTheGridNotACollision) {
  // Position control with the contact plane 3 mm below the stock surface: material stands up
  // to 3 mm into the wheel, deeper than the default search depth below the plane.
  const auto m = Build(testing::Plate(), 0.5, 0.2);
  SurfelState state = MakeSurfelState(*m);
  WheelSpec wheel;
  wheel.model = ContactModel::kWinkler;
  ProcessSimulation sim(*m, state, wheel, ProcessSpec{});
  ContactPoint cp;
  cp.p_WC = Eigen::Vector3d(50, 25, 0.2 - 3.0);
  cp.force_control = false;
  cp.infeed_mm = 0;
  cp.dwell_s = 0;  // measure only
  const ContactPointResult r = sim.Step(cp, 0);
  // Winkler: p = k max(I, 0) per cell, I = 3 - gap(x, y) over the contact grid.
  const double k =
      wheel.youngs_modulus_mpa * (1 - wheel.poisson_ratio) /
      ((1 + wheel.poisson_ratio) * (1 - 2 * wheel.poisson_ratio) * wheel.rubber_thickness_mm);
  const ContactGrid& g = sim.last_trace().grid;
  double expected = 0;
  for (int j = 0; j < g.ny; ++j) {
    for (int i = 0; i < g.nx; ++i) {
      const double gap =
          WheelGap(wheel, g.x0_mm + (i + 0.5) * g.dx_mm, g.y0_mm + (j + 0.5) * g.dy_mm);
      expected += k * std::max(0.0, 3.0 - gap) * g.cell_area_mm2();
    }
  }
  EXPECT_NEAR(r.force_n, expected, 1e-3 * expected);
  // The cylinder holds material beyond the grid's length (|x| > 7.1 mm up to 17 mm), 3 mm deep
  // at most: in the 20 mm rubber, so no collision, but a contact longer than the grid. Exactly
  // the surfels there, by a brute-force count over the whole part.
  int off_grid = 0;
  for (size_t i = 0; i < m->size(); ++i) {
    const Eigen::Vector3d q = state.DisplacedPoint(*m, i).cast<double>() - cp.p_WC;
    const double depth = q.z() - WheelGap(wheel, q.x(), q.y());
    off_grid += std::abs(q.x()) > -g.x0_mm + 1e-3 && depth > 2e-3;
  }
  EXPECT_GT(off_grid, 1000);
  EXPECT_NEAR(r.off_grid_surfels, off_grid, 0.002 * off_grid);
  EXPECT_EQ(r.collision_surfels, 0);
}

TEST(Process, OnACurvedPartTheTurnedWheelFindsWhatIsOffTheGridAsABruteForceCountDoes) {
  // Half a cylinder (radius 80 mm, axis along z), the contact frame turned with the normal at
  // 30 degrees round it, the contact plane 2 mm below the stock: material stands in the wheel
  // past the grid's ends, all within the rubber. The wheel-body check finds it through the
  // index's hierarchy, with the turned frame's loose boxes and the cells' plane bounds: exactly
  // the surfels a brute-force count over the whole part finds, under every vector cap.
  const auto m = Build(testing::HalfCylinder(80, 100), 0.4, 0.2);
  WheelSpec wheel;
  wheel.model = ContactModel::kWinkler;
  const double phi = 30 * std::numbers::pi / 180;
  const Eigen::Vector3d n(std::cos(phi), std::sin(phi), 0);
  Eigen::Matrix3d R_WC;
  R_WC.col(0) = Eigen::Vector3d::UnitZ().cross(n);
  R_WC.col(1) = Eigen::Vector3d::UnitZ();
  R_WC.col(2) = n;
  ContactPoint cp;
  cp.p_WC = (80.2 - 2.0) * n + Eigen::Vector3d(0, 0, 50);
  cp.q_WC = Eigen::Quaterniond(R_WC);
  cp.force_control = false;
  cp.infeed_mm = 0;
  cp.dwell_s = 0;  // measure only
  for (VectorIsa cap : {VectorIsa::kAvx512, VectorIsa::kAvx2, VectorIsa::kBaseline}) {
    SCOPED_TRACE(static_cast<int>(cap));
    const VectorIsa before = LimitVectorIsa(cap);
    SurfelState state = MakeSurfelState(*m);
    ProcessSimulation sim(*m, state, wheel, ProcessSpec{});
    const ContactPointResult r = sim.Step(cp, 0);
    LimitVectorIsa(before);
    const ContactGrid& g = sim.last_trace().grid;
    const Eigen::Matrix3d R_CW = R_WC.transpose();
    int off_grid = 0, hub = 0;
    for (size_t i = 0; i < m->size(); ++i) {
      const Eigen::Vector3d q = R_CW * (state.DisplacedPoint(*m, i).cast<double>() - cp.p_WC);
      const double depth = q.z() - WheelGap(wheel, q.x(), q.y());
      off_grid += std::abs(q.x()) > -g.x0_mm + 1e-3 && depth > 2e-3;
      hub += depth > wheel.rubber_thickness_mm;
    }
    EXPECT_GT(off_grid, 300);
    EXPECT_EQ(hub, 0);
    EXPECT_NEAR(r.off_grid_surfels, off_grid, 0.002 * off_grid);
    EXPECT_EQ(r.collision_surfels, 0);
  }
}

// Brute force, over every surfel: how many are inside the wheel at this pose and approach,
// deeper than its rubber (the hub).
int SurfelsInTheHub(const WorkpieceModel& m, const SurfelState& state, const WheelSpec& wheel,
                    const ContactPoint& cp, double approach_mm) {
  const Eigen::Matrix3d R_CW = cp.q_WC.toRotationMatrix().transpose();
  int n = 0;
  for (size_t i = 0; i < m.size(); ++i) {
    const Eigen::Vector3d q = R_CW * (state.DisplacedPoint(m, i).cast<double>() - cp.p_WC);
    n += q.z() + approach_mm - WheelGap(wheel, q.x(), q.y()) > wheel.rubber_thickness_mm;
  }
  return n;
}

void FindTheWheelInsideThePart() {
  const auto m = Build(testing::Plate(), 0.5, 0.2);
  SurfelState state = MakeSurfelState(*m);
  WheelSpec wheel;
  wheel.model = ContactModel::kWinkler;
  ProcessSimulation sim(*m, state, wheel, ProcessSpec{});
  ContactPoint below;
  below.p_WC = Eigen::Vector3d(50, 25, 0.2 - 30.1);
  below.dwell_s = 0;
  for (const bool force_control : {false, true}) {
    below.force_control = force_control;
    below.force_n = 20;
    const ContactPointResult r = sim.Step(below, 0);
    const int hub = SurfelsInTheHub(*m, state, wheel, below, 0.0);
    EXPECT_GT(hub, 5000);  // |x - 50| <= 30 mm across the 25 mm width, at 0.5 mm spacing
    EXPECT_TRUE(r.no_contact);
    EXPECT_NEAR(r.collision_surfels, hub, 0.002 * hub) << "force control " << force_control;
  }
  // Turned: the plate stands in the wheel's disc, its normal across the wheel's axis. The hub
  // material at most 0.5 mm deeper than the rubber lies in the step's search box, where only
  // material facing the wheel is judged, so a few of the brute-force count may be missed.
  ContactPoint turned;
  turned.p_WC = Eigen::Vector3d(50, 25.1, 0.2);
  turned.q_WC = Eigen::Quaterniond(Eigen::AngleAxisd(M_PI / 2, Eigen::Vector3d::UnitX()));
  turned.force_control = false;
  turned.dwell_s = 0;
  const ContactPointResult r = sim.Step(turned, 1);
  const int hub = SurfelsInTheHub(*m, state, wheel, turned, 0.0);
  EXPECT_GT(hub, 500);
  EXPECT_GE(r.collision_surfels, 0.95 * hub);
  EXPECT_EQ(state.d_mm, MakeSurfelState(*m).d_mm);  // measured only (no dwell): nothing removed
}

TEST(Process, FindsTheWheelInsideThePartWhereverItIs) {
  // Poses a programmer gets wrong: the contact 30.1 mm below the stock (the plate runs through
  // the hub), under position and force control, and the wheel turned 90 degrees about the belt
  // direction (its disc slicing the plate). None of that material is under the wheel's face,
  // so the step finds nothing to press on, yet the wheel is in the part: collisions, as many as
  // a brute-force count of the surfels in the hub. Under each vector cap (the wheel body's
  // preselection has an AVX-512 and a scalar version, its node test an AVX2 and a baseline one).
  for (VectorIsa cap : {VectorIsa::kAvx512, VectorIsa::kAvx2, VectorIsa::kBaseline}) {
    SCOPED_TRACE(static_cast<int>(cap));
    const VectorIsa before = LimitVectorIsa(cap);
    FindTheWheelInsideThePart();
    LimitVectorIsa(before);
  }
}

TEST(ProblemRegions, ARegionRunsOnAcrossTheSeamOfTwoPatches) {
  // Two plates side by side, sharing the edge x = 50 (as two faces of a part do), and two
  // undercut areas: the rectangle [40, 60] x [20, 30] across the seam, and [80, 90] x [5, 10]
  // on the second plate alone. Two regions, the first of 200 mm^2 centred on (50, 25): the seam
  // must not cut it in two.
  const auto m = TwoPlates(0.5, 0.01);
  SurfelState state = MakeSurfelState(*m);
  auto in = [](const Eigen::Vector3f& p, double x0, double x1, double y0, double y1) {
    return p.x() >= x0 && p.x() <= x1 && p.y() >= y0 && p.y() <= y1;
  };
  double area_a = 0, area_b = 0;  // of the surfels in each rectangle
  for (size_t i = 0; i < m->size(); ++i) {
    const Eigen::Vector3f& p = m->p_WB[i];
    const bool is_a = in(p, 40, 60, 20, 30), is_b = in(p, 80, 90, 5, 10);
    if (is_a || is_b) state.d_mm[i] = 0.2f;
    area_a += is_a ? m->area_mm2[i] : 0.0;
    area_b += is_b ? m->area_mm2[i] : 0.0;
  }
  EXPECT_NEAR(area_a, 200, 20);  // the rectangles' areas, give or take a row of surfels
  EXPECT_NEAR(area_b, 50, 10);
  const std::vector<int32_t> never(m->size(), -1);
  const auto regions = FindProblemRegions(*m, state, {-0.05, 0.05}, {}, never, never);
  ASSERT_EQ(regions.size(), 2u);
  EXPECT_EQ(regions[0].kind, ErrorClass::kUndercut);
  EXPECT_NEAR(regions[0].area_mm2, area_a, 1e-6 * area_a);  // all of it, both sides of the seam
  EXPECT_NEAR(regions[0].centroid_mm.x(), 50, 0.3);
  EXPECT_NEAR(regions[0].centroid_mm.y(), 25, 0.3);
  EXPECT_NEAR(regions[1].area_mm2, area_b, 1e-6 * area_b);
}

TEST(Process, ATiltedWheelPressesPastTheGridButCollidesWithNothing) {
  // The wheel tilted 10 degrees about the belt direction on a flat plate, pressed with 20 N: its
  // edge digs in. With sharp edges (edge radius 0) the contact is longer than the default grid
  // (2 x 7.1 mm): that is no collision (the material is in the rubber), but the grid does not
  // cover the contact, so it is off the grid, as many surfels as a brute-force count against
  // the wheel's profile finds. A grid 2 x 12 mm long covers it, and then nothing is off the
  // grid. The default 3 mm edge radius rounds the edge off: then the contact stays on the
  // default grid (the plain cylinder would put 30 surfels past its ends).
  const auto m = Build(testing::Plate(), 0.5, 0.2);
  ContactPoint cp;
  cp.p_WC = Eigen::Vector3d(50, 25, 0.2);
  cp.q_WC = Eigen::Quaterniond(Eigen::AngleAxisd(10 * M_PI / 180, Eigen::Vector3d::UnitX()));
  cp.force_control = true;
  cp.force_n = 20;
  cp.dwell_s = 0;
  const Eigen::Matrix3d R_CW = cp.q_WC.toRotationMatrix().transpose();
  for (const double edge_radius_mm : {0.0, 3.0}) {
    WheelSpec wheel;
    wheel.model = ContactModel::kWinkler;
    wheel.edge_radius_mm = edge_radius_mm;
    for (const double half_length_mm : {0.0, 12.0}) {
      SCOPED_TRACE(::testing::Message()
                   << "edge radius " << edge_radius_mm << ", half length " << half_length_mm);
      SurfelState state = MakeSurfelState(*m);
      ProcessSpec process;
      process.half_length_mm = half_length_mm;
      ProcessSimulation sim(*m, state, wheel, process);
      const ContactPointResult r = sim.Step(cp, 0);
      EXPECT_NEAR(r.force_n, 20, 1e-4);
      EXPECT_EQ(r.collision_surfels, 0);
      const ContactGrid& g = sim.last_trace().grid;
      int off_grid = 0;
      for (size_t i = 0; i < m->size(); ++i) {
        const Eigen::Vector3d q = R_CW * (state.DisplacedPoint(*m, i).cast<double>() - cp.p_WC);
        const double depth = q.z() + r.approach_mm - WheelGap(wheel, q.x(), q.y());
        off_grid += std::abs(q.x()) > -g.x0_mm && depth > 1e-3;
      }
      EXPECT_EQ(r.off_grid_surfels, off_grid);
      if (half_length_mm == 0 && edge_radius_mm == 0) {
        EXPECT_GT(off_grid, 0);  // a few, at this 0.5 mm spacing
      } else {
        EXPECT_EQ(off_grid, 0);
      }
    }
  }
}

}  // namespace
}  // namespace surfgrind::sim
