// STUB: being implemented.
#include "surfgrind/sim/io/error_map.h"

namespace surfgrind::sim {
void WriteErrorMapPng(const std::filesystem::path&, const WorkpieceModel&, const SurfelState&,
                      const ToleranceBand&, const ErrorMapOptions&) {}
}  // namespace surfgrind::sim
