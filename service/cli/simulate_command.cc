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
#include "surfgrind/service/simulate.h"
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
  cmd->add_flag("--exit-by-verdict", o.exit_by_verdict,
                "Exit 7 when the verdict is REJECTED (default: exit 0 whatever the verdict; it is "
                "in result.json and the summary)");
}

int RunSimulate(const SimulateOptions& o) {
  const auto t_start = Clock::now();
  auto t0 = Clock::now();
  const service::JobFile job = service::LoadJobFile(o.job_path);
  service::ToleranceFromProto(job.job);  // a bad band is reported before the model is built
  if (!job.job.has_workpiece()) ThrowInvalid("workpiece", "is required");
  if (!job.job.has_cell()) ThrowInvalid("cell", "is required to simulate");
  if (!job.job.has_program()) ThrowInvalid("program", "is required to simulate");
  // The output folders are checked before the workpiece's files are loaded and the program is
  // simulated, so that an unwritable --out is not found only at the end.
  std::vector<std::string> subdirs;
  if (!o.trace.empty()) subdirs.push_back("trace");
  if (o.snapshot_every > 0) subdirs.push_back("snapshots");
  PrepareOutputDir("--out", o.out_dir, subdirs);
  const service::WorkpieceInputs in =
      service::WorkpieceFromProto(job.job.workpiece(), job.base_dir);
  const auto model = service::BuildModel(in);
  const service::PreparedSimulation prepared =
      service::PrepareSimulation(job.job, *model, in.patches.size(), job.base_dir);
  const auto& points = prepared.points;
  const double model_ms = Ms(t0);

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

  t0 = Clock::now();
  service::SimulationHooks hooks;
  hooks.progress_every = static_cast<size_t>(o.progress_every);
  hooks.trace = traced;
  hooks.on_progress = [&](const sim::ProgramProgress& p) {
    const sim::Assessment& a = p.assessment;
    spdlog::info(
        "contact point {}/{}: removed {:.4f} mm^3, error max {:+.4f} min {:+.4f} mm, "
        "undercut {:.1f} %, gouge {:.1f} %",
        p.done, p.total, p.removed_volume_mm3, a.max_mm, a.min_mm,
        100 * a.area_share(sim::ErrorClass::kUndercut),
        100 * a.area_share(sim::ErrorClass::kGouge));
    return true;
  };
  hooks.on_point = [&](size_t k, const sim::ContactPointResult& r,
                       sim::ProcessSimulation& simulation) {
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
      sim::WriteErrorMapPng(out / "snapshots" / (std::to_string(k + 1) + ".png"), *model,
                            simulation.state(), prepared.band);
    }
  };
  service::SimulationOutcome outcome = service::Simulate(*model, prepared, hooks);
  v1::SimulationResult& result = outcome.result;
  const sim::SurfelState& state = *outcome.state;
  const sim::ToleranceBand& band = prepared.band;
  const service::ProgramInputs& program = prepared.program;
  const uint32_t no_contact = result.no_contact_points();
  t0 = Clock::now();
  sim::WriteSurfelsPly(out / "surfels.ply", *model, state, band);
  sim::WriteErrorMapPng(out / "error_map.png", *model, state, band);
  auto* t = result.mutable_timings();
  t->set_model_ms(model_ms);
  t->set_write_ms(Ms(t0));
  t->set_total_ms(Ms(t_start));
  service::WriteJsonFile(out / "result.json", result);

  if (o.json) {
    std::cout << service::ToJson(result);
  } else if (!o.quiet) {
    std::printf("surfgrind simulate: %s\n", o.out_dir.c_str());
    std::printf("  verdict    %s\n", result.verdict() == v1::PASS ? "PASS" : "REJECTED");
    for (const auto& reason : result.reasons()) std::printf("    - %s\n", reason.c_str());
    for (const auto& warning : result.model().warnings()) {
      std::printf("  warning    %s\n", warning.c_str());
    }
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
  // Exit 0 whatever the verdict unless asked: scripts rely on it (the verdict is in result.json).
  if (o.exit_by_verdict && result.verdict() != v1::PASS) return service::kExitRejected;
  return service::kExitOk;
}

}  // namespace surfgrind::cli
