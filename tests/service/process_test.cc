// The cell and the program at the edge: examples/plate_pass.json is accepted as written, and
// every bad program gets an error that names the field.
#include "surfgrind/service/process.h"

#include <gtest/gtest.h>

#include <fstream>
#include <sstream>

#include "surfgrind/service/job.h"
#include "surfgrind/sim/error.h"

namespace surfgrind::service {
namespace {

std::string PlatePass() {
  std::ifstream in(std::filesystem::path(SURFGRIND_SOURCE_DIR) / "examples/plate_pass.json");
  std::stringstream s;
  s << in.rdbuf();
  return s.str();
}

std::string Replace(std::string s, const std::string& from, const std::string& to) {
  const size_t at = s.find(from);
  EXPECT_NE(at, std::string::npos) << from;
  return at == std::string::npos ? s : s.replace(at, from.size(), to);
}

Error ProgramError(const std::string& json) {
  try {
    const v1::Job job = ParseJobJson(json, "job.json");
    CellFromProto(job.cell(), ".");
    const ProgramInputs p = ProgramFromProto(job.program());
    CheckReach(p, CellFromProto(job.cell(), ".").wheel, Eigen::Vector3d(0, 0, 0),
               Eigen::Vector3d(100, 50, 0.2));
  } catch (const Error& e) {
    return e;
  }
  ADD_FAILURE() << "expected an error";
  return Error(ErrorCode::kInternal, "", "");
}

void Expect(const std::string& json, const std::string& where, const std::string& reason) {
  const Error e = ProgramError(json);
  EXPECT_EQ(e.code(), ErrorCode::kInvalidArgument) << e.what();
  EXPECT_NE(e.where().find(where), std::string::npos) << e.what();
  EXPECT_NE(e.reason().find(reason), std::string::npos) << e.what();
}

TEST(Program, AcceptsThePlatePassExampleAsWritten) {
  const v1::Job job = ParseJobJson(PlatePass(), "plate_pass.json");
  const CellInputs cell = CellFromProto(job.cell(), ".");
  EXPECT_EQ(cell.wheel.radius_mm, 50);
  EXPECT_EQ(cell.wheel.model, sim::ContactModel::kElasticLayer);
  EXPECT_DOUBLE_EQ(cell.process.belt_speed_mm_s, 20000.0);  // 20 m/s, given in m/s
  const ProgramInputs p = ProgramFromProto(job.program());
  ASSERT_EQ(p.paths.size(), 1u);
  ASSERT_EQ(p.paths[0].size(), 2u);
  EXPECT_TRUE(p.paths[0][0].force_control);
  EXPECT_EQ(p.paths[0][0].force_n, 20);
  EXPECT_EQ(p.paths[0][1].p_WC.x(), 80);
}

TEST(Program, RejectsAProgramWithoutPaths) {
  v1::Program program;
  try {
    ProgramFromProto(program);
    FAIL();
  } catch (const Error& e) {
    EXPECT_EQ(e.where(), "program.paths");
    EXPECT_NE(e.reason().find("is empty"), std::string::npos);
  }
}

TEST(Program, RejectsAPathWithoutPoints) {
  const v1::Job job = ParseJobJson(PlatePass(), "j");
  v1::Program program = job.program();
  program.mutable_paths(0)->clear_points();
  try {
    ProgramFromProto(program);
    FAIL();
  } catch (const Error& e) {
    EXPECT_EQ(e.where(), "program.paths[0].points");
    EXPECT_NE(e.reason().find("is empty"), std::string::npos);
  }
}

TEST(Program, RejectsAQuaternionFarFromUnitNorm) {
  Expect(Replace(PlatePass(), R"("orientation": {"w": 1, "x": 0, "y": 0, "z": 0},
      "forceN": 20, "feedMmPerS": 10 },)",
                 R"("orientation": {"w": 0.2, "x": 0, "y": 0, "z": 0},
      "forceN": 20, "feedMmPerS": 10 },)"),
         "program.paths[0].points[0].orientation", "has norm 0.2");
}

TEST(Program, RejectsANaNPosition) {
  Expect(
      Replace(PlatePass(), R"({"x": 80, "y": 25, "z": 0.2})", R"({"x": "NaN", "y": 25, "z": 0.2})"),
      "program.paths[0].points[1].positionMm.x", "is not finite");
}

TEST(Program, RejectsANonPositiveFeed) {
  Expect(Replace(PlatePass(), R"("forceN": 20, "feedMmPerS": 10 } ] } ] })",
                 R"("forceN": 20, "feedMmPerS": 0 } ] } ] })"),
         "program.paths[0].points[1].feedMmPerS", "expected > 0");
}

TEST(Program, RejectsANegativeForce) {
  Expect(Replace(PlatePass(), R"("forceN": 20, "feedMmPerS": 10 } ] } ] })",
                 R"("forceN": -5, "feedMmPerS": 10 } ] } ] })"),
         "program.paths[0].points[1].forceN", "is -5, expected >= 0");
}

TEST(Program, RejectsNeitherControlMode) {
  Expect(Replace(PlatePass(), R"("forceN": 20, "feedMmPerS": 10 } ] } ] })",
                 R"("feedMmPerS": 10 } ] } ] })"),
         "program.paths[0].points[1]", "gives neither forceN");
}

TEST(Program, RejectsBothControlModesNamingTheField) {
  Expect(Replace(PlatePass(), R"("forceN": 20, "feedMmPerS": 10 } ] } ] })",
                 R"("forceN": 20, "infeedMm": 0.1, "feedMmPerS": 10 } ] } ] })"),
         "job.json", "oneof field 'control' is already set");
}

TEST(Program, RejectsAPointTheWheelCannotReach) {
  Expect(Replace(PlatePass(), R"({"x": 80, "y": 25, "z": 0.2})", R"({"x": 80, "y": 25, "z": 500})"),
         "program.paths[0].points[1].positionMm", "mm from the workpiece; the wheel reaches");
}

TEST(Cell, RejectsAPoissonRatioOfOneHalf) {
  Expect(Replace(PlatePass(), R"("poissonRatio": 0.45)", R"("poissonRatio": 0.5)"),
         "cell.wheel.poissonRatio", "expected 0 <= nu < 0.5");
}

TEST(Cell, RejectsANonPositiveBeltSpeed) {
  Expect(Replace(PlatePass(), R"("speedMPerS": 20)", R"("speedMPerS": 0)"), "cell.belt.speedMPerS",
         "expected > 0");
}

}  // namespace
}  // namespace surfgrind::service
