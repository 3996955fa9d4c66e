// Subcommands of the `surfgrind` CLI.
#pragma once

#include <CLI/CLI.hpp>
#include <string>
#include <vector>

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

struct SimulateOptions {
  std::string job_path;
  std::string out_dir;
  std::vector<int> trace;    // contact points (after densification) to trace
  int snapshot_every = 0;    // error-map snapshots every N points (0: none)
  int progress_every = 100;  // online assessment every N points
  bool json = false;
  bool quiet = false;
};

// `surfgrind simulate JOB.json --out DIR [--trace K,...] [--snapshot-every N]`.
void AddSimulateCommand(CLI::App& app, SimulateOptions& options);
int RunSimulate(const SimulateOptions& options);

}  // namespace surfgrind::cli
