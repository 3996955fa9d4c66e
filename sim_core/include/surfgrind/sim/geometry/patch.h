// A patch of the designed surface: anything that maps a (u,v) parameter box to the workpiece
// frame W, with first derivatives and an oriented unit normal. NURBS patches (nurbs.h) and
// OpenCASCADE faces (step_import.h) implement it; the surfel sampler sees only this interface.
#pragma once

#include <Eigen/Core>
#include <span>
#include <string>
#include <vector>

namespace surfgrind::sim {

struct ParamBox {
  double u0 = 0, u1 = 1;
  double v0 = 0, v1 = 1;
};

// The surface at one (u,v): point p_W (mm), derivatives dP/du and dP/dv (mm per unit parameter)
// and the unit normal pointing to the stock side (face orientation already applied). `n` is zero
// where the normal is undefined (a pole, a degenerate edge).
struct SurfaceFrame {
  Eigen::Vector3d p = Eigen::Vector3d::Zero();
  Eigen::Vector3d du = Eigen::Vector3d::Zero();
  Eigen::Vector3d dv = Eigen::Vector3d::Zero();
  Eigen::Vector3d n = Eigen::Vector3d::Zero();
};

class SurfacePatch {
 public:
  virtual ~SurfacePatch() = default;

  // The (u,v) box that the sampler grids. For a trimmed face, the bounding box of its trim loops.
  virtual ParamBox Domain() const = 0;

  // Evaluates out[k] at uv[k]. Safe to call from several threads at once.
  virtual void Evaluate(std::span<const Eigen::Vector2d> uv, std::span<SurfaceFrame> out) const = 0;

  // Evaluates out[i + us.size() * j] at (us[i], vs[j]). Safe to call from several threads at once.
  // The default calls Evaluate; implementations override it when a tensor grid is cheaper.
  virtual void EvaluateGrid(std::span<const double> us, std::span<const double> vs,
                            std::span<SurfaceFrame> out) const;

  // True when the face has trim loops, so that Contains can be false inside Domain().
  virtual bool IsTrimmed() const { return false; }

  // Whether (u,v) lies on the face (inside its trim loops, boundary included). Thread-safe.
  virtual bool Contains(double /*u*/, double /*v*/) const { return true; }

  // The boundary curves of the face in its parameter plane, as uv polylines: the four domain
  // edges of an untrimmed patch, the edges of the trim loops of a trimmed one. Consecutive
  // vertices are at most about max_step_mm apart in 3D. Degenerate edges (poles) are left out.
  virtual std::vector<std::vector<Eigen::Vector2d>> BoundaryPolylines(double max_step_mm) const = 0;

  // A short human-readable name for messages: "patches[3]", "face 12 (B-spline surface)".
  virtual std::string Name() const = 0;
};

}  // namespace surfgrind::sim
