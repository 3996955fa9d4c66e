// STEP import: shapes built with OpenCASCADE in the test, written with STEPControl_Writer, read
// back with LoadStepPatches and checked against the analytic surfaces they were built from.
#include "surfgrind/sim/geometry/step_import.h"

#include <gtest/gtest.h>
#include <unistd.h>
#include <Eigen/Geometry>

#include <BRepAlgoAPI_Cut.hxx>
#include <BRepBuilderAPI_MakeEdge.hxx>
#include <BRepBuilderAPI_MakeFace.hxx>
#include <BRepBuilderAPI_NurbsConvert.hxx>
#include <BRepPrimAPI_MakeBox.hxx>
#include <BRepPrimAPI_MakeCone.hxx>
#include <BRepPrimAPI_MakeCylinder.hxx>
#include <BRepPrimAPI_MakePrism.hxx>
#include <BRepPrimAPI_MakeRevol.hxx>
#include <BRepPrimAPI_MakeSphere.hxx>
#include <BRepPrimAPI_MakeTorus.hxx>
#include <BRep_Builder.hxx>
#include <GeomAPI_ProjectPointOnCurve.hxx>
#include <GeomAPI_ProjectPointOnSurf.hxx>
#include <Geom_BSplineCurve.hxx>
#include <Geom_BSplineSurface.hxx>
#include <Geom_OffsetSurface.hxx>
#include <IFSelect_ReturnStatus.hxx>
#include <Interface_Static.hxx>
#include <Message.hxx>
#include <Message_Messenger.hxx>
#include <Message_PrinterOStream.hxx>
#include <STEPControl_Controller.hxx>
#include <STEPControl_Writer.hxx>
#include <TColStd_Array1OfInteger.hxx>
#include <TColStd_Array1OfReal.hxx>
#include <TColgp_Array1OfPnt.hxx>
#include <TColgp_Array2OfPnt.hxx>
#include <TopoDS_Compound.hxx>
#include <TopoDS_Shape.hxx>
#include <gp.hxx>
#include <gp_Ax2.hxx>
#include <gp_Pln.hxx>
#include <gp_Pnt.hxx>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <functional>
#include <latch>
#include <memory>
#include <set>
#include <sstream>
#include <string>
#include <string_view>
#include <thread>
#include <vector>

#include "surfgrind/sim/error.h"

namespace surfgrind::sim {
namespace {

namespace fs = std::filesystem;
using Patches = std::vector<std::unique_ptr<SurfacePatch>>;

// Exact analytic faces (plane, cylinder, cone, sphere, torus) evaluate with rounding error only;
// OCCT's own geometric tolerance (Precision::Confusion) bounds it with a wide margin.
constexpr double kExactTol = 1e-7;
// NURBS faces (converted, revolved B-spline profile, offset of a B-spline) are exact rational
// representations, but their poles and weights travel through STEP as decimal text and the
// rational evaluation and the projections used to check them add rounding: 1e-6 mm.
constexpr double kNurbsTol = 1e-6;
// A unit normal is normalized in double precision.
constexpr double kUnitTol = 1e-12;
// Cosine slack when comparing a normal with the analytic direction (rounding only).
constexpr double kDirTol = 1e-9;

// OCCT's writer prints progress banners to stdout; keep the test log readable.
class QuietOcct : public testing::Environment {
 public:
  void SetUp() override {
    Message::DefaultMessenger()->RemovePrinters(STANDARD_TYPE(Message_PrinterOStream));
  }
};
[[maybe_unused]] testing::Environment* const kQuietOcct =
    testing::AddGlobalTestEnvironment(new QuietOcct);

fs::path TempPath(std::string_view name) {
  return fs::path(testing::TempDir()) /
         ("surfgrind_step_" + std::string(name) + "_" + std::to_string(::getpid()) + ".step");
}

void WriteStep(const TopoDS_Shape& shape, const fs::path& path) {
  STEPControl_Writer writer;
  ASSERT_EQ(writer.Transfer(shape, STEPControl_AsIs), IFSelect_RetDone);
  ASSERT_EQ(writer.Write(path.string().c_str()), IFSelect_RetDone);
}

Patches RoundTrip(const TopoDS_Shape& shape, std::string_view name) {
  const fs::path path = TempPath(name);
  WriteStep(shape, path);
  Patches patches = LoadStepPatches(path);
  fs::remove(path);
  return patches;
}

std::vector<const SurfacePatch*> OfType(const Patches& patches, std::string_view type) {
  std::string needle = "(";
  needle += type;
  needle += ")";
  std::vector<const SurfacePatch*> out;
  for (const auto& p : patches) {
    if (p->Name().find(needle) != std::string::npos) out.push_back(p.get());
  }
  return out;
}

struct Grid {
  std::vector<double> us, vs;
  std::vector<SurfaceFrame> frames;
  Eigen::Vector2d uv(size_t k) const { return {us[k % us.size()], vs[k / us.size()]}; }
};

// An n x n grid over the patch's Domain, corners included.
Grid SampleGrid(const SurfacePatch& patch, int n) {
  const ParamBox box = patch.Domain();
  Grid g;
  for (int i = 0; i < n; ++i) {
    g.us.push_back(box.u0 + (box.u1 - box.u0) * i / (n - 1));
    g.vs.push_back(box.v0 + (box.v1 - box.v0) * i / (n - 1));
  }
  g.frames.resize(g.us.size() * g.vs.size());
  patch.EvaluateGrid(g.us, g.vs, g.frames);
  return g;
}

SurfaceFrame EvalAt(const SurfacePatch& patch, const Eigen::Vector2d& uv) {
  SurfaceFrame f;
  patch.Evaluate(std::span<const Eigen::Vector2d>(&uv, 1), std::span<SurfaceFrame>(&f, 1));
  return f;
}

// The 3D points of a uv polyline, through the patch.
std::vector<Eigen::Vector3d> Points3d(const SurfacePatch& patch,
                                      const std::vector<Eigen::Vector2d>& line) {
  std::vector<SurfaceFrame> frames(line.size());
  patch.Evaluate(line, frames);
  std::vector<Eigen::Vector3d> out;
  for (const auto& f : frames) out.push_back(f.p);
  return out;
}

double Rho(const Eigen::Vector3d& p) { return std::hypot(p.x(), p.y()); }

// Signed area of a closed uv loop given as consecutive edge polylines (shoelace over all segments).
double SignedArea(const std::vector<std::vector<Eigen::Vector2d>>& edges) {
  double a = 0;
  for (const auto& e : edges) {
    for (size_t k = 0; k + 1 < e.size(); ++k) {
      a += 0.5 * (e[k].x() * e[k + 1].y() - e[k + 1].x() * e[k].y());
    }
  }
  return a;
}

template <typename F>
void ExpectThrowsError(F&& f, ErrorCode code, const std::string& where,
                       const std::string& reason_part) {
  try {
    f();
    ADD_FAILURE() << "no surfgrind::Error thrown";
  } catch (const Error& e) {
    EXPECT_EQ(e.code(), code) << e.what();
    EXPECT_EQ(e.where(), where);
    EXPECT_NE(std::string(e.what()).find(where), std::string::npos) << e.what();
    EXPECT_NE(e.reason().find(reason_part), std::string::npos) << e.reason();
  }
}

constexpr double kCylR = 10, kCylH = 25;

TopoDS_Shape Cylinder() { return BRepPrimAPI_MakeCylinder(kCylR, kCylH).Shape(); }

// Box 100 x 60 x 10 with a through hole of radius 8 at (50, 30).
constexpr double kHoleR = 8;
const Eigen::Vector2d kHoleC(50, 30);
TopoDS_Shape PlateWithHole() {
  const TopoDS_Shape box = BRepPrimAPI_MakeBox(100, 60, 10).Shape();
  const TopoDS_Shape pin =
      BRepPrimAPI_MakeCylinder(gp_Ax2(gp_Pnt(kHoleC.x(), kHoleC.y(), -5), gp::DZ()), kHoleR, 20)
          .Shape();
  BRepAlgoAPI_Cut cut(box, pin);
  EXPECT_TRUE(cut.IsDone());
  return cut.Shape();
}

// The plane patch whose points all have z == `z`.
const SurfacePatch* PlaneAtZ(const Patches& patches, double z) {
  for (const SurfacePatch* p : OfType(patches, "plane")) {
    const Grid g = SampleGrid(*p, 3);
    if (std::all_of(g.frames.begin(), g.frames.end(),
                    [&](const SurfaceFrame& f) { return std::abs(f.p.z() - z) < 1e-6; })) {
      return p;
    }
  }
  return nullptr;
}

// A bicubic B-spline patch over [0,30]^2 with gentle bumps (curvature radii well above 2 mm).
Handle(Geom_BSplineSurface) BumpySurface() {
  TColgp_Array2OfPnt poles(1, 4, 1, 4);
  const double z[4][4] = {{0, 1, 1, 0}, {1, 3, 2, 1}, {0, 2, 3, 1}, {0, 1, 0, 0}};
  for (int i = 0; i < 4; ++i) {
    for (int j = 0; j < 4; ++j) poles(i + 1, j + 1) = gp_Pnt(10.0 * i, 10.0 * j, z[i][j]);
  }
  TColStd_Array1OfReal knots(1, 2);
  knots(1) = 0;
  knots(2) = 1;
  TColStd_Array1OfInteger mults(1, 2);
  mults(1) = 4;
  mults(2) = 4;
  return new Geom_BSplineSurface(poles, knots, knots, mults, mults, 3, 3);
}

// A cubic B-spline profile in the XZ plane, x in [10, 15], z in [0, 20].
Handle(Geom_BSplineCurve) Profile() {
  TColgp_Array1OfPnt poles(1, 5);
  poles(1) = gp_Pnt(10, 0, 0);
  poles(2) = gp_Pnt(14, 0, 4);
  poles(3) = gp_Pnt(11, 0, 10);
  poles(4) = gp_Pnt(15, 0, 15);
  poles(5) = gp_Pnt(12, 0, 20);
  TColStd_Array1OfReal knots(1, 3);
  knots(1) = 0;
  knots(2) = 0.5;
  knots(3) = 1;
  TColStd_Array1OfInteger mults(1, 3);
  mults(1) = 4;
  mults(2) = 1;
  mults(3) = 4;
  return new Geom_BSplineCurve(poles, knots, mults, 3);
}

// --- cylinder ---

TEST(StepImport, ReadsCylinderAsOneLateralFaceAndTwoCaps) {
  const Patches patches = RoundTrip(Cylinder(), "cylinder");
  ASSERT_EQ(patches.size(), 3u);
  ASSERT_EQ(OfType(patches, "cylinder").size(), 1u);
  ASSERT_EQ(OfType(patches, "plane").size(), 2u);

  const Grid lateral = SampleGrid(*OfType(patches, "cylinder")[0], 21);
  for (const SurfaceFrame& f : lateral.frames) {
    EXPECT_NEAR(Rho(f.p), kCylR, kExactTol);
    EXPECT_GE(f.p.z(), -kExactTol);
    EXPECT_LE(f.p.z(), kCylH + kExactTol);
    EXPECT_NEAR(f.n.norm(), 1, kUnitTol);
    const Eigen::Vector3d radial = Eigen::Vector3d(f.p.x(), f.p.y(), 0).normalized();
    EXPECT_GT(f.n.dot(radial), 1 - kDirTol) << "the normal must point out of the solid";
  }
  for (double z : {0.0, kCylH}) {
    const SurfacePatch* cap = PlaneAtZ(patches, z);
    ASSERT_NE(cap, nullptr) << "no cap at z = " << z;
    const Eigen::Vector3d out(0, 0, z == 0 ? -1 : 1);
    for (const SurfaceFrame& f : SampleGrid(*cap, 11).frames) {
      EXPECT_NEAR(f.p.z(), z, kExactTol);
      EXPECT_GT(f.n.dot(out), 1 - kDirTol) << "cap at z = " << z;
    }
  }
}

TEST(StepImport, ReportsCapsAsTrimmedAndLateralFaceAsItsFullRectangle) {
  const Patches patches = RoundTrip(Cylinder(), "cylinder_trim");
  ASSERT_EQ(patches.size(), 3u);
  EXPECT_FALSE(OfType(patches, "cylinder")[0]->IsTrimmed());
  for (const SurfacePatch* cap : OfType(patches, "plane")) EXPECT_TRUE(cap->IsTrimmed());
}

TEST(StepImport, LeavesSeamOutOfCylinderBoundary) {
  const Patches patches = RoundTrip(Cylinder(), "cylinder_seam");
  const SurfacePatch& lateral = *OfType(patches, "cylinder").at(0);
  const auto lines = lateral.BoundaryPolylines(1.0);
  ASSERT_EQ(lines.size(), 2u) << "the two circles only; the seam is no boundary";
  std::set<double> zs;
  for (const auto& line : lines) {
    const auto pts = Points3d(lateral, line);
    for (const auto& p : pts) {
      EXPECT_NEAR(Rho(p), kCylR, kExactTol);
      EXPECT_NEAR(p.z(), pts.front().z(), kExactTol) << "a seam line would run along z";
    }
    EXPECT_LT((pts.front() - pts.back()).norm(), kExactTol) << "each circle is closed";
    zs.insert(std::round(pts.front().z()));
  }
  EXPECT_EQ(zs, (std::set<double>{0.0, kCylH}));
}

TEST(StepImport, SamplesCapCircleNoCoarserThanMaxStep) {
  const Patches patches = RoundTrip(Cylinder(), "cylinder_cap");
  const SurfacePatch* cap = PlaneAtZ(patches, kCylH);
  ASSERT_NE(cap, nullptr);
  for (double step : {0.5, 3.0}) {
    const auto lines = cap->BoundaryPolylines(step);
    ASSERT_EQ(lines.size(), 1u);
    const auto pts = Points3d(*cap, lines[0]);
    ASSERT_GE(pts.size(), 2u);
    const double circumference = 2 * M_PI * kCylR;
    EXPECT_GE(pts.size(), static_cast<size_t>(std::ceil(circumference / step)) + 1);
    EXPECT_LE(pts.size(), static_cast<size_t>(std::ceil(circumference / step)) + 2)
        << "no needless oversampling";
    for (size_t k = 0; k < pts.size(); ++k) {
      EXPECT_NEAR(Rho(pts[k]), kCylR, kExactTol);
      EXPECT_NEAR(pts[k].z(), kCylH, kExactTol);
      // Chords of arcs no longer than `step`; 1e-9 relative for the arc-length integration.
      if (k > 0) {
        EXPECT_LE((pts[k] - pts[k - 1]).norm(), step * (1 + 1e-9)) << "k = " << k;
      }
    }
  }
}

TEST(StepImport, TraversesOuterLoopsCounterClockwiseAndHolesClockwiseInUv) {
  const Patches cylinder = RoundTrip(Cylinder(), "cylinder_loops");
  for (double z : {0.0, kCylH}) {
    const SurfacePatch* cap = PlaneAtZ(cylinder, z);
    ASSERT_NE(cap, nullptr);
    // The plane's uv is in mm: the disc's area, less the polygon's chord deficit (< 0.1 %).
    EXPECT_NEAR(SignedArea(cap->BoundaryPolylines(0.5)), M_PI * kCylR * kCylR,
                1e-3 * M_PI * kCylR * kCylR)
        << "cap at z = " << z;
  }

  const Patches plate = RoundTrip(PlateWithHole(), "plate_loops");
  const SurfacePatch* top = PlaneAtZ(plate, 10);
  ASSERT_NE(top, nullptr);
  std::vector<std::vector<Eigen::Vector2d>> outer, hole;
  for (const auto& line : top->BoundaryPolylines(0.5)) {
    const Eigen::Vector3d p = Points3d(*top, line).front();
    const bool on_hole = std::abs((p.head<2>() - kHoleC).norm() - kHoleR) < 1e-6;
    (on_hole ? hole : outer).push_back(line);
  }
  EXPECT_EQ(outer.size(), 4u);
  ASSERT_FALSE(hole.empty());
  EXPECT_NEAR(SignedArea(outer), 100.0 * 60.0, 1e-6);
  EXPECT_NEAR(SignedArea(hole), -M_PI * kHoleR * kHoleR, 1e-3 * M_PI * kHoleR * kHoleR);
}

// --- trimming ---

TEST(StepImport, ExcludesPointsOutsideCapCircle) {
  const Patches patches = RoundTrip(Cylinder(), "cylinder_contains");
  for (const SurfacePatch* cap : OfType(patches, "plane")) {
    ASSERT_TRUE(cap->IsTrimmed());
    const Grid g = SampleGrid(*cap, 41);
    int inside = 0, outside = 0;
    for (size_t k = 0; k < g.frames.size(); ++k) {
      const double rho = Rho(g.frames[k].p);
      if (std::abs(rho - kCylR) < 1e-3) continue;  // the classifier's ON band is ~tolerance wide
      const bool expected = rho < kCylR;
      EXPECT_EQ(cap->Contains(g.uv(k).x(), g.uv(k).y()), expected) << cap->Name() << " rho " << rho;
      (expected ? inside : outside)++;
    }
    EXPECT_GT(inside, 100);
    EXPECT_GT(outside, 100) << "the corners of the cap's UV box lie outside its circle";
  }
}

TEST(StepImport, KeepsHoleOutOfPlateFace) {
  const Patches patches = RoundTrip(PlateWithHole(), "plate");
  ASSERT_EQ(patches.size(), 7u) << "6 box sides and the hole's wall";
  const SurfacePatch* top = PlaneAtZ(patches, 10);
  ASSERT_NE(top, nullptr);
  ASSERT_TRUE(top->IsTrimmed());
  const Grid g = SampleGrid(*top, 61);
  int in_hole = 0, on_plate = 0;
  for (size_t k = 0; k < g.frames.size(); ++k) {
    const Eigen::Vector3d& p = g.frames[k].p;
    const double d = (p.head<2>() - kHoleC).norm();
    const bool in_rect = p.x() > 1e-3 && p.x() < 100 - 1e-3 && p.y() > 1e-3 && p.y() < 60 - 1e-3;
    if (std::abs(d - kHoleR) < 1e-3 || !in_rect) continue;
    const bool expected = d > kHoleR;
    EXPECT_EQ(top->Contains(g.uv(k).x(), g.uv(k).y()), expected) << "at " << p.transpose();
    (expected ? on_plate : in_hole)++;
  }
  EXPECT_GT(in_hole, 20);
  EXPECT_GT(on_plate, 1000);
  EXPECT_GT(g.frames[0].n.z(), 1 - kDirTol);

  // The hole's wall: on the hole circle, normals pointing into the hole (out of the material).
  const auto walls = OfType(patches, "cylinder");
  ASSERT_EQ(walls.size(), 1u);
  for (const SurfaceFrame& f : SampleGrid(*walls[0], 15).frames) {
    const Eigen::Vector2d radial = f.p.head<2>() - kHoleC;
    EXPECT_NEAR(radial.norm(), kHoleR, kExactTol);
    EXPECT_LT(f.n.head<2>().dot(radial.normalized()), -1 + kDirTol);
  }

  // The top face's boundary: the rectangle and the hole circle.
  int on_circle = 0;
  for (const auto& line : top->BoundaryPolylines(1.0)) {
    const auto pts = Points3d(*top, line);
    for (size_t k = 0; k < pts.size(); ++k) {
      const Eigen::Vector3d& p = pts[k];
      const bool on_rect = std::min({std::abs(p.x()), std::abs(p.x() - 100), std::abs(p.y()),
                                     std::abs(p.y() - 60)}) < kExactTol;
      const bool circle = std::abs((p.head<2>() - kHoleC).norm() - kHoleR) < kExactTol;
      EXPECT_TRUE(on_rect || circle) << p.transpose();
      on_circle += circle;
      if (k > 0) {
        EXPECT_LE((p - pts[k - 1]).norm(), 1.0 * (1 + 1e-9));
      }
    }
  }
  EXPECT_GE(on_circle, static_cast<int>(2 * M_PI * kHoleR));
}

// --- other analytic surfaces ---

TEST(StepImport, ReadsSphereWithOutwardNormalsAndZeroNormalsAtPoles) {
  const Eigen::Vector3d c(1, 2, 3);
  constexpr double kR = 7;
  const Patches patches =
      RoundTrip(BRepPrimAPI_MakeSphere(gp_Pnt(c.x(), c.y(), c.z()), kR).Shape(), "sphere");
  ASSERT_EQ(patches.size(), 1u);
  const SurfacePatch& s = *patches[0];
  EXPECT_NE(s.Name().find("(sphere)"), std::string::npos) << s.Name();
  EXPECT_FALSE(s.IsTrimmed());
  EXPECT_TRUE(s.BoundaryPolylines(1.0).empty()) << "a seam and two poles, no boundary";
  const Grid g = SampleGrid(s, 21);
  int poles = 0;
  for (const SurfaceFrame& f : g.frames) {
    EXPECT_NEAR((f.p - c).norm(), kR, kExactTol);
    if (std::abs(std::abs(f.p.z() - c.z()) - kR) < kExactTol) {  // at a pole
      EXPECT_EQ(f.n, Eigen::Vector3d::Zero());
      ++poles;
    } else {
      EXPECT_NEAR(f.n.norm(), 1, kUnitTol);
      EXPECT_GT(f.n.dot((f.p - c) / kR), 1 - kDirTol);
    }
  }
  EXPECT_EQ(poles, 2 * 21);
}

TEST(StepImport, ReadsConeWithOutwardNormalsAndZeroNormalAtApex) {
  constexpr double kR = 10, kH = 20;
  const Patches patches = RoundTrip(BRepPrimAPI_MakeCone(kR, 0, kH).Shape(), "cone");
  ASSERT_EQ(patches.size(), 2u);
  const auto cones = OfType(patches, "cone");
  ASSERT_EQ(cones.size(), 1u);
  ASSERT_EQ(OfType(patches, "plane").size(), 1u);
  int apex = 0;
  for (const SurfaceFrame& f : SampleGrid(*cones[0], 21).frames) {
    const double rho = Rho(f.p);
    EXPECT_NEAR(rho, kR * (1 - f.p.z() / kH), kExactTol);
    if (rho < kExactTol) {
      EXPECT_EQ(f.n, Eigen::Vector3d::Zero());
      ++apex;
      continue;
    }
    // Outward normal of the cone x^2 + y^2 = (R (1 - z/H))^2: (H x/rho, H y/rho, R) normalized.
    const Eigen::Vector3d expected =
        Eigen::Vector3d(kH * f.p.x() / rho, kH * f.p.y() / rho, kR).normalized();
    EXPECT_GT(f.n.dot(expected), 1 - kDirTol);
  }
  EXPECT_EQ(apex, 21);
  const auto lines = cones[0]->BoundaryPolylines(1.0);
  ASSERT_EQ(lines.size(), 1u) << "the base circle; the seam and the apex are no boundary";
  for (const auto& p : Points3d(*cones[0], lines[0])) {
    EXPECT_NEAR(Rho(p), kR, kExactTol);
    EXPECT_NEAR(p.z(), 0, kExactTol);
  }
}

TEST(StepImport, ReadsTorusOnItsImplicitEquation) {
  constexpr double kR = 20, kr = 5;
  const Patches patches = RoundTrip(BRepPrimAPI_MakeTorus(kR, kr).Shape(), "torus");
  ASSERT_EQ(patches.size(), 1u);
  EXPECT_NE(patches[0]->Name().find("(torus)"), std::string::npos) << patches[0]->Name();
  EXPECT_TRUE(patches[0]->BoundaryPolylines(1.0).empty()) << "two seams, no boundary";
  for (const SurfaceFrame& f : SampleGrid(*patches[0], 21).frames) {
    const double rho = Rho(f.p);
    EXPECT_NEAR(std::hypot(rho - kR, f.p.z()), kr, kExactTol);
    const Eigen::Vector3d tube_center = kR / rho * Eigen::Vector3d(f.p.x(), f.p.y(), 0);
    EXPECT_GT(f.n.dot((f.p - tube_center) / kr), 1 - kDirTol);
  }
}

// --- B-spline based surfaces ---

TEST(StepImport, ReadsRevolvedBSplineProfileOnTheProfile) {
  const Handle(Geom_BSplineCurve) profile = Profile();
  const TopoDS_Shape edge = BRepBuilderAPI_MakeEdge(profile).Edge();
  const TopoDS_Shape revolved = BRepPrimAPI_MakeRevol(edge, gp::OZ(), 2 * M_PI).Shape();
  const Patches patches = RoundTrip(revolved, "revolved");
  ASSERT_EQ(patches.size(), 1u);
  EXPECT_NE(patches[0]->Name().find("(surface of revolution)"), std::string::npos)
      << patches[0]->Name();
  for (const SurfaceFrame& f : SampleGrid(*patches[0], 21).frames) {
    // Rotate the point back into the XZ plane; it must lie on the profile.
    const double rho = Rho(f.p);
    GeomAPI_ProjectPointOnCurve proj(gp_Pnt(rho, 0, f.p.z()), profile);
    ASSERT_GT(proj.NbPoints(), 0);
    EXPECT_LT(proj.LowerDistance(), kNurbsTol);
    // The normal is perpendicular to the hoop direction and to the profile's tangent there.
    gp_Pnt foot;
    gp_Vec tangent;
    profile->D1(proj.LowerDistanceParameter(), foot, tangent);
    const double c = f.p.x() / rho, s = f.p.y() / rho;
    const Eigen::Vector3d t =
        Eigen::Vector3d(tangent.X() * c, tangent.X() * s, tangent.Z()).normalized();
    EXPECT_NEAR(f.n.norm(), 1, kUnitTol);
    EXPECT_NEAR(f.n.dot(Eigen::Vector3d(-s, c, 0)), 0, kDirTol);
    EXPECT_NEAR(f.n.dot(t), 0, kNurbsTol);
  }
}

TEST(StepImport, KeepsNurbsConvertedCylinderOnTheCylinder) {
  BRepBuilderAPI_NurbsConvert convert(Cylinder());
  ASSERT_TRUE(convert.IsDone());
  const Patches patches = RoundTrip(convert.Shape(), "nurbs_cylinder");
  ASSERT_EQ(patches.size(), 3u);
  EXPECT_EQ(OfType(patches, "B-spline surface").size(), 3u);
  int laterals = 0, caps = 0;
  for (const auto& patch : patches) {
    const Grid g = SampleGrid(*patch, 21);
    const bool lateral = std::abs(g.frames.front().p.z() - g.frames.back().p.z()) > 1;
    if (lateral) {
      ++laterals;
      for (const SurfaceFrame& f : g.frames) {
        EXPECT_NEAR(Rho(f.p), kCylR, kNurbsTol);
        EXPECT_GT(f.n.dot(Eigen::Vector3d(f.p.x(), f.p.y(), 0).normalized()), 1 - kNurbsTol);
      }
      continue;
    }
    ++caps;
    const double z = g.frames.front().p.z();
    ASSERT_TRUE(std::abs(z) < kNurbsTol || std::abs(z - kCylH) < kNurbsTol) << z;
    EXPECT_TRUE(patch->IsTrimmed());
    for (size_t k = 0; k < g.frames.size(); ++k) {
      const SurfaceFrame& f = g.frames[k];
      EXPECT_NEAR(f.p.z(), z, kNurbsTol);
      EXPECT_GT(f.n.z() * (z < 1 ? -1 : 1), 1 - kNurbsTol);
      const double rho = Rho(f.p);
      if (std::abs(rho - kCylR) > 1e-3) {
        EXPECT_EQ(patch->Contains(g.uv(k).x(), g.uv(k).y()), rho < kCylR) << "rho " << rho;
      }
    }
  }
  EXPECT_EQ(laterals, 1);
  EXPECT_EQ(caps, 2);
}

TEST(StepImport, ReadsOffsetSurfaceAtTheOffsetDistance) {
  constexpr double kOffset = 2;
  const Handle(Geom_BSplineSurface) base = BumpySurface();
  const Handle(Geom_OffsetSurface) offset = new Geom_OffsetSurface(base, kOffset);
  const TopoDS_Shape face = BRepBuilderAPI_MakeFace(offset, 0, 1, 0, 1, 1e-7).Face();
  const Patches patches = RoundTrip(face, "offset");
  ASSERT_EQ(patches.size(), 1u);
  EXPECT_NE(patches[0]->Name().find("(offset surface)"), std::string::npos) << patches[0]->Name();
  for (const SurfaceFrame& f : SampleGrid(*patches[0], 15).frames) {
    GeomAPI_ProjectPointOnSurf proj(gp_Pnt(f.p.x(), f.p.y(), f.p.z()), base);
    ASSERT_GT(proj.NbPoints(), 0);
    EXPECT_NEAR(proj.LowerDistance(), kOffset, kNurbsTol);
    const gp_Pnt foot = proj.NearestPoint();
    const Eigen::Vector3d away(f.p.x() - foot.X(), f.p.y() - foot.Y(), f.p.z() - foot.Z());
    EXPECT_NEAR(f.n.norm(), 1, kUnitTol);
    EXPECT_GT(f.n.dot(away / kOffset), 1 - kNurbsTol);
  }
}

// --- evaluation ---

TEST(StepImport, MatchesDerivativesWithFiniteDifferences) {
  std::vector<Patches> shapes;
  shapes.push_back(RoundTrip(BRepPrimAPI_MakeSphere(5).Shape(), "fd_sphere"));
  shapes.push_back(RoundTrip(BRepPrimAPI_MakeTorus(20, 5).Shape(), "fd_torus"));
  shapes.push_back(RoundTrip(BRepBuilderAPI_NurbsConvert(Cylinder()).Shape(), "fd_nurbs"));
  shapes.push_back(RoundTrip(
      BRepBuilderAPI_MakeFace(new Geom_OffsetSurface(BumpySurface(), 2), 0, 1, 0, 1, 1e-7).Face(),
      "fd_offset"));
  for (const Patches& patches : shapes) {
    for (const auto& patch : patches) {
      const ParamBox b = patch->Domain();
      const double hu = 1e-6 * (b.u1 - b.u0), hv = 1e-6 * (b.v1 - b.v0);
      for (double fu : {0.2, 0.5, 0.8}) {
        for (double fv : {0.3, 0.6}) {
          const Eigen::Vector2d uv(b.u0 + fu * (b.u1 - b.u0), b.v0 + fv * (b.v1 - b.v0));
          const SurfaceFrame f = EvalAt(*patch, uv);
          const Eigen::Vector3d du = (EvalAt(*patch, uv + Eigen::Vector2d(hu, 0)).p -
                                      EvalAt(*patch, uv - Eigen::Vector2d(hu, 0)).p) /
                                     (2 * hu);
          const Eigen::Vector3d dv = (EvalAt(*patch, uv + Eigen::Vector2d(0, hv)).p -
                                      EvalAt(*patch, uv - Eigen::Vector2d(0, hv)).p) /
                                     (2 * hv);
          // Central differences: O(h^2) truncation plus ~1e-16 |p| / h rounding, both < 1e-6.
          EXPECT_LT((du - f.du).norm(), 1e-6 * std::max(1.0, f.du.norm())) << patch->Name();
          EXPECT_LT((dv - f.dv).norm(), 1e-6 * std::max(1.0, f.dv.norm())) << patch->Name();
          EXPECT_NEAR(std::abs(f.n.dot(f.du.cross(f.dv).normalized())), 1, kUnitTol);
        }
      }
      // EvaluateGrid and Evaluate agree point by point (same OCCT call underneath).
      const Grid g = SampleGrid(*patch, 7);
      for (size_t k = 0; k < g.frames.size(); ++k) {
        const SurfaceFrame f = EvalAt(*patch, g.uv(k));
        EXPECT_EQ(f.p, g.frames[k].p);
        EXPECT_EQ(f.n, g.frames[k].n);
      }
    }
  }
}

// Runs body(t) on `threads` threads released together.
void RunConcurrently(int threads, const std::function<void(int)>& body) {
  std::latch start(threads);
  std::vector<std::thread> pool;
  for (int t = 0; t < threads; ++t) {
    pool.emplace_back([&, t] {
      start.arrive_and_wait();
      body(t);
    });
  }
  for (auto& th : pool) th.join();
}

bool SameFrames(const std::vector<SurfaceFrame>& a, const std::vector<SurfaceFrame>& b) {
  if (a.size() != b.size()) return false;
  for (size_t k = 0; k < a.size(); ++k) {
    if (a[k].p != b[k].p || a[k].du != b[k].du || a[k].dv != b[k].dv || a[k].n != b[k].n) {
      return false;
    }
  }
  return true;
}

TEST(StepImport, EvaluatesIdenticallyFromConcurrentThreads) {
  // B-spline faces (the adaptor's span cache), an offset face (its nested basis adaptor) and
  // analytic ones, evaluated by 4 threads at once and compared bit for bit with one thread.
  const Patches nurbs = RoundTrip(BRepBuilderAPI_NurbsConvert(Cylinder()).Shape(), "mt_nurbs");
  const Patches offset = RoundTrip(
      BRepBuilderAPI_MakeFace(new Geom_OffsetSurface(BumpySurface(), 2), 0, 1, 0, 1, 1e-7).Face(),
      "mt_offset");
  const Patches plate = RoundTrip(PlateWithHole(), "mt_plate");
  std::vector<const SurfacePatch*> subjects;
  for (const Patches* ps : {&nurbs, &offset, &plate}) {
    for (const auto& p : *ps) subjects.push_back(p.get());
  }
  constexpr int kN = 41;
  struct Result {
    std::vector<SurfaceFrame> grid, rows;
  };
  auto compute = [&](const SurfacePatch& p) {
    Result r;
    const Grid g = SampleGrid(p, kN);
    r.grid = g.frames;
    r.rows.resize(kN * kN);
    std::vector<Eigen::Vector2d> row(kN);
    for (int j = 0; j < kN; ++j) {
      for (int i = 0; i < kN; ++i) row[i] = {g.us[i], g.vs[j]};
      p.Evaluate(row, std::span<SurfaceFrame>(r.rows).subspan(j * kN, kN));
    }
    return r;
  };
  std::vector<Result> reference;
  for (const SurfacePatch* p : subjects) reference.push_back(compute(*p));

  std::atomic<int> mismatches{0};
  RunConcurrently(4, [&](int t) {
    for (int round = 0; round < 10; ++round) {
      for (size_t s = 0; s < subjects.size(); ++s) {
        const size_t k = (s + t) % subjects.size();  // different orders, overlapping on each
        const Result r = compute(*subjects[k]);
        if (!SameFrames(r.grid, reference[k].grid) || !SameFrames(r.rows, reference[k].rows)) {
          ++mismatches;
        }
      }
    }
  });
  EXPECT_EQ(mismatches.load(), 0);
}

TEST(StepImport, ClassifiesIdenticallyFromConcurrentThreads) {
  // The plate's top and bottom faces have two wires each (outline and hole), the case where
  // OCCT's classifier walks its per-wire tables. 4 threads classify the same face at once, each
  // starting at a different point so that they are in different phases.
  const Patches plate = RoundTrip(PlateWithHole(), "mt_plate_contains");
  std::vector<const SurfacePatch*> subjects;
  for (const auto& p : plate) {
    if (p->IsTrimmed()) subjects.push_back(p.get());
  }
  ASSERT_EQ(subjects.size(), 2u);
  constexpr int kN = 41, kThreads = 4;
  auto compute = [&](const SurfacePatch& p, int start) {
    const ParamBox b = p.Domain();
    std::vector<char> in(kN * kN);
    for (int m = 0; m < kN * kN; ++m) {
      const int k = (m + start) % (kN * kN), i = k % kN, j = k / kN;
      in[k] =
          p.Contains(b.u0 + (b.u1 - b.u0) * (i + 0.5) / kN, b.v0 + (b.v1 - b.v0) * (j + 0.5) / kN);
    }
    return in;
  };
  std::vector<std::vector<char>> reference;
  for (const SurfacePatch* p : subjects) reference.push_back(compute(*p, 0));

  std::atomic<int> mismatches{0};
  RunConcurrently(kThreads, [&](int t) {
    for (int round = 0; round < 12; ++round) {
      for (size_t k = 0; k < subjects.size(); ++k) {
        if (compute(*subjects[k], t * kN * kN / kThreads) != reference[k]) ++mismatches;
      }
    }
  });
  EXPECT_EQ(mismatches.load(), 0);
}

// --- files, units, names ---

TEST(StepImport, ReturnsMillimetresWhateverTheFileAndSessionUnits) {
  const fs::path path = TempPath("inch");
  // The STEP statics exist only once the STEP session is initialised; this test must not rely
  // on an earlier test (ctest runs each test in its own process) to have done it.
  STEPControl_Controller::Init();
  Interface_Static::SetCVal("write.step.unit", "INCH");
  WriteStep(Cylinder(), path);
  Interface_Static::SetCVal("write.step.unit", "MM");
  {
    std::ifstream in(path);
    std::stringstream text;
    text << in.rdbuf();
    ASSERT_NE(text.str().find("'INCH'"), std::string::npos) << "the file must declare inches";
  }
  // Someone else in the process asks OCCT for metres; the import must still give mm.
  Interface_Static::SetCVal("xstep.cascade.unit", "M");
  struct Restore {
    ~Restore() { Interface_Static::SetCVal("xstep.cascade.unit", "MM"); }
  } restore;
  const Patches patches = LoadStepPatches(path);
  fs::remove(path);
  const auto lateral = OfType(patches, "cylinder");
  ASSERT_EQ(lateral.size(), 1u);
  for (const SurfaceFrame& f : SampleGrid(*lateral[0], 11).frames) {
    // Inch values written as text, times 25.4: rounding well below 1e-6 mm.
    EXPECT_NEAR(Rho(f.p), kCylR, kNurbsTol);
    EXPECT_LE(f.p.z(), kCylH + kNurbsTol);
  }
}

TEST(StepImport, NamesFacesByFileIndexAndSurfaceType) {
  const Patches box = RoundTrip(BRepPrimAPI_MakeBox(10, 20, 30).Shape(), "box");
  ASSERT_EQ(box.size(), 6u);
  for (size_t i = 0; i < box.size(); ++i) {
    EXPECT_EQ(box[i]->Name(), "face " + std::to_string(i) + " (plane)");
    EXPECT_FALSE(box[i]->IsTrimmed()) << "a box side is its plane's rectangle";
  }
  std::set<std::string> names;
  for (const auto& p : RoundTrip(Cylinder(), "names")) names.insert(p->Name());
  EXPECT_EQ(names.size(), 3u);
  int cylinders = 0;
  for (const std::string& n : names) {
    ASSERT_EQ(n.rfind("face ", 0), 0u) << n;
    EXPECT_TRUE(n.substr(5, 1) >= "0" && n.substr(5, 1) <= "2") << n;
    cylinders += n.ends_with(" (cylinder)");
    EXPECT_TRUE(n.ends_with(" (cylinder)") || n.ends_with(" (plane)")) << n;
  }
  EXPECT_EQ(cylinders, 1);
}

TEST(StepImport, ReadsEveryFaceOfSolidsShellsAndFreeFaces) {
  TopoDS_Compound compound;
  BRep_Builder builder;
  builder.MakeCompound(compound);
  builder.Add(compound, BRepPrimAPI_MakeBox(gp_Pnt(100, 0, 0), 10, 20, 30).Solid());     // 6 faces
  builder.Add(compound, BRepPrimAPI_MakeSphere(gp_Pnt(-50, 0, 0), 5).Shell());           // 1 face
  builder.Add(compound, BRepBuilderAPI_MakeFace(gp_Pln(gp::XOY()), 0, 5, 0, 5).Face());  // free
  const Patches patches = RoundTrip(compound, "compound");
  ASSERT_EQ(patches.size(), 8u);
  EXPECT_EQ(OfType(patches, "plane").size(), 7u);
  EXPECT_EQ(OfType(patches, "sphere").size(), 1u);
  std::set<std::string> names;
  for (const auto& p : patches) names.insert(p->Name());
  EXPECT_EQ(names.size(), patches.size()) << "each face once, each with its own index";
}

TEST(StepImport, ReportsMissingFileAsNotFound) {
  const fs::path path = TempPath("does_not_exist");
  fs::remove(path);
  ExpectThrowsError([&] { LoadStepPatches(path); }, ErrorCode::kNotFound, path.string(), "no such");
}

TEST(StepImport, RejectsRandomTextAsInvalidArgument) {
  const fs::path path = TempPath("garbage");
  std::ofstream(path) << "this is not ISO-10303-21 at all\n#1 = FOO(1,2;\n\x01\x02 garbage\n";
  ExpectThrowsError([&] { LoadStepPatches(path); }, ErrorCode::kInvalidArgument, path.string(),
                    "could not read it as STEP (IFSelect_Ret");
  fs::remove(path);
}

TEST(StepImport, RejectsEmptyFileAsInvalidArgument) {
  const fs::path path = TempPath("empty");
  std::ofstream{path};
  ASSERT_EQ(fs::file_size(path), 0u);
  ExpectThrowsError([&] { LoadStepPatches(path); }, ErrorCode::kInvalidArgument, path.string(),
                    "is empty (0 bytes)");
  fs::remove(path);
}

TEST(StepImport, SaysAFileWithoutTheStepHeaderIsNoStepFile) {
  const fs::path path = TempPath("binary");
  std::ofstream(path, std::ios::binary) << std::string("\x89PNG\r\n\x1a\n\0\0\0\rIHDR", 16);
  ExpectThrowsError([&] { LoadStepPatches(path); }, ErrorCode::kInvalidArgument, path.string(),
                    "is not a STEP file: it does not start with the ISO-10303-21 header");
  fs::remove(path);
}

// A box written as STEP, its text.
std::string BoxStepText() {
  const fs::path path = TempPath("box_text");
  WriteStep(BRepPrimAPI_MakeBox(10, 20, 30).Shape(), path);
  std::ifstream in(path);
  std::stringstream text;
  text << in.rdbuf();
  fs::remove(path);
  return text.str();
}

TEST(StepImport, RefusesADamagedFileSayingWhyAndKeepsOpenCascadesTextOffStdout) {
  // One ADVANCED_FACE entity deleted: the shell refers to it, OpenCASCADE reports the unresolved
  // reference and would read a box of five faces. A damaged file is refused, with OpenCASCADE's
  // words in the reason, and none of its text reaches stdout (a CLI's --json output).
  std::string text = BoxStepText();
  const size_t face = text.find("ADVANCED_FACE");
  ASSERT_NE(face, std::string::npos);
  const size_t begin = text.rfind('\n', face) + 1, end = text.find(";\n", face) + 2;
  text.erase(begin, end - begin);
  const fs::path damaged = TempPath("damaged");
  std::ofstream(damaged) << text;
  testing::internal::CaptureStdout();
  ExpectThrowsError([&] { LoadStepPatches(damaged); }, ErrorCode::kInvalidArgument,
                    damaged.string(), "is damaged: OpenCASCADE read it with 1 failure");
  ExpectThrowsError([&] { LoadStepPatches(damaged); }, ErrorCode::kInvalidArgument,
                    damaged.string(), "Unresolved Reference");
  // Truncated in the middle of its data: a parse error, with its line.
  const fs::path truncated = TempPath("truncated");
  const std::string whole = BoxStepText();
  std::ofstream(truncated) << whole.substr(0, whole.size() / 2) << "\n#9999=FOO(\n";
  ExpectThrowsError([&] { LoadStepPatches(truncated); }, ErrorCode::kInvalidArgument,
                    truncated.string(), "OpenCASCADE says:");
  EXPECT_EQ(testing::internal::GetCapturedStdout(), "");
  // The whole box still reads, six faces.
  const fs::path good = TempPath("good");
  std::ofstream(good) << whole;
  EXPECT_EQ(LoadStepPatches(good).size(), 6u);
  for (const auto& p : {damaged, truncated, good}) fs::remove(p);
}

TEST(StepImport, RejectsDirectoryAsInvalidArgument) {
  const fs::path dir = fs::path(testing::TempDir());
  ExpectThrowsError([&] { LoadStepPatches(dir); }, ErrorCode::kInvalidArgument, dir.string(),
                    "directory");
}

TEST(StepImport, RejectsStepFileWithoutFaces) {
  const fs::path path = TempPath("edge_only");
  WriteStep(BRepBuilderAPI_MakeEdge(gp_Pnt(0, 0, 0), gp_Pnt(10, 0, 0)).Edge(), path);
  ExpectThrowsError([&] { LoadStepPatches(path); }, ErrorCode::kInvalidArgument, path.string(),
                    "no face");
  fs::remove(path);
}

TEST(StepImport, RejectsNonPositiveBoundaryStep) {
  const Patches patches = RoundTrip(Cylinder(), "bad_step");
  const SurfacePatch& p = *patches[0];
  ExpectThrowsError([&] { p.BoundaryPolylines(0); }, ErrorCode::kInvalidArgument, p.Name(),
                    "max_step_mm");
}

// One solid with both kinds of face: a bilinear B-spline top, z = 10 + x y / 10 over [0, 10]^2
// (exactly representable), extruded down to z = 0 ... the prism's bottom is the same surface
// moved down 10 mm, and its four sides are swept straight edges (a bilinear patch has straight
// edges), so they lie on the side planes.
TEST(StepImport, ReadsASolidWithABSplineFaceAndAnalyticFacesOnTheirKnownSurfaces) {
  TColgp_Array2OfPnt poles(1, 2, 1, 2);
  for (int i = 0; i < 2; ++i) {
    for (int j = 0; j < 2; ++j) {
      const double x = 10.0 * i, y = 10.0 * j;
      poles.SetValue(i + 1, j + 1, gp_Pnt(x, y, 10 + x * y / 10));
    }
  }
  TColStd_Array1OfReal knots(1, 2);
  knots.SetValue(1, 0);
  knots.SetValue(2, 1);
  TColStd_Array1OfInteger mults(1, 2);
  mults.SetValue(1, 2);
  mults.SetValue(2, 2);
  Handle(Geom_BSplineSurface) top =
      new Geom_BSplineSurface(poles, knots, knots, mults, mults, 1, 1);
  const TopoDS_Face face = BRepBuilderAPI_MakeFace(top, 1e-7);
  const TopoDS_Shape solid = BRepPrimAPI_MakePrism(face, gp_Vec(0, 0, -10)).Shape();
  const Patches patches = RoundTrip(solid, "bspline_prism");
  ASSERT_EQ(patches.size(), 6u);
  const auto bsplines = OfType(patches, "B-spline surface");
  ASSERT_EQ(bsplines.size(), 2u) << "top and bottom";
  // OCCT sweeps the B-spline's (straight) edges, so the sides are surfaces of linear extrusion:
  // analytic swept surfaces, geometrically the four side planes.
  const auto planes = OfType(patches, "surface of extrusion");
  ASSERT_EQ(planes.size(), 4u) << "the four sides";
  int tops = 0;
  for (const SurfacePatch* p : bsplines) {
    const Grid g = SampleGrid(*p, 9);
    const bool is_top = g.frames[40].p.z() > 5;
    tops += is_top;
    for (const SurfaceFrame& f : g.frames) {
      // On the known surface, 1e-6 mm: the STEP file stores the poles as decimal text.
      EXPECT_NEAR(f.p.z(), (is_top ? 10 : 0) + f.p.x() * f.p.y() / 10, 1e-6);
      // Outward: up on the top, down on the bottom (the exact normal is (-y/10, -x/10, 1)).
      const Eigen::Vector3d up = Eigen::Vector3d(-f.p.y() / 10, -f.p.x() / 10, 1).normalized();
      EXPECT_NEAR(f.n.dot(up), is_top ? 1.0 : -1.0, 1e-9);
    }
  }
  EXPECT_EQ(tops, 1);
  for (const SurfacePatch* p : planes) {
    for (const SurfaceFrame& f : SampleGrid(*p, 5).frames) {
      const double on_side = std::min(
          {std::abs(f.p.x()), std::abs(f.p.x() - 10), std::abs(f.p.y()), std::abs(f.p.y() - 10)});
      EXPECT_NEAR(on_side, 0, 1e-7);
      // Outward: away from the prism's axis x = y = 5.
      EXPECT_GT(f.n.x() * (f.p.x() - 5) + f.n.y() * (f.p.y() - 5), 0);
    }
  }
}

}  // namespace
}  // namespace surfgrind::sim
