// STUB: being implemented.
#include "surfgrind/sim/mesh/triangle_mesh.h"

#include "surfgrind/sim/error.h"

namespace surfgrind::sim {
TriangleMesh LoadMesh(const std::filesystem::path& path, MeshLoadStats*) {
  throw Error(ErrorCode::kInternal, path.string(), "mesh loading not implemented yet");
}
void WriteStlBinary(const std::filesystem::path&, const TriangleMesh&) {}
void WriteStlAscii(const std::filesystem::path&, const TriangleMesh&) {}
void WriteObj(const std::filesystem::path&, const TriangleMesh&) {}
void WritePlyBinary(const std::filesystem::path&, const TriangleMesh&) {}
}  // namespace surfgrind::sim
