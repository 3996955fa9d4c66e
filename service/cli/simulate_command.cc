// `surfgrind simulate JOB.json --out DIR`: the program run on the surfel model, offline.
#include <spdlog/spdlog.h>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <iostream>
#include <sstream>

#include "cli/commands.h"
#include "surfgrind/service/exit_codes.h"
#include "surfgrind/service/job.h"
#include "surfgrind/service/process.h"
#include "surfgrind/service/report.h"
#include "surfgrind/sim/error.h"
#include "surfgrind/sim/io/atomic_file.h"
#include "surfgrind/sim/io/error_map.h"
#include "surfgrind/sim/io/ply_writer.h"
#include "surfgrind/sim/process/fixture_check.h"
#include "surfgrind/sim/process/simulation.h"

namespace surfgrind::cli {
namespace {

using Clock = std::chrono::steady_clock;
double Ms(Clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
}

void WriteTraceCsv(const std::filesystem::path& path, const sim::ContactTrace& t) {
  sim::AtomicFile out(path);
  out.Write("x_mm,y_mm,penetration_mm,pressure_mpa,removal_mm\n");
  char line[160];
  for (int j = 0; j < t.grid.ny; ++j) {
    for (int i = 0; i < t.grid.nx; ++i) {
      const size_t c = i + static_cast<size_t>(t.grid.nx) * j;
      const double x = t.grid.x0_mm + (i + 0.5) * t.grid.dx_mm;
      const double y = t.grid.y0_mm + (j + 0.5) * t.grid.dy_mm;
      const int n = std::snprintf(line, sizeof line, "%.6g,%.6g,%.6g,%.6g,%.6g\n", x, y,
                                  t.penetration_mm[c], t.pressure_mpa[c], t.removal_mm[c]);
      out.Write(line, static_cast<size_t>(n));
    }
  }
  out.Commit();
}

}  // namespace

void AddSimulateCommand(CLI::App& app, SimulateOptions& o) {
  CLI::App* cmd = app.add_subcommand(
      "simulate",
      "Simulate a job's program on its workpiece: removal, final error, verdict; "
      "writes result.json, surfels.ply, error_map.png, traces and snapshots");
  cmd->add_option("job", o.job_path, "Job file (proto JSON) with workpiece, cell and program")
      ->required();
  cmd->add_option("--out", o.out_dir, "Output folder (created if missing)")->required();
  cmd->add_option("--trace", o.trace, "Contact points (after densification) to trace, K,...")
      ->delimiter(',');
  cmd->add_option("--snapshot-every", o.snapshot_every,
                  "Write the error map every N contact points into DIR/snapshots/")
      ->check(CLI::NonNegativeNumber);
  cmd->add_option("--progress-every", o.progress_every,
                  "Online assessment every N contact points (logged with -v)")
      ->check(CLI::PositiveNumber);
  cmd->add_flag("--json", o.json, "Print the result JSON on stdout instead of the summary");
  cmd->add_flag("-q,--quiet", o.quiet, "Print nothing on success");
}

int RunSimulate(const SimulateOptions& o) {
  const auto t_start = Clock::now();
  v1::SimulationResult result;
  auto t0 = Clock::now();
  const service::JobFile job = service::LoadJobFile(o.job_path);
  const sim::ToleranceBand band = service::ToleranceFromProto(job.job);
  if (!job.job.has_workpiece()) ThrowInvalid("workpiece", "is required");
  if (!job.job.has_cell()) ThrowInvalid("cell", "is required to simulate");
  if (!job.job.has_program()) ThrowInvalid("program", "is required to simulate");
  const service::WorkpieceInputs in =
      service::WorkpieceFromProto(job.job.workpiece(), job.base_dir);
  const service::CellInputs cell = service::CellFromProto(job.job.cell(), job.base_dir);
  const service::ProgramInputs program = service::ProgramFromProto(job.job.program());
  const std::vector<uint8_t> toleranced = service::TolerancedPatches(job.job, in.patches.size());

  const auto model = service::BuildModel(in);
  sim::SurfelState state = sim::MakeSurfelState(*model);
  Eigen::Vector3d lo = Eigen::Vector3d::Constant(INFINITY), hi = -lo;
  for (size_t i = 0; i < model->size(); ++i) {
    lo = lo.cwiseMin(state.DisplacedPoint(*model, i).cast<double>());
    hi = hi.cwiseMax(state.DisplacedPoint(*model, i).cast<double>());
  }
  service::CheckReach(program, cell.wheel, lo, hi);
  const double model_ms = Ms(t0);

  // Densify every path; contact points are numbered across the whole program.
  std::vector<sim::ContactPoint> points;
  std::vector<int> path_of;
  for (size_t k = 0; k < program.paths.size(); ++k) {
    for (const sim::ContactPoint& cp : sim::Densify(program.paths[k], cell.densify)) {
      points.push_back(cp);
      path_of.push_back(static_cast<int>(k));
    }
  }
  std::vector<uint8_t> traced(points.size(), 0);
  for (int k : o.trace) {
    if (k < 0 || static_cast<size_t>(k) >= points.size()) {
      ThrowInvalid("--trace", "point " + std::to_string(k) + " does not exist; the program has " +
                                  std::to_string(points.size()) +
                                  " contact points after densification");
    }
    traced[k] = 1;
  }
  const std::filesystem::path out(o.out_dir);
  std::error_code ec;
  std::filesystem::create_directories(out, ec);
  if (ec) ThrowInvalid(o.out_dir, "cannot be created: " + ec.message());
  if (!o.trace.empty()) std::filesystem::create_directories(out / "trace");
  if (o.snapshot_every > 0) std::filesystem::create_directories(out / "snapshots");

  t0 = Clock::now();
  sim::ProcessSimulation simulation(*model, state, cell.wheel, cell.process);
  // Fixtures are sampled at a quarter of the face width, at most 1 mm apart.
  const sim::FixtureCheck fixtures(cell.fixtures, std::min(1.0, 0.25 * cell.wheel.width_mm));
  std::vector<double> fmin(program.paths.size(), INFINITY), fmax(program.paths.size(), 0),
      fsum(program.paths.size(), 0);
  std::vector<uint32_t> fcount(program.paths.size(), 0);
  uint32_t no_contact = 0, collisions = 0;
  sim::RunOptions run;
  run.band = band;
  run.progress_every = static_cast<size_t>(o.progress_every);
  run.trace = traced;
  run.on_progress = [&](const sim::ProgramProgress& p) {
    const sim::Assessment& a = p.assessment;
    spdlog::info(
        "contact point {}/{}: removed {:.4f} mm^3, error max {:+.4f} min {:+.4f} mm, "
        "undercut {:.1f} %, gouge {:.1f} %",
        p.done, p.total, p.removed_volume_mm3, a.max_mm, a.min_mm,
        100 * a.area_share(sim::ErrorClass::kUndercut),
        100 * a.area_share(sim::ErrorClass::kGouge));
    return true;
  };
  run.on_point = [&](size_t k, const sim::ContactPointResult& r) {
    const int idx = static_cast<int>(k);
    const int path = path_of[k];
    if (r.no_contact) {
      ++no_contact;
    } else {
      fmin[path] = std::min(fmin[path], r.force_n);
      fmax[path] = std::max(fmax[path], r.force_n);
      fsum[path] += r.force_n;
      ++fcount[path];
    }
    if (!r.converged) {
      auto* w = result.add_warnings();
      w->set_contact_point(idx);
      w->set_what("the contact solve did not converge");
    }
    if (!std::isfinite(r.force_n) || !std::isfinite(r.removed_mm3)) {
      auto* w = result.add_warnings();
      w->set_contact_point(idx);
      w->set_what("a non-finite force or removal");
    }
    const sim::FixtureCheck::Hit fixture_hit =
        fixtures.Check(points[k].q_WC, points[k].p_WC, cell.wheel, r.approach_mm);
    if (fixture_hit.points > 0) {
      auto* w = result.add_warnings();
      w->set_contact_point(idx);
      w->set_what("collision with fixture '" + cell.fixture_names[fixture_hit.fixture] +
                  "': " + std::to_string(fixture_hit.points) + " of its points inside the wheel");
    }
    if (r.collision_surfels > 0 || fixture_hit.points > 0) ++collisions;
    if (r.collision_surfels > 0) {
      auto* w = result.add_warnings();
      w->set_contact_point(idx);
      w->set_what("collision: " + std::to_string(r.collision_surfels) +
                  " surfels inside the wheel body off its face");
    }
    if (traced[k]) {
      const sim::ContactTrace& tr = simulation.last_trace();
      WriteTraceCsv(out / "trace" / (std::to_string(k) + ".csv"), tr);
      const sim::FieldPanel base{"",
                                 "",
                                 tr.grid.nx,
                                 tr.grid.ny,
                                 tr.grid.x0_mm,
                                 tr.grid.y0_mm,
                                 tr.grid.dx_mm,
                                 tr.grid.dy_mm,
                                 {},
                                 tr.mask};
      sim::FieldPanel panels[3] = {base, base, base};
      panels[0].title = "contact situation: penetration";
      panels[0].unit = "mm";
      panels[0].values = tr.penetration_mm;
      panels[1].title = "pressure";
      panels[1].unit = "MPa";
      panels[1].values = tr.pressure_mpa;
      panels[2].title = "removal";
      panels[2].unit = "mm";
      panels[2].values = tr.removal_mm;
      char title[160];
      std::snprintf(title, sizeof title, "contact point %zu: force %.2f N, approach %.4f mm", k,
                    r.force_n, r.approach_mm);
      sim::WriteFieldPanelsPng(out / "trace" / (std::to_string(k) + ".png"), title, panels);
    }
    if (o.snapshot_every > 0 && (k + 1) % static_cast<size_t>(o.snapshot_every) == 0) {
      simulation.FlushNormals();
      sim::WriteErrorMapPng(out / "snapshots" / (std::to_string(k + 1) + ".png"), *model, state,
                            band);
    }
  };
  sim::RunProgram(simulation, points, run);
  const double simulate_ms = Ms(t0);

  t0 = Clock::now();
  // Post analysis over the toleranced patches.
  sim::SurfelArray<float> d_tol(state.d_mm), area_tol(model->area_mm2);
  for (size_t i = 0; i < model->size(); ++i) {
    if (!toleranced[model->patch_id[i]]) {
      d_tol[i] = 0.0f;  // counts as ok; carries no area
      area_tol[i] = 0.0f;
    }
  }
  const sim::Assessment a = sim::Assess(state.d_mm, model->area_mm2, band);
  const sim::Assessment at = sim::Assess(d_tol, area_tol, band);
  const auto regions = sim::FindProblemRegions(*model, state, band, toleranced,
                                               simulation.first_touch(), simulation.last_touch());
  const double assess_ms = Ms(t0);

  // Verdict: every toleranced surfel in tolerance and no collision.
  auto count_of = [&](sim::ErrorClass c) { return at.count[static_cast<int>(c)]; };
  if (count_of(sim::ErrorClass::kUndercut) > 0) {
    result.add_reasons(std::to_string(count_of(sim::ErrorClass::kUndercut)) +
                       " toleranced surfels are undercut (worst " +
                       std::to_string(at.max_mm - band.upper_mm) + " mm above the band)");
  }
  if (count_of(sim::ErrorClass::kGouge) > 0) {
    result.add_reasons(std::to_string(count_of(sim::ErrorClass::kGouge)) +
                       " toleranced surfels are gouged (worst " +
                       std::to_string(band.lower_mm - at.min_mm) + " mm below the band)");
  }
  if (count_of(sim::ErrorClass::kNoStock) > 0) {
    result.add_reasons(std::to_string(count_of(sim::ErrorClass::kNoStock)) +
                       " toleranced surfels have no stock, so their error is unknown");
  }
  if (collisions > 0) {
    result.add_reasons(std::to_string(collisions) + " contact points collide with the wheel body");
  }
  result.set_verdict(result.reasons_size() == 0 ? v1::PASS : v1::REJECTED);
  result.set_removed_volume_mm3(simulation.removed_volume_mm3());
  result.set_programmed_points(static_cast<uint32_t>(program.programmed_points));
  result.set_contact_points(static_cast<uint32_t>(points.size()));
  result.set_no_contact_points(no_contact);
  result.set_collision_points(collisions);
  result.set_lower_mm(band.lower_mm);
  result.set_upper_mm(band.upper_mm);
  for (size_t k = 0; k < program.paths.size(); ++k) {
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
  *result.mutable_model() = service::MakeModelReport(*model, a, h, band);
  *result.mutable_error() = result.model().error();
  *result.mutable_classes() = result.model().classes();

  t0 = Clock::now();
  sim::WriteSurfelsPly(out / "surfels.ply", *model, state, band);
  sim::WriteErrorMapPng(out / "error_map.png", *model, state, band);
  auto* t = result.mutable_timings();
  t->set_model_ms(model_ms);
  t->set_simulate_ms(simulate_ms);
  t->set_per_contact_point_us(points.empty() ? 0 : 1000 * simulate_ms / points.size());
  t->set_assess_ms(assess_ms);
  t->set_write_ms(Ms(t0));
  t->set_total_ms(Ms(t_start));
  service::WriteJsonFile(out / "result.json", result);

  if (o.json) {
    std::cout << service::ToJson(result);
  } else if (!o.quiet) {
    std::printf("surfgrind simulate: %s\n", o.out_dir.c_str());
    std::printf("  verdict    %s\n", result.verdict() == v1::PASS ? "PASS" : "REJECTED");
    for (const auto& reason : result.reasons()) std::printf("    - %s\n", reason.c_str());
    std::printf("  program    %s: %u programmed points, %u contact points, %u without contact\n",
                program.name.c_str(), result.programmed_points(), result.contact_points(),
                no_contact);
    std::printf("  removed    %.4f mm^3\n", result.removed_volume_mm3());
    for (const auto& f : result.forces()) {
      std::printf("  force      %s: min %.3f  mean %.3f  max %.3f N\n", f.name().c_str(), f.min_n(),
                  f.mean_n(), f.max_n());
    }
    if (result.has_error()) {
      std::printf("  error      min %+.4f  max %+.4f  mean %+.4f mm\n", result.error().min_mm(),
                  result.error().max_mm(), result.error().mean_mm());
    }
    std::printf("  regions    %d problem regions, %d warnings\n", result.problem_regions_size(),
                result.warnings_size());
    std::printf("  timings    %.1f us per contact point, total %.1f ms\n",
                t->per_contact_point_us(), t->total_ms());
  }
  return service::kExitOk;
}

}  // namespace surfgrind::cli
