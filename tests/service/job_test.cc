// Job files at the edge: the bundled example is accepted as written, and every kind of bad input
// gets an error that names the field or file and says why.
#include <gtest/gtest.h>
#include <unistd.h>

#include <fstream>

#include "surfgrind/service/job.h"
#include "surfgrind/sim/error.h"

namespace surfgrind::service {
namespace {

const char* kPlate = R"({
  "workpiece": {
    "design": { "patches": [ {
      "degreeU": 1, "degreeV": 1, "countU": 2, "countV": 2,
      "knotsU": [0, 0, 1, 1], "knotsV": [0, 0, 1, 1],
      "controlPointsMm": [ {"x": 0, "y": 0, "z": 0}, {"x": 100, "y": 0, "z": 0},
                           {"x": 0, "y": 50, "z": 0}, {"x": 100, "y": 50, "z": 0} ] } ] },
    "stock": { "uniformAllowanceMm": 0.2 },
    "sampling": { "spacingMm": 0.25 }
  },
  "tolerance": { "lowerMm": -0.02, "upperMm": 0.02 }
})";

std::string Replace(std::string s, const std::string& from, const std::string& to) {
  const size_t at = s.find(from);
  EXPECT_NE(at, std::string::npos) << from;
  return at == std::string::npos ? s : s.replace(at, from.size(), to);
}

std::filesystem::path Dir() {
  static const auto dir = [] {
    auto d = std::filesystem::temp_directory_path() /
             ("surfgrind_job_test_" + std::to_string(::getpid()));
    std::filesystem::create_directories(d);
    return d;
  }();
  return dir;
}

std::filesystem::path WriteFile(const std::string& name, const std::string& text) {
  const auto p = Dir() / name;
  std::ofstream(p, std::ios::binary) << text;
  return p;
}

// Loads the job and converts all of it; returns the error it raised.
Error LoadError(const std::string& json) {
  try {
    const JobFile f = LoadJobFile(WriteFile("job.json", json));
    ToleranceFromProto(f.job);
    WorkpieceFromProto(f.job.workpiece(), f.base_dir);
  } catch (const Error& e) {
    return e;
  }
  ADD_FAILURE() << "expected an error";
  return Error(ErrorCode::kInternal, "", "");
}

void ExpectError(const std::string& json, ErrorCode code, const std::string& where,
                 const std::string& reason_part) {
  const Error e = LoadError(json);
  EXPECT_EQ(e.code(), code) << e.what();
  EXPECT_NE(e.where().find(where), std::string::npos) << e.what();
  EXPECT_NE(e.reason().find(reason_part), std::string::npos) << e.what();
}

TEST(Job, AcceptsThePlateExampleAsWritten) {
  const JobFile f = LoadJobFile(WriteFile("plate.json", kPlate));
  const sim::ToleranceBand band = ToleranceFromProto(f.job);
  EXPECT_EQ(band.lower_mm, -0.02);
  EXPECT_EQ(band.upper_mm, 0.02);
  const WorkpieceInputs in = WorkpieceFromProto(f.job.workpiece(), f.base_dir);
  ASSERT_EQ(in.patches.size(), 1u);
  EXPECT_EQ(in.stock.kind, sim::StockSpec::Kind::kUniformAllowance);
  EXPECT_EQ(in.stock.uniform_allowance_mm, 0.2);
  EXPECT_EQ(in.sampling.spacing_mm, 0.25);
  EXPECT_EQ(in.sampling.boundary_interval_mm, 0.125);  // documented default: spacing / 2
}

TEST(Job, AcceptsTheBundledExampleFile) {
  const JobFile f =
      LoadJobFile(std::filesystem::path(SURFGRIND_SOURCE_DIR) / "examples/plate.json");
  EXPECT_NO_THROW(WorkpieceFromProto(f.job.workpiece(), f.base_dir));
}

TEST(Job, RejectsAMissingJobFile) {
  try {
    LoadJobFile(Dir() / "nope.json");
    FAIL();
  } catch (const Error& e) {
    EXPECT_EQ(e.code(), ErrorCode::kNotFound);
    EXPECT_NE(e.where().find("nope.json"), std::string::npos);
  }
}

TEST(Job, RejectsAnUnknownFieldByName) {
  ExpectError(Replace(kPlate, "\"stock\":", "\"stok\":"), ErrorCode::kInvalidArgument, "job.json",
              "stok: Cannot find field");
}

TEST(Job, RejectsBrokenJson) {
  ExpectError("{\"workpiece\": ", ErrorCode::kInvalidArgument, "job.json", "is not a valid job");
}

TEST(Job, NamesTheFieldOfAValueOfTheWrongTypeInJsonSpelling) {
  ExpectError(Replace(kPlate, "\"degreeU\": 1", "\"degreeU\": -1"), ErrorCode::kInvalidArgument,
              "job.json", "(workpiece.design.patches[0].degreeU): invalid value -1");
}

TEST(Job, RejectsNaNControlPoint) {
  ExpectError(
      Replace(kPlate, "{\"x\": 100, \"y\": 0, \"z\": 0}", "{\"x\": \"NaN\", \"y\": 0, \"z\": 0}"),
      ErrorCode::kInvalidArgument, "workpiece.design.patches[0].controlPointsMm[1]",
      "is not finite");
}

TEST(Job, RejectsKnotVectorOfTheWrongLength) {
  ExpectError(Replace(kPlate, "\"knotsU\": [0, 0, 1, 1]", "\"knotsU\": [0, 0, 0.5, 1, 1]"),
              ErrorCode::kInvalidArgument, "workpiece.design.patches[0].knotsU",
              "has 5 knots, expected countU + degreeU + 1 = 4");
}

TEST(Job, RejectsDegeneratePatch) {
  ExpectError(Replace(kPlate, "{\"x\": 0, \"y\": 50, \"z\": 0}, {\"x\": 100, \"y\": 50, \"z\": 0}",
                      "{\"x\": 0, \"y\": 0, \"z\": 0}, {\"x\": 100, \"y\": 0, \"z\": 0}"),
              ErrorCode::kInvalidArgument, "workpiece.design.patches[0]", "is degenerate");
}

TEST(Job, RejectsZeroSpacing) {
  ExpectError(Replace(kPlate, "\"spacingMm\": 0.25", "\"spacingMm\": 0"),
              ErrorCode::kInvalidArgument, "workpiece.sampling.spacingMm",
              "is 0 (or missing), expected > 0");
}

TEST(Job, RejectsNegativeSpacing) {
  ExpectError(Replace(kPlate, "\"spacingMm\": 0.25", "\"spacingMm\": -0.5"),
              ErrorCode::kInvalidArgument, "workpiece.sampling.spacingMm", "is -0.5, expected > 0");
}

TEST(Job, RejectsNonPositiveBoundaryInterval) {
  ExpectError(
      Replace(kPlate, "\"spacingMm\": 0.25", "\"spacingMm\": 0.25, \"boundaryIntervalMm\": 0"),
      ErrorCode::kInvalidArgument, "workpiece.sampling.boundaryIntervalMm", "is 0, expected > 0");
}

TEST(Job, RejectsLowerToleranceAboveUpper) {
  ExpectError(Replace(kPlate, "\"lowerMm\": -0.02", "\"lowerMm\": 0.05"),
              ErrorCode::kInvalidArgument, "tolerance", "lowerMm (0.05) is above upperMm (0.02)");
}

TEST(Job, RejectsMissingTolerance) {
  ExpectError(Replace(kPlate, ",\n  \"tolerance\": { \"lowerMm\": -0.02, \"upperMm\": 0.02 }", ""),
              ErrorCode::kInvalidArgument, "tolerance", "is required");
}

TEST(Job, RejectsNaNAllowance) {
  ExpectError(Replace(kPlate, "\"uniformAllowanceMm\": 0.2", "\"uniformAllowanceMm\": \"NaN\""),
              ErrorCode::kInvalidArgument, "workpiece.stock.uniformAllowanceMm", "is not finite");
}

TEST(Job, RejectsBothPatchesAndStepFile) {
  ExpectError(Replace(kPlate, "\"design\": {", "\"design\": { \"stepFile\": \"part.step\","),
              ErrorCode::kInvalidArgument, "workpiece.design",
              "gives both patches and stepFile; give one");
}

TEST(Job, RejectsAMissingStockMeshFileByItsResolvedPath) {
  ExpectError(Replace(kPlate, "\"uniformAllowanceMm\": 0.2", "\"meshFile\": \"no_such_stock.stl\""),
              ErrorCode::kNotFound,
              "workpiece.stock.meshFile: " + (Dir() / "no_such_stock.stl").string(), "");
}

TEST(Job, RejectsAnEmptyStockMeshFile) {
  WriteFile("empty.stl", "");
  ExpectError(Replace(kPlate, "\"uniformAllowanceMm\": 0.2", "\"meshFile\": \"empty.stl\""),
              ErrorCode::kInvalidArgument,
              "workpiece.stock.meshFile: " + (Dir() / "empty.stl").string(), "");
}

TEST(Job, RejectsABrokenStockMeshFile) {
  WriteFile("broken.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n");
  ExpectError(Replace(kPlate, "\"uniformAllowanceMm\": 0.2", "\"meshFile\": \"broken.obj\""),
              ErrorCode::kInvalidArgument,
              "workpiece.stock.meshFile: " + (Dir() / "broken.obj").string(), "out of range");
}

TEST(Job, RejectsAMissingStepFile) {
  ExpectError(
      R"({"workpiece": {"design": {"stepFile": "nope.step"}, "stock": {"uniformAllowanceMm": 0.1},
                 "sampling": {"spacingMm": 1}}, "tolerance": {"lowerMm": -0.1, "upperMm": 0.1}})",
      ErrorCode::kNotFound, "workpiece.design.stepFile: " + (Dir() / "nope.step").string(), "");
}

TEST(Job, RejectsNonPositiveMaxAllowance) {
  ExpectError(Replace(kPlate, "\"uniformAllowanceMm\": 0.2",
                      "\"uniformAllowanceMm\": 0.2, \"maxAllowanceMm\": -1"),
              ErrorCode::kInvalidArgument, "workpiece.stock.maxAllowanceMm", "is -1, expected > 0");
}

}  // namespace
}  // namespace surfgrind::service
