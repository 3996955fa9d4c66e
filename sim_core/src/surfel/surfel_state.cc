// STUB
#include "surfgrind/sim/surfel/surfel_state.h"
namespace surfgrind::sim {
Eigen::Vector3f SurfelState::DisplacedPoint(const WorkpieceModel& model, size_t i) const {
  const float d = d_mm[i];
  return d == d ? Eigen::Vector3f(model.p_WB[i] + d * model.n_W[i]) : model.p_WB[i];
}
SurfelState MakeSurfelState(const WorkpieceModel&) { return {}; }
void ComputeDisplacedNormals(const WorkpieceModel&, SurfelState&) {}
}
