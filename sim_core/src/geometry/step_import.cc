#include "surfgrind/sim/geometry/step_import.h"

#include <BRepAdaptor_Curve.hxx>
#include <BRepAdaptor_Surface.hxx>
#include <BRepTools.hxx>
#include <BRepTopAdaptor_FClass2d.hxx>
#include <BRep_Tool.hxx>
#include <GCPnts_AbscissaPoint.hxx>
#include <GCPnts_UniformAbscissa.hxx>
#include <Geom2d_Curve.hxx>
#include <GeomAbs_SurfaceType.hxx>
#include <Geom_Surface.hxx>
#include <IFSelect_ReturnStatus.hxx>
#include <Message.hxx>
#include <Message_Messenger.hxx>
#include <Message_Printer.hxx>
#include <Precision.hxx>
#include <STEPControl_Reader.hxx>
#include <Standard_Failure.hxx>
#include <TopAbs_Orientation.hxx>
#include <TopAbs_ShapeEnum.hxx>
#include <TopAbs_State.hxx>
#include <TopExp.hxx>
#include <TopExp_Explorer.hxx>
#include <TopTools_IndexedMapOfShape.hxx>
#include <TopoDS.hxx>
#include <TopoDS_Edge.hxx>
#include <TopoDS_Face.hxx>
#include <TopoDS_Shape.hxx>
#include <TopoDS_Wire.hxx>
#include <gp_Pnt.hxx>
#include <gp_Pnt2d.hxx>
#include <gp_Vec.hxx>

#include <Eigen/Geometry>
#include <algorithm>
#include <array>
#include <cmath>
#include <fstream>
#include <memory>
#include <mutex>
#include <span>
#include <string>
#include <system_error>
#include <utility>
#include <vector>

#include "surfgrind/sim/error.h"

namespace surfgrind::sim {
namespace {

// Most points a boundary polyline of one edge gets, whatever max_step_mm asks for.
constexpr int kMaxPolylinePoints = 1'000'000;

// The normal is undefined, as in OCCT's CSLib::Normal, where a derivative is shorter than the
// linear tolerance (a pole, a cone apex: within Precision::Confusion = 1e-7 mm per unit parameter
// of it, which also covers a UV box that overshoots the apex by a vertex tolerance and would give
// the mirrored nappe's inward normal) or the two derivatives are parallel (sine below 1e-10).
constexpr double kMinDerivative = 1e-7;  // Precision::Confusion(), mm per unit parameter
constexpr double kMinSine = 1e-10;

const char* SurfaceTypeName(GeomAbs_SurfaceType type) {
  switch (type) {
    case GeomAbs_Plane:
      return "plane";
    case GeomAbs_Cylinder:
      return "cylinder";
    case GeomAbs_Cone:
      return "cone";
    case GeomAbs_Sphere:
      return "sphere";
    case GeomAbs_Torus:
      return "torus";
    case GeomAbs_BezierSurface:
      return "Bezier surface";
    case GeomAbs_BSplineSurface:
      return "B-spline surface";
    case GeomAbs_SurfaceOfRevolution:
      return "surface of revolution";
    case GeomAbs_SurfaceOfExtrusion:
      return "surface of extrusion";
    case GeomAbs_OffsetSurface:
      return "offset surface";
    case GeomAbs_OtherSurface:
      return "other surface";
  }
  return "unknown surface";
}

const char* ReturnStatusName(IFSelect_ReturnStatus status) {
  switch (status) {
    case IFSelect_RetVoid:
      return "IFSelect_RetVoid";
    case IFSelect_RetDone:
      return "IFSelect_RetDone";
    case IFSelect_RetError:
      return "IFSelect_RetError";
    case IFSelect_RetFail:
      return "IFSelect_RetFail";
    case IFSelect_RetStop:
      return "IFSelect_RetStop";
  }
  return "IFSelect status unknown";
}

Eigen::Vector3d ToEigen(const gp_XYZ& xyz) { return {xyz.X(), xyz.Y(), xyz.Z()}; }

// The frame at (u,v) of `surface` (which already carries the face location). `reversed` flips the
// normal so that it points out of the solid for a TopAbs_REVERSED face.
SurfaceFrame FrameAt(const BRepAdaptor_Surface& surface, bool reversed, double u, double v) {
  SurfaceFrame f;
  try {
    gp_Pnt p;
    gp_Vec du, dv;
    surface.D1(u, v, p, du, dv);
    f.p = ToEigen(p.XYZ());
    f.du = ToEigen(du.XYZ());
    f.dv = ToEigen(dv.XYZ());
  } catch (const Standard_Failure&) {
    // OCCT refuses the derivatives where they are undefined (an offset surface over a pole of its
    // basis throws Geom_UndefinedDerivative). The point may still exist; the normal does not.
    f = SurfaceFrame{};
    try {
      f.p = ToEigen(surface.Value(u, v).XYZ());
    } catch (const Standard_Failure&) {
      f.p = Eigen::Vector3d::Constant(std::nan(""));
    }
    return f;
  }
  const Eigen::Vector3d n = f.du.cross(f.dv);
  const double norm = n.norm(), du_len = f.du.norm(), dv_len = f.dv.norm();
  // `!(a > b)` also leaves n zero for NaN.
  if (!(du_len > kMinDerivative) || !(dv_len > kMinDerivative) ||
      !(norm > kMinSine * du_len * dv_len)) {
    return f;
  }
  f.n = (reversed ? -1.0 : 1.0) / norm * n;
  return f;
}

// Whether every pcurve of the face's single wire runs along one side of `box`: the face is its
// surface's rectangular patch [u0,u1] x [v0,v1] (a cylinder between two circles, a box side, a
// whole sphere with its seam and poles), so Contains is true all over Domain().
bool IsNaturalRectangle(const TopoDS_Face& face, const ParamBox& box) {
  int wires = 0;
  for (TopExp_Explorer w(face, TopAbs_WIRE); w.More(); w.Next()) ++wires;
  if (wires != 1) return false;
  // Parameters written to STEP as text come back within ~1e-15 relative; 1e-9 of the span is far
  // tighter than any real trim curve that merely comes close to the box.
  const double tol_u = 1e-9 * std::max(1.0, box.u1 - box.u0);
  const double tol_v = 1e-9 * std::max(1.0, box.v1 - box.v0);
  constexpr int kSamples = 9;
  for (TopExp_Explorer e(face, TopAbs_EDGE); e.More(); e.Next()) {
    const TopoDS_Edge& edge = TopoDS::Edge(e.Current());
    double first = 0, last = 0;
    const Handle(Geom2d_Curve) pcurve = BRep_Tool::CurveOnSurface(edge, face, first, last);
    if (pcurve.IsNull()) return false;
    bool on_u0 = true, on_u1 = true, on_v0 = true, on_v1 = true;
    for (int k = 0; k < kSamples; ++k) {
      const gp_Pnt2d uv = pcurve->Value(first + (last - first) * k / (kSamples - 1));
      on_u0 = on_u0 && std::abs(uv.X() - box.u0) <= tol_u;
      on_u1 = on_u1 && std::abs(uv.X() - box.u1) <= tol_u;
      on_v0 = on_v0 && std::abs(uv.Y() - box.v0) <= tol_v;
      on_v1 = on_v1 && std::abs(uv.Y() - box.v1) <= tol_v;
    }
    if (!(on_u0 || on_u1 || on_v0 || on_v1)) return false;
  }
  return true;
}

// BRepTopAdaptor_FClass2d instances for one face, each used by one thread at a time.
//
// BRepTopAdaptor_FClass2d::Perform is const, and it builds its own BRepAdaptor_Surface and (near a
// trim curve) its own BRepClass_FaceClassifier, but it is NOT safe to share between threads: it
// reads its wire polygons from NCollection_Sequence members (TabClass, TabOrien) by index, and
// NCollection_BaseSequence::Find moves a mutable cursor (myCurrentItem, myCurrentIndex) on every
// const access. Shared by 4 threads it returned wrong states and crashed (OCCT 7.6.3; test
// ClassifiesIdenticallyFromConcurrentThreads; valgrind --tool=helgrind points at Find), while one
// classifier per thread, even on the same face, is race-free. Its Copy throws, so it cannot be
// copied per call either, and building one per call would rediscretize the wires every time.
// So each caller borrows a classifier of its own: the lock covers only the pop and the push, and
// the pool grows to the number of threads that classify at once.
class ClassifierPool {
 public:
  ClassifierPool(const TopoDS_Face& face, double tol) : face_(face), tol_(tol) {
    idle_.push_back(Make());  // built eagerly: a face OCCT cannot classify fails at import
  }

  TopAbs_State Classify(double u, double v) const {
    std::unique_ptr<BRepTopAdaptor_FClass2d> classifier;
    {
      std::lock_guard<std::mutex> lock(mutex_);
      if (!idle_.empty()) {
        classifier = std::move(idle_.back());
        idle_.pop_back();
      }
    }
    if (!classifier) classifier = Make();
    TopAbs_State state = TopAbs_UNKNOWN;
    try {
      state = classifier->Perform(gp_Pnt2d(u, v));
    } catch (const Standard_Failure&) {
      state = TopAbs_UNKNOWN;
    }
    std::lock_guard<std::mutex> lock(mutex_);
    idle_.push_back(std::move(classifier));
    return state;
  }

 private:
  std::unique_ptr<BRepTopAdaptor_FClass2d> Make() const {
    return std::make_unique<BRepTopAdaptor_FClass2d>(face_, tol_);
  }

  TopoDS_Face face_;
  double tol_;
  mutable std::mutex mutex_;
  mutable std::vector<std::unique_ptr<BRepTopAdaptor_FClass2d>> idle_;
};

// One OpenCASCADE face. Holds only immutable OCCT data (the face shares its TShape, surface and
// curves with the reader's shape, all read-only after the transfer) plus the trim classifiers.
//
// Thread safety: BRepAdaptor_Surface / GeomAdaptor_Surface keep a mutable B-spline cache (and an
// offset surface's nested adaptor), so none is kept as a member: every Evaluate / EvaluateGrid
// call builds its own BRepAdaptor_Surface (without the UV-bounds restriction, which would cost a
// BRepTools::UVBounds per call). That is a handle copy and a few small allocations, cheap next to
// a grid row. Geom_* / Geom2d_* objects themselves have no evaluation cache since OCCT 7.1.
// Trim classification: see ClassifierPool.
class OcctFacePatch final : public SurfacePatch {
 public:
  OcctFacePatch(const TopoDS_Face& face, ParamBox box, std::string name)
      : face_(face),
        reversed_(face.Orientation() == TopAbs_REVERSED),
        box_(box),
        trimmed_(!IsNaturalRectangle(TopoDS::Face(face.Oriented(TopAbs_FORWARD)), box)),
        name_(std::move(name)) {
    if (trimmed_) {
      // The face tolerance (3D, mm) as the uv tolerance: at least Precision::PConfusion. It only
      // widens the ON band where the classifier falls back to the exact face classifier.
      const double tol = std::max(BRep_Tool::Tolerance(face_), Precision::PConfusion());
      classifier_ = std::make_unique<ClassifierPool>(face_, tol);
    }
  }

  ParamBox Domain() const override { return box_; }

  void Evaluate(std::span<const Eigen::Vector2d> uv, std::span<SurfaceFrame> out) const override {
    if (out.size() != uv.size()) {
      throw Error(ErrorCode::kInternal, name_,
                  "Evaluate got " + std::to_string(uv.size()) + " points but room for " +
                      std::to_string(out.size()) + " frames");
    }
    const BRepAdaptor_Surface surface(face_, Standard_False);  // per call: see the class comment
    for (size_t k = 0; k < uv.size(); ++k) {
      out[k] = FrameAt(surface, reversed_, uv[k].x(), uv[k].y());
    }
  }

  void EvaluateGrid(std::span<const double> us, std::span<const double> vs,
                    std::span<SurfaceFrame> out) const override {
    if (out.size() != us.size() * vs.size()) {
      throw Error(ErrorCode::kInternal, name_,
                  "EvaluateGrid got " + std::to_string(us.size()) + " x " +
                      std::to_string(vs.size()) + " points but room for " +
                      std::to_string(out.size()) + " frames");
    }
    const BRepAdaptor_Surface surface(face_, Standard_False);  // per call: see the class comment
    for (size_t j = 0; j < vs.size(); ++j) {
      for (size_t i = 0; i < us.size(); ++i) {
        out[i + us.size() * j] = FrameAt(surface, reversed_, us[i], vs[j]);
      }
    }
  }

  bool IsTrimmed() const override { return trimmed_; }

  bool Contains(double u, double v) const override {
    if (!trimmed_) {
      const double tol_u = 1e-9 * std::max(1.0, box_.u1 - box_.u0);
      const double tol_v = 1e-9 * std::max(1.0, box_.v1 - box_.v0);
      return u >= box_.u0 - tol_u && u <= box_.u1 + tol_u && v >= box_.v0 - tol_v &&
             v <= box_.v1 + tol_v;
    }
    const TopAbs_State state = classifier_->Classify(u, v);
    return state == TopAbs_IN || state == TopAbs_ON;
  }

  std::vector<std::vector<Eigen::Vector2d>> BoundaryPolylines(double max_step_mm) const override {
    if (!(max_step_mm > 0) || !std::isfinite(max_step_mm)) {
      throw Error(ErrorCode::kInvalidArgument, name_,
                  "BoundaryPolylines needs max_step_mm > 0, got " + std::to_string(max_step_mm));
    }
    // Explore the FORWARD face: then an edge's composed orientation says how its pcurve runs in
    // the loop (outer loops counter-clockwise in uv, holes clockwise), as OCCT's classifiers use
    // it.
    const TopoDS_Face face = TopoDS::Face(face_.Oriented(TopAbs_FORWARD));
    std::vector<std::vector<Eigen::Vector2d>> polylines;
    for (TopExp_Explorer w(face, TopAbs_WIRE); w.More(); w.Next()) {
      for (TopExp_Explorer e(w.Current(), TopAbs_EDGE); e.More(); e.Next()) {
        const TopoDS_Edge& edge = TopoDS::Edge(e.Current());
        // Poles are not boundaries, nor is a seam: the face lies on both of its sides.
        if (BRep_Tool::Degenerated(edge) || BRep_Tool::IsClosed(edge, face)) continue;
        std::vector<Eigen::Vector2d> line = SampleEdge(edge, face, max_step_mm);
        if (line.size() >= 2) polylines.push_back(std::move(line));
      }
    }
    return polylines;
  }

  std::string Name() const override { return name_; }

 private:
  // The edge's pcurve at points equally spaced in 3D arc length, no more than max_step_mm apart.
  static std::vector<Eigen::Vector2d> SampleEdge(const TopoDS_Edge& edge, const TopoDS_Face& face,
                                                 double max_step_mm) {
    double first = 0, last = 0;
    const Handle(Geom2d_Curve) pcurve = BRep_Tool::CurveOnSurface(edge, face, first, last);
    if (pcurve.IsNull()) return {};
    // The pcurve on the surface, in 3D: the very points the polyline's uv map to.
    const BRepAdaptor_Curve curve(edge, face);
    const double t0 = curve.FirstParameter(), t1 = curve.LastParameter();
    const double length = GCPnts_AbscissaPoint::Length(curve);
    const double segments = std::ceil(length / max_step_mm);
    const int count =
        std::isfinite(segments)
            ? static_cast<int>(std::clamp(segments + 1, 2.0, 1.0 * kMaxPolylinePoints))
            : kMaxPolylinePoints;
    std::vector<double> params(count);
    GCPnts_UniformAbscissa uniform;
    if (count > 2 && length > Precision::Confusion()) {
      uniform.Initialize(curve, count, t0, t1);
    }
    if (uniform.IsDone() && uniform.NbPoints() == count) {
      for (int k = 0; k < count; ++k) params[k] = uniform.Parameter(k + 1);
    } else {  // a straight line (uniform in its parameter) or a very short edge
      for (int k = 0; k < count; ++k) params[k] = t0 + (t1 - t0) * k / (count - 1);
    }
    // Edges are SameParameter, so the 3D and pcurve ranges coincide; map linearly in case not.
    const double scale = t1 > t0 ? (last - first) / (t1 - t0) : 0.0;
    std::vector<Eigen::Vector2d> line(count);
    for (int k = 0; k < count; ++k) {
      const double t = k == 0 ? first : k == count - 1 ? last : first + (params[k] - t0) * scale;
      const gp_Pnt2d uv = pcurve->Value(t);
      line[k] = {uv.X(), uv.Y()};
    }
    if (edge.Orientation() == TopAbs_REVERSED) std::reverse(line.begin(), line.end());
    return line;
  }

  TopoDS_Face face_;
  bool reversed_;
  ParamBox box_;
  bool trimmed_;
  std::string name_;
  std::unique_ptr<const ClassifierPool> classifier_;  // null for an untrimmed face
};

// The patch for one face, or null when the face cannot be gridded: it has no surface, or its UV
// box is empty or unbounded (an infinite plane without wires).
std::unique_ptr<SurfacePatch> MakePatch(const TopoDS_Face& face, int index) {
  try {
    if (BRep_Tool::Surface(face).IsNull()) return nullptr;
    ParamBox box;
    BRepTools::UVBounds(face, box.u0, box.u1, box.v0, box.v1);
    const std::array<double, 4> bounds = {box.u0, box.u1, box.v0, box.v1};
    for (double b : bounds) {
      if (!std::isfinite(b) || Precision::IsInfinite(b)) return nullptr;
    }
    if (!(box.u1 > box.u0) || !(box.v1 > box.v0)) return nullptr;
    const BRepAdaptor_Surface surface(face, Standard_False);
    std::string name =
        "face " + std::to_string(index) + " (" + SurfaceTypeName(surface.GetType()) + ")";
    return std::make_unique<OcctFacePatch>(face, box, std::move(name));
  } catch (const Standard_Failure&) {
    return nullptr;  // OCCT could not bound or classify this face
  }
}

// STEPControl_Reader goes through process-wide XSTEP state (Interface_Static parameters, the
// controller registry), so reads are serialized. Evaluation needs no lock.
std::mutex& ReaderMutex() {
  static std::mutex mutex;
  return mutex;
}

// OpenCASCADE reports what it finds wrong in a file through its default messenger, which
// prints to stdout (in colour): that text would land in a CLI's --json output and in the
// daemon's log unparsed. While a file is read the messenger's printers are replaced by this one,
// which keeps the failures (and alarms) to put into our own errors; then they are restored.
class CollectingPrinter : public Message_Printer {
 public:
  mutable std::vector<std::string> fails, alarms;

 protected:
  void send(const TCollection_AsciiString& text, const Message_Gravity gravity) const override {
    std::string line(text.ToCString());
    while (!line.empty() && std::isspace(static_cast<unsigned char>(line.back()))) line.pop_back();
    if (line.empty()) return;
    // The STEP reader sends its errors as information, marked "*** ERR" in the text.
    const bool fail = gravity == Message_Fail || line.find("* ERR ") != std::string::npos;
    if (fail && fails.size() < 16) fails.push_back(line);
    if (!fail && gravity == Message_Alarm && alarms.size() < 16) alarms.push_back(line);
  }
};

class MessagesCollected {
 public:
  MessagesCollected() : printer_(new CollectingPrinter) {
    const Handle(Message_Messenger)& m = Message::DefaultMessenger();
    saved_ = m->Printers();
    m->ChangePrinters().Clear();
    m->AddPrinter(printer_);
  }
  ~MessagesCollected() {
    const Handle(Message_Messenger)& m = Message::DefaultMessenger();
    m->ChangePrinters().Clear();
    for (Message_SequenceOfPrinters::Iterator it(saved_); it.More(); it.Next()) {
      m->AddPrinter(it.Value());
    }
  }
  MessagesCollected(const MessagesCollected&) = delete;
  MessagesCollected& operator=(const MessagesCollected&) = delete;
  const CollectingPrinter& printer() const { return *printer_; }

 private:
  Handle(CollectingPrinter) printer_;
  Message_SequenceOfPrinters saved_;
};

// "; OpenCASCADE says: <first failure>" (and how many more), or "".
std::string WhatOcctSaid(const CollectingPrinter& p) {
  const std::vector<std::string>& said = p.fails.empty() ? p.alarms : p.fails;
  if (said.empty()) return "";
  std::string out = "; OpenCASCADE says: " + said.front();
  if (said.size() > 1) out += " (and " + std::to_string(said.size() - 1) + " more)";
  return out;
}

}  // namespace

std::vector<std::unique_ptr<SurfacePatch>> LoadStepPatches(const std::filesystem::path& path) {
  const std::string where = path.string();
  std::error_code ec;
  const auto status = std::filesystem::status(path, ec);
  if (status.type() == std::filesystem::file_type::not_found) {
    throw Error(ErrorCode::kNotFound, where, "no such STEP file");
  }
  if (ec) ThrowInvalid(where, "cannot be examined: " + ec.message());
  if (std::filesystem::is_directory(status)) {
    ThrowInvalid(where, "is a directory, expected a STEP file");
  }

  // What a STEP file must start with (ISO 10303-21), checked before OpenCASCADE, whose own
  // verdict on a wrong file is one status code.
  {
    std::ifstream in(path, std::ios::binary);
    if (!in) ThrowInvalid(where, "cannot be read");
    std::string head(4096, '\0');
    in.read(head.data(), static_cast<std::streamsize>(head.size()));
    head.resize(static_cast<size_t>(in.gcount()));
    if (head.empty()) ThrowInvalid(where, "is empty (0 bytes), expected a STEP file");
    if (head.find("ISO-10303-21") == std::string::npos) {
      ThrowInvalid(where, "is not a STEP file: it does not start with the ISO-10303-21 header");
    }
  }

  std::lock_guard<std::mutex> lock(ReaderMutex());
  const MessagesCollected messages;
  TopoDS_Shape shape;
  try {
    STEPControl_Reader reader;
    const IFSelect_ReturnStatus read = reader.ReadFile(where.c_str());
    if (read != IFSelect_RetDone) {
      ThrowInvalid(where, std::string("OpenCASCADE could not read it as STEP (") +
                              ReturnStatusName(read) + ")" + WhatOcctSaid(messages.printer()));
    }
    // Read, but with failures (an unresolved reference, a malformed entity): entities were
    // dropped, so faces may be missing. A damaged file must not silently become a smaller part.
    if (!messages.printer().fails.empty()) {
      const size_t n = messages.printer().fails.size();
      ThrowInvalid(where, "is damaged: OpenCASCADE read it with " + std::to_string(n) +
                              (n >= 16  ? " or more failures"
                               : n == 1 ? " failure"
                                        : " failures") +
                              ", so parts of it may be missing" + WhatOcctSaid(messages.printer()));
    }
    // Lengths in mm. OCCT converts the file's units to the reader's system length unit, which
    // ReadFile takes from the process-wide xstep.cascade.unit (default "MM"); setting it on this
    // reader after ReadFile makes the result mm even if someone changed that static. 1.0 = 1 mm.
    reader.SetSystemLengthUnit(1.0);
    const int roots = reader.NbRootsForTransfer();
    if (reader.TransferRoots() == 0) {
      ThrowInvalid(where, "OpenCASCADE transferred none of its " + std::to_string(roots) +
                              " root entities to a shape");
    }
    shape = reader.OneShape();
  } catch (const Standard_Failure& e) {
    ThrowInvalid(where, std::string("OpenCASCADE failed reading it: ") + e.DynamicType()->Name() +
                            " " + e.GetMessageString());
  }
  if (shape.IsNull()) ThrowInvalid(where, "the transferred STEP shape is empty");

  // Each face once, in file order, even where a compound shares faces between solids.
  TopTools_IndexedMapOfShape faces;
  TopExp::MapShapes(shape, TopAbs_FACE, faces);
  if (faces.Extent() == 0) ThrowInvalid(where, "holds no face");

  std::vector<std::unique_ptr<SurfacePatch>> patches;
  patches.reserve(faces.Extent());
  for (int i = 1; i <= faces.Extent(); ++i) {
    // Faces without a surface or with an empty or unbounded UV box are skipped; the name keeps the
    // face's index among all faces, so a gap shows which one.
    if (auto patch = MakePatch(TopoDS::Face(faces(i)), i - 1)) patches.push_back(std::move(patch));
  }
  if (patches.empty()) {
    ThrowInvalid(where, "none of its " + std::to_string(faces.Extent()) +
                            " faces has a surface with a bounded parameter box");
  }
  return patches;
}

}  // namespace surfgrind::sim
