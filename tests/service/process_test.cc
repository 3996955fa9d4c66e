// The cell and the program at the edge: examples/plate_pass.json is accepted as written, and
// every bad program gets an error that names the field. Then the simulation's result: what its
// statistics cover and which warnings it gives.
#include "surfgrind/service/process.h"

#include <gtest/gtest.h>

#include <fstream>
#include <sstream>
#include <utility>
#include <vector>

#include "surfgrind/service/job.h"
#include "surfgrind/service/simulate.h"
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
    const sim::WheelSpec wheel = CellFromProto(job.cell(), ".").wheel;
    CheckReach(p, wheel, Eigen::Vector3d(0, 0, 0), Eigen::Vector3d(100, 50, 0.2));
    CheckInfeed(p, wheel);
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

TEST(Program, RejectsAOnePointPathNamingIt) {
  const v1::Job job = ParseJobJson(PlatePass(), "j");
  v1::Program program = job.program();
  program.mutable_paths(0)->mutable_points()->RemoveLast();
  try {
    ProgramFromProto(program);
    FAIL();
  } catch (const Error& e) {
    EXPECT_EQ(e.code(), ErrorCode::kInvalidArgument);
    EXPECT_EQ(e.where(), "program.paths[0].points");
    EXPECT_NE(e.reason().find("path 'pass-1'"), std::string::npos) << e.what();
    EXPECT_NE(e.reason().find("a path needs at least two points: its removal follows from the "
                              "path length and the feed"),
              std::string::npos)
        << e.what();
  }
}

// The plate pass with the text `from` of its second point (or its cell) replaced by `to`.
std::string WithPoint1(const std::string& from, const std::string& to) {
  return Replace(PlatePass(), R"("forceN": 20, "feedMmPerS": 10 } ] } ] })",
                 Replace(R"("forceN": 20, "feedMmPerS": 10 } ] } ] })", from, to));
}
const char* kPoint1Orientation =
    R"({"x": 80, "y": 25, "z": 0.2}, "orientation": {"w": 1, "x": 0, "y": 0, "z": 0})";

// Absurd magnitudes (a typo or a unit mix-up) overflow the removal model to Inf or NaN; each is
// refused with the field, the value and the limit that docs/PROCESS.md gives.
TEST(Program, RejectsAbsurdMagnitudesNamingTheFieldAndTheLimit) {
  const std::string p1 = "program.paths[0].points[1]";
  struct Case {
    std::string json, where, reason;
  };
  const std::vector<Case> cases = {
      {WithPoint1(R"("forceN": 20)", R"("forceN": 1e300)"), p1 + ".forceN",
       "is 1e+300 N, far beyond any sensible value (at most 10000 N)"},
      {WithPoint1(R"("forceN": 20)", R"("forceN": 10000.5)"), p1 + ".forceN", "at most 10000 N"},
      {WithPoint1(R"("feedMmPerS": 10)", R"("feedMmPerS": 1e-300)"), p1 + ".feedMmPerS",
       "far below any sensible value (at least 0.001 mm/s)"},
      {WithPoint1(R"("feedMmPerS": 10)", R"("feedMmPerS": 1e300)"), p1 + ".feedMmPerS",
       "at most 10000 mm/s"},
      {WithPoint1(R"("forceN": 20)", R"("infeedMm": 1e300)"), p1 + ".infeedMm", "at most 5000 mm"},
      // Deeper than the plate cell's 20 mm of rubber: the hub would be in the part.
      {WithPoint1(R"("forceN": 20)", R"("infeedMm": 20.5)"), p1 + ".infeedMm",
       "is 20.5 mm, deeper than the wheel's rubber (cell.wheel.rubberThicknessMm = 20 mm)"},
      {Replace(PlatePass(), kPoint1Orientation,
               R"({"x": 80, "y": 25, "z": 0.2}, "abcDeg": {"a": 1e300, "b": 0, "c": 0})"),
       p1 + ".abcDeg.a", "expected within +-360 degrees"},
      {Replace(PlatePass(), kPoint1Orientation,
               R"({"x": 80, "y": 25, "z": 0.2}, "abcDeg": {"a": 0, "b": 0, "c": -361})"),
       p1 + ".abcDeg.c", "is -361 degrees"},
      {Replace(PlatePass(), kPoint1Orientation,
               R"({"x": 80, "y": 25, "z": 0.2}, "wprDeg": {"w": 0, "p": 1e300, "r": 0})"),
       p1 + ".wprDeg.p", "expected within +-360 degrees"},
      {Replace(PlatePass(), R"({"x": 80, "y": 25, "z": 0.2})",
               R"({"x": 80, "y": -1e300, "z": 0.2})"),
       p1 + ".positionMm.y", "expected within +-100000 mm"},
      {Replace(PlatePass(), R"("speedMPerS": 20)", R"("speedMPerS": 1e300)"),
       "cell.belt.speedMPerS", "at most 200 m/s"},
      {Replace(PlatePass(), R"("gritFactor": 1.0)", R"("gritFactor": 1e300)"),
       "cell.belt.gritFactor", "at most 1000)"},
      {Replace(PlatePass(), R"("removalCoefficientMm2PerN": 2.5e-5)",
               R"("removalCoefficientMm2PerN": 1e300)"),
       "cell.process.removalCoefficientMm2PerN", "at most 1 mm^2/N"},
      {Replace(PlatePass(), R"("pressureExponent": 1.0)", R"("pressureExponent": 1e300)"),
       "cell.process.pressureExponent", "at most 4)"},
      {Replace(PlatePass(), R"("radiusMm": 50)", R"("radiusMm": 1e300)"), "cell.wheel.radiusMm",
       "at most 5000 mm"},
      {Replace(PlatePass(), R"("radiusMm": 50)", R"("radiusMm": 1e-300)"), "cell.wheel.radiusMm",
       "at least 1 mm"},
      {Replace(PlatePass(), R"("widthMm": 25)", R"("widthMm": 1e300)"), "cell.wheel.widthMm",
       "at most 5000 mm"},
      {Replace(PlatePass(), R"("youngsModulusMpa": 10)", R"("youngsModulusMpa": 1e300)"),
       "cell.wheel.youngsModulusMpa", "at most 1000000 MPa"},
      {Replace(PlatePass(), R"("youngsModulusMpa": 10)", R"("youngsModulusMpa": 1e-300)"),
       "cell.wheel.youngsModulusMpa", "at least 0.001 MPa"},
      {Replace(PlatePass(), R"("rubberThicknessMm": 20)", R"("rubberThicknessMm": 1e300)"),
       "cell.wheel.rubberThicknessMm", "thicker than the wheel's radius radiusMm = 50 mm"},
      // A grid nanometres long would need the wheel pressed metres deep to carry the force.
      {Replace(PlatePass(), R"("pressureExponent": 1.0)",
               R"("pressureExponent": 1.0, "contactHalfLengthMm": 1e-9)"),
       "cell.process.contactHalfLengthMm",
       "is 1e-09 mm, far below any sensible value (at least 0.1 mm)"},
  };
  for (const Case& c : cases) {
    SCOPED_TRACE(c.where);
    Expect(c.json, c.where, c.reason);
  }
}

TEST(Program, AcceptsMagnitudesAtTheirLimits) {
  std::string json = Replace(PlatePass(), R"("forceN": 20, "feedMmPerS": 10 },)",
                             R"("forceN": 10000, "feedMmPerS": 0.001 },)");
  json = Replace(json, R"("forceN": 20, "feedMmPerS": 10 } ] } ] })",
                 R"("infeedMm": 20, "feedMmPerS": 10000 } ] } ] })");
  json = Replace(json, kPoint1Orientation,
                 R"({"x": 80, "y": 25, "z": 0.2}, "abcDeg": {"a": 360, "b": -360, "c": 0})");
  json = Replace(json, R"("speedMPerS": 20)", R"("speedMPerS": 200)");
  const v1::Job job = ParseJobJson(json, "j");
  const CellInputs cell = CellFromProto(job.cell(), ".");
  EXPECT_DOUBLE_EQ(cell.process.belt_speed_mm_s, 200'000.0);
  const ProgramInputs p = ProgramFromProto(job.program());
  EXPECT_NO_THROW(CheckInfeed(p, cell.wheel));
  EXPECT_EQ(p.paths[0][0].force_n, 10000);
  EXPECT_EQ(p.paths[0][0].feed_mm_s, 0.001);
  EXPECT_EQ(p.paths[0][1].infeed_mm, 20);
  // A = 360 and B = -360 are full turns: the identity.
  EXPECT_NEAR(sim::AngleDeg(p.paths[0][1].q_WC, Eigen::Quaterniond::Identity()), 0, 1e-9);
}

TEST(Program, BoundsAHalfSpaceWheelsInfeedByItsRadius) {
  // No rubber thickness: the half-space's only bound is the wheel's centre, 50 mm deep.
  const std::string half_space =
      Replace(PlatePass(), R"("rubberThicknessMm": 20, "contactModel": "ELASTIC_LAYER")",
              R"("contactModel": "HALF_SPACE")");
  auto with_infeed = [&](const std::string& mm) {
    return Replace(half_space, R"("forceN": 20, "feedMmPerS": 10 } ] } ] })",
                   R"("infeedMm": )" + mm + R"(, "feedMmPerS": 10 } ] } ] })");
  };
  Expect(with_infeed("50.5"), "program.paths[0].points[1].infeedMm",
         "is 50.5 mm, deeper than the wheel's radius (cell.wheel.radiusMm = 50 mm)");
  const v1::Job job = ParseJobJson(with_infeed("30"), "j");
  EXPECT_NO_THROW(
      CheckInfeed(ProgramFromProto(job.program()), CellFromProto(job.cell(), ".").wheel));
}

TEST(Cell, RejectsAPoissonRatioOfOneHalf) {
  Expect(Replace(PlatePass(), R"("poissonRatio": 0.45)", R"("poissonRatio": 0.5)"),
         "cell.wheel.poissonRatio", "expected 0 <= nu < 0.5");
}

TEST(Cell, RejectsANonPositiveBeltSpeed) {
  Expect(Replace(PlatePass(), R"("speedMPerS": 20)", R"("speedMPerS": 0)"), "cell.belt.speedMPerS",
         "expected > 0");
}

// ---------------------------------------------------------------------------------------------
// The simulation's result.

// A 100 x 50 mm plate at z = 0 in two patches, x 0..50 (patch 0) and x 50..100 (patch 1), with
// 0.2 mm of stock, sampled at 1 mm; the plate pass's cell (20 N, 10 mm/s, 20 m/s: a groove about
// 0.045 mm deep). Each path runs along x at y = 25 on the stock (z = 0.2) through the given x.
struct PathSpec {
  std::string name;
  std::vector<double> x_mm;
};

std::string TwoPatchJob(const std::string& tolerance, const std::vector<PathSpec>& paths) {
  auto patch = [](int x0, int x1) {
    const std::string a = std::to_string(x0), b = std::to_string(x1);
    return R"({ "degreeU": 1, "degreeV": 1, "countU": 2, "countV": 2,
      "knotsU": [0, 0, 1, 1], "knotsV": [0, 0, 1, 1],
      "controlPointsMm": [ {"x": )" +
           a + R"(, "y": 0, "z": 0}, {"x": )" + b + R"(, "y": 0, "z": 0}, {"x": )" + a +
           R"(, "y": 50, "z": 0}, {"x": )" + b + R"(, "y": 50, "z": 0} ] })";
  };
  std::string program;
  for (const PathSpec& p : paths) {
    std::string points;
    for (double x : p.x_mm) {
      points += std::string(points.empty() ? "" : ",") + R"({ "positionMm": {"x": )" +
                FormatNumber(x) + R"(, "y": 25, "z": 0.2},
        "orientation": {"w": 1, "x": 0, "y": 0, "z": 0}, "forceN": 20, "feedMmPerS": 10 })";
    }
    program += std::string(program.empty() ? "" : ",") + R"({ "name": ")" + p.name +
               R"(", "points": [)" + points + "] }";
  }
  return R"({ "workpiece": { "design": { "patches": [ )" + patch(0, 50) + ", " + patch(50, 100) +
         R"( ] },
    "stock": { "uniformAllowanceMm": 0.2 }, "sampling": { "spacingMm": 1 } },
  "tolerance": )" +
         tolerance + R"(,
  "cell": {
    "wheel": { "radiusMm": 50, "widthMm": 25, "edgeRadiusMm": 3, "youngsModulusMpa": 10,
               "poissonRatio": 0.45, "rubberThicknessMm": 20, "contactModel": "ELASTIC_LAYER" },
    "belt": { "speedMPerS": 20, "gritFactor": 1.0 },
    "process": { "removalCoefficientMm2PerN": 2.5e-5, "pressureExponent": 1.0 } },
  "program": { "name": "test", "paths": [ )" +
         program + " ] } }";
}

struct Simulated {
  std::shared_ptr<const sim::WorkpieceModel> model;
  PreparedSimulation prepared;
  v1::SimulationResult result;
};

Simulated SimulateJob(const std::string& json) {
  const v1::Job job = ParseJobJson(json, "job.json");
  const WorkpieceInputs in = WorkpieceFromProto(job.workpiece(), ".");
  Simulated s;
  s.model = BuildModel(in);
  s.prepared = PrepareSimulation(job, *s.model, in.patches.size(), ".");
  s.result = Simulate(*s.model, s.prepared, {}).result;
  return s;
}

size_t SurfelsOfPatch(const sim::WorkpieceModel& model, uint32_t patch) {
  size_t n = 0;
  for (size_t i = 0; i < model.size(); ++i) n += model.patch_id[i] == patch;
  return n;
}

// The band [0.19, 0.3] holds the untouched stock (0.2) but not the groove (about 0.155), which
// the pass from x = 5 to 30 cuts into patch 0 alone (the contact reaches about 7 mm past it).
constexpr const char* kGrooveBand = R"({ "lowerMm": 0.19, "upperMm": 0.3)";

TEST(SimulationResult, ClassesAndErrorCoverOnlyTheTolerancedPatches) {
  const Simulated s = SimulateJob(
      TwoPatchJob(std::string(kGrooveBand) + R"(, "patchIds": [1] })", {{"groove", {5, 30}}}));
  const v1::SimulationResult& r = s.result;
  // Patch 1 is untouched: every one of its surfels keeps its 0.2 mm of stock, in the band.
  EXPECT_EQ(r.verdict(), v1::PASS) << r.reasons_size();
  EXPECT_EQ(r.classes().ok_count(), SurfelsOfPatch(*s.model, 1));
  EXPECT_EQ(r.classes().undercut_count(), 0u);
  EXPECT_EQ(r.classes().gouge_count(), 0u);
  EXPECT_EQ(r.classes().no_stock_count(), 0u);
  EXPECT_NEAR(r.classes().total_area_mm2(), 50 * 50, 0.01 * 2500);
  EXPECT_NEAR(r.classes().ok_area_share(), 1, 1e-9);
  EXPECT_NEAR(r.error().min_mm(), 0.2, 1e-6);
  EXPECT_NEAR(r.error().max_mm(), 0.2, 1e-6);
  EXPECT_NEAR(r.error().mean_mm(), 0.2, 1e-6);
  EXPECT_NEAR(r.error().rms_mm(), 0.2, 1e-6);
  // The model report keeps every surfel: the groove in patch 0 is there.
  EXPECT_EQ(r.model().surfel_count(), s.model->size());
  EXPECT_GT(r.model().classes().gouge_count(), 0u);
  EXPECT_NEAR(r.model().classes().total_area_mm2(), 100 * 50, 0.01 * 5000);
  EXPECT_LT(r.model().error().min_mm(), 0.19);
}

TEST(SimulationResult, ClassesAndErrorCoverEveryPatchWhenNoneIsNamed) {
  const Simulated s =
      SimulateJob(TwoPatchJob(std::string(kGrooveBand) + " }", {{"groove", {5, 30}}}));
  const v1::SimulationResult& r = s.result;
  EXPECT_EQ(r.verdict(), v1::REJECTED);
  EXPECT_GT(r.classes().gouge_count(), 0u);
  EXPECT_EQ(r.classes().ok_count() + r.classes().gouge_count() + r.classes().undercut_count(),
            s.model->size());
  EXPECT_NEAR(r.classes().total_area_mm2(), 100 * 50, 0.01 * 5000);
  EXPECT_LT(r.error().min_mm(), 0.19);
  EXPECT_NEAR(r.error().max_mm(), 0.2, 1e-6);
}

std::vector<std::pair<int, std::string>> WarningsWith(const v1::SimulationResult& r,
                                                      const std::string& part) {
  std::vector<std::pair<int, std::string>> out;
  for (const v1::Warning& w : r.warnings()) {
    if (w.what().find(part) != std::string::npos) out.emplace_back(w.contact_point(), w.what());
  }
  return out;
}

TEST(SimulationResult, WarnsOncePerRunOfNoContactPointsWithinAPath) {
  // Two paths in the air off the plate's x = 0 edge (the footprint reaches about 8 mm), 10 mm
  // each at 0.25 mm steps: contact points 0..40 and 41..81. Then a pass on the plate (82..162)
  // and one that runs off its x = 100 edge to x = 150, contact points 163..403.
  const Simulated s = SimulateJob(TwoPatchJob(
      R"({ "lowerMm": -1, "upperMm": 1 })",
      {{"air-1", {-40, -30}}, {"air-2", {-40, -30}}, {"pass", {10, 30}}, {"exit", {90, 150}}}));
  const v1::SimulationResult& r = s.result;
  ASSERT_EQ(r.contact_points(), 404u);
  const auto runs = WarningsWith(r, "no contact");
  ASSERT_EQ(runs.size(), 3u);
  EXPECT_EQ(runs[0].first, 0);
  EXPECT_EQ(runs[0].second, "no contact at contact points 0 to 40 of path 'air-1' (41 points)");
  EXPECT_EQ(runs[1].first, 41);
  EXPECT_EQ(runs[1].second, "no contact at contact points 41 to 81 of path 'air-2' (41 points)");
  // The exit run starts where the wheel leaves the plate: between x = 100 and about 110.
  const int first = runs[2].first;
  ASSERT_GE(first, 163);
  const double x = s.prepared.points[first].p_WC.x();
  EXPECT_GT(x, 100);
  EXPECT_LT(x, 100 + std::sqrt(2 * 50 * 0.5) + 3);
  EXPECT_EQ(runs[2].second, "no contact at contact points " + std::to_string(first) +
                                " to 403 of path 'exit' (" + std::to_string(404 - first) +
                                " points)");
  EXPECT_EQ(r.no_contact_points(), 41u + 41u + static_cast<uint32_t>(404 - first));
}

TEST(SimulationResult, WarnsOfARepeatedPointWithItsIndex) {
  // 10 to 20 mm: contact points 0..39; the repeat of x = 20 is one contact point (40, from
  // programmed point 1); programmed point 2 starts at 41; 20 to 30 mm ends at 81.
  const Simulated s =
      SimulateJob(TwoPatchJob(R"({ "lowerMm": -1, "upperMm": 1 })", {{"pass", {10, 20, 20, 30}}}));
  const v1::SimulationResult& r = s.result;
  ASSERT_EQ(r.contact_points(), 82u);
  const auto repeats = WarningsWith(r, "repeats the position");
  ASSERT_EQ(repeats.size(), 1u);
  EXPECT_EQ(repeats[0].first, 41);
  EXPECT_EQ(repeats[0].second,
            "program.paths[0].points[2] (path 'pass') repeats the position of point 1: a "
            "zero-length segment, so the wheel dwells 0 s and removes nothing there");
  EXPECT_EQ(r.verdict(), v1::PASS);
}

TEST(SimulationResult, ListsWarningsInContactPointOrder) {
  const Simulated s = SimulateJob(TwoPatchJob(R"({ "lowerMm": -1, "upperMm": 1 })",
                                              {{"air", {-40, -30}}, {"pass", {10, 20, 20, 30}}}));
  ASSERT_GE(s.result.warnings_size(), 2);
  for (int k = 1; k < s.result.warnings_size(); ++k) {
    EXPECT_LE(s.result.warnings(k - 1).contact_point(), s.result.warnings(k).contact_point());
  }
}

std::string ReplaceAll(std::string s, const std::string& from, const std::string& to) {
  EXPECT_NE(s.find(from), std::string::npos) << from;
  for (size_t at = s.find(from); at != std::string::npos; at = s.find(from, at + to.size())) {
    s.replace(at, from.size(), to);
  }
  return s;
}

TEST(SimulationResult, RejectsAContactThatRunsPastTheGridNamingTheFieldToRaise) {
  // The wheel pressed 0.8 mm into the stock under position control: the undeformed wheel meets
  // the plate out to x = +-sqrt(2 R 0.8 mm) = +-8.94 mm, past the default grid's ends
  // (+-7.0711 mm = sqrt(2 R 0.5 mm)). Nothing collides, but the contact is not modelled there:
  // REJECTED, one warning for the run, and the field to raise. A grid of the length the reason
  // suggests holds it: PASS within a wide band. (A wheel tilted 10 degrees at 20 N served here
  // once, but against the wheel's profile its rounded edge stays on the grid.)
  const std::string deep =
      ReplaceAll(TwoPatchJob(R"({ "lowerMm": -1, "upperMm": 1 })", {{"deep", {20, 30}}}),
                 R"("forceN": 20)", R"("infeedMm": 0.8)");
  const v1::SimulationResult short_grid = SimulateJob(deep).result;
  EXPECT_EQ(short_grid.verdict(), v1::REJECTED);
  EXPECT_EQ(short_grid.collision_points(), 0u);
  EXPECT_EQ(short_grid.off_grid_points(), short_grid.contact_points());
  ASSERT_EQ(short_grid.reasons_size(), 1);
  EXPECT_NE(short_grid.reasons(0).find("past the contact grid's ends (x = +-7.0711 mm)"),
            std::string::npos)
      << short_grid.reasons(0);
  EXPECT_NE(short_grid.reasons(0).find("cell.process.contactHalfLengthMm"), std::string::npos);
  const auto runs = WarningsWith(short_grid, "runs past the contact grid");
  ASSERT_EQ(runs.size(), 1u);
  EXPECT_EQ(runs[0].first, 0);

  // The reason says how far the contact reaches and what to set: that length holds it.
  const std::string& reason = short_grid.reasons(0);
  const size_t at = reason.find("contactHalfLengthMm to ");
  ASSERT_NE(at, std::string::npos) << reason;
  const double suggested =
      std::stod(reason.substr(at + std::string("contactHalfLengthMm to ").size()));
  EXPECT_GT(suggested, 7.0711) << reason;
  EXPECT_LT(suggested, 20) << reason;
  const v1::SimulationResult long_grid =
      SimulateJob(
          Replace(deep, R"("process": {)",
                  R"("process": { "contactHalfLengthMm": )" + FormatNumber(suggested) + ","))
          .result;
  EXPECT_EQ(long_grid.off_grid_points(), 0u) << suggested;
  EXPECT_EQ(long_grid.collision_points(), 0u);
  EXPECT_EQ(long_grid.verdict(), v1::PASS) << long_grid.reasons_size();
}

TEST(SimulationResult, RejectsAWheelDrivenThroughThePart) {
  // Force-controlled points 30.1 mm below the stock: the plate runs through the wheel's hub
  // (rubber 20 mm). Nothing is under the face to press on, but every point collides.
  const std::string job =
      ReplaceAll(TwoPatchJob(R"({ "lowerMm": -1, "upperMm": 1 })", {{"through", {20, 30}}}),
                 R"("z": 0.2},)", R"("z": -29.9},)");
  const v1::SimulationResult r = SimulateJob(job).result;
  EXPECT_EQ(r.verdict(), v1::REJECTED);
  EXPECT_EQ(r.collision_points(), r.contact_points());
  EXPECT_EQ(r.no_contact_points(), r.contact_points());
  EXPECT_EQ(r.off_grid_points(), 0u);  // it collides: that is the reason, not the grid
  ASSERT_EQ(r.reasons_size(), 1);
  EXPECT_EQ(r.reasons(0), "41 contact points collide with the wheel body");
}

TEST(SimulationResult, WarnsOnceWhenTheSurfelsAreCoarseAgainstTheContactGrid) {
  // The default grid's cells are 2 sqrt(2 R 0.5 mm) / 64 = 0.221 mm by 25 / 64 = 0.391 mm: the
  // two-patch job's 1 mm spacing is coarser than twice 0.391 mm, 0.5 mm is not.
  const std::string job = TwoPatchJob(R"({ "lowerMm": -1, "upperMm": 1 })", {{"pass", {20, 30}}});
  const v1::SimulationResult coarse = SimulateJob(job).result;
  const auto said = WarningsWith(coarse, "coarse against the contact grid");
  ASSERT_EQ(said.size(), 1u);
  EXPECT_EQ(said[0].first, -1);
  EXPECT_NE(said[0].second.find("sample at 0.7813 mm or finer"), std::string::npos)
      << said[0].second;
  const v1::SimulationResult fine =
      SimulateJob(Replace(job, R"("spacingMm": 1)", R"("spacingMm": 0.5)")).result;
  EXPECT_TRUE(WarningsWith(fine, "coarse").empty());
}

TEST(SimulationResult, TheModelReportWarnsOfAPartOnlyAFewSpacingsAcross) {
  // The 100 x 50 mm plate is 111.8 mm across: 112 spacings of 1 mm, no warning; at 10 mm (the
  // sampler fits its grid to each 50 mm patch, so the spacing is at most 10 mm) fewer than 20
  // spacings, a warning with the figures (as a STEP file in cm read as mm would give).
  const std::string job = TwoPatchJob(R"({ "lowerMm": -1, "upperMm": 1 })", {{"pass", {20, 30}}});
  EXPECT_EQ(SimulateJob(job).result.model().warnings_size(), 0);
  const v1::SimulationResult coarse =
      SimulateJob(Replace(job, R"("spacingMm": 1)", R"("spacingMm": 10)")).result;
  ASSERT_EQ(coarse.model().warnings_size(), 1);
  EXPECT_NE(coarse.model().warnings(0).find("only 111.803 mm across, "), std::string::npos)
      << coarse.model().warnings(0);
}

}  // namespace
}  // namespace surfgrind::service
