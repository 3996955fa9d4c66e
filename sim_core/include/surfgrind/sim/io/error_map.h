// The error map: a PNG image of the grinding error over the part, rendered headless (a software
// splat renderer, no display or GPU), with a labelled colour bar in mm.
#pragma once

#include <filesystem>

#include "surfgrind/sim/assess/assessment.h"
#include "surfgrind/sim/surfel/surfel_state.h"

namespace surfgrind::sim {

struct ErrorMapOptions {
  int width_px = 1280;
  int height_px = 800;
};

// Renders the displaced surfels as shaded discs coloured by ErrorColor, viewed orthographically
// along the direction in which the part is thinnest (its smallest principal axis, from the side
// most normals face), with a colour bar labelled in mm (min, lower, upper, max) and a legend of
// the class shares. Written atomically. Throws surfgrind::Error naming the file on I/O failure.
void WriteErrorMapPng(const std::filesystem::path& path, const WorkpieceModel& model,
                      const SurfelState& state, const ToleranceBand& band,
                      const ErrorMapOptions& options = {});

}  // namespace surfgrind::sim
