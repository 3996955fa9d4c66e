// Subcommands of the `surfgrind` CLI.
#pragma once

#include <CLI/CLI.hpp>
#include <string>

namespace surfgrind::cli {

struct ModelOptions {
  std::string job_path;
  std::string out_dir;
  bool json = false;   // print the report JSON on stdout instead of the summary
  bool quiet = false;  // print nothing on success
  int image_width_px = 1280, image_height_px = 800;
};

// `surfgrind model JOB.json --out DIR`: builds the surfel model and writes report.json,
// surfels.ply and error_map.png into DIR. Returns the process exit code.
void AddModelCommand(CLI::App& app, ModelOptions& options);
int RunModel(const ModelOptions& options);

}  // namespace surfgrind::cli
