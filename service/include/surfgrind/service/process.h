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

// Limits on the cell's and the program's magnitudes (docs/PROCESS.md, "Validation", says why).
// Each is far past any real cell, so only a typo or a unit mix-up reaches one; past them the
// removal model overflows to Inf or NaN.
namespace limits {
inline constexpr double kMaxWheelRadiusMm = 5000;           // and at least kMinWheelSizeMm
inline constexpr double kMaxWheelWidthMm = 5000;            // and at least kMinWheelSizeMm
inline constexpr double kMinWheelSizeMm = 1;                // radius and width
inline constexpr double kMinYoungsModulusMpa = 1e-3;        // 1 kPa, softer than any foam
inline constexpr double kMaxYoungsModulusMpa = 1e6;         // five times steel
inline constexpr double kMaxBeltSpeedMPerS = 200;           // belts run at 5 to 60 m/s
inline constexpr double kMaxGritFactor = 1000;              // K_A is about 1
inline constexpr double kMaxRemovalCoefficientMm2PerN = 1;  // C_A is about 1e-5 to 1e-4
inline constexpr double kMaxPressureExponent = 4;           // alpha is 0.5 to 1.5
inline constexpr double kMaxPositionMm = 100'000;           // |x|, |y|, |z| of a point: 100 m
inline constexpr double kMaxAngleDeg = 360;                 // |A|, |B|, |C|, |W|, |P|, |R|
inline constexpr double kMaxForceN = 10'000;                // belt grinding presses 5 to 500 N
inline constexpr double kMinFeedMmPerS = 1e-3;              // 1 um/s
inline constexpr double kMaxFeedMmPerS = 10'000;            // 10 m/s
inline constexpr double kMinContactHalfLengthMm = 0.1;      // contacts are millimetres long
}  // namespace limits

struct CellInputs {
  sim::WheelSpec wheel;
  sim::ProcessSpec process;
  sim::DensifyOptions densify;
  std::vector<std::string> fixture_names;
  std::vector<sim::TriangleMesh> fixtures;
};

// Defaults where the job is silent (docs/PROCESS.md says why): pressure exponent 1, a 64 x 64
// contact grid, half-length sqrt(2 R 0.5 mm), max step 0.25 mm and 0.5 degrees. Rejects values
// out of their range or past the limits above (the rubber may be no thicker than the radius),
// naming the field (cell.belt.speedMPerS).
CellInputs CellFromProto(const v1::Cell& cell, const std::filesystem::path& base_dir,
                         const std::string& field = "cell");

struct ProgramInputs {
  std::string name;
  std::vector<std::string> path_names;
  std::vector<std::vector<sim::PathPoint>> paths;
  size_t programmed_points = 0;
};

// Rejects an empty program, a path of fewer than two points, NaNs, bad quaternions (norm off by
// more than 1e-3), a feed <= 0, a force < 0, a negative infeed, both or neither control mode,
// and magnitudes past the limits above (an infeed past kMaxWheelRadiusMm: no wheel has rubber
// that thick), naming the field (program.paths[0].points[12].orientation).
ProgramInputs ProgramFromProto(const v1::Program& program, const std::string& field = "program");

// Rejects a point farther than the wheel can reach from the workpiece (its box, lo..hi, mm).
void CheckReach(const ProgramInputs& program, const sim::WheelSpec& wheel,
                const Eigen::Vector3d& lo_mm, const Eigen::Vector3d& hi_mm,
                const std::string& field = "program");

// Rejects an infeed deeper than the wheel's rubber (a deeper one drives the hub into the part),
// or, on a half-space wheel without a rubber thickness, deeper than its radius (the wheel's
// centre would reach the part's surface).
void CheckInfeed(const ProgramInputs& program, const sim::WheelSpec& wheel,
                 const std::string& field = "program");

}  // namespace surfgrind::service
