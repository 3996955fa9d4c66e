// The cell and the program of a job, validated (field-path errors) and converted to sim_core.
#pragma once

#include <filesystem>
#include <string>
#include <vector>

#include "surfgrind/sim/contact/contact_solver.h"
#include "surfgrind/sim/mesh/triangle_mesh.h"
#include "surfgrind/sim/path/pose.h"
#include "surfgrind/sim/process/simulation.h"
#include "surfgrind/v1/job.pb.h"

namespace surfgrind::service {

struct CellInputs {
  sim::WheelSpec wheel;
  sim::ProcessSpec process;
  sim::DensifyOptions densify;
  std::vector<std::string> fixture_names;
  std::vector<sim::TriangleMesh> fixtures;
};

// Defaults where the job is silent (docs/PROCESS.md says why): pressure exponent 1, a 64 x 64
// contact grid, half-length sqrt(2 R 0.5 mm), max step 0.25 mm and 0.5 degrees.
CellInputs CellFromProto(const v1::Cell& cell, const std::filesystem::path& base_dir,
                         const std::string& field = "cell");

struct ProgramInputs {
  std::string name;
  std::vector<std::string> path_names;
  std::vector<std::vector<sim::PathPoint>> paths;
  size_t programmed_points = 0;
};

// Rejects an empty program or path, NaNs, bad quaternions (norm off by more than 1e-3), a feed
// <= 0, a force < 0, a negative infeed, and both or neither control mode, naming the field
// (program.paths[0].points[12].orientation).
ProgramInputs ProgramFromProto(const v1::Program& program, const std::string& field = "program");

// Rejects a point farther than the wheel can reach from the workpiece (its box, lo..hi, mm).
void CheckReach(const ProgramInputs& program, const sim::WheelSpec& wheel,
                const Eigen::Vector3d& lo_mm, const Eigen::Vector3d& hi_mm,
                const std::string& field = "program");

}  // namespace surfgrind::service
