// A triangle mesh in the workpiece frame (mm), as read from a stock file.
#pragma once

#include <Eigen/Core>
#include <array>
#include <cstdint>
#include <filesystem>
#include <vector>

namespace surfgrind::sim {

struct TriangleMesh {
  std::vector<Eigen::Vector3f> vertices_mm;
  std::vector<std::array<uint32_t, 3>> triangles;  // indices into vertices_mm
};

// Reads STL (binary or ASCII, told apart by content, not by the word "solid"), OBJ (v/f records,
// polygons fanned into triangles, negative indices, v/vt/vn forms) or PLY (ascii,
// binary_little_endian, binary_big_endian; vertex x/y/z of any numeric type; face lists
// vertex_indices or vertex_index; other elements and properties skipped). The format is chosen by
// the file extension (.stl, .obj, .ply, case-insensitive).
//
// Throws surfgrind::Error naming the file: NOT_FOUND if it cannot be opened; INVALID_ARGUMENT for
// an unknown extension, a truncated or malformed file (with the line or byte offset), a non-finite
// coordinate, an index out of range, or a mesh with no non-degenerate triangle. Degenerate
// (zero-area) triangles are dropped and counted in `dropped_degenerate`.
struct MeshLoadStats {
  size_t dropped_degenerate = 0;
};
TriangleMesh LoadMesh(const std::filesystem::path& path, MeshLoadStats* stats = nullptr);

// Writers, used by tests and tools to make stock files: binary STL, ASCII STL, OBJ, binary PLY.
void WriteStlBinary(const std::filesystem::path& path, const TriangleMesh& mesh);
void WriteStlAscii(const std::filesystem::path& path, const TriangleMesh& mesh);
void WriteObj(const std::filesystem::path& path, const TriangleMesh& mesh);
void WritePlyBinary(const std::filesystem::path& path, const TriangleMesh& mesh);

}  // namespace surfgrind::sim
