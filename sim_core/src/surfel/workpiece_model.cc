// STUB
#include "surfgrind/sim/surfel/workpiece_model.h"
namespace surfgrind::sim {
std::shared_ptr<const WorkpieceModel> BuildWorkpieceModel(std::span<const SurfacePatch* const>, const SamplingSpec&, const StockSpec&, const BuildOptions&) { return nullptr; }
}
