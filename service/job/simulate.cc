#include "surfgrind/service/simulate.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <string>
#include <vector>

#include "surfgrind/service/job.h"
#include "surfgrind/service/report.h"
#include "surfgrind/sim/error.h"
#include "surfgrind/sim/process/fixture_check.h"

namespace surfgrind::service {
namespace {

// Errors are float; 0.1 um is far below any tolerance and prints without float noise.
double RoundUm(double mm) { return std::round(mm * 1e4) / 1e4; }

// A contact half length that holds a contact that reached reach_mm along the belt on a grid
// too short for it: the part of the contact off the grid carried no force, so the wheel went in
// deeper than it will on a long enough grid, and further out. A third more (and at least 1 mm),
// rounded up to half a millimetre: on the plate tilted 10 degrees, 7.75 mm reached on the
// default grid; 9 mm still fell short (9.25 mm reached), 10.5 mm held it.
double SuggestedHalfLengthMm(double reach_mm) {
  return std::ceil(std::max(1.3 * reach_mm, reach_mm + 1) * 2) / 2;
}

// A run of consecutive contact points of one path that share a condition (no contact, a contact
// past the grid): [first, last], and the largest count seen in it. Reported as one warning when
// it ends: the condition stops, the path changes, or the program ends.
struct PointRun {
  int first = -1, last = -1, most = 0;
  int path = -1;
  bool open() const { return first >= 0; }
  int points() const { return last - first + 1; }
  // "contact point 12 of path 'p'" or "contact points 41 to 81 of path 'p'".
  std::string Where(const std::string& path_name) const {
    std::string s = points() == 1 ? "contact point " : "contact points ";
    s += std::to_string(first);
    if (points() > 1) {
      s += " to ";
      s += std::to_string(last);
    }
    s += " of path '";
    s += path_name;
    s += "'";
    return s;
  }
};

// A segment shorter than this (1 nm) is a repeated point: Densify gives it no dwell.
constexpr double kZeroSegmentMm = 1e-6;

// A warning for every programmed point that repeats its predecessor's position (a zero-length
// segment: no dwell, so nothing is removed along it), at the point's first contact point.
void RepeatedPointWarnings(const PreparedSimulation& job,
                           std::vector<sim::SimulationWarning>& warnings) {
  const auto& paths = job.program.paths;
  size_t first = 0;  // the path's first contact point
  for (size_t k = 0; k < paths.size(); ++k) {
    size_t end = first;
    while (end < job.points.size() && job.path_of[end] == static_cast<int>(k)) ++end;
    for (size_t j = 1; j < paths[k].size(); ++j) {
      if (!((paths[k][j].p_WC - paths[k][j - 1].p_WC).norm() < kZeroSegmentMm)) continue;
      int at = -1;
      for (size_t i = first; i < end; ++i) {
        if (job.points[i].source_index == static_cast<int>(j)) {
          at = static_cast<int>(i);
          break;
        }
      }
      warnings.push_back(
          {at, "program.paths[" + std::to_string(k) + "].points[" + std::to_string(j) +
                   "] (path '" + job.program.path_names[k] + "') repeats the position of point " +
                   std::to_string(j - 1) +
                   ": a zero-length segment, so the wheel dwells 0 s and removes nothing there"});
    }
    first = end;
  }
}

// The assessment of the toleranced patches' surfels alone.
sim::Assessment AssessToleranced(const sim::WorkpieceModel& model, const sim::SurfelState& state,
                                 const std::vector<uint8_t>& toleranced,
                                 const sim::ToleranceBand& band) {
  std::vector<float> d_mm, area_mm2;
  d_mm.reserve(model.size());
  area_mm2.reserve(model.size());
  for (size_t i = 0; i < model.size(); ++i) {
    if (!toleranced[model.patch_id[i]]) continue;
    d_mm.push_back(state.d_mm[i]);
    area_mm2.push_back(model.area_mm2[i]);
  }
  return sim::Assess(d_mm, area_mm2, band);
}

}  // namespace

void DisplacedBounds(const sim::WorkpieceModel& model, const sim::SurfelState& state,
                     Eigen::Vector3d& lo_mm, Eigen::Vector3d& hi_mm) {
  lo_mm = Eigen::Vector3d::Constant(INFINITY);
  hi_mm = -lo_mm;
  for (size_t i = 0; i < model.size(); ++i) {
    const Eigen::Vector3d p = state.DisplacedPoint(model, i).cast<double>();
    if (!p.allFinite()) continue;  // no stock: its displaced point is unknown
    lo_mm = lo_mm.cwiseMin(p);
    hi_mm = hi_mm.cwiseMax(p);
  }
}

PreparedSimulation PrepareSimulation(const v1::Job& job, const sim::WorkpieceModel& model,
                                     size_t patch_count, const std::filesystem::path& base_dir) {
  PreparedSimulation p;
  p.band = ToleranceFromProto(job);
  if (!job.has_cell()) ThrowInvalid("cell", "is required to simulate");
  if (!job.has_program()) ThrowInvalid("program", "is required to simulate");
  p.cell = CellFromProto(job.cell(), base_dir);
  p.program = ProgramFromProto(job.program());
  p.toleranced = TolerancedPatches(job, patch_count);
  const sim::SurfelState state = sim::MakeSurfelState(model);
  Eigen::Vector3d lo, hi;
  DisplacedBounds(model, state, lo, hi);
  CheckReach(p.program, p.cell.wheel, lo, hi);
  CheckInfeed(p.program, p.cell.wheel);
  // Densify every path; contact points are numbered across the whole program.
  for (size_t k = 0; k < p.program.paths.size(); ++k) {
    for (const sim::ContactPoint& cp : sim::Densify(p.program.paths[k], p.cell.densify)) {
      p.points.push_back(cp);
      p.path_of.push_back(static_cast<int>(k));
    }
  }
  return p;
}

SimulationOutcome Simulate(const sim::WorkpieceModel& model, const PreparedSimulation& job,
                           const SimulationHooks& hooks) {
  SimulationOutcome out;
  v1::SimulationResult& result = out.result;
  out.state = std::make_unique<sim::SurfelState>(sim::MakeSurfelState(model));
  sim::SurfelState& state = *out.state;
  const sim::ToleranceBand& band = job.band;
  const CellInputs& cell = job.cell;
  const ProgramInputs& program = job.program;
  const auto& points = job.points;

  sim::ProcessSimulation simulation(model, state, cell.wheel, cell.process);
  // Fixtures are sampled at a quarter of the face width, at most 1 mm apart.
  const sim::FixtureCheck fixtures(cell.fixtures, std::min(1.0, 0.25 * cell.wheel.width_mm));
  const size_t paths = program.paths.size();
  std::vector<double> fmin(paths, INFINITY), fmax(paths, 0), fsum(paths, 0);
  std::vector<uint32_t> fcount(paths, 0);
  uint32_t no_contact = 0, collisions = 0, off_grid = 0;
  double off_grid_reach_mm = 0;  // the farthest along the belt that contact off the grid reached
  const double half_length_mm = -simulation.grid().x0_mm;
  // Collected and sorted by contact point at the end: a run of no-contact points is only known
  // when it ends, and repeated points are known before the run.
  std::vector<sim::SimulationWarning> warnings;
  RepeatedPointWarnings(job, warnings);
  // Surfels much sparser than the contact grid's cells sample the removal too coarsely: on the
  // plate pass, spacings of 1-2 mm (against cells of 0.22 x 0.39 mm) removed 11-17 % too little
  // volume, 0.5 mm 0.6 %. Not an error (a coarse first look is legitimate), but said.
  {
    const sim::ContactGrid& g = simulation.grid();
    const double fine_mm = 2 * std::max(g.dx_mm, g.dy_mm);
    if (simulation.spacing_mm() > fine_mm) {
      std::string what = "the surfels (about ";
      what += FormatNumber(RoundUm(simulation.spacing_mm()));
      what += " mm apart) are coarse against the contact grid's cells (";
      what += FormatNumber(RoundUm(g.dx_mm));
      what += " x ";
      what += FormatNumber(RoundUm(g.dy_mm));
      what += " mm): the removal may be off by 10 % or more; sample at ";
      what += FormatNumber(RoundUm(fine_mm));
      what += " mm or finer (workpiece.sampling.spacingMm)";
      warnings.push_back({-1, std::move(what)});
    }
  }
  sim::RunOptions run;
  run.band = band;
  run.progress_every = hooks.progress_every;
  run.trace = hooks.trace;
  run.on_progress = hooks.on_progress;
  auto warn = [&](int point, std::string what) { warnings.push_back({point, std::move(what)}); };
  PointRun no_contact_run, off_grid_run;
  auto close_no_contact = [&] {
    const PointRun& nc = no_contact_run;
    if (!nc.open()) return;
    std::string what = "no contact at " + nc.Where(program.path_names[nc.path]);
    if (nc.points() > 1) what += " (" + std::to_string(nc.points()) + " points)";
    warn(nc.first, std::move(what));
    no_contact_run = PointRun{};
  };
  auto close_off_grid = [&] {
    const PointRun& og = off_grid_run;
    if (!og.open()) return;
    std::string what = "the contact runs past the contact grid's ends (x = +-";
    what += FormatNumber(RoundUm(half_length_mm));
    what += " mm) at ";
    what += og.Where(program.path_names[og.path]);
    what += " (";
    if (og.points() > 1) {
      what += std::to_string(og.points());
      what += " points, ";
    }
    what += "up to ";
    what += std::to_string(og.most);
    what += " surfels in the rubber off the grid): raise cell.process.contactHalfLengthMm";
    warn(og.first, std::move(what));
    off_grid_run = PointRun{};
  };
  // Extends `pr` with point idx of `path` while `on`; a run never spans two paths.
  auto extend = [](PointRun& pr, bool on, int idx, int path, int amount, auto&& close_run) {
    if (pr.open() && (!on || pr.path != path)) close_run();
    if (!on) return;
    if (!pr.open()) {
      pr.first = idx;
      pr.path = path;
    }
    pr.last = idx;
    pr.most = std::max(pr.most, amount);
  };
  run.on_point = [&](size_t k, const sim::ContactPointResult& r) {
    const int idx = static_cast<int>(k);
    const int path = job.path_of[k];
    extend(no_contact_run, r.no_contact, idx, path, 0, close_no_contact);
    // (A point that collides is rejected for that; its material off the grid adds nothing.)
    const bool off = r.off_grid_surfels > 0 && r.collision_surfels == 0;
    extend(off_grid_run, off, idx, path, r.off_grid_surfels, close_off_grid);
    off_grid += off;
    if (off) off_grid_reach_mm = std::max(off_grid_reach_mm, r.off_grid_reach_mm);
    if (r.no_contact) {
      ++no_contact;
    } else {
      fmin[path] = std::min(fmin[path], r.force_n);
      fmax[path] = std::max(fmax[path], r.force_n);
      fsum[path] += r.force_n;
      ++fcount[path];
    }
    if (!r.converged) warn(idx, "the contact solve did not converge");
    if (!std::isfinite(r.force_n) || !std::isfinite(r.removed_mm3)) {
      warn(idx, "a non-finite force or removal");
    }
    const sim::FixtureCheck::Hit fixture_hit =
        fixtures.Check(points[k].q_WC, points[k].p_WC, cell.wheel, r.approach_mm);
    if (fixture_hit.points > 0) {
      warn(idx, "collision with fixture '" + cell.fixture_names[fixture_hit.fixture] +
                    "': " + std::to_string(fixture_hit.points) + " of its points inside the wheel");
    }
    if (r.collision_surfels > 0 || fixture_hit.points > 0) ++collisions;
    if (r.collision_surfels > 0) {
      warn(idx, "collision: " + std::to_string(r.collision_surfels) +
                    " surfels inside the wheel's body (deeper than the rubber, or where the "
                    "contact cannot reach)");
    }
    out.points_done = k + 1;
    if (hooks.on_point) hooks.on_point(k, r, simulation);
  };
  using Clock = std::chrono::steady_clock;
  auto ms_since = [](Clock::time_point t0) {
    return std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
  };
  auto t0 = Clock::now();
  sim::RunProgram(simulation, points, run);
  close_no_contact();
  close_off_grid();
  std::stable_sort(warnings.begin(), warnings.end(),
                   [](const sim::SimulationWarning& x, const sim::SimulationWarning& y) {
                     return x.contact_point < y.contact_point;
                   });
  for (sim::SimulationWarning& w : warnings) {
    auto* pw = result.add_warnings();
    pw->set_contact_point(w.contact_point);
    pw->set_what(std::move(w.what));
  }
  out.completed = out.points_done == points.size();
  const double simulate_ms = ms_since(t0);
  t0 = Clock::now();

  // Post analysis: `a` over every surfel (the model report), `at` over the toleranced patches'
  // surfels alone (the verdict, result.error and result.classes).
  const sim::Assessment a = sim::Assess(state.d_mm, model.area_mm2, band);
  const sim::Assessment at = AssessToleranced(model, state, job.toleranced, band);
  const auto regions = sim::FindProblemRegions(model, state, band, job.toleranced,
                                               simulation.first_touch(), simulation.last_touch());

  // Verdict: every toleranced surfel in tolerance and no collision.
  auto count_of = [&](sim::ErrorClass c) { return at.count[static_cast<int>(c)]; };
  if (count_of(sim::ErrorClass::kUndercut) > 0) {
    result.add_reasons(std::to_string(count_of(sim::ErrorClass::kUndercut)) +
                       " toleranced surfels are undercut (worst " +
                       FormatNumber(RoundUm(at.max_mm - band.upper_mm)) + " mm above the band)");
  }
  if (count_of(sim::ErrorClass::kGouge) > 0) {
    result.add_reasons(std::to_string(count_of(sim::ErrorClass::kGouge)) +
                       " toleranced surfels are gouged (worst " +
                       FormatNumber(RoundUm(band.lower_mm - at.min_mm)) + " mm below the band)");
  }
  if (count_of(sim::ErrorClass::kNoStock) > 0) {
    result.add_reasons(std::to_string(count_of(sim::ErrorClass::kNoStock)) +
                       " toleranced surfels have no stock, so their error is unknown");
  }
  if (collisions > 0) {
    result.add_reasons(std::to_string(collisions) + " contact points collide with the wheel body");
  }
  if (off_grid > 0) {
    result.add_reasons(std::to_string(off_grid) +
                       " contact points press the wheel past the contact grid's ends (x = +-" +
                       FormatNumber(RoundUm(half_length_mm)) +
                       " mm), where the contact is not modelled: it reaches x = +-" +
                       FormatNumber(RoundUm(off_grid_reach_mm)) +
                       " mm, so raise cell.process.contactHalfLengthMm to " +
                       FormatNumber(SuggestedHalfLengthMm(off_grid_reach_mm)) + " mm or more");
  }
  if (!out.completed) {
    result.add_reasons("stopped after " + std::to_string(out.points_done) + " of " +
                       std::to_string(points.size()) + " contact points: no verdict");
    result.set_verdict(v1::VERDICT_UNSPECIFIED);
  } else {
    result.set_verdict(result.reasons_size() == 0 ? v1::PASS : v1::REJECTED);
  }
  result.set_removed_volume_mm3(simulation.removed_volume_mm3());
  result.set_programmed_points(static_cast<uint32_t>(program.programmed_points));
  result.set_contact_points(static_cast<uint32_t>(points.size()));
  result.set_no_contact_points(no_contact);
  result.set_collision_points(collisions);
  result.set_off_grid_points(off_grid);
  result.set_lower_mm(band.lower_mm);
  result.set_upper_mm(band.upper_mm);
  for (size_t k = 0; k < paths; ++k) {
    auto* f = result.add_forces();
    f->set_name(program.path_names[k]);
    f->set_contact_points(fcount[k]);
    if (fcount[k] > 0) {
      f->set_min_n(fmin[k]);
      f->set_max_n(fmax[k]);
      f->set_mean_n(fsum[k] / fcount[k]);
    }
  }
  for (const sim::ProblemRegion& r : regions) {
    auto* pr = result.add_problem_regions();
    pr->set_kind(r.kind == sim::ErrorClass::kUndercut ? "undercut" : "gouge");
    pr->set_area_mm2(r.area_mm2);
    pr->mutable_centroid_mm()->set_x(r.centroid_mm.x());
    pr->mutable_centroid_mm()->set_y(r.centroid_mm.y());
    pr->mutable_centroid_mm()->set_z(r.centroid_mm.z());
    pr->set_worst_mm(r.worst_mm);
    pr->set_surfels(static_cast<uint32_t>(r.surfels));
    pr->set_first_contact_point(r.first_contact);
    pr->set_last_contact_point(r.last_contact);
  }
  const sim::ErrorHistogram h = a.with_stock() > 0
                                    ? sim::Histogram(state.d_mm, a.min_mm, a.max_mm, 40)
                                    : sim::ErrorHistogram{};
  *result.mutable_model() = MakeModelReport(model, a, h, band);
  FillAssessment(at, result.mutable_error(), result.mutable_classes());
  if (at.with_stock() == 0) result.clear_error();  // no toleranced surfel has an error to give
  auto* t = result.mutable_timings();
  t->set_simulate_ms(simulate_ms);
  t->set_per_contact_point_us(out.points_done == 0 ? 0 : 1000 * simulate_ms / out.points_done);
  t->set_assess_ms(ms_since(t0));
  return out;
}

}  // namespace surfgrind::service
