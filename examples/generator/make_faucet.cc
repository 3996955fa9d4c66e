// Generates the bundled free-form example, examples/faucet*: a faucet spout made of three B-spline
// faces (a crowned top arching along the spout and two bulged, flared sides that meet it at sharp
// creases), its cast stock with a non-uniform allowance, and two grinding programs for its top:
// one that the simulator rejects and one that passes. Everything is derived from the constants
// below with arithmetic and square roots only (no libm transcendentals, whose last bits may vary
// between CPUs), so every run writes the same bytes and the committed files can be checked
// against a fresh run (ctest faucet_example_reproducible).
//
//   make_faucet OUT_DIR   writes OUT_DIR/faucet.step, faucet_stock.ply, faucet_reject.json and
//                         faucet_pass.json
#include <APIHeaderSection_MakeHeader.hxx>
#include <BRepAdaptor_Surface.hxx>
#include <BRepBuilderAPI_MakeFace.hxx>
#include <BRepBuilderAPI_Sewing.hxx>
#include <BRepTools.hxx>
#include <Geom_BSplineSurface.hxx>
#include <IFSelect_ReturnStatus.hxx>
#include <Message.hxx>
#include <Message_Messenger.hxx>
#include <Message_PrinterOStream.hxx>
#include <STEPControl_Reader.hxx>
#include <STEPControl_Writer.hxx>
#include <Standard_Failure.hxx>
#include <TColStd_Array1OfInteger.hxx>
#include <TColStd_Array1OfReal.hxx>
#include <TColgp_Array2OfPnt.hxx>
#include <TCollection_HAsciiString.hxx>
#include <TopAbs_Orientation.hxx>
#include <TopExp.hxx>
#include <TopTools_IndexedMapOfShape.hxx>
#include <TopoDS.hxx>
#include <TopoDS_Face.hxx>
#include <TopoDS_Shape.hxx>
#include <gp_Pnt.hxx>
#include <gp_Vec.hxx>

#include <Eigen/Geometry>
#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <sstream>
#include <stdexcept>
#include <string>
#include <vector>

namespace {

using Eigen::Vector3d;

// --- The part ----------------------------------------------------------------------------------
// The spout's spine lies in the x-z plane: a parabola that rises out of the faucet body (x = 0),
// crests at x = kApexXMm with curvature radius kApexRadiusMm and dives toward the outlet (x =
// kLengthMm), where it slopes 45 degrees down. It is convex along its whole length, and its
// tightest radius (100 mm) is twice the wheel's, so the wheel never bridges a hollow.
constexpr double kLengthMm = 140.0;
constexpr double kApexXMm = 40.0;
constexpr double kApexRadiusMm = 100.0;
constexpr double kRiseMm = 30.0;
// The top is kWidthBaseMm wide at the body, narrowing linearly to kWidthTipMm at the outlet, and
// crowned by kCrownMm across (a radius of about 300 mm: a cast spout is never flat, but a crown
// much stronger than the rubber's few tenths of a mm of deflection would make a flat wheel grind
// only the middle of its track).
constexpr double kWidthBaseMm = 52.0;
constexpr double kWidthTipMm = 42.0;
constexpr double kCrownMm = 1.0;
// Each side drops kSideDropMm below the crease (perpendicular to the spine), flares kSideFlareMm
// outward and bulges kSideBulgeMm more at mid height. At the crease the side leaves the top about
// 60 degrees from the top's normal: a sharp edge, not a fillet.
constexpr double kSideDropMm = 14.0;
constexpr double kSideFlareMm = 3.0;
constexpr double kSideBulgeMm = 1.0;
// Control points along the spout (cubic B-spline, clamped uniform knots).
constexpr int kPolesU = 13;
constexpr int kDegreeU = 3;

double SpineZ(double x) { return kRiseMm - (x - kApexXMm) * (x - kApexXMm) / (2 * kApexRadiusMm); }
double SpineSlope(double x) { return -(x - kApexXMm) / kApexRadiusMm; }
double WidthMm(double x) { return kWidthBaseMm + (kWidthTipMm - kWidthBaseMm) * x / kLengthMm; }
// The unit normal of the spine in the x-z plane, pointing up (out of the top).
Vector3d SpineNormal(double x) { return Vector3d(-SpineSlope(x), 0, 1).normalized(); }

// --- The stock ---------------------------------------------------------------------------------
// A casting's allowance is never uniform: here the core shifted toward -y, so the +y side carries
// more metal (0.33 mm at the crease) than the -y side (0.17 mm), and the middle of the spout,
// where the mould is deepest, 0.03 mm more than its ends. Smooth (a polynomial in position) and
// within 0.15-0.36 mm everywhere on the part.
double AllowanceMm(const Vector3d& p_W) {
  const double ex = (p_W.x() - 0.5 * kLengthMm) / (0.5 * kLengthMm);
  return 0.24 + 0.09 * p_W.y() / 32.0 + 0.03 * (1 - ex * ex);
}

// --- The cell ----------------------------------------------------------------------------------
// As in examples/plate_pass.json, with a narrower wheel (20 mm), which follows the crown and
// reaches along the creases. The removal coefficients give Q = C_A K_A V_b F / V_w mm^3 per mm of
// path (0.5 F / V_w here), which the programs below use to set their feeds.
constexpr double kWheelRadiusMm = 50.0;
constexpr double kWheelWidthMm = 20.0;
constexpr double kWheelEdgeRadiusMm = 3.0;
constexpr double kBeltSpeedMPerS = 20.0;
constexpr double kGritFactor = 1.0;
constexpr double kRemovalCoefficientMm2PerN = 2.5e-5;

// --- B-spline surfaces -------------------------------------------------------------------------

// Clamped uniform knots for `poles` control points of degree `degree`: distinct values and
// multiplicities, as OCCT takes them.
void UniformKnots(int poles, int degree, TColStd_Array1OfReal& knots,
                  TColStd_Array1OfInteger& mults) {
  const int spans = poles - degree;
  knots.Resize(1, spans + 1, false);
  mults.Resize(1, spans + 1, false);
  for (int i = 0; i <= spans; ++i) {
    knots(i + 1) = static_cast<double>(i) / spans;
    mults(i + 1) = (i == 0 || i == spans) ? degree + 1 : 1;
  }
}

// The Greville abscissa of control point i (0-based) on those knots: where a B-spline that
// interpolates a linear function has that control point. Sampling there keeps x(u) = L u exact.
double Greville(int i, int poles, int degree) {
  const int spans = poles - degree;
  auto knot = [&](int k) {  // the k-th entry of the full (repeated) knot vector
    return std::clamp(static_cast<double>(k - degree) / spans, 0.0, 1.0);
  };
  double sum = 0;
  for (int k = i + 1; k <= i + degree; ++k) sum += knot(k);
  return sum / degree;
}

gp_Pnt ToPnt(const Vector3d& p) { return gp_Pnt(p.x(), p.y(), p.z()); }

enum class Face { kTop, kSidePlusY, kSideMinusY };

// The three faces, quadratic (one Bezier span) across and cubic along the spout, all on the same
// u knots and the same spine samples, so that the crease rows of control points are identical
// and the faces meet exactly. u runs along the spout (+x); v is chosen per face so that
// P_u x P_v points out of the part: across the top from -y to +y, down the +y side, up the -y
// side.
Handle(Geom_BSplineSurface) MakeSurface(Face face) {
  TColgp_Array2OfPnt poles(1, kPolesU, 1, 3);
  for (int i = 0; i < kPolesU; ++i) {
    const double x = kLengthMm * Greville(i, kPolesU, kDegreeU);
    const Vector3d spine(x, 0, SpineZ(x));
    const Vector3d n = SpineNormal(x);
    const Vector3d half_width(0, 0.5 * WidthMm(x), 0);
    const Vector3d crease_plus = spine + half_width, crease_minus = spine - half_width;
    // A quadratic Bezier's middle pole at twice the offset puts the curve's midpoint at it.
    std::array<Vector3d, 3> row;
    switch (face) {
      case Face::kTop:
        row = {crease_minus, spine + 2 * kCrownMm * n, crease_plus};
        break;
      case Face::kSidePlusY: {
        const Vector3d bottom = crease_plus - kSideDropMm * n + Vector3d(0, kSideFlareMm, 0);
        row = {crease_plus, 0.5 * (crease_plus + bottom) + Vector3d(0, 2 * kSideBulgeMm, 0),
               bottom};
        break;
      }
      case Face::kSideMinusY: {
        const Vector3d bottom = crease_minus - kSideDropMm * n - Vector3d(0, kSideFlareMm, 0);
        row = {bottom, 0.5 * (crease_minus + bottom) - Vector3d(0, 2 * kSideBulgeMm, 0),
               crease_minus};
        break;
      }
    }
    for (int j = 0; j < 3; ++j) poles(i + 1, j + 1) = ToPnt(row[j]);
  }
  TColStd_Array1OfReal knots_u, knots_v;
  TColStd_Array1OfInteger mults_u, mults_v;
  UniformKnots(kPolesU, kDegreeU, knots_u, mults_u);
  UniformKnots(3, 2, knots_v, mults_v);
  return new Geom_BSplineSurface(poles, knots_u, knots_v, mults_u, mults_v, kDegreeU, 2);
}

struct SurfacePoint {
  Vector3d p;   // on the design, mm
  Vector3d du;  // dP/du, mm
  Vector3d dv;  // dP/dv, mm
  Vector3d n;   // unit normal P_u x P_v (out of the part)
};

SurfacePoint Evaluate(const Geom_BSplineSurface& s, double u, double v) {
  gp_Pnt p;
  gp_Vec du, dv;
  s.D1(u, v, p, du, dv);
  SurfacePoint out;
  out.p = Vector3d(p.X(), p.Y(), p.Z());
  out.du = Vector3d(du.X(), du.Y(), du.Z());
  out.dv = Vector3d(dv.X(), dv.Y(), dv.Z());
  out.n = out.du.cross(out.dv).normalized();
  return out;
}

// --- STEP --------------------------------------------------------------------------------------

// The faces sewn into one open shell (so the creases are shared edges, as a CAD tool exports
// them), written as AP214 in mm. The FILE_NAME header would carry the time of writing; it is
// fixed so that the file depends on the geometry alone.
void WriteStep(const std::vector<Handle(Geom_BSplineSurface)>& surfaces,
               const std::filesystem::path& path) {
  BRepBuilderAPI_Sewing sewing(1e-6);
  for (const auto& s : surfaces) {
    BRepBuilderAPI_MakeFace face(s, 1e-7);
    if (!face.IsDone()) throw std::runtime_error("OCCT could not make a face of a surface");
    sewing.Add(face.Face());
  }
  sewing.Perform();
  const TopoDS_Shape shell = sewing.SewedShape();
  if (sewing.NbContigousEdges() != 2 || sewing.NbFreeEdges() != 8) {
    // The three faces have 12 edges; the two creases are each shared by two of them (contiguous),
    // which leaves 8 free ones.
    throw std::runtime_error("sewing found " + std::to_string(sewing.NbContigousEdges()) +
                             " shared and " + std::to_string(sewing.NbFreeEdges()) +
                             " free edges, expected 2 and 8: the creases are not shared");
  }
  STEPControl_Writer writer;
  if (writer.Transfer(shell, STEPControl_AsIs) != IFSelect_RetDone) {
    throw std::runtime_error("OCCT could not transfer the shell to STEP");
  }
  APIHeaderSection_MakeHeader header(writer.Model());
  header.SetName(new TCollection_HAsciiString("faucet"));
  header.SetTimeStamp(new TCollection_HAsciiString("2024-01-01T00:00:00"));
  header.SetAuthorValue(1, new TCollection_HAsciiString("surfgrind make_faucet"));
  header.SetOrganizationValue(1, new TCollection_HAsciiString("surfgrind"));
  header.SetOriginatingSystem(new TCollection_HAsciiString("surfgrind make_faucet"));
  header.SetAuthorisation(new TCollection_HAsciiString(""));
  header.Apply(writer.Model());
  if (writer.Write(path.c_str()) != IFSelect_RetDone) {
    throw std::runtime_error("OCCT could not write " + path.string());
  }
}

// The patch index (STEP faces in file order, as surfgrind numbers them) of each of our faces,
// found by reading the file back; also checks that each face's normal points out of the part,
// which is what the surfel model takes as the stock side.
std::vector<int> FaceIndicesInFile(const std::vector<Handle(Geom_BSplineSurface)>& surfaces,
                                   const std::filesystem::path& path) {
  STEPControl_Reader reader;
  if (reader.ReadFile(path.c_str()) != IFSelect_RetDone || reader.TransferRoots() == 0) {
    throw std::runtime_error("cannot read back " + path.string());
  }
  TopTools_IndexedMapOfShape faces;
  TopExp::MapShapes(reader.OneShape(), TopAbs_FACE, faces);
  if (faces.Extent() != static_cast<int>(surfaces.size())) {
    throw std::runtime_error(path.string() + " has " + std::to_string(faces.Extent()) +
                             " faces, expected " + std::to_string(surfaces.size()));
  }
  std::vector<int> index(surfaces.size(), -1);
  for (int f = 1; f <= faces.Extent(); ++f) {
    const TopoDS_Face& face = TopoDS::Face(faces(f));
    double u0, u1, v0, v1;
    BRepTools::UVBounds(face, u0, u1, v0, v1);
    const BRepAdaptor_Surface adaptor(face);
    gp_Pnt p;
    gp_Vec du, dv;
    adaptor.D1(0.5 * (u0 + u1), 0.5 * (v0 + v1), p, du, dv);
    Vector3d n = Vector3d(du.X(), du.Y(), du.Z()).cross(Vector3d(dv.X(), dv.Y(), dv.Z()));
    if (face.Orientation() == TopAbs_REVERSED) n = -n;
    const Vector3d p_file(p.X(), p.Y(), p.Z());
    for (size_t s = 0; s < surfaces.size(); ++s) {
      const SurfacePoint mid = Evaluate(*surfaces[s], 0.5, 0.5);
      if ((mid.p - p_file).norm() < 1e-6) {
        if (n.normalized().dot(mid.n) < 0.99) {
          throw std::runtime_error("face " + std::to_string(f - 1) + " of " + path.string() +
                                   " points into the part");
        }
        index[s] = f - 1;
      }
    }
  }
  for (int i : index) {
    if (i < 0) throw std::runtime_error("a face of " + path.string() + " was not found again");
  }
  return index;
}

// --- Stock mesh --------------------------------------------------------------------------------

// The stock as one connected sheet (shared vertices, no cracks) over the whole part, a structured
// grid: rows along the spout, columns around its cross-section from the bottom of the -y side over
// the top to the bottom of the +y side. Each design point is offset by the allowance along its
// normal; at the creases, where the two faces' normals differ, the offset is a fillet of radius =
// allowance (the offset of a sharp convex edge), swept through the normals in between. The sheet
// runs 1 mm past the design's free edges so that the rays of the boundary surfels hit it. Returns
// the largest gap between the mesh and the exact offset surface at the middle of each grid cell
// (its chordal error), which must stay far below the tolerance.
double WriteStockPly(const std::vector<Handle(Geom_BSplineSurface)>& surfaces,
                     const std::filesystem::path& path) {
  const Geom_BSplineSurface& top = *surfaces[0];
  const Geom_BSplineSurface& plus = *surfaces[1];
  const Geom_BSplineSurface& minus = *surfaces[2];
  // Spacings: about 1.2 mm along the spout (chordal error 1.2^2 / (8 * 100 mm) = 0.0018 mm on the
  // arch), 1.2 mm across the top, 0.7 mm down the bulged sides, 7.5 degrees around the fillets.
  constexpr int kRows = 128, kTopColumns = 40, kSideColumns = 20, kFilletSteps = 8;
  constexpr double kOvershootMm = 1.0;

  auto stock = [](const SurfacePoint& s) { return Vector3d(s.p + AllowanceMm(s.p) * s.n); };
  // One cross-section at parameter u, without the overshoot columns.
  auto section = [&](double u) {
    std::vector<Vector3d> col;
    for (int j = 0; j <= kSideColumns; ++j) {
      col.push_back(stock(Evaluate(minus, u, static_cast<double>(j) / kSideColumns)));
    }
    auto fillet = [&](const SurfacePoint& from, const SurfacePoint& to) {
      // The crease point is the same on both faces; nlerp through the normals, normalised.
      for (int k = 1; k < kFilletSteps; ++k) {
        const double f = static_cast<double>(k) / kFilletSteps;
        const Vector3d n = ((1 - f) * from.n + f * to.n).normalized();
        col.push_back(from.p + AllowanceMm(from.p) * n);
      }
    };
    fillet(Evaluate(minus, u, 1), Evaluate(top, u, 0));
    for (int j = 0; j <= kTopColumns; ++j) {
      col.push_back(stock(Evaluate(top, u, static_cast<double>(j) / kTopColumns)));
    }
    fillet(Evaluate(top, u, 1), Evaluate(plus, u, 0));
    for (int j = 0; j <= kSideColumns; ++j) {
      col.push_back(stock(Evaluate(plus, u, static_cast<double>(j) / kSideColumns)));
    }
    // Past the bottom edges, straight on.
    auto extend = [&](const Vector3d& edge, const Vector3d& inner) {
      return Vector3d(edge + kOvershootMm * (edge - inner).normalized());
    };
    col.insert(col.begin(), extend(col[0], col[1]));
    col.push_back(extend(col[col.size() - 1], col[col.size() - 2]));
    return col;
  };
  std::vector<std::vector<Vector3d>> rows;
  for (int i = 0; i <= kRows; ++i) rows.push_back(section(static_cast<double>(i) / kRows));
  // Past the ends of the spout, straight on.
  auto extend_row = [&](const std::vector<Vector3d>& edge, const std::vector<Vector3d>& inner) {
    std::vector<Vector3d> out(edge.size());
    for (size_t j = 0; j < edge.size(); ++j) {
      out[j] = edge[j] + kOvershootMm * (edge[j] - inner[j]).normalized();
    }
    return out;
  };
  rows.insert(rows.begin(), extend_row(rows[0], rows[1]));
  rows.push_back(extend_row(rows[rows.size() - 1], rows[rows.size() - 2]));

  // Chordal error on the faces: the exact stock at the middle of each cell against the middle of
  // the cell's diagonal, which is where a flat triangle strays farthest from a curved cell.
  double chordal_mm = 0;
  auto check = [&](const Geom_BSplineSurface& s, int columns, size_t first_column) {
    for (int i = 0; i < kRows; ++i) {
      for (int j = 0; j < columns; ++j) {
        const Vector3d exact = stock(Evaluate(s, (i + 0.5) / kRows, (j + 0.5) / columns));
        const size_t r = static_cast<size_t>(i) + 1, c = first_column + j;
        const Vector3d diagonal = 0.5 * (rows[r][c] + rows[r + 1][c + 1]);
        chordal_mm = std::max(chordal_mm, (exact - diagonal).norm());
      }
    }
  };
  check(minus, kSideColumns, 1);
  check(top, kTopColumns, 1 + kSideColumns + kFilletSteps);
  check(plus, kSideColumns, 1 + kSideColumns + 2 * kFilletSteps + kTopColumns);

  const size_t n_rows = rows.size(), n_cols = rows[0].size();
  const size_t n_faces = 2 * (n_rows - 1) * (n_cols - 1);
  std::ostringstream out(std::ios::binary);
  out << "ply\nformat binary_little_endian 1.0\ncomment faucet stock, made by make_faucet\n"
      << "element vertex " << n_rows * n_cols << "\nproperty float x\nproperty float y\n"
      << "property float z\nelement face " << n_faces
      << "\nproperty list uchar int vertex_indices\n"
      << "end_header\n";
  auto put_le = [&](uint32_t bits) {
    const char b[4] = {static_cast<char>(bits & 0xff), static_cast<char>((bits >> 8) & 0xff),
                       static_cast<char>((bits >> 16) & 0xff),
                       static_cast<char>((bits >> 24) & 0xff)};
    out.write(b, 4);
  };
  for (const auto& row : rows) {
    for (const Vector3d& p : row) {
      for (int k = 0; k < 3; ++k) {
        const float f = static_cast<float>(p[k]);
        uint32_t bits;
        std::memcpy(&bits, &f, 4);
        put_le(bits);
      }
    }
  }
  auto id = [&](size_t i, size_t j) { return static_cast<uint32_t>(i * n_cols + j); };
  for (size_t i = 0; i + 1 < n_rows; ++i) {
    for (size_t j = 0; j + 1 < n_cols; ++j) {
      // Counter-clockwise seen from outside: along the spout, then around the section.
      const std::array<std::array<uint32_t, 3>, 2> tris = {
          {{id(i, j), id(i + 1, j), id(i + 1, j + 1)}, {id(i, j), id(i + 1, j + 1), id(i, j + 1)}}};
      for (const auto& t : tris) {
        out.put(3);
        for (uint32_t v : t) put_le(v);
      }
    }
  }
  std::ofstream file(path, std::ios::binary);
  file << out.str();
  if (!file) throw std::runtime_error("cannot write " + path.string());
  return chordal_mm;
}

// --- Programs ----------------------------------------------------------------------------------

// A number in the shortest fixed form with at most `decimals` decimals ("20", "0.25"), never "-0".
std::string Num(double v, int decimals) {
  char buf[64];
  std::snprintf(buf, sizeof buf, "%.*f", decimals, v);
  std::string s(buf);
  if (s.find('.') != std::string::npos) {
    while (s.back() == '0') s.pop_back();
    if (s.back() == '.') s.pop_back();
  }
  if (s == "-0") s = "0";
  return s;
}

struct Pass {
  std::string name;
  // The line the pass follows on the top: v = const (0 at the -y crease, 1 at the +y crease),
  // or, where crease_distance_mm > 0, this far from the nearer crease, which converges toward
  // the outlet as the spout narrows.
  double v;
  double crease_distance_mm;
  double force_n;
  // The feed follows from the depth the pass is meant to take: a pass removes Q = C_A K_A V_b F /
  // V_w mm^3 per mm of path, and passes `band` of the top's width W apart leave an average depth
  // Q / (band W), so V_w = C_A K_A V_b F / (band W depth).
  double band;
  double depth_fraction;  // the depth as a share of the local allowance (where depth_mm <= 0)
  double depth_mm;        // > 0: this depth everywhere instead
  // Near the base, the feed is slowed by 1 + base_boost (1 - u): see FaucetPassProgram.
  double base_boost;
  // Over the first kRunInMm the feed is slowed by on average this factor, most at the edge (a
  // linear ramp): there the contact has not yet swept the material ahead of it, so a steady feed
  // leaves the first millimetres short. (The force presses on the material under the wheel only,
  // which makes up much of that; before the simulator masked the cells past a free edge it took
  // twice the slowdown.)
  double run_in_slowdown;
  // The first point this far before the base edge, along the pass, so that the wheel is already
  // on the corner where the base edge meets the crease.
  double run_on_mm;
};

struct ProgramSpec {
  std::string name;
  std::vector<Pass> passes;
};

// Programmed points every 2 mm in x along the spout (2.1-2.9 mm of path), and every 0.5 mm over
// the first and last kRunInMm, where the feed changes.
constexpr int kSegments = 70;
constexpr double kRunInMm = 2.0;
// Over the last kRunInMm the feed is this much faster: as the contact runs off the outlet edge
// the force presses on less and less material (found with the simulator).
constexpr double kRunOutSpeedup = 1.75;

std::vector<double> PassParameters() {
  std::vector<double> u;
  for (int j = 0; j <= kSegments; ++j) {
    const double x = kLengthMm * j / kSegments;
    if (j == 1) {
      for (double xr = 0.5; xr < x - 1e-9; xr += 0.5) u.push_back(xr / kLengthMm);
    }
    if (j == kSegments) {
      // From past the last 2 mm point (the run-out's start may be one: no repeated point).
      for (double xr = kLengthMm - kRunInMm; xr < x - 1e-9; xr += 0.5) {
        if (xr / kLengthMm > u.back() + 1e-12) u.push_back(xr / kLengthMm);
      }
    }
    u.push_back(x / kLengthMm);
  }
  return u;
}

std::string ProgramJson(const Geom_BSplineSurface& top, const ProgramSpec& program) {
  const double q_per_feed =
      kRemovalCoefficientMm2PerN * kGritFactor * kBeltSpeedMPerS * 1000.0;  // mm^3/mm per N/(mm/s)
  const std::vector<double> params = PassParameters();
  std::ostringstream o;
  o << "  \"program\": { \"name\": \"" << program.name << "\", \"paths\": [\n";
  for (size_t k = 0; k < program.passes.size(); ++k) {
    const Pass& pass = program.passes[k];
    o << "    { \"name\": \"" << pass.name << "\", \"points\": [\n";
    for (size_t j = 0; j < params.size(); ++j) {
      const double u = params[j];
      const double x_mm = kLengthMm * u;
      double v = pass.v;
      if (pass.crease_distance_mm > 0) {
        // y is linear in v on the top (y = W (v - 1/2)), so this keeps the distance in mm.
        const double d = pass.crease_distance_mm / WidthMm(x_mm);
        v = pass.v < 0.5 ? d : 1 - d;
      }
      const SurfacePoint s = Evaluate(top, u, v);
      // The contact frame: z the design normal (toward the wheel centre), x the pass direction
      // (the belt runs along the pass), y = z x x the wheel axis, across the pass.
      const Vector3d z = s.n;
      const Vector3d x = (s.du - s.du.dot(z) * z).normalized();
      const Vector3d y = z.cross(x);
      Eigen::Matrix3d r;
      r.col(0) = x;
      r.col(1) = y;
      r.col(2) = z;
      Eigen::Quaterniond q(r);
      q.normalize();
      if (q.w() < 0) q.coeffs() = -q.coeffs();
      // The programmed contact is on the stock surface (where the wheel first touches).
      const double allowance = AllowanceMm(s.p);
      Vector3d p = s.p + allowance * z;
      if (j == 0) p -= pass.run_on_mm * x;
      const double depth = pass.depth_mm > 0 ? pass.depth_mm : pass.depth_fraction * allowance;
      double feed = q_per_feed * pass.force_n / (pass.band * WidthMm(x_mm) * depth);
      feed /= 1 + pass.base_boost * (1 - u);
      if (x_mm < kRunInMm - 1e-9) {
        const double ramp = 2 * (1 - (x_mm + 0.25) / kRunInMm);  // 1.75 .. 0.25, mean 1
        feed /= 1 + (pass.run_in_slowdown - 1) * ramp;
      }
      if (x_mm > kLengthMm - kRunInMm - 1e-9) feed *= kRunOutSpeedup;
      o << "      { \"positionMm\": {\"x\": " << Num(p.x(), 4) << ", \"y\": " << Num(p.y(), 4)
        << ", \"z\": " << Num(p.z(), 4) << "}, \"orientation\": {\"w\": " << Num(q.w(), 7)
        << ", \"x\": " << Num(q.x(), 7) << ", \"y\": " << Num(q.y(), 7)
        << ", \"z\": " << Num(q.z(), 7) << "},\n        \"forceN\": " << Num(pass.force_n, 2)
        << ", \"feedMmPerS\": " << Num(feed, 3) << " }" << (j + 1 < params.size() ? ",\n" : "\n");
    }
    o << "    ] }" << (k + 1 < program.passes.size() ? ",\n" : "\n");
  }
  o << "  ] }\n";
  return o.str();
}

std::string JobJson(const Geom_BSplineSurface& top, int top_patch, const ProgramSpec& program) {
  std::ostringstream o;
  o << "{\n"
    << "  \"workpiece\": {\n"
    << "    \"design\": { \"stepFile\": \"faucet.step\" },\n"
    << "    \"stock\": { \"meshFile\": \"faucet_stock.ply\" },\n"
    << "    \"sampling\": { \"spacingMm\": 0.3 }\n"
    << "  },\n"
    << "  \"tolerance\": { \"lowerMm\": -0.05, \"upperMm\": 0.05, \"patchIds\": [" << top_patch
    << "] },\n"
    << "  \"cell\": {\n"
    << "    \"wheel\": { \"radiusMm\": " << Num(kWheelRadiusMm, 3)
    << ", \"widthMm\": " << Num(kWheelWidthMm, 3)
    << ", \"edgeRadiusMm\": " << Num(kWheelEdgeRadiusMm, 3) << ", \"youngsModulusMpa\": 10,\n"
    << "               \"poissonRatio\": 0.45, \"rubberThicknessMm\": 20, \"contactModel\": "
       "\"ELASTIC_LAYER\" },\n"
    << "    \"belt\": { \"speedMPerS\": " << Num(kBeltSpeedMPerS, 3)
    << ", \"gritFactor\": " << Num(kGritFactor, 3) << " },\n"
    << "    \"process\": { \"removalCoefficientMm2PerN\": 2.5e-5, \"pressureExponent\": 1.0,\n"
    << "                 \"maxStepMm\": 0.4 }\n"
    << "  },\n"
    << ProgramJson(top, program) << "}\n";
  return o.str();
}

void WriteText(const std::filesystem::path& path, const std::string& text) {
  std::ofstream file(path, std::ios::binary);
  file << text;
  if (!file) throw std::runtime_error("cannot write " + path.string());
}

// The first draft a programmer might write: six passes side by side from the -y crease to the
// +y crease, at one force and one feed set for the mean allowance (0.25 mm), with the outer passes
// 6-7 mm inside the creases so that the wheel never hangs over an edge. The simulator rejects it:
// the strips along both creases are never reached (undercut), the casting's thick +y side keeps
// material (undercut), its thin -y side loses too much (gouge), and each pass steps into the ledge
// that the one before left, so the pressure piles onto the unground side.
ProgramSpec FaucetRejectProgram() {
  ProgramSpec program{"faucet-reject", {}};
  constexpr int kPasses = 6;
  constexpr double kV0 = 0.17, kV1 = 0.83;
  for (int k = 0; k < kPasses; ++k) {
    const double v = kV0 + (kV1 - kV0) * k / (kPasses - 1);
    program.passes.push_back({"pass-" + std::to_string(k + 1), v, 0.0, 20.0,
                              (kV1 - kV0) / (kPasses - 1), 1.0, 0.25, 0.0, 1.0, 0.0});
  }
  return program;
}

// The program that passes. Nine passes at 20 N, a ninth of the width apart (about 5.5 mm, so a
// 14 mm wide track is covered by two to three passes), each fed for the local allowance (slower
// where the casting is thicker). What makes it pass, each found with the simulator:
// - Interleaved order: passes 1, 3, 5, 7, 9 first, on fresh stock, then 2, 4, 6, 8 on the ridges
//   between their grooves, where the pressure self-levels. Side by side, each pass would step
//   into the previous one's ledge and the last would gouge the +y crease.
// - The outer passes ride 1.75 mm from the creases, the wheel hanging 8 mm over the edge, with
//   more depth (the strip next to a crease is reached by one pass only, since the next pass's
//   rounded face edge stops about 3 mm short of it), and slightly more toward the wide base.
// - Per-pass depth shares from two rounds of simulation: with this order the removal drifts
//   about 10 % toward the thick +y side, so the -y passes take more than the allowance and the
//   +y passes less (the simulator removes 1963 mm^3).
// - A run-in: slower over the first 2 mm, most at the edge, and a 1 mm run-on for the outer
//   passes onto the corners where the base edge meets the creases; a faster run-out. Their
//   factors were found again once the simulator stopped gridding material past the part's
//   free edges (the old ones, tuned to that, gouged the base edge and the outlet).
ProgramSpec FaucetPassProgram() {
  struct Row {
    int k;  // 0 at the -y crease .. 8 at the +y crease
    double depth_fraction, run_in_slowdown, crease_distance_mm, base_boost, run_on_mm;
  };
  constexpr int kPasses = 9;
  // In the order they run.
  constexpr std::array<Row, kPasses> kRows = {{
      {0, 1.3392, 1.07, 1.75, 0.02, 1.0},
      {2, 0.9858, 1.45, 0, 0, 0},
      {4, 0.99882, 1.45, 0, 0, 0},
      {6, 0.87792, 1.45, 0, 0, 0},
      {8, 1.116, 1.212, 1.75, 0.075, 1.0},
      {1, 1.03602, 1.45, 0, 0, 0},
      {3, 1.04904, 1.45, 0, 0, 0},
      {5, 1.0695, 1.45, 0, 0, 0},
      {7, 0.82212, 1.165, 0, 0, 0},
  }};
  ProgramSpec program{"faucet-pass", {}};
  for (const Row& row : kRows) {
    program.passes.push_back({"pass-" + std::to_string(row.k + 1), (row.k + 0.5) / kPasses,
                              row.crease_distance_mm, 20.0, 1.0 / kPasses, row.depth_fraction, 0.0,
                              row.base_boost, row.run_in_slowdown, row.run_on_mm});
  }
  return program;
}

}  // namespace

int main(int argc, char** argv) {
  if (argc != 2) {
    std::fprintf(stderr, "usage: make_faucet OUT_DIR\n");
    return 2;
  }
  // OCCT's STEP writer and reader report their statistics on stdout; only ours should be there.
  Message::DefaultMessenger()->RemovePrinters(STANDARD_TYPE(Message_PrinterOStream));
  try {
    const std::filesystem::path dir(argv[1]);
    std::filesystem::create_directories(dir);
    const std::vector<Handle(Geom_BSplineSurface)> surfaces = {
        MakeSurface(Face::kTop), MakeSurface(Face::kSidePlusY), MakeSurface(Face::kSideMinusY)};
    WriteStep(surfaces, dir / "faucet.step");
    const std::vector<int> patch = FaceIndicesInFile(surfaces, dir / "faucet.step");
    const double chordal_mm = WriteStockPly(surfaces, dir / "faucet_stock.ply");
    if (!(chordal_mm < 0.005)) {
      throw std::runtime_error("the stock mesh's chordal error is " + std::to_string(chordal_mm) +
                               " mm, expected < 0.005 mm (a tenth of the tolerance)");
    }

    const ProgramSpec reject = FaucetRejectProgram();
    const ProgramSpec pass = FaucetPassProgram();
    WriteText(dir / "faucet_reject.json", JobJson(*surfaces[0], patch[0], reject));
    WriteText(dir / "faucet_pass.json", JobJson(*surfaces[0], patch[0], pass));
    std::printf(
        "make_faucet: %s\n  faces      top %d, side +y %d, side -y %d (STEP file order)\n"
        "  stock      chordal error %.5f mm\n",
        dir.c_str(), patch[0], patch[1], patch[2], chordal_mm);
  } catch (const Standard_Failure& e) {
    std::fprintf(stderr, "make_faucet: OpenCASCADE failed: %s\n", e.GetMessageString());
    return 1;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "make_faucet: %s\n", e.what());
    return 1;
  }
  return 0;
}
