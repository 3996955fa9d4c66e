#include <spdlog/spdlog.h>
#include <unistd.h>

#include <cerrno>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <iostream>

#include "cli/commands.h"
#include "surfgrind/service/exit_codes.h"
#include "surfgrind/service/job.h"
#include "surfgrind/service/report.h"
#include "surfgrind/sim/error.h"
#include "surfgrind/sim/io/error_map.h"
#include "surfgrind/sim/io/ply_writer.h"
#include "surfgrind/sim/surfel/surfel_state.h"

namespace surfgrind::cli {
namespace {

using Clock = std::chrono::steady_clock;
double Ms(Clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
}

constexpr int kHistogramBins = 40;

namespace fs = std::filesystem;

// The nearest existing ancestor of `p` (or `p` itself) when it is not a folder: the file in the
// way of creating `p`. Empty if there is none.
fs::path FileInTheWay(const fs::path& p) {
  for (fs::path q = p; !q.empty(); q = q.parent_path()) {
    std::error_code ec;
    const fs::file_status st = fs::status(q, ec);
    if (fs::exists(st)) return fs::is_directory(st) ? fs::path() : q;
    if (q == q.parent_path()) break;
  }
  return {};
}

void CreateDirectory(const fs::path& dir) {
  std::error_code ec;
  fs::create_directories(dir, ec);
  if (!ec && fs::is_directory(dir, ec)) return;
  std::string reason = "cannot be created: " + (ec ? ec.message() : "not a directory");
  const fs::path blocker = FileInTheWay(dir);
  if (blocker == dir) {
    reason += " (a file is in the way)";
  } else if (!blocker.empty()) {
    reason += " (" + blocker.string() + " is a file, in the way)";
  }
  ThrowInvalid(dir.string(), reason);
}

// Creates and removes a file in `dir`, so that a folder we may not write to is found before the
// work rather than after it.
void ProbeWritable(const fs::path& dir) {
  std::string name = (dir / ".surfgrind-write-test-XXXXXX").string();
  const int fd = ::mkstemp(name.data());
  if (fd < 0) {
    const int err = errno;
    ThrowInvalid(dir.string(), std::string("cannot be written to: ") + std::strerror(err) +
                                   " (a file could not be created in it)");
  }
  ::close(fd);
  ::unlink(name.c_str());
}

void PrintSummary(const std::string& out_dir, const service::WorkpieceInputs& in,
                  const v1::ModelReport& r) {
  const auto& c = r.classes();
  std::printf("surfgrind model: %s\n", out_dir.c_str());
  std::printf("  design     %s, %u patch(es)\n", in.design_source.c_str(), r.patch_count());
  std::printf("  stock      %s\n", in.stock_source.c_str());
  std::printf("  surfels    %llu (%llu grid, %llu boundary), %llu with no stock hit\n",
              static_cast<unsigned long long>(r.surfel_count()),
              static_cast<unsigned long long>(r.grid_surfel_count()),
              static_cast<unsigned long long>(r.boundary_surfel_count()),
              static_cast<unsigned long long>(r.no_hit_count()));
  for (const std::string& skipped : r.skipped_patches()) {
    std::printf("  skipped    %s\n", skipped.c_str());
  }
  for (const std::string& warning : r.warnings()) std::printf("  warning    %s\n", warning.c_str());
  std::printf("  tolerance  [%+.4f, %+.4f] mm\n", r.lower_mm(), r.upper_mm());
  if (r.has_error()) {
    std::printf("  error      min %+.4f  max %+.4f  mean %+.4f  rms %.4f mm\n", r.error().min_mm(),
                r.error().max_mm(), r.error().mean_mm(), r.error().rms_mm());
  } else {
    std::printf("  error      unknown: no surfel found stock\n");
  }
  std::printf(
      "  classes    ok %llu (%.1f %%)  undercut %llu (%.1f %%)  gouge %llu (%.1f %%)  "
      "no stock %llu (%.1f %%) of %.1f mm^2\n",
      static_cast<unsigned long long>(c.ok_count()), 100 * c.ok_area_share(),
      static_cast<unsigned long long>(c.undercut_count()), 100 * c.undercut_area_share(),
      static_cast<unsigned long long>(c.gouge_count()), 100 * c.gouge_area_share(),
      static_cast<unsigned long long>(c.no_stock_count()), 100 * c.no_stock_area_share(),
      c.total_area_mm2());
  const auto& t = r.timings();
  std::printf(
      "  timings    load %.1f  sample %.1f  stock %.1f  normals %.1f  assess %.2f  "
      "write %.1f  total %.1f ms\n",
      t.load_ms(), t.sample_ms(), t.stock_ms(), t.normals_ms(), t.assess_ms(), t.write_ms(),
      t.total_ms());
  std::printf("  wrote      %s/report.json, %s/surfels.ply, %s/error_map.png\n", out_dir.c_str(),
              out_dir.c_str(), out_dir.c_str());
}

}  // namespace

void PrepareOutputDir(const std::string& flag, const std::string& dir,
                      const std::vector<std::string>& subdirs) {
  if (dir.empty()) ThrowInvalid(flag, "empty path");
  const fs::path out(dir);
  CreateDirectory(out);
  ProbeWritable(out);
  for (const std::string& sub : subdirs) {
    CreateDirectory(out / sub);
    ProbeWritable(out / sub);
  }
}

void AddModelCommand(CLI::App& app, ModelOptions& o) {
  CLI::App* cmd = app.add_subcommand(
      "model",
      "Build the surfel model of a job's workpiece and assess its error against the "
      "tolerance; writes report.json, surfels.ply and error_map.png");
  cmd->add_option("job", o.job_path, "Job file (proto JSON)")->required();
  cmd->add_option("--out", o.out_dir, "Output folder (created if missing)")->required();
  cmd->add_flag("--json", o.json, "Print the report JSON on stdout instead of the summary");
  cmd->add_flag("-q,--quiet", o.quiet, "Print nothing on success");
  cmd->add_option("--image-width", o.image_width_px, "Error map width in pixels")
      ->check(CLI::Range(200, 8000));
  cmd->add_option("--image-height", o.image_height_px, "Error map height in pixels")
      ->check(CLI::Range(150, 8000));
}

int RunModel(const ModelOptions& o) {
  const auto t_start = Clock::now();
  v1::Timings timings;

  auto t0 = Clock::now();
  const service::JobFile job = service::LoadJobFile(o.job_path);
  const sim::ToleranceBand band = service::ToleranceFromProto(job.job);
  if (!job.job.has_workpiece()) ThrowInvalid("workpiece", "is required");
  // Before the workpiece's files are loaded and the model built, which can take a while.
  PrepareOutputDir("--out", o.out_dir);
  const service::WorkpieceInputs in =
      service::WorkpieceFromProto(job.job.workpiece(), job.base_dir);
  timings.set_load_ms(Ms(t0));
  spdlog::info("loaded {} ({}; {}) in {:.1f} ms", o.job_path, in.design_source, in.stock_source,
               timings.load_ms());

  const auto model = service::BuildModel(in);
  timings.set_sample_ms(model->timings.sample_ms);
  timings.set_stock_ms(model->timings.stock_ms);
  spdlog::info("built {} surfels: sampling {:.1f} ms, stock {:.1f} ms", model->size(),
               model->timings.sample_ms, model->timings.stock_ms);

  t0 = Clock::now();
  const sim::SurfelState state = sim::MakeSurfelState(*model);
  timings.set_normals_ms(Ms(t0));

  t0 = Clock::now();
  const sim::Assessment a = sim::Assess(state.d_mm, model->area_mm2, band);
  const sim::ErrorHistogram h = a.with_stock() > 0
                                    ? sim::Histogram(state.d_mm, a.min_mm, a.max_mm, kHistogramBins)
                                    : sim::ErrorHistogram{};
  timings.set_assess_ms(Ms(t0));

  t0 = Clock::now();
  const std::filesystem::path out(o.out_dir);
  sim::WriteSurfelsPly(out / "surfels.ply", *model, state, band);
  sim::WriteErrorMapPng(out / "error_map.png", *model, state, band,
                        {o.image_width_px, o.image_height_px});
  timings.set_write_ms(Ms(t0));

  v1::ModelReport report = service::MakeModelReport(*model, a, h, band);
  timings.set_total_ms(Ms(t_start));
  *report.mutable_timings() = timings;
  service::WriteJsonFile(out / "report.json", report);

  if (o.json) {
    std::cout << service::ToJson(report);
  } else if (!o.quiet) {
    PrintSummary(o.out_dir, in, report);
  }
  return service::kExitOk;
}

}  // namespace surfgrind::cli
