// The job format (proto/surfgrind/v1/job.proto) at the edge: reading job files, validating them
// with field-path errors, and converting them to sim_core's plain types. The CLI and the daemon
// share this one conversion module; sim_core never sees protobuf.
#pragma once

#include <filesystem>
#include <memory>
#include <string>
#include <string_view>
#include <vector>

#include "surfgrind/sim/assess/assessment.h"
#include "surfgrind/sim/geometry/patch.h"
#include "surfgrind/sim/mesh/triangle_mesh.h"
#include "surfgrind/sim/surfel/workpiece_model.h"
#include "surfgrind/v1/job.pb.h"

namespace surfgrind::service {

// Parses proto JSON with protobuf's own parser. Unknown fields are an error that names them.
// Throws surfgrind::Error (INVALID_ARGUMENT, where = source) whose reason names the field path in
// the job's JSON spelling, e.g. "(workpiece.design.patches[0].degreeU): invalid value -1".
// The text must be strict RFC 8259 JSON (no trailing commas, single quotes, unquoted keys or
// comments, which protobuf's parser would let through); a syntax error's `where` is
// "source:LINE:COL". A leading UTF-8 byte order mark is skipped.
v1::Job ParseJobJson(std::string_view json, const std::string& source);

struct JobFile {
  v1::Job job;
  std::filesystem::path path;      // as given
  std::filesystem::path base_dir;  // relative paths in the job resolve against this folder
};

// Reads and parses a job file: NOT_FOUND if it does not exist; INVALID_ARGUMENT if it is a
// directory or cannot be read (with the system's reason), and as above.
JobFile LoadJobFile(const std::filesystem::path& path);
// The text of a job (or cell) file. A missing file is NOT_FOUND ("no such file"); a folder or an
// unreadable file is INVALID_ARGUMENT with the reason.
std::string ReadJobText(const std::filesystem::path& path);
// A file holding only a Cell in proto JSON: checked as strictly as a job, positions in its own
// lines and columns, field paths as in a job (`cell.wheel.radiusMm`).
v1::Cell ParseCellJson(std::string_view json, const std::string& source);

// A workpiece's inputs in sim_core's types. Owns what sim_core only borrows.
struct WorkpieceInputs {
  std::vector<std::unique_ptr<sim::SurfacePatch>> patches;
  std::vector<const sim::SurfacePatch*> patch_ptrs;  // views of `patches`, for the build
  std::unique_ptr<sim::TriangleMesh> stock_mesh;     // set when the stock is a mesh file
  sim::StockSpec stock;
  sim::SamplingSpec sampling;
  std::string design_source;  // "1 NURBS patch" or the STEP file's path
  std::string stock_source;   // "uniform allowance 0.2 mm" or the mesh file's path
};

// Validates `w` (field paths start with `field`) and loads the files it names (STEP, stock mesh),
// resolving relative paths against base_dir. Throws surfgrind::Error naming the field or file.
WorkpieceInputs WorkpieceFromProto(const v1::Workpiece& w, const std::filesystem::path& base_dir,
                                   const std::string& field = "workpiece");

// Builds the surfel model of validated inputs. The model's own errors (a spacing that makes too
// many surfels, a design with nothing to sample) come back with the job's field path
// (`workpiece.sampling.spacingMm`).
std::shared_ptr<const sim::WorkpieceModel> BuildModel(const WorkpieceInputs& in,
                                                      const std::string& field = "workpiece");

// Validates the tolerance band: present, finite, lower <= upper.
sim::ToleranceBand ToleranceFromProto(const v1::Job& job, const std::string& field = "tolerance");

// Which patches the band applies to: one flag per patch (all when tolerance.patchIds is empty).
// An id that names no patch is an error naming it.
std::vector<uint8_t> TolerancedPatches(const v1::Job& job, size_t patch_count,
                                       const std::string& field = "tolerance");

}  // namespace surfgrind::service
