#include "surfgrind/sim/geometry/patch.h"

#include <vector>

namespace surfgrind::sim {

void SurfacePatch::EvaluateGrid(std::span<const double> us, std::span<const double> vs,
                                std::span<SurfaceFrame> out) const {
  std::vector<Eigen::Vector2d> uv(us.size());
  for (size_t j = 0; j < vs.size(); ++j) {
    for (size_t i = 0; i < us.size(); ++i) uv[i] = {us[i], vs[j]};
    Evaluate(uv, out.subspan(j * us.size(), us.size()));
  }
}

}  // namespace surfgrind::sim
