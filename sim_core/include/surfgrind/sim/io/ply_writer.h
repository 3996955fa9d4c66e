// Surfels as a binary little-endian PLY point cloud (CloudCompare, MeshLab, ParaView).
#pragma once

#include <filesystem>

#include "surfgrind/sim/assess/assessment.h"
#include "surfgrind/sim/surfel/surfel_state.h"

namespace surfgrind::sim {

// Vertex properties: float x y z (displaced point, mm), float nx ny nz (displaced normal),
// float d (displacement, mm; NaN where no stock), uchar cls (ErrorClass: 0 ok, 1 undercut,
// 2 gouge, 3 no stock), uchar red green blue (the error map's colours). Written atomically
// (a temporary file renamed into place). Throws surfgrind::Error naming the file on I/O failure.
void WriteSurfelsPly(const std::filesystem::path& path, const WorkpieceModel& model,
                     const SurfelState& state, const ToleranceBand& band);

}  // namespace surfgrind::sim
