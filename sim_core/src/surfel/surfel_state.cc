#include "surfgrind/sim/surfel/surfel_state.h"

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include <Eigen/Geometry>
#include <cmath>

namespace surfgrind::sim {
namespace {

// The displaced normal of surfel i: n - g, g the least-squares surface gradient of d over the
// surfel's neighbours in its tangent plane (see surfel_state.h for the link to Eq. 4).
Eigen::Vector3f DisplacedNormal(const WorkpieceModel& m, const SurfelState& s, uint32_t i) {
  const Eigen::Vector3f& n = m.n_W[i];
  const float di = s.d_mm[i];
  if (!std::isfinite(di)) return n;
  Eigen::Vector3f e1 = m.t_u[i] - m.t_u[i].dot(n) * n;
  const float len = e1.norm();
  if (!(len > 1e-6f)) return n;
  e1 /= len;
  const Eigen::Vector3f e2 = n.cross(e1);
  float sxx = 0, sxy = 0, syy = 0, sxz = 0, syz = 0;
  for (int32_t j : m.neighbours[i]) {
    if (j < 0) continue;
    const float dj = s.d_mm[j];
    if (!std::isfinite(dj)) continue;
    const Eigen::Vector3f delta = m.p_WB[j] - m.p_WB[i];
    const float x = delta.dot(e1), y = delta.dot(e2), z = dj - di;
    sxx += x * x;
    sxy += x * y;
    syy += y * y;
    sxz += x * z;
    syz += y * z;
  }
  const float trace = sxx + syy;
  if (!(trace > 0)) return n;
  float gx, gy;
  const float det = sxx * syy - sxy * sxy;
  if (det > 1e-6f * trace * trace) {
    gx = (syy * sxz - sxy * syz) / det;
    gy = (sxx * syz - sxy * sxz) / det;
  } else {  // neighbours on one line: the gradient along that line only
    gx = sxz / trace;
    gy = syz / trace;
  }
  return (n - gx * e1 - gy * e2).normalized();
}

}  // namespace

Eigen::Vector3f SurfelState::DisplacedPoint(const WorkpieceModel& model, size_t i) const {
  const float d = d_mm[i];
  return std::isfinite(d) ? Eigen::Vector3f(model.p_WB[i] + d * model.n_W[i]) : model.p_WB[i];
}

SurfelState MakeSurfelState(const WorkpieceModel& model) {
  SurfelState s;
  s.d_mm = model.d0_mm;
  s.n_WD.resize(model.size());
  s.flags.assign(model.size(), 0);
  for (size_t i = 0; i < model.size(); ++i) {
    if (!std::isfinite(s.d_mm[i])) s.flags[i] |= kFlagNoStock;
  }
  ComputeDisplacedNormals(model, s);
  return s;
}

void ComputeDisplacedNormals(const WorkpieceModel& model, SurfelState& state) {
  tbb::parallel_for(tbb::blocked_range<uint32_t>(0, static_cast<uint32_t>(model.size()), 4096),
                    [&](const auto& r) {
                      for (uint32_t i = r.begin(); i < r.end(); ++i) {
                        state.n_WD[i] = DisplacedNormal(model, state, i);
                      }
                    });
}

void UpdateDisplacedNormals(const WorkpieceModel& model, SurfelState& state,
                            std::span<const uint32_t> changed, std::vector<uint32_t>& scratch) {
  scratch.clear();
  for (uint32_t i : changed) {
    scratch.push_back(i);
    for (int32_t j : model.neighbours[i]) {
      if (j >= 0) scratch.push_back(static_cast<uint32_t>(j));
    }
    for (uint32_t k = model.extra_dependents_offset[i]; k < model.extra_dependents_offset[i + 1];
         ++k) {
      scratch.push_back(model.extra_dependents[k]);
    }
  }
  // Recomputing a surfel twice gives the same normal, so duplicates need no removal.
  for (uint32_t i : scratch) state.n_WD[i] = DisplacedNormal(model, state, i);
}

void UpdateDisplacedNormals(const WorkpieceModel& model, SurfelState& state,
                            std::span<const uint32_t> changed, std::vector<uint32_t>& scratch,
                            NormalStamps& stamps) {
  if (stamps.stamp.size() != model.size()) {
    stamps.stamp.assign(model.size(), 0);
    stamps.epoch = 0;
  }
  if (++stamps.epoch == 0) {  // wrapped: clear and start again
    std::fill(stamps.stamp.begin(), stamps.stamp.end(), 0);
    stamps.epoch = 1;
  }
  const uint32_t epoch = stamps.epoch;
  scratch.clear();
  auto add = [&](uint32_t i) {
    if (stamps.stamp[i] == epoch) return;
    stamps.stamp[i] = epoch;
    scratch.push_back(i);
  };
  for (uint32_t i : changed) {
    add(i);
    for (int32_t j : model.neighbours[i]) {
      if (j >= 0) add(static_cast<uint32_t>(j));
    }
    for (uint32_t k = model.extra_dependents_offset[i]; k < model.extra_dependents_offset[i + 1];
         ++k) {
      add(model.extra_dependents[k]);
    }
  }
  // Each surfel once (the stamps), each from the displacements alone: the lanes of work are
  // independent, so a long list (the end of a program) uses every core, as the first one does.
  constexpr size_t kGrain = 4096;
  if (scratch.size() < 4 * kGrain) {
    for (uint32_t i : scratch) state.n_WD[i] = DisplacedNormal(model, state, i);
    return;
  }
  tbb::parallel_for(tbb::blocked_range<size_t>(0, scratch.size(), kGrain),
                    [&](const tbb::blocked_range<size_t>& r) {
                      for (size_t k = r.begin(); k < r.end(); ++k) {
                        state.n_WD[scratch[k]] = DisplacedNormal(model, state, scratch[k]);
                      }
                    });
}

}  // namespace surfgrind::sim
