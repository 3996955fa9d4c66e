#include "surfgrind/sim/process/simulation.h"

#include <Eigen/Dense>
#include <Eigen/Geometry>
#include <algorithm>
#include <cmath>
#include <deque>

namespace surfgrind::sim {
namespace {

ContactGrid MakeGrid(const WheelSpec& wheel, const ProcessSpec& p) {
  ContactGrid g;
  g.nx = p.grid_nx;
  g.ny = p.grid_ny;
  const double half = p.half_length_mm > 0
                          ? p.half_length_mm
                          : std::sqrt(2.0 * wheel.radius_mm * 0.5);  // cylinder within 0.5 mm
  g.dx_mm = 2 * half / g.nx;
  g.dy_mm = wheel.width_mm / g.ny;
  g.x0_mm = -half;
  g.y0_mm = -0.5 * wheel.width_mm;
  return g;
}

// The typical surfel spacing: sqrt(2) times the median grid-surfel radius (half a cell diagonal).
// A relative pressure change of 1e-6 per iteration is far below what the removal resolves (the
// force is still met to 1e-6 by the root find); it saves about a quarter of the CG iterations
// against the solver's 1e-8 default (docs/PERFORMANCE.md).
ContactSolverOptions SolverOptions() {
  ContactSolverOptions o;
  o.tolerance = 1e-6;
  return o;
}

double SpacingEstimate(const WorkpieceModel& m) {
  std::vector<float> r;
  const size_t step = std::max<size_t>(1, m.grid_surfel_count / 4096);
  for (size_t i = 0; i < m.grid_surfel_count; i += step) r.push_back(m.radius_mm[i]);
  if (r.empty()) return 1.0;
  std::nth_element(r.begin(), r.begin() + r.size() / 2, r.end());
  return std::sqrt(2.0) * r[r.size() / 2];
}

}  // namespace

ProcessSimulation::ProcessSimulation(const WorkpieceModel& model, SurfelState& state,
                                     const WheelSpec& wheel, const ProcessSpec& process)
    : model_(model),
      state_(state),
      wheel_(wheel),
      process_(process),
      grid_(MakeGrid(wheel, process)),
      spacing_mm_(SpacingEstimate(model)),
      solver_(wheel, grid_, SolverOptions()),
      index_(model, state, std::max(2.0, 8 * spacing_mm_)) {
  // Consecutive contact points are alike: start each solve from the last one (measured to save
  // 5-25 % of the solve time, docs/PERFORMANCE.md).
  solver_.set_warm_start(true);
  const double h = spacing_mm_;
  gridding_radius_mm_ = std::max({grid_.dx_mm, grid_.dy_mm, 1.5 * h});
  const size_t cells = static_cast<size_t>(grid_.nx) * grid_.ny;
  height_.assign(cells, 0.0f);
  pressure_.assign(cells, 0.0f);
  removal_.assign(cells, 0.0f);
  mask_.assign(cells, 0);
  gridding_.cell_start.assign(cells + 1, 0);
  gridding_.cursor.reserve(cells);
  gridding_.wsum.reserve(cells);
  gridding_.zsum.reserve(cells);
  first_touch_.assign(model.size(), -1);
  last_touch_.assign(model.size(), -1);
  trace_.grid = grid_;
  // Room for the surfels under a wheel footprint: its area over the surfel area, twice.
  const size_t expected =
      static_cast<size_t>(2.0 * (2 * -grid_.x0_mm + 2 * gridding_radius_mm_) *
                          (wheel.width_mm + 2 * gridding_radius_mm_) / (h * h)) +
      1024;
  found_.reserve(4 * expected);
  local_.reserve(expected);
  local_p_.reserve(expected);
  changed_.reserve(expected);
  gridding_.cell_ids.reserve(expected);
  dirty_flag_.assign(model.size(), 0);
  dirty_.reserve(std::min(model.size(), 4 * kNormalBatch * expected / 8 + expected));
  normal_scratch_.reserve(5 * dirty_.capacity() + 64);
  normal_stamp_.stamp.assign(model.size(), 0);
}

ProcessSimulation::~ProcessSimulation() = default;

void ProcessSimulation::FlushNormals() {
  UpdateDisplacedNormals(model_, state_, dirty_, normal_scratch_, normal_stamp_);
  for (uint32_t i : dirty_) dirty_flag_[i] = 0;
  dirty_.clear();
  steps_since_flush_ = 0;
}

double ProcessSimulation::belt_factor() const {
  double e = 0;
  if (std::isfinite(process_.wear_volume_mm3)) e += removed_mm3_ / process_.wear_volume_mm3;
  if (std::isfinite(process_.wear_time_s)) e += time_s_ / process_.wear_time_s;
  return std::exp(-e);
}

void GridPoints(std::span<const Eigen::Vector3f> points_C, const ContactGrid& grid_,
                const GriddingParams& params, GriddingScratch& scratch, std::span<float> height_,
                std::span<uint8_t> mask_) {
  if (params.method == Gridding::kShepard) {
    // Scatter: each point adds its weight to the cells whose centre lies within the radius
    // (about pi r^2 / (dx dy) cells), rather than each cell gathering from its neighbourhood.
    const int nx = grid_.nx, ny = grid_.ny;
    const size_t cells = static_cast<size_t>(nx) * ny;
    scratch.wsum.assign(cells, 0.0f);
    scratch.zsum.assign(cells, 0.0f);
    const float r = static_cast<float>(params.radius_mm), r2 = r * r;
    const float inv_dx = static_cast<float>(1.0 / grid_.dx_mm);
    const float inv_dy = static_cast<float>(1.0 / grid_.dy_mm);
    const float x0 = static_cast<float>(grid_.x0_mm), y0 = static_cast<float>(grid_.y0_mm);
    const float dx = static_cast<float>(grid_.dx_mm), dy = static_cast<float>(grid_.dy_mm);
    for (const Eigen::Vector3f& q : points_C) {
      const int i0 = std::max(0, static_cast<int>(std::ceil((q.x() - r - x0) * inv_dx - 0.5f)));
      const int i1 =
          std::min(nx - 1, static_cast<int>(std::floor((q.x() + r - x0) * inv_dx - 0.5f)));
      const int j0 = std::max(0, static_cast<int>(std::ceil((q.y() - r - y0) * inv_dy - 0.5f)));
      const int j1 =
          std::min(ny - 1, static_cast<int>(std::floor((q.y() + r - y0) * inv_dy - 0.5f)));
      for (int j = j0; j <= j1; ++j) {
        const float ddy = q.y() - (y0 + (j + 0.5f) * dy);
        float* ws = &scratch.wsum[static_cast<size_t>(nx) * j];
        float* zs = &scratch.zsum[static_cast<size_t>(nx) * j];
        for (int i = i0; i <= i1; ++i) {
          const float ddx = q.x() - (x0 + (i + 0.5f) * dx);
          const float d2 = ddx * ddx + ddy * ddy;
          if (d2 > r2) continue;
          // Shepard, power 2; the floor (1e-6 mm)^2 makes a point on a centre dominate it.
          const float w = 1.0f / (d2 + 1e-12f);
          ws[i] += w;
          zs[i] += w * q.z();
        }
      }
    }
    for (size_t c = 0; c < cells; ++c) {
      const bool any = scratch.wsum[c] > 0;  // no point near: masked, never extrapolated
      mask_[c] = any ? 1 : 0;
      height_[c] = any ? scratch.zsum[c] / scratch.wsum[c] : 0.0f;
    }
    return;
  }
  std::vector<uint32_t>& cell_start_ = scratch.cell_start;
  std::vector<uint32_t>& cell_ids_ = scratch.cell_ids;
  const std::span<const Eigen::Vector3f> local_p_ = points_C;
  const int nx = grid_.nx, ny = grid_.ny;
  const size_t cells = static_cast<size_t>(nx) * ny;
  // Bin the local surfels by grid cell (counting sort).
  cell_start_.assign(cells + 1, 0);
  auto cell_of = [&](const Eigen::Vector3f& q, int& ix, int& iy) {
    ix = static_cast<int>(std::floor((q.x() - grid_.x0_mm) / grid_.dx_mm));
    iy = static_cast<int>(std::floor((q.y() - grid_.y0_mm) / grid_.dy_mm));
    return ix >= 0 && iy >= 0 && ix < nx && iy < ny;
  };
  for (const Eigen::Vector3f& q : local_p_) {
    int ix, iy;
    if (cell_of(q, ix, iy)) ++cell_start_[ix + nx * iy + 1];
  }
  for (size_t c = 0; c < cells; ++c) cell_start_[c + 1] += cell_start_[c];
  cell_ids_.resize(cell_start_[cells]);
  {
    std::vector<uint32_t>& cursor = scratch.cursor;  // the next free place of each cell
    cursor.assign(cell_start_.begin(), cell_start_.end() - 1);
    for (uint32_t k = 0; k < local_p_.size(); ++k) {
      int ix, iy;
      if (cell_of(local_p_[k], ix, iy)) cell_ids_[cursor[ix + nx * iy]++] = k;
    }
  }
  const double r = params.radius_mm, r2 = r * r;
  const int kx = static_cast<int>(std::ceil(r / grid_.dx_mm));
  const int ky = static_cast<int>(std::ceil(r / grid_.dy_mm));
  const bool kriging = params.method == Gridding::kKriging;
  constexpr int kMaxK = 12;
  for (int iy = 0; iy < ny; ++iy) {
    for (int ix = 0; ix < nx; ++ix) {
      const double cx = grid_.x0_mm + (ix + 0.5) * grid_.dx_mm;
      const double cy = grid_.y0_mm + (iy + 0.5) * grid_.dy_mm;
      double wsum = 0, zsum = 0, exact = NAN;
      // The kMaxK nearest for kriging (distance, value, x, y).
      std::array<std::array<double, 4>, kMaxK> near;
      int nnear = 0;
      for (int jy = std::max(0, iy - ky); jy <= std::min(ny - 1, iy + ky); ++jy) {
        for (int jx = std::max(0, ix - kx); jx <= std::min(nx - 1, ix + kx); ++jx) {
          const size_t c = jx + static_cast<size_t>(nx) * jy;
          for (uint32_t s = cell_start_[c]; s < cell_start_[c + 1]; ++s) {
            const Eigen::Vector3f& q = local_p_[cell_ids_[s]];
            const double ddx = q.x() - cx, ddy = q.y() - cy, d2 = ddx * ddx + ddy * ddy;
            if (d2 > r2) continue;
            if (d2 < 1e-12) exact = q.z();
            const double w = 1.0 / (d2 + 1e-12);  // Shepard, power 2
            wsum += w;
            zsum += w * q.z();
            if (kriging) {
              std::array<double, 4> e{std::sqrt(d2), q.z(), q.x(), q.y()};
              if (nnear < kMaxK) {
                near[nnear++] = e;
              } else {
                auto far =
                    std::max_element(near.begin(), near.end(),
                                     [](const auto& a, const auto& b) { return a[0] < b[0]; });
                if (e[0] < (*far)[0]) *far = e;
              }
            }
          }
        }
      }
      const size_t c = ix + static_cast<size_t>(nx) * iy;
      if (wsum == 0) {  // no surfel near: masked, never extrapolated
        mask_[c] = 0;
        height_[c] = 0;
        continue;
      }
      mask_[c] = 1;
      double z = std::isnan(exact) ? zsum / wsum : exact;
      if (kriging && nnear >= 3) {
        // Ordinary kriging, linear variogram gamma(h) = nugget + slope h (h > 0), gamma(0) = 0.
        Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, 0, kMaxK + 1, kMaxK + 1> a(nnear + 1,
                                                                                         nnear + 1);
        Eigen::Matrix<double, Eigen::Dynamic, 1, 0, kMaxK + 1, 1> b(nnear + 1);
        auto gamma = [&](double hh) {
          return hh > 0 ? params.kriging_nugget_mm2 + params.kriging_slope_mm * hh : 0.0;
        };
        for (int i = 0; i < nnear; ++i) {
          for (int j = 0; j < nnear; ++j) {
            a(i, j) = gamma(std::hypot(near[i][2] - near[j][2], near[i][3] - near[j][3]));
          }
          a(i, nnear) = a(nnear, i) = 1.0;
          b(i) = gamma(near[i][0]);
        }
        a(nnear, nnear) = 0.0;
        b(nnear) = 1.0;
        // A concrete vector: `auto` would keep an expression that refers to the LU temporary.
        const Eigen::Matrix<double, Eigen::Dynamic, 1, 0, kMaxK + 1, 1> x =
            a.partialPivLu().solve(b);
        double zk = 0;
        for (int i = 0; i < nnear; ++i) zk += x(i) * near[i][1];
        if (std::isfinite(zk)) z = zk;
      }
      height_[c] = static_cast<float>(z);
    }
  }
}

ContactPointResult ProcessSimulation::Step(const ContactPoint& cp, int index,
                                           const StepOptions& options) {
  ContactPointResult out;
  const Eigen::Matrix3f R_WC = cp.q_WC.toRotationMatrix().cast<float>();
  const Eigen::Matrix3f R_CW = R_WC.transpose();
  const Eigen::Vector3f p_WC = cp.p_WC.cast<float>();
  const Eigen::Vector3f z_C = R_WC.col(2);
  // The footprint box in C, widened by the gridding radius, and its bounding box in W.
  const float hx = static_cast<float>(-grid_.x0_mm + gridding_radius_mm_);
  const float hy = static_cast<float>(0.5 * wheel_.width_mm + gridding_radius_mm_);
  // Surfels down to the deepest the wheel can press are candidates: the configured depth, or
  // more for a deep infeed, or for an approach that the last force-controlled points needed.
  const float hz = static_cast<float>(
      std::max({process_.contact_depth_mm, cp.force_control ? 0.0 : cp.infeed_mm + 0.5,
                2.0 * last_approach_mm_ + 0.5}));
  // Above the plane, material up to the rubber's thickness is in the wheel (deep contact, or a
  // collision with the hub beyond it), so it is found too.
  const float hz_up = static_cast<float>(
      std::max<double>(hz, std::min(wheel_.radius_mm, std::isfinite(wheel_.rubber_thickness_mm)
                                                          ? wheel_.rubber_thickness_mm + 0.5
                                                          : 0.5 * wheel_.radius_mm)));
  const Eigen::Vector3f centre_W = p_WC + 0.5f * (hz_up - hz) * z_C;
  const Eigen::Vector3f half_W = R_WC.cwiseAbs() * Eigen::Vector3f(hx, hy, 0.5f * (hz_up + hz));
  index_.Query(centre_W - half_W, centre_W + half_W, found_);
  local_.clear();
  local_p_.clear();
  for (uint32_t i : found_) {
    const Eigen::Vector3f q = R_CW * (state_.DisplacedPoint(model_, i) - p_WC);
    if (std::abs(q.x()) > hx || std::abs(q.y()) > hy || q.z() < -hz || q.z() > hz_up) continue;
    if (!std::isfinite(state_.d_mm[i])) continue;  // no stock: nothing to grind
    if (model_.n_W[i].dot(z_C) < 0.2f) continue;   // faces away from the wheel
    local_.push_back(i);
    local_p_.push_back(q);
  }
  out.surfels = static_cast<int>(local_.size());
  if (local_.empty()) {
    out.no_contact = true;
    return out;
  }
  GridPoints(local_p_, grid_,
             {process_.gridding, gridding_radius_mm_, process_.kriging_nugget_mm2,
              process_.kriging_slope_mm},
             gridding_, height_, mask_);
  ContactResult cr = cp.force_control
                         ? solver_.SolveForce(height_, mask_, cp.force_n, pressure_)
                         : solver_.SolvePosition(height_, mask_, cp.infeed_mm, pressure_);
  out.force_n = cr.force_n;
  out.approach_mm = cr.approach_mm;
  last_approach_mm_ = std::isfinite(cr.approach_mm) ? cr.approach_mm : 0.0;
  out.max_pressure_mpa = cr.max_pressure_mpa;
  out.contact_cells = cr.contact_cells;
  out.iterations = cr.iterations;
  out.converged = cr.converged;
  out.no_contact = cr.contact_cells == 0;

  // Hammann's local model per cell: dh = C_A K_A k_t V_b p^alpha dt.
  const double k = process_.removal_coefficient_mm2_per_n * process_.grit_factor * belt_factor() *
                   process_.belt_speed_mm_s * cp.dwell_s;
  const size_t cells = height_.size();
  for (size_t c = 0; c < cells; ++c) {
    const double p = pressure_[c];
    removal_[c] = p > 0 ? static_cast<float>(k * (process_.pressure_exponent == 1.0
                                                      ? p
                                                      : std::pow(p, process_.pressure_exponent)))
                        : 0.0f;
  }
  // Back to the surfels, by bilinear interpolation between cell centres.
  changed_.clear();
  double removed = 0, deepest = 0;
  const int nx = grid_.nx, ny = grid_.ny;
  auto removal_at = [&](int ix, int iy) -> double {
    ix = std::clamp(ix, 0, nx - 1);
    iy = std::clamp(iy, 0, ny - 1);
    return removal_[ix + static_cast<size_t>(nx) * iy];
  };
  for (size_t s = 0; s < local_.size(); ++s) {
    const Eigen::Vector3f& q = local_p_[s];
    const double u = (q.x() - grid_.x0_mm) / grid_.dx_mm - 0.5;
    const double v = (q.y() - grid_.y0_mm) / grid_.dy_mm - 0.5;
    // How far the material stands inside the undeformed wheel's cylinder (<= 0: outside).
    auto depth_in_cylinder = [&] {
      const double x = q.x(), r = wheel_.radius_mm;
      return std::abs(x) < r ? q.z() + cr.approach_mm - (r - std::sqrt(r * r - x * x)) : -INFINITY;
    };
    if (u < -0.5 || v < -0.5 || u > nx - 0.5 || v > ny - 0.5) {
      // Off the contact grid: beside the face there is no wheel, but material inside the
      // wheel's cylinder beyond the grid's length hits the wheel where no contact is modelled.
      if (std::abs(q.y()) < 0.5 * wheel_.width_mm && depth_in_cylinder() > 1e-3) {
        ++out.collision_surfels;
      }
      continue;
    }
    // Deeper into the wheel than its rubber: the hub. (The cylinder's gap is >= 0, so only
    // material higher than the rubber above the plane can be that deep.)
    if (q.z() + cr.approach_mm > wheel_.rubber_thickness_mm &&
        depth_in_cylinder() > wheel_.rubber_thickness_mm) {
      ++out.collision_surfels;
    }
    const int i0 = static_cast<int>(std::floor(u)), j0 = static_cast<int>(std::floor(v));
    const double fu = u - i0, fv = v - j0;
    const double dh = (1 - fu) * (1 - fv) * removal_at(i0, j0) +
                      fu * (1 - fv) * removal_at(i0 + 1, j0) +
                      (1 - fu) * fv * removal_at(i0, j0 + 1) + fu * fv * removal_at(i0 + 1, j0 + 1);
    if (!(dh > 0)) continue;
    const uint32_t i = local_[s];
    // The depth is along the contact normal; the surfel moves along its design normal.
    const double cosine = std::max(0.2f, model_.n_W[i].dot(z_C));
    const double dd = dh / cosine;
    state_.d_mm[i] -= static_cast<float>(dd);
    removed += dd * model_.area_mm2[i];
    deepest = std::max(deepest, dd);
    changed_.push_back(i);
    index_.NoteMove(i, state_.d_mm[i]);
    if (first_touch_[i] < 0) first_touch_[i] = index;
    last_touch_[i] = index;
  }
  out.removed_mm3 = removed;
  removed_mm3_ += removed;
  time_s_ += cp.dwell_s;
  // Displaced normals are not needed inside a step; they are brought up to date in batches,
  // each affected surfel once per batch (a surfel stays under the wheel for many steps).
  for (uint32_t i : changed_) {
    if (!dirty_flag_[i]) {
      dirty_flag_[i] = 1;
      dirty_.push_back(i);
    }
  }
  if (++steps_since_flush_ >= kNormalBatch || dirty_.size() + changed_.size() > dirty_.capacity()) {
    FlushNormals();
  }
  index_.Refresh(state_);
  if (options.trace) {
    trace_.penetration_mm.resize(cells);
    for (size_t c = 0; c < cells; ++c) {
      const int ix = static_cast<int>(c % nx), iy = static_cast<int>(c / nx);
      const double gap = WheelGap(wheel_, grid_.x0_mm + (ix + 0.5) * grid_.dx_mm,
                                  grid_.y0_mm + (iy + 0.5) * grid_.dy_mm);
      trace_.penetration_mm[c] =
          mask_[c] ? static_cast<float>(height_[c] + cr.approach_mm - gap) : NAN;
    }
    trace_.pressure_mpa = pressure_;
    trace_.removal_mm = removal_;
    trace_.mask = mask_;
  }
  return out;
}

std::vector<ContactPointResult> RunProgram(ProcessSimulation& simulation,
                                           std::span<const ContactPoint> points,
                                           const RunOptions& options) {
  std::vector<ContactPointResult> results;
  results.reserve(points.size());
  const size_t every = std::max<size_t>(1, options.progress_every);
  for (size_t k = 0; k < points.size(); ++k) {
    StepOptions step;
    step.trace = k < options.trace.size() && options.trace[k] != 0;
    results.push_back(simulation.Step(points[k], static_cast<int>(k), step));
    if (options.on_point) options.on_point(k, results.back());
    if (options.on_progress && ((k + 1) % every == 0 || k + 1 == points.size())) {
      ProgramProgress progress;
      progress.done = k + 1;
      progress.total = points.size();
      progress.removed_volume_mm3 = simulation.removed_volume_mm3();
      progress.assessment =
          Assess(simulation.state().d_mm, simulation.model().area_mm2, options.band);
      if (!options.on_progress(progress)) break;
    }
  }
  simulation.FlushNormals();
  return results;
}

std::vector<ProblemRegion> FindProblemRegions(const WorkpieceModel& model, const SurfelState& state,
                                              const ToleranceBand& band,
                                              const std::vector<uint8_t>& patch_toleranced,
                                              const std::vector<int32_t>& first_touch,
                                              const std::vector<int32_t>& last_touch) {
  const size_t n = model.size();
  std::vector<uint8_t> seen(n, 0);
  std::vector<ProblemRegion> regions;
  std::vector<uint32_t> queue;
  auto cls = [&](size_t i) {
    if (!patch_toleranced.empty() && !patch_toleranced[model.patch_id[i]]) {
      return ErrorClass::kOk;
    }
    return Classify(state.d_mm[i], band);
  };
  for (size_t s = 0; s < n; ++s) {
    const ErrorClass c = cls(s);
    if (seen[s] || (c != ErrorClass::kUndercut && c != ErrorClass::kGouge)) continue;
    ProblemRegion r;
    r.kind = c;
    queue.assign(1, static_cast<uint32_t>(s));
    seen[s] = 1;
    double weight = 0;
    Eigen::Vector3d sum = Eigen::Vector3d::Zero(), plain = Eigen::Vector3d::Zero();
    for (size_t head = 0; head < queue.size(); ++head) {
      const uint32_t i = queue[head];
      const double excess = c == ErrorClass::kUndercut ? state.d_mm[i] - band.upper_mm
                                                       : band.lower_mm - state.d_mm[i];
      r.worst_mm = std::max(r.worst_mm, excess);
      r.area_mm2 += model.area_mm2[i];
      const Eigen::Vector3d p = state.DisplacedPoint(model, i).cast<double>();
      sum += model.area_mm2[i] * p;
      plain += p;
      weight += model.area_mm2[i];
      ++r.surfels;
      if (first_touch[i] >= 0) {
        r.first_contact =
            r.first_contact < 0 ? first_touch[i] : std::min(r.first_contact, first_touch[i]);
        r.last_contact = std::max(r.last_contact, last_touch[i]);
      }
      auto visit = [&](int32_t j) {
        if (j < 0 || seen[j] || cls(j) != c) return;
        seen[j] = 1;
        queue.push_back(static_cast<uint32_t>(j));
      };
      for (int32_t j : model.neighbours[i]) visit(j);
      for (uint32_t k = model.extra_dependents_offset[i]; k < model.extra_dependents_offset[i + 1];
           ++k) {
        visit(static_cast<int32_t>(model.extra_dependents[k]));
      }
    }
    r.centroid_mm = weight > 0 ? Eigen::Vector3d(sum / weight) : Eigen::Vector3d(plain / r.surfels);
    regions.push_back(r);
  }
  std::sort(regions.begin(), regions.end(),
            [](const ProblemRegion& a, const ProblemRegion& b) { return a.area_mm2 > b.area_mm2; });
  return regions;
}

}  // namespace surfgrind::sim
