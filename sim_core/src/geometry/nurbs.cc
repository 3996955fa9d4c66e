// STUB
#include "surfgrind/sim/geometry/nurbs.h"
namespace surfgrind::sim {
void ValidateNurbs(const NurbsSurface&, std::string_view) {}
SurfaceDerivatives EvaluateNurbs(const NurbsSurface&, double, double) { return {}; }
NurbsPatch::NurbsPatch(NurbsSurface surface, std::string name) : s_(std::move(surface)), name_(std::move(name)) {}
ParamBox NurbsPatch::Domain() const { return {}; }
void NurbsPatch::Evaluate(std::span<const Eigen::Vector2d>, std::span<SurfaceFrame>) const {}
void NurbsPatch::EvaluateGrid(std::span<const double>, std::span<const double>, std::span<SurfaceFrame>) const {}
std::vector<std::vector<Eigen::Vector2d>> NurbsPatch::BoundaryPolylines(double) const { return {}; }
}  // namespace surfgrind::sim
