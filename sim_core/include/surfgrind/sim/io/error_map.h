// The error map: a PNG image of the grinding error over the part, rendered headless (a software
// splat renderer, no display or GPU), with a labelled colour bar in mm.
#pragma once

#include <filesystem>
#include <span>
#include <string>

#include "surfgrind/sim/assess/assessment.h"
#include "surfgrind/sim/surfel/surfel_state.h"

namespace surfgrind::sim {

struct ErrorMapOptions {
  int width_px = 1280;
  int height_px = 800;
};

// Renders the displaced surfels as shaded discs coloured by ErrorColor, viewed orthographically
// along a principal axis of the part: the one, from the side, that the ground surfels (d < d0)
// face most, so a closed solid is seen from the face that was ground; with nothing ground, the
// direction in which the part is thinnest (its smallest principal axis, from the side most
// normals face). With a colour bar labelled in mm (min, lower, upper, max) and a legend of the
// class shares. Written atomically. Throws surfgrind::Error naming the file on I/O failure.
void WriteErrorMapPng(const std::filesystem::path& path, const WorkpieceModel& model,
                      const SurfelState& state, const ToleranceBand& band,
                      const ErrorMapOptions& options = {});

// A scalar field on a regular grid, for the contact traces (the paper's Fig. 5): values[i + nx j]
// at (x0 + (i + 0.5) dx, y0 + (j + 0.5) dy); cells with mask 0 (or a NaN value) are blank.
struct FieldPanel {
  std::string title;  // e.g. "pressure"
  std::string unit;   // e.g. "MPa"
  int nx = 0, ny = 0;
  double x0_mm = 0, y0_mm = 0, dx_mm = 1, dy_mm = 1;
  std::span<const float> values;
  std::span<const uint8_t> mask;  // empty: every cell
};

// Panels side by side, each a heatmap (x to the right, y up) with its title, its range and a
// colour ramp; a title line on top. Written atomically; errors name the file.
void WriteFieldPanelsPng(const std::filesystem::path& path, const std::string& title,
                         std::span<const FieldPanel> panels, int width_px = 1500,
                         int height_px = 560);

}  // namespace surfgrind::sim
