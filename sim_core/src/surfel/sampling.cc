// The designed surface sampled into surfels: a regular (u,v) grid per patch whose lines are placed
// by arc length, trimmed, with poles merged; then the paper's boundary re-sampling (surfels of
// radius e inserted along every boundary curve at interval e, and grid surfels whose radius reaches
// past a boundary shrunk).
#include "surfel/sampling.h"

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include <Eigen/Geometry>
#include <algorithm>
#include <cmath>
#include <string>

#include "surfgrind/sim/error.h"

namespace surfgrind::sim::internal {
namespace {

constexpr int kProbe = 65;  // probe lines per direction used to measure arc lengths

// n parameters whose cumulative length `cum` (over `probe`) is evenly spread; ends are exact.
std::vector<double> InvertCumulative(const std::vector<double>& probe,
                                     const std::vector<double>& cum, int n) {
  std::vector<double> out(n);
  const double total = cum.back();
  size_t i = 0;
  for (int k = 0; k < n; ++k) {
    const double t = total * k / (n - 1);
    while (i + 2 < cum.size() && cum[i + 1] < t) ++i;
    const double span = cum[i + 1] - cum[i];
    const double f = span > 0 ? std::clamp((t - cum[i]) / span, 0.0, 1.0) : 0.0;
    out[k] = probe[i] + f * (probe[i + 1] - probe[i]);
  }
  out.front() = probe.front();
  out.back() = probe.back();
  return out;
}

Eigen::Vector3f ToF(const Eigen::Vector3d& v) { return v.cast<float>(); }

// A normal for a frame whose normal is undefined (a pole, an apex): the normal a tiny step toward
// the domain centre, where the surface is regular.
SurfaceFrame RepairNormal(const SurfacePatch& patch, const ParamBox& b, double u, double v,
                          const SurfaceFrame& f) {
  if (f.n.squaredNorm() > 0) return f;
  SurfaceFrame out = f;
  const Eigen::Vector2d c(0.5 * (b.u0 + b.u1), 0.5 * (b.v0 + b.v1));
  for (double step : {1e-7, 1e-5, 1e-3}) {
    const Eigen::Vector2d uv = Eigen::Vector2d(u, v) + step * (c - Eigen::Vector2d(u, v));
    SurfaceFrame g;
    patch.Evaluate(std::span(&uv, 1), std::span(&g, 1));
    if (g.n.squaredNorm() > 0) {
      out.n = g.n;
      if (out.du.squaredNorm() == 0) out.du = g.du;
      if (out.dv.squaredNorm() == 0) out.dv = g.dv;
      return out;
    }
  }
  return out;
}

Eigen::Vector3f UnitOr(const Eigen::Vector3d& v, const Eigen::Vector3f& fallback) {
  const double len = v.norm();
  return len > 0 ? ToF(v / len) : fallback;
}

// A unit vector perpendicular to n.
Eigen::Vector3f AnyPerpendicular(const Eigen::Vector3f& n) {
  const Eigen::Vector3f a =
      std::abs(n.x()) < 0.9f ? Eigen::Vector3f::UnitX() : Eigen::Vector3f::UnitY();
  return n.cross(a).normalized();
}

// Which samples of one grid row (parameter v, columns us) lie on a trimmed face. The face's own
// Contains() decides, but it is asked only for samples next to a crossing of the row with the
// trim polylines, and once per run of samples between crossings, not once per sample: an exact
// classifier (OCCT's) costs microseconds a call. The polylines need not be closed or exact: a
// sample one grid cell or more from every crossing shares the answer of its run.
void ClassifyRow(const SurfacePatch& patch, const std::vector<std::vector<Eigen::Vector2d>>& lines,
                 const std::vector<double>& us, double v, double v_shift, uint8_t* keep) {
  // Crossings are found on a line a hair off the row (v_shift, far below a grid step), so that a
  // row through a polyline vertex, or through the seam between two edges' end points, still
  // sees the crossing there.
  const double vc = v + v_shift;
  thread_local std::vector<double> cross;
  cross.clear();
  for (const auto& line : lines) {
    for (size_t t = 0; t + 1 < line.size(); ++t) {
      const Eigen::Vector2d& a = line[t];
      const Eigen::Vector2d& b = line[t + 1];
      if ((a.y() <= vc) != (b.y() <= vc)) {
        cross.push_back(a.x() + (vc - a.y()) * (b.x() - a.x()) / (b.y() - a.y()));
      }
    }
  }
  std::sort(cross.begin(), cross.end());
  const size_t nu = us.size();
  auto contains = [&](size_t i) -> uint8_t { return patch.Contains(us[i], v) ? 1 : 0; };
  size_t i = 0, c = 0;
  while (i < nu) {
    // The run of samples up to the next crossing; samples next to a crossing are asked alone.
    while (c < cross.size() && cross[c] < us[i]) ++c;
    const double next = c < cross.size() ? cross[c] : INFINITY;
    const double prev = c > 0 ? cross[c - 1] : -INFINITY;
    size_t end = i;
    while (end < nu && us[end] <= next) ++end;  // [i, end) lies between prev and next
    thread_local std::vector<size_t> inner;
    inner.clear();
    for (size_t k = i; k < end; ++k) {
      const bool near = us[std::min(k + 1, nu - 1)] >= next || us[k > 0 ? k - 1 : 0] <= prev;
      if (near) {
        keep[k] = contains(k);
      } else {
        inner.push_back(k);
      }
    }
    if (!inner.empty()) {
      // One answer for the run, checked at both of its ends: if they disagree a crossing was
      // missed (an open polyline), and every sample of the run is asked.
      const uint8_t first = contains(inner.front()), last = contains(inner.back());
      for (size_t k : inner) keep[k] = first == last ? first : contains(k);
    }
    i = end;
  }
}

struct PatchGrid {
  GridLines lines;
  size_t offset = 0;           // first index of this patch in the uncompacted grid arrays
  std::vector<int32_t> to_id;  // grid index -> surfel id (merged pole samples -> the pole), -1
  std::vector<uint8_t> pole;   // grid index -> 1 where the sample is a merged pole
  // The boundary curves in uv, fetched once (OCCT samples its pcurves for them): they classify
  // the trim and carry the boundary re-sampling.
  std::vector<std::vector<Eigen::Vector2d>> boundary;
};

// Applies f to every per-surfel array that the sampler fills (all but d0_mm).
template <class F>
void ForEachSampledArray(WorkpieceModel& m, F&& f) {
  f(m.p_WB);
  f(m.n_W);
  f(m.area_mm2);
  f(m.patch_id);
  f(m.t_u);
  f(m.t_v);
  f(m.neighbours);
  f(m.radius_mm);
  f(m.kind);
}

void Reserve(WorkpieceModel& m, size_t n) {
  ForEachSampledArray(m, [n](auto& a) { a.reserve(n); });
}

void Resize(WorkpieceModel& m, size_t n) {
  ForEachSampledArray(m, [n](auto& a) { a.resize(n); });
}

}  // namespace

GridLines PlanGridLines(const SurfacePatch& patch, double spacing_mm) {
  const ParamBox b = patch.Domain();
  if (!(std::isfinite(b.u0) && std::isfinite(b.u1) && std::isfinite(b.v0) && std::isfinite(b.v1) &&
        b.u1 > b.u0 && b.v1 > b.v0)) {
    ThrowInvalid(patch.Name(), "has an empty or infinite parameter domain [" + FormatNumber(b.u0) +
                                   ", " + FormatNumber(b.u1) + "] x [" + FormatNumber(b.v0) + ", " +
                                   FormatNumber(b.v1) + "]");
  }
  std::vector<double> pu(kProbe), pv(kProbe);
  for (int i = 0; i < kProbe; ++i) {
    pu[i] = b.u0 + (b.u1 - b.u0) * i / (kProbe - 1);
    pv[i] = b.v0 + (b.v1 - b.v0) * i / (kProbe - 1);
  }
  std::vector<SurfaceFrame> f(kProbe * kProbe);
  patch.EvaluateGrid(pu, pv, f);
  std::vector<double> cum_u(kProbe, 0.0), cum_v(kProbe, 0.0);
  double max_u = 0.0, max_v = 0.0;
  for (int j = 0; j < kProbe; ++j) {
    double c = 0.0;
    for (int i = 1; i < kProbe; ++i) {
      c += (f[i + kProbe * j].p - f[i - 1 + kProbe * j].p).norm();
      cum_u[i] += c;
    }
    max_u = std::max(max_u, c);
  }
  for (int i = 0; i < kProbe; ++i) {
    double c = 0.0;
    for (int j = 1; j < kProbe; ++j) {
      c += (f[i + kProbe * j].p - f[i + kProbe * (j - 1)].p).norm();
      cum_v[j] += c;
    }
    max_v = std::max(max_v, c);
  }
  for (const SurfaceFrame& fr : f) {
    if (!fr.p.allFinite()) ThrowInvalid(patch.Name(), "evaluates to a non-finite point");
  }
  // "No length" relative to the patch itself (its probe points' extent), not to the spacing.
  Eigen::AlignedBox3d box;
  for (const SurfaceFrame& fr : f) box.extend(fr.p);
  const double tiny = 1e-9 * (1.0 + box.diagonal().norm());
  if (!(max_u > tiny) || !(max_v > tiny)) {
    ThrowInvalid(patch.Name(), std::string("is degenerate: its ") + (max_u > tiny ? "v" : "u") +
                                   " lines have no length (" +
                                   FormatNumber(std::min(max_u, max_v)) + " mm)");
  }
  const double nu = std::ceil(max_u / spacing_mm - 1e-6) + 1;
  const double nv = std::ceil(max_v / spacing_mm - 1e-6) + 1;
  if (nu * nv > 4e9) {
    throw Error(ErrorCode::kResourceExhausted, "sampling.spacingMm",
                "spacing " + FormatNumber(spacing_mm) + " mm would make " + FormatNumber(nu * nv) +
                    " surfels on " + patch.Name() + "; use a larger spacingMm");
  }
  GridLines g;
  g.us = InvertCumulative(pu, cum_u, std::max(2, static_cast<int>(nu)));
  g.vs = InvertCumulative(pv, cum_v, std::max(2, static_cast<int>(nv)));
  return g;
}

void SamplePatches(std::span<const SurfacePatch* const> patches, const SamplingSpec& spec,
                   size_t max_surfels, WorkpieceModel& m) {
  const double h = spec.spacing_mm, e = spec.boundary_interval_mm;
  // 1. Plan every grid and check the size before allocating anything.
  std::vector<PatchGrid> grids(patches.size());
  size_t total = 0;
  for (size_t k = 0; k < patches.size(); ++k) {
    try {
      grids[k].lines = PlanGridLines(*patches[k], h);
    } catch (const Error& err) {
      // A face without area or with a broken parametrisation (slivers in CAD exports) is left
      // out and reported, rather than failing the whole workpiece. Inline NURBS patches were
      // validated before; size limits still fail.
      if (err.code() != ErrorCode::kInvalidArgument) throw;
      m.skipped_patches.push_back(err.what());
      grids[k].lines = {};
    }
    grids[k].offset = total;
    total += grids[k].lines.us.size() * grids[k].lines.vs.size();
    if (total > max_surfels) {
      throw Error(ErrorCode::kResourceExhausted, "sampling.spacingMm",
                  "spacing " + FormatNumber(h) + " mm makes more than " +
                      std::to_string(max_surfels) + " surfels (the limit); use a larger spacingMm");
    }
  }
  // 2. Evaluate every grid into the (uncompacted) arrays, rows in parallel. Room for the
  // boundary surfels is reserved now (about perimeter / e of them), so appending them later
  // does not copy the arrays.
  size_t boundary_estimate = 1024;
  for (const PatchGrid& pg : grids) {
    boundary_estimate +=
        static_cast<size_t>(2.5 * (pg.lines.us.size() + pg.lines.vs.size()) * h / e);
  }
  Reserve(m, total + boundary_estimate);
  Resize(m, total);
  std::vector<uint8_t> keep(total, 1);
  m.patches.resize(patches.size());
  for (size_t k = 0; k < patches.size(); ++k) {
    const SurfacePatch& patch = *patches[k];
    const ParamBox box = patch.Domain();
    const std::vector<double>& us = grids[k].lines.us;
    const std::vector<double>& vs = grids[k].lines.vs;
    const size_t nu = us.size(), nv = vs.size(), off = grids[k].offset;
    if (nu == 0) continue;  // skipped
    const bool trimmed = patch.IsTrimmed();
    grids[k].boundary = patch.BoundaryPolylines(std::min(e, h));
    if (trimmed) {
      const auto& trim = grids[k].boundary;
      double min_dv = INFINITY;
      for (size_t j = 1; j < nv; ++j) min_dv = std::min(min_dv, vs[j] - vs[j - 1]);
      const double v_shift = 1.234567e-4 * min_dv;
      tbb::parallel_for(tbb::blocked_range<size_t>(0, nv, 8), [&](const auto& r) {
        for (size_t j = r.begin(); j < r.end(); ++j) {
          ClassifyRow(patch, trim, us, vs[j], v_shift, keep.data() + off + nu * j);
        }
      });
    }
    const size_t rows_per_task = std::max<size_t>(1, 4096 / nu);
    tbb::parallel_for(tbb::blocked_range<size_t>(0, nv, rows_per_task), [&](const auto& r) {
      // One buffer per worker thread, reused by all its tasks (no allocation per task).
      thread_local std::vector<SurfaceFrame> f;
      f.resize(nu * r.size());
      patch.EvaluateGrid(us, std::span(vs).subspan(r.begin(), r.size()), f);
      for (size_t j = r.begin(); j < r.end(); ++j) {
        const double wv = 0.5 * (vs[std::min(j + 1, nv - 1)] - vs[j > 0 ? j - 1 : 0]);
        for (size_t i = 0; i < nu; ++i) {
          const size_t g = off + i + nu * j;
          SurfaceFrame fr = f[i + nu * (j - r.begin())];
          if (!keep[g]) continue;  // outside the trim
          fr = RepairNormal(patch, box, us[i], vs[j], fr);
          if (fr.n.squaredNorm() == 0) {  // no normal anywhere near: cannot carry a surfel
            keep[g] = 0;
            continue;
          }
          const double wu = 0.5 * (us[std::min(i + 1, nu - 1)] - us[i > 0 ? i - 1 : 0]);
          m.p_WB[g] = ToF(fr.p);
          m.n_W[g] = ToF(fr.n);
          m.t_u[g] = UnitOr(fr.du, AnyPerpendicular(m.n_W[g]));
          m.t_v[g] = UnitOr(fr.dv, m.n_W[g].cross(m.t_u[g]));
          m.area_mm2[g] = static_cast<float>(fr.du.cross(fr.dv).norm() * wu * wv);
          m.patch_id[g] = static_cast<uint32_t>(k);
          m.kind[g] = SurfelKind::kGrid;
        }
      }
    });
  }
  // 3. Merge poles: a boundary row or column whose samples all coincide keeps one surfel.
  for (size_t k = 0; k < patches.size(); ++k) {
    PatchGrid& pg = grids[k];
    const size_t nu = pg.lines.us.size(), nv = pg.lines.vs.size(), off = pg.offset;
    pg.to_id.assign(nu * nv, -1);
    pg.pole.assign(nu * nv, 0);
    if (nu == 0) continue;  // skipped
    std::vector<int64_t> alias(nu * nv);
    for (size_t g = 0; g < nu * nv; ++g) alias[g] = static_cast<int64_t>(g);
    // A line counts as collapsed (a pole) when it is shorter than a millionth of the spacing and
    // than a ten-millionth of the patch's size (so a huge spacing does not collapse real edges).
    Eigen::AlignedBox3f extent;
    for (size_t g = 0; g < nu * nv; g += std::max<size_t>(1, nu * nv / 64)) {
      if (keep[off + g]) extent.extend(m.p_WB[off + g]);
    }
    const double collapsed =
        std::min(1e-6 * h, 1e-7 * (1.0 + (extent.isEmpty() ? 0.0 : extent.diagonal().norm())));
    auto collapse = [&](auto index, size_t count) {  // index(t) -> grid index along the line
      double len = 0.0;
      for (size_t t = 1; t < count; ++t) {
        if (!keep[off + index(t)] || !keep[off + index(t - 1)]) return;
        len += (m.p_WB[off + index(t)] - m.p_WB[off + index(t - 1)]).norm();
      }
      if (len > collapsed) return;
      const size_t first = index(0);
      pg.pole[first] = 1;
      for (size_t t = 1; t < count; ++t) {
        keep[off + index(t)] = 0;
        alias[index(t)] = static_cast<int64_t>(first);
      }
    };
    collapse([&](size_t t) { return t; }, nu);                  // v = v0
    collapse([&](size_t t) { return t + nu * (nv - 1); }, nu);  // v = v1
    collapse([&](size_t t) { return t * nu; }, nv);             // u = u0
    collapse([&](size_t t) { return nu - 1 + t * nu; }, nv);    // u = u1
    for (size_t g = 0; g < nu * nv; ++g) {
      if (alias[g] != static_cast<int64_t>(g)) pg.to_id[g] = static_cast<int32_t>(-2 - alias[g]);
    }
  }
  // 4. Compact the kept grid samples (stable) and give them ids.
  size_t n = 0;
  for (size_t k = 0; k < patches.size(); ++k) {
    PatchGrid& pg = grids[k];
    const size_t count = pg.lines.us.size() * pg.lines.vs.size();
    m.patches[k].name = patches[k]->Name();
    m.patches[k].grid_nu = static_cast<int>(pg.lines.us.size());
    m.patches[k].grid_nv = static_cast<int>(pg.lines.vs.size());
    m.patches[k].grid_first = static_cast<uint32_t>(n);
    for (size_t g = 0; g < count; ++g) {
      const size_t src = pg.offset + g;
      if (!keep[src]) continue;
      if (n != src) {
        m.p_WB[n] = m.p_WB[src];
        m.n_W[n] = m.n_W[src];
        m.t_u[n] = m.t_u[src];
        m.t_v[n] = m.t_v[src];
        m.area_mm2[n] = m.area_mm2[src];
        m.patch_id[n] = m.patch_id[src];
        m.kind[n] = m.kind[src];
      }
      pg.to_id[g] = static_cast<int32_t>(n++);
    }
    for (size_t g = 0; g < count; ++g) {  // merged samples take the id of their pole
      if (pg.to_id[g] <= -2) pg.to_id[g] = pg.to_id[static_cast<size_t>(-2 - pg.to_id[g])];
    }
    m.patches[k].grid_count = static_cast<uint32_t>(n - m.patches[k].grid_first);
  }
  Resize(m, n);
  m.grid_surfel_count = n;
  // 5. Grid neighbours and radii.
  for (size_t k = 0; k < patches.size(); ++k) {
    const PatchGrid& pg = grids[k];
    const int64_t nu = static_cast<int64_t>(pg.lines.us.size());
    const int64_t nv = static_cast<int64_t>(pg.lines.vs.size());
    if (nu == 0) continue;  // skipped
    auto id_at = [&](int64_t i, int64_t j) -> int32_t {
      if (i < 0 || j < 0 || i >= nu || j >= nv) return -1;
      return pg.to_id[i + nu * j];
    };
    tbb::parallel_for(
        tbb::blocked_range<int64_t>(0, nv, std::max<int64_t>(1, 4096 / nu)), [&](const auto& r) {
          for (int64_t j = r.begin(); j < r.end(); ++j) {
            for (int64_t i = 0; i < nu; ++i) {
              // Only the sample that owns the id (not a merged alias, not a dropped one) sets it
              // up.
              if (!keep[pg.offset + i + nu * j]) continue;
              const int32_t id = pg.to_id[i + nu * j];
              std::array<int32_t, 4> nb{id_at(i - 1, j), id_at(i + 1, j), id_at(i, j - 1),
                                        id_at(i, j + 1)};
              if (pg.pole[i + nu * j]) {
                // A pole: its neighbours are spread around the first ring of samples next to it.
                const bool row = (j == 0 || j == nv - 1) && id_at(1 % nu, j) == id;
                for (int s = 0; s < 4; ++s) {
                  nb[s] = row ? id_at((s * nu) / 4, j == 0 ? 1 : nv - 2)
                              : id_at(i == 0 ? 1 : nu - 2, (s * nv) / 4);
                }
              }
              for (auto& x : nb) {
                if (x == id) x = -1;
              }
              m.neighbours[id] = nb;
              const Eigen::Vector3f& p = m.p_WB[id];
              auto dist = [&](int32_t o) { return o >= 0 ? (m.p_WB[o] - p).norm() : 0.0f; };
              float hu = std::max(dist(nb[0]), dist(nb[1]));
              float hv = std::max(dist(nb[2]), dist(nb[3]));
              if (hu == 0) hu = hv > 0 ? hv : static_cast<float>(h);
              if (hv == 0) hv = hu;
              m.radius_mm[id] = 0.5f * std::sqrt(hu * hu + hv * hv);
            }
          }
        });
  }
  // 6. Boundary re-sampling (paper, "Sharp feature representation").
  for (size_t k = 0; k < patches.size(); ++k) {
    const SurfacePatch& patch = *patches[k];
    const PatchGrid& pg = grids[k];
    const std::vector<double>& us = pg.lines.us;
    const std::vector<double>& vs = pg.lines.vs;
    const int64_t nu = static_cast<int64_t>(us.size()), nv = static_cast<int64_t>(vs.size());
    const ParamBox box = patch.Domain();
    m.patches[k].boundary_first = static_cast<uint32_t>(m.size());
    if (nu == 0) continue;  // skipped
    for (const std::vector<Eigen::Vector2d>& line : pg.boundary) {
      if (line.size() < 2) continue;
      std::vector<SurfaceFrame> lf(line.size());
      patch.Evaluate(line, lf);
      std::vector<double> cum(line.size(), 0.0);
      for (size_t t = 1; t < line.size(); ++t) cum[t] = cum[t - 1] + (lf[t].p - lf[t - 1].p).norm();
      const double length = cum.back();
      if (!(length > 0)) continue;
      const bool closed = (lf.front().p - lf.back().p).norm() < 1e-9 * (1.0 + length);
      const int count = std::max(1, static_cast<int>(std::lround(length / e)));
      const double step = length / count;
      // Placements along the curve; the end point belongs to the next edge (or is the start).
      std::vector<Eigen::Vector2d> uv(count);
      std::vector<Eigen::Vector3d> dir(count);
      size_t seg = 0;
      for (int c = 0; c < count; ++c) {
        const double s = c * step;
        while (seg + 2 < cum.size() && cum[seg + 1] < s) ++seg;
        const double span = cum[seg + 1] - cum[seg];
        const double f = span > 0 ? std::clamp((s - cum[seg]) / span, 0.0, 1.0) : 0.0;
        uv[c] = line[seg] + f * (line[seg + 1] - line[seg]);
        dir[c] = lf[seg + 1].p - lf[seg].p;
      }
      std::vector<SurfaceFrame> pf(count);
      patch.Evaluate(uv, pf);
      std::vector<int32_t> slot(count, -1);
      for (int c = 0; c < count; ++c) {
        const SurfaceFrame fr = RepairNormal(patch, box, uv[c].x(), uv[c].y(), pf[c]);
        if (fr.n.squaredNorm() == 0 || !fr.p.allFinite()) continue;
        const Eigen::Vector3f p = ToF(fr.p), nrm = ToF(fr.n);
        Eigen::Vector3f tangent = UnitOr(dir[c], AnyPerpendicular(nrm));
        tangent = (tangent - tangent.dot(nrm) * nrm).normalized();
        // The grid samples around this point: duplicates, the inward neighbour, radius shrink.
        const int64_t ci = std::clamp<int64_t>(
            std::upper_bound(us.begin(), us.end(), uv[c].x()) - us.begin() - 1, 0, nu - 1);
        const int64_t cj = std::clamp<int64_t>(
            std::upper_bound(vs.begin(), vs.end(), uv[c].y()) - vs.begin() - 1, 0, nv - 1);
        int32_t duplicate = -1, inward = -1;
        float inward_dist = INFINITY;
        for (int64_t j = std::max<int64_t>(0, cj - 1); j <= std::min(nv - 1, cj + 2); ++j) {
          for (int64_t i = std::max<int64_t>(0, ci - 1); i <= std::min(nu - 1, ci + 2); ++i) {
            const int32_t g = pg.to_id[i + nu * j];
            if (g < 0) continue;
            const Eigen::Vector3f off = m.p_WB[g] - p;
            const float dist = off.norm();
            if (dist < 0.25f * static_cast<float>(std::min(e, h))) duplicate = g;
            m.radius_mm[g] = std::min(m.radius_mm[g], std::max(static_cast<float>(e), dist));
            if (dist > 0.1f * static_cast<float>(e) && std::abs(off.dot(tangent)) < 0.8f * dist &&
                dist < inward_dist) {
              inward = g;
              inward_dist = dist;
            }
          }
        }
        if (duplicate >= 0) {
          slot[c] = duplicate;
          continue;
        }
        const int32_t id = static_cast<int32_t>(m.size());
        m.p_WB.push_back(p);
        m.n_W.push_back(nrm);
        m.area_mm2.push_back(0.0f);
        m.patch_id.push_back(static_cast<uint32_t>(k));
        m.t_u.push_back(tangent);
        Eigen::Vector3f across = nrm.cross(tangent);
        if (inward >= 0 && across.dot(m.p_WB[inward] - p) < 0) across = -across;
        m.t_v.push_back(across);
        m.neighbours.push_back({-1, -1, inward, -1});
        m.radius_mm.push_back(static_cast<float>(e));
        m.kind.push_back(SurfelKind::kBoundary);
        slot[c] = id;
      }
      // Chain links between consecutive placements (wrapping around a closed curve).
      for (int c = 0; c < count; ++c) {
        const int32_t id = slot[c];
        if (id < 0 || m.kind[id] != SurfelKind::kBoundary) continue;
        const int prev = c > 0 ? c - 1 : (closed ? count - 1 : -1);
        const int next = c + 1 < count ? c + 1 : (closed ? 0 : -1);
        if (prev >= 0 && slot[prev] != id) m.neighbours[id][0] = slot[prev];
        if (next >= 0 && slot[next] != id) m.neighbours[id][1] = slot[next];
      }
    }
    m.patches[k].boundary_count = static_cast<uint32_t>(m.size() - m.patches[k].boundary_first);
    if (m.size() > max_surfels) {
      throw Error(ErrorCode::kResourceExhausted, "sampling.boundaryIntervalMm",
                  "boundary interval " + FormatNumber(e) + " mm makes more than " +
                      std::to_string(max_surfels) + " surfels (the limit)");
    }
  }
  // 7. Extra dependents: surfel j depends on i (lists it) but i does not list j.
  const size_t count = m.size();
  m.extra_dependents_offset.assign(count + 1, 0);
  auto lists = [&](int32_t a, int32_t b) {
    const auto& nb = m.neighbours[a];
    return nb[0] == b || nb[1] == b || nb[2] == b || nb[3] == b;
  };
  for (int pass = 0; pass < 2; ++pass) {
    std::vector<uint32_t> fill;
    if (pass == 1) {
      for (size_t i = 0; i < count; ++i)
        m.extra_dependents_offset[i + 1] += m.extra_dependents_offset[i];
      m.extra_dependents.assign(m.extra_dependents_offset[count], 0);
      fill.assign(m.extra_dependents_offset.begin(), m.extra_dependents_offset.end() - 1);
    }
    for (size_t j = 0; j < count; ++j) {
      for (int32_t i : m.neighbours[j]) {
        if (i < 0 || lists(i, static_cast<int32_t>(j))) continue;
        if (pass == 0) {
          ++m.extra_dependents_offset[i + 1];
        } else {
          m.extra_dependents[fill[i]++] = static_cast<uint32_t>(j);
        }
      }
    }
  }
}

}  // namespace surfgrind::sim::internal
