// STEP import through OpenCASCADE. Every face of every solid, shell or free face in the file
// becomes one SurfacePatch, whatever its surface type (B-spline, Bezier, plane, cylinder, cone,
// sphere, torus, surface of revolution or extrusion, offset), evaluated through OCCT with the face
// orientation respected (the normal points out of the solid) and trimmed by the face's wires.
#pragma once

#include <filesystem>
#include <memory>
#include <vector>

#include "surfgrind/sim/geometry/patch.h"

namespace surfgrind::sim {

// Reads the STEP file at `path` (lengths converted to mm by OCCT). Throws surfgrind::Error naming
// the file: NOT_FOUND if it does not exist, INVALID_ARGUMENT if OCCT cannot read it or it holds
// no face.
std::vector<std::unique_ptr<SurfacePatch>> LoadStepPatches(const std::filesystem::path& path);

}  // namespace surfgrind::sim
