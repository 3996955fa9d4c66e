// Tensor-product NURBS surfaces: validation, evaluation of the point and its first and second
// partial derivatives (Piegl & Tiller, The NURBS Book, A2.3, A3.6 and A4.4), and the normal.
#pragma once

#include <Eigen/Core>
#include <string>
#include <string_view>
#include <vector>

#include "surfgrind/sim/geometry/patch.h"

namespace surfgrind::sim {

// The plain description of a NURBS patch (the job format's NurbsPatch without protobuf).
struct NurbsSurface {
  int degree_u = 1, degree_v = 1;
  int count_u = 2, count_v = 2;
  std::vector<double> knots_u, knots_v;         // count + degree + 1 each, non-decreasing
  std::vector<Eigen::Vector3d> control_points;  // mm, u fastest: index i + count_u * j
  std::vector<double> weights;                  // empty (all 1) or one per control point, > 0
  bool reverse_normal = false;
};

// Throws surfgrind::Error (INVALID_ARGUMENT) naming `where` + the field (knotsU, weights[3], ...)
// for: degree < 1, count < degree + 1, a knot vector of the wrong length, decreasing or non-finite
// knots, an empty parameter domain, a wrong number of control points or weights, non-finite
// control points, weights <= 0, and a degenerate patch (no area: its control net spans no surface).
void ValidateNurbs(const NurbsSurface& s, std::string_view where);

// The derivatives S^(k,l) = d^(k+l) S / du^k dv^l for k + l <= 2 at one (u,v).
struct SurfaceDerivatives {
  Eigen::Vector3d p, du, dv, duu, duv, dvv;
};

// Evaluates a validated surface. (u,v) outside the domain is clamped to it.
SurfaceDerivatives EvaluateNurbs(const NurbsSurface& s, double u, double v);

// The SurfacePatch over a validated NURBS surface. Its domain is [knots[p], knots[count]].
class NurbsPatch final : public SurfacePatch {
 public:
  NurbsPatch(NurbsSurface surface, std::string name);

  const NurbsSurface& surface() const { return s_; }

  ParamBox Domain() const override;
  void Evaluate(std::span<const Eigen::Vector2d> uv, std::span<SurfaceFrame> out) const override;
  void EvaluateGrid(std::span<const double> us, std::span<const double> vs,
                    std::span<SurfaceFrame> out) const override;
  std::vector<std::vector<Eigen::Vector2d>> BoundaryPolylines(double max_step_mm) const override;
  std::string Name() const override { return name_; }

 private:
  NurbsSurface s_;
  std::string name_;
};

}  // namespace surfgrind::sim
