// STUB: being implemented.
#include "surfgrind/sim/geometry/step_import.h"

#include "surfgrind/sim/error.h"

namespace surfgrind::sim {
std::vector<std::unique_ptr<SurfacePatch>> LoadStepPatches(const std::filesystem::path& path) {
  throw Error(ErrorCode::kInternal, path.string(), "STEP import not implemented yet");
}
}  // namespace surfgrind::sim
