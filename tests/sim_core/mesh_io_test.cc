// Tests of the stock-mesh readers and writers (surfgrind/sim/mesh/triangle_mesh.h).
//
// The truth is independent of the code under test: meshes built by hand (a cube of 12 triangles,
// a tetrahedron, a pyramid) and files whose bytes the tests write themselves. The writers are
// checked by reading their output back and, for the binary formats, by looking at the bytes.
#include <gtest/gtest.h>
#include <unistd.h>

#include <algorithm>
#include <array>
#include <bit>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <limits>
#include <string>
#include <string_view>
#include <type_traits>
#include <vector>

#include <Eigen/Geometry>

#include "surfgrind/sim/error.h"
#include "surfgrind/sim/mesh/triangle_mesh.h"

namespace surfgrind::sim {
namespace {

namespace fs = std::filesystem;
using Tri = std::array<uint32_t, 3>;

// --- Hand-built meshes -----------------------------------------------------------------------

// An axis-aligned box [10, 12] x [-5, -2] x [0.5, 4.5] (volume 24) as 12 outward triangles.
TriangleMesh Box() {
  TriangleMesh m;
  const float x0 = 10, x1 = 12, y0 = -5, y1 = -2, z0 = 0.5f, z1 = 4.5f;
  m.vertices_mm = {{x0, y0, z0}, {x1, y0, z0}, {x1, y1, z0}, {x0, y1, z0},
                   {x0, y0, z1}, {x1, y0, z1}, {x1, y1, z1}, {x0, y1, z1}};
  m.triangles = {{0, 2, 1}, {0, 3, 2}, {4, 5, 6}, {4, 6, 7}, {0, 1, 5}, {0, 5, 4},
                 {3, 7, 6}, {3, 6, 2}, {0, 4, 7}, {0, 7, 3}, {1, 2, 6}, {1, 6, 5}};
  return m;
}

// The unit tetrahedron (volume 1/6), outward.
TriangleMesh Tetrahedron() {
  TriangleMesh m;
  m.vertices_mm = {{0, 0, 0}, {1, 0, 0}, {0, 1, 0}, {0, 0, 1}};
  m.triangles = {{0, 2, 1}, {0, 1, 3}, {0, 3, 2}, {1, 2, 3}};
  return m;
}

// A tetrahedron whose coordinates have no short decimal form, one of them subnormal.
TriangleMesh AwkwardTetrahedron() {
  TriangleMesh m;
  m.vertices_mm = {{0.1f, 1.0f / 3.0f, -2.5e6f},
                   {12345.678f, 1e-7f, 7.0f / 9.0f},
                   {1e-40f, 98765.4321f, -0.3f},
                   {-1.0f / 7.0f, -3.4e-5f, 2.0e6f / 3.0f}};
  m.triangles = {{0, 2, 1}, {0, 1, 3}, {0, 3, 2}, {1, 2, 3}};
  return m;
}

// A flat grid of n x n squares, two triangles each, (n+1)^2 vertices.
TriangleMesh Grid(uint32_t n) {
  TriangleMesh m;
  for (uint32_t j = 0; j <= n; ++j) {
    for (uint32_t i = 0; i <= n; ++i) {
      m.vertices_mm.emplace_back(0.25f * static_cast<float>(i), 0.5f * static_cast<float>(j),
                                 static_cast<float>((i * 7 + j * 3) % 5));
    }
  }
  for (uint32_t j = 0; j < n; ++j) {
    for (uint32_t i = 0; i < n; ++i) {
      const uint32_t a = j * (n + 1) + i, b = a + 1, c = a + n + 1, d = c + 1;
      m.triangles.push_back({a, b, d});
      m.triangles.push_back({a, d, c});
    }
  }
  return m;
}

double SignedVolume(const TriangleMesh& m) {
  double volume = 0;
  for (const Tri& t : m.triangles) {
    const Eigen::Vector3d a = m.vertices_mm[t[0]].cast<double>();
    const Eigen::Vector3d b = m.vertices_mm[t[1]].cast<double>();
    const Eigen::Vector3d c = m.vertices_mm[t[2]].cast<double>();
    volume += a.dot(b.cross(c)) / 6.0;
  }
  return volume;
}

// The triangles as positions (bit patterns), each rotated (orientation kept) to start at its
// smallest corner, sorted: equal for two meshes that hold the same oriented triangles however
// their vertices are numbered.
std::vector<std::array<uint32_t, 9>> CanonicalTriangles(const TriangleMesh& m) {
  std::vector<std::array<uint32_t, 9>> out;
  for (const Tri& t : m.triangles) {
    std::array<std::array<uint32_t, 3>, 3> corners;
    for (int k = 0; k < 3; ++k) {
      for (int j = 0; j < 3; ++j) corners[k][j] = std::bit_cast<uint32_t>(m.vertices_mm[t[k]][j]);
    }
    std::rotate(corners.begin(), std::min_element(corners.begin(), corners.end()), corners.end());
    std::array<uint32_t, 9> flat;
    for (int k = 0; k < 3; ++k) {
      for (int j = 0; j < 3; ++j) flat[3 * k + j] = corners[k][j];
    }
    out.push_back(flat);
  }
  std::sort(out.begin(), out.end());
  return out;
}

// Same vertices (bit for bit) in the same order, same triangles.
void ExpectIdentical(const TriangleMesh& actual, const TriangleMesh& expected) {
  ASSERT_EQ(actual.vertices_mm.size(), expected.vertices_mm.size());
  for (size_t i = 0; i < expected.vertices_mm.size(); ++i) {
    for (int j = 0; j < 3; ++j) {
      EXPECT_EQ(std::bit_cast<uint32_t>(actual.vertices_mm[i][j]),
                std::bit_cast<uint32_t>(expected.vertices_mm[i][j]))
          << "vertex " << i << " coordinate " << j << ": " << actual.vertices_mm[i][j] << " vs "
          << expected.vertices_mm[i][j];
    }
  }
  EXPECT_EQ(actual.triangles, expected.triangles);
}

// --- Bytes written by hand -------------------------------------------------------------------

class Bytes {
 public:
  Bytes& Text(std::string_view s) {
    data_.append(s);
    return *this;
  }
  Bytes& Raw(std::string_view s) { return Text(s); }
  template <typename T>
  Bytes& Le(T value) {
    const auto bits = ToBits(value);
    for (size_t i = 0; i < sizeof(T); ++i) data_.push_back(static_cast<char>(bits >> (8 * i)));
    return *this;
  }
  template <typename T>
  Bytes& Be(T value) {
    const auto bits = ToBits(value);
    for (size_t i = sizeof(T); i-- > 0;) data_.push_back(static_cast<char>(bits >> (8 * i)));
    return *this;
  }
  const std::string& str() const { return data_; }
  size_t size() const { return data_.size(); }

 private:
  template <typename T>
  static uint64_t ToBits(T value) {
    if constexpr (std::is_same_v<T, float>) {
      return std::bit_cast<uint32_t>(value);
    } else if constexpr (std::is_same_v<T, double>) {
      return std::bit_cast<uint64_t>(value);
    } else {
      return static_cast<uint64_t>(static_cast<std::make_unsigned_t<T>>(value));
    }
  }
  std::string data_;
};

// A binary STL of the mesh's triangles with a given 80-byte header start and normal.
std::string BinaryStlBytes(const TriangleMesh& m, std::string_view header_text) {
  Bytes b;
  std::string header(80, ' ');
  header.replace(0, header_text.size(), header_text);
  b.Raw(header).Le(static_cast<uint32_t>(m.triangles.size()));
  for (const Tri& t : m.triangles) {
    b.Le(0.0f).Le(0.0f).Le(0.0f);  // readers must not trust the normal
    for (const uint32_t i : t)
      b.Le(m.vertices_mm[i].x()).Le(m.vertices_mm[i].y()).Le(m.vertices_mm[i].z());
    b.Le(uint16_t{0x1234});  // attribute bytes, often colour
  }
  return b.str();
}

std::string ReadBytes(const fs::path& path) {
  std::ifstream in(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>());
}

// --- Fixture ---------------------------------------------------------------------------------

class MeshIo : public ::testing::Test {
 protected:
  void SetUp() override {
    const auto* info = ::testing::UnitTest::GetInstance()->current_test_info();
    dir_ = fs::path(::testing::TempDir()) /
           ("surfgrind_mesh_io_" + std::to_string(::getpid()) + "_" + info->name());
    fs::remove_all(dir_);
    fs::create_directories(dir_);
  }
  void TearDown() override {
    std::error_code ignored;
    fs::remove_all(dir_, ignored);
  }

  fs::path Write(const std::string& name, std::string_view bytes) {
    const fs::path path = dir_ / name;
    std::ofstream out(path, std::ios::binary);
    out.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
    EXPECT_TRUE(out.good()) << path;
    return path;
  }

  fs::path dir_;
};

// Loading `path` throws surfgrind::Error with this code, naming the file, with `fragment` in the
// reason.
::testing::AssertionResult LoadFails(const fs::path& path, ErrorCode code,
                                     std::string_view fragment) {
  try {
    LoadMesh(path);
  } catch (const Error& e) {
    if (e.code() != code) {
      return ::testing::AssertionFailure() << "code " << ErrorCodeName(e.code()) << ", expected "
                                           << ErrorCodeName(code) << ": " << e.what();
    }
    if (e.where() != path.string()) {
      return ::testing::AssertionFailure() << "where is '" << e.where() << "', expected " << path;
    }
    if (e.reason().find(fragment) == std::string::npos) {
      return ::testing::AssertionFailure()
             << "reason '" << e.reason() << "' lacks '" << fragment << "'";
    }
    return ::testing::AssertionSuccess() << e.what();
  } catch (const std::exception& e) {
    return ::testing::AssertionFailure() << "threw a non-surfgrind exception: " << e.what();
  }
  return ::testing::AssertionFailure() << "loaded " << path << " without an error";
}

constexpr ErrorCode kInvalid = ErrorCode::kInvalidArgument;

// --- STL -------------------------------------------------------------------------------------

TEST_F(MeshIo, ReadsBinaryStlWrittenByteByByte) {
  const TriangleMesh box = Box();
  const std::string bytes = BinaryStlBytes(box, "made by hand");
  ASSERT_EQ(bytes.size(), 84u + 50u * 12u);
  MeshLoadStats stats;
  stats.dropped_degenerate = 99;
  const TriangleMesh mesh = LoadMesh(Write("box.stl", bytes), &stats);
  EXPECT_EQ(mesh.vertices_mm.size(), 8u) << "shared corners are merged";
  EXPECT_EQ(mesh.triangles.size(), 12u);
  EXPECT_EQ(stats.dropped_degenerate, 0u);
  EXPECT_EQ(CanonicalTriangles(mesh), CanonicalTriangles(box));
  EXPECT_DOUBLE_EQ(SignedVolume(mesh), 24.0);
}

TEST_F(MeshIo, ReadsBinaryStlWhoseHeaderStartsWithSolid) {
  const TriangleMesh box = Box();
  const TriangleMesh mesh =
      LoadMesh(Write("cad.stl", BinaryStlBytes(box, "solid part exported by a CAD tool")));
  EXPECT_EQ(mesh.vertices_mm.size(), 8u);
  EXPECT_EQ(CanonicalTriangles(mesh), CanonicalTriangles(box));
}

TEST_F(MeshIo, ReadsBinaryStlWithUppercaseExtension) {
  const TriangleMesh mesh = LoadMesh(Write("BOX.STL", BinaryStlBytes(Box(), "")));
  EXPECT_EQ(mesh.triangles.size(), 12u);
}

TEST_F(MeshIo, MergesOnlyExactlyEqualStlVertices) {
  // Two triangles sharing the edge (0,0,0)-(1,0,0), written with +0 in one and -0 in the other;
  // a third triangle whose corner is one float step away from (1,0,0).
  TriangleMesh m;
  const float next = std::nextafter(1.0f, 2.0f);
  m.vertices_mm = {{0, 0, 0},     {1, 0, 0},  {0, 1, 0},    {-0.0f, -0.0f, 0},
                   {1, -0.0f, 0}, {0, -1, 0}, {next, 0, 0}, {1, 1, 0}};
  m.triangles = {{0, 1, 2}, {3, 5, 4}, {6, 7, 2}};
  const TriangleMesh mesh = LoadMesh(Write("weld.stl", BinaryStlBytes(m, "")));
  EXPECT_EQ(mesh.triangles.size(), 3u);
  EXPECT_EQ(mesh.vertices_mm.size(), 6u);  // (0,0,0) (1,0,0) (0,1,0) (0,-1,0) (next,0,0) (1,1,0)
  EXPECT_EQ(mesh.triangles[0][0], mesh.triangles[1][0]);
  EXPECT_EQ(mesh.triangles[0][1], mesh.triangles[1][2]);
  EXPECT_NE(mesh.triangles[2][0], mesh.triangles[0][1]);
}

TEST_F(MeshIo, ReadsAsciiStlWithMixedCaseKeywordsOddWhitespaceAndCrlf) {
  const std::string text =
      "  SOLID tetra with a long name\r\n"
      "facet NORMAL 0 0 -1\r\n"
      "\touter Loop\r\n"
      "\t\tvertex 0 0 0\r\n"
      "\t\tVERTEX 0.0e0 1.0 0\r\n"
      "\t\tvertex +1 0 0\r\n"
      "\tENDLOOP\r\n"
      "endfacet\r\n"
      "\r\n"
      "facet normal nan nan nan outer loop vertex 0 0 0 vertex 1 0 0 vertex 0 0 1 endloop "
      "endfacet\r\n"
      "  facet   normal  -1  0  0\n    outer loop\n      vertex 0 0 0\n      vertex 0 0 1E0\n"
      "      vertex 0 1 0\n    endloop\n  endfacet\n"
      "facet normal 0.577 0.577 0.577\nouter loop\nvertex 1 0 0\nvertex 0 1 0\nvertex 0 0 .1e1\n"
      "endloop\nendfacet\n"
      "EndSolid tetra with a long name\r\n\r\n";
  const TriangleMesh mesh = LoadMesh(Write("tetra.stl", text));
  EXPECT_EQ(mesh.vertices_mm.size(), 4u);
  EXPECT_EQ(CanonicalTriangles(mesh), CanonicalTriangles(Tetrahedron()));
  EXPECT_NEAR(SignedVolume(mesh), 1.0 / 6.0, 1e-12);
}

TEST_F(MeshIo, ReadsAsciiStlWithSeveralSolids) {
  const std::string text =
      "solid first\n"
      "facet normal 0 0 -1\nouter loop\nvertex 0 0 0\nvertex 0 1 0\nvertex 1 0 0\nendloop\n"
      "endfacet\n"
      "facet normal 0 -1 0\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nvertex 0 0 1\nendloop\n"
      "endfacet\n"
      "endsolid first\n"
      "solid\n"
      "facet normal -1 0 0\nouter loop\nvertex 0 0 0\nvertex 0 0 1\nvertex 0 1 0\nendloop\n"
      "endfacet\n"
      "facet normal 1 1 1\nouter loop\nvertex 1 0 0\nvertex 0 1 0\nvertex 0 0 1\nendloop\n"
      "endfacet\n"
      "endsolid\n";
  const TriangleMesh mesh = LoadMesh(Write("two.stl", text));
  EXPECT_EQ(mesh.vertices_mm.size(), 4u) << "vertices are merged across solids";
  EXPECT_EQ(CanonicalTriangles(mesh), CanonicalTriangles(Tetrahedron()));
}

TEST_F(MeshIo, RejectsTruncatedBinaryStl) {
  Bytes b;
  b.Raw(std::string(80, 'x')).Le(uint32_t{1000}).Raw(std::string(4000 - 84, '\0'));
  const fs::path path = Write("cut.stl", b.str());
  EXPECT_TRUE(LoadFails(path, kInvalid,
                        "binary STL is truncated: header says 1000 triangles (50084 bytes) but "
                        "the file has 4000 bytes"));
}

TEST_F(MeshIo, RejectsTruncatedBinaryStlWhoseHeaderStartsWithSolid) {
  std::string bytes = BinaryStlBytes(Box(), "solid box");
  bytes.resize(bytes.size() - 7);
  EXPECT_TRUE(LoadFails(Write("cut.stl", bytes), kInvalid,
                        "binary STL is truncated: header says 12 triangles (684 bytes) but the "
                        "file has 677 bytes"));
}

TEST_F(MeshIo, RejectsBinaryStlWithTrailingBytes) {
  const std::string bytes = BinaryStlBytes(Box(), "") + "xx";
  EXPECT_TRUE(LoadFails(Write("long.stl", bytes), kInvalid, "binary STL is longer than"));
}

TEST_F(MeshIo, RejectsBinaryStlWithAHugeTriangleCount) {
  Bytes b;
  b.Raw(std::string(80, '\0')).Le(uint32_t{0xFFFFFFFF}).Raw(std::string(50, '\0'));
  EXPECT_TRUE(LoadFails(Write("huge.stl", b.str()), kInvalid,
                        "header says 4294967295 triangles (214748364834 bytes) but the file has "
                        "134 bytes"));
}

TEST_F(MeshIo, RejectsBinaryStlWithANonFiniteCoordinate) {
  TriangleMesh m = Tetrahedron();
  std::string bytes = BinaryStlBytes(m, "");
  // Triangle 1, corner 2, y: 84 + 50 + 12 (normal) + 24 + 4.
  const size_t offset = 84 + 50 + 12 + 24 + 4;
  const float nan = std::numeric_limits<float>::quiet_NaN();
  std::memcpy(bytes.data() + offset, &nan, 4);  // the host is little-endian (x86, arm64)
  EXPECT_TRUE(LoadFails(Write("nan.stl", bytes), kInvalid,
                        "triangle 1 has a non-finite vertex coordinate (nan at byte offset " +
                            std::to_string(offset) + ")"));
}

TEST_F(MeshIo, RejectsBinaryStlWithZeroTriangles) {
  const std::string bytes = BinaryStlBytes(TriangleMesh{}, "");
  EXPECT_TRUE(LoadFails(Write("zero.stl", bytes), kInvalid, "0 triangles"));
}

TEST_F(MeshIo, RejectsAsciiStlWithABadNumber) {
  const std::string text =
      "solid t\n"
      "facet normal 0 0 1\n"
      " outer loop\n"
      "  vertex 0 0 0\n"
      "  vertex 1 0.5x 0\n"
      "  vertex 0 1 0\n"
      " endloop\n"
      "endfacet\n"
      "endsolid t\n";
  EXPECT_TRUE(LoadFails(Write("bad.stl", text), kInvalid,
                        "line 5: bad number '0.5x' for a vertex coordinate"));
}

TEST_F(MeshIo, RejectsAsciiStlWithANonFiniteVertex) {
  const std::string text =
      "solid t\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nvertex 0 inf 0\n"
      "endloop\nendfacet\nendsolid t\n";
  EXPECT_TRUE(LoadFails(Write("inf.stl", text), kInvalid, "line 6: vertex has a non-finite"));
}

TEST_F(MeshIo, RejectsAsciiStlWithAMissingKeyword) {
  const std::string text =
      "solid t\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nvertex 0 1 0\n"
      "vertex 1 1 0\nendloop\nendfacet\nendsolid t\n";
  EXPECT_TRUE(
      LoadFails(Write("quad.stl", text), kInvalid, "line 7: expected 'endloop', found 'vertex'"));
}

TEST_F(MeshIo, RejectsAsciiStlThatEndsInsideASolid) {
  const std::string text =
      "solid t\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nvertex 0 1 0\n"
      "endloop\nendfacet\n";
  EXPECT_TRUE(LoadFails(Write("open.stl", text), kInvalid,
                        "the file ends inside the solid begun on line 1 (no 'endsolid')"));
  const std::string cut = "solid t\nfacet normal 0 0 1\nouter loop\nvertex 0 0";
  EXPECT_TRUE(LoadFails(Write("cut.stl", cut), kInvalid,
                        "line 4: expected a vertex coordinate, found the end of the file"));
}

TEST_F(MeshIo, RejectsShortStlThatIsNotAscii) {
  EXPECT_TRUE(LoadFails(Write("short.stl", "hello"), kInvalid,
                        "is neither a binary STL (5 bytes, shorter than the 84-byte header) nor "
                        "an ASCII STL"));
  EXPECT_TRUE(LoadFails(Write("text.stl", std::string(200, 'a')), kInvalid,
                        "nor an ASCII STL (it does not start with 'solid')"));
}

// --- OBJ -------------------------------------------------------------------------------------

TEST_F(MeshIo, ReadsObjWithQuadsNegativeIndicesAndSlashForms) {
  const std::string text =
      "# a box as quads, in every face-vertex form\n"
      "mtllib box.mtl\n"
      "o box\n"
      "v 10 -5 0.5\n"
      "v 12 -5 0.5\n"
      "v 12 -2 0.5 1.0\n"  // with w
      "v 10 -2 0.5\n"
      "v 10 -5 4.5\n"
      "v 12 -5 4.5 0.1 0.2 0.3\n"  // with a vertex colour
      "v 12 -2 4.5\n"
      "v 10 -2 4.5   # trailing comment\n"
      "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvt 0.5 0.5\nvt 0.5 0\nvt 0 0.5\n"
      "vn 0 0 1\nvn 0 0 -1\nvn 0 1 0\nvn 0 -1 0\nvn 1 0 0\nvn -1 0 0\nvn 1 1 1\n"
      "g sides\n"
      "usemtl steel\n"
      "s 1\n"
      "f 1//2 4//2 3//2 2//2\n"  // bottom
      "f 5/1 6/2 7/3 8/4\n"      // top
      "f 1/1/1 2/2/2 6/3/3 5/4/4\n"
      "f -5 -1 -2 -6\n"  // back: 4 8 7 3
      "s off\n"
      "f\t1 5\t8 4\n"  // left
      "f 2/2/2 3/3/3 7/7/7\n"
      "f 2/-1/-1 7/-2 6\n"
      "l 1 2\n";
  MeshLoadStats stats;
  const TriangleMesh mesh = LoadMesh(Write("box.obj", text), &stats);
  TriangleMesh expected = Box();
  // The order and numbering of the file: quads fanned from their first corner.
  expected.triangles = {{0, 3, 2}, {0, 2, 1}, {4, 5, 6}, {4, 6, 7}, {0, 1, 5}, {0, 5, 4},
                        {3, 7, 6}, {3, 6, 2}, {0, 4, 7}, {0, 7, 3}, {1, 2, 6}, {1, 6, 5}};
  ExpectIdentical(mesh, expected);
  EXPECT_EQ(stats.dropped_degenerate, 0u);
  EXPECT_DOUBLE_EQ(SignedVolume(mesh), 24.0);
}

TEST_F(MeshIo, ResolvesObjRelativeIndicesAgainstTheVerticesSoFar) {
  const std::string text =
      "v 0 0 0\nv 1 0 0\nv 0 1 0\n"
      "f -3 -2 -1\n"
      "v 0 0 1\nv 1 0 1\nv 0 1 1\n"
      "f -3 -2 -1\n"
      "f 7 8 9\n"  // forward references are allowed
      "v 5 5 5\nv 6 5 5\nv 5 6 5\n";
  const TriangleMesh mesh = LoadMesh(Write("rel.obj", text));
  EXPECT_EQ(mesh.vertices_mm.size(), 9u);
  EXPECT_EQ(mesh.triangles, (std::vector<Tri>{{0, 1, 2}, {3, 4, 5}, {6, 7, 8}}));
}

TEST_F(MeshIo, ReadsObjWithCrlfLineEndings) {
  const std::string text =
      "# tetrahedron\r\nv 0 0 0\r\nv 1 0 0\r\nv 0 1 0\r\nv 0 0 1\r\n\r\n"
      "f 1 3 2\r\nf 1 2 4\r\nf 1 4 3\r\nf 2 3 4\r\n";
  ExpectIdentical(LoadMesh(Write("tetra.obj", text)), Tetrahedron());
}

TEST_F(MeshIo, ReadsObjAndAsciiStlThatStartWithAUtf8ByteOrderMark) {
  const std::string bom = "\xEF\xBB\xBF";
  const TriangleMesh obj = LoadMesh(Write("bom.obj", bom + "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"));
  EXPECT_EQ(obj.triangles, (std::vector<Tri>{{0, 1, 2}}));
  const TriangleMesh stl = LoadMesh(
      Write("bom.stl", bom + "solid s\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\n"
                             "vertex 0 1 0\nendloop\nendfacet\nendsolid s\n"));
  EXPECT_EQ(stl.triangles.size(), 1u);
}

TEST_F(MeshIo, RejectsObjIndexOutOfRange) {
  std::string text;
  for (const Eigen::Vector3f& v : Box().vertices_mm) {
    text += "v " + std::to_string(v.x()) + " " + std::to_string(v.y()) + " " +
            std::to_string(v.z()) + "\n";
  }
  text += "f 1 2 3\nf 1 3 9\nf 1 3 12\n";  // lines 9 (fine), 10 and 11 (out of range)
  EXPECT_TRUE(LoadFails(Write("range.obj", text), kInvalid,
                        "line 10: face index 9 out of range (the file has 8 vertices)"));
}

TEST_F(MeshIo, RejectsObjRelativeIndexBeforeTheFirstVertex) {
  EXPECT_TRUE(LoadFails(Write("rel.obj", "v 0 0 0\nv 1 0 0\nf -1 -2 -3\nv 0 1 0\n"), kInvalid,
                        "line 3: relative face index -3 points before the first vertex"));
}

TEST_F(MeshIo, RejectsObjIndexZero) {
  EXPECT_TRUE(LoadFails(Write("zero.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n"), kInvalid,
                        "line 4: face index 0 is invalid"));
}

TEST_F(MeshIo, RejectsObjWithANan) {
  EXPECT_TRUE(LoadFails(Write("nan.obj", "v 0 0 0\nv 1 nan 0\nv 0 1 0\nf 1 2 3\n"), kInvalid,
                        "line 2: vertex 2 has a non-finite coordinate 'nan'"));
}

TEST_F(MeshIo, RejectsObjWithBadRecords) {
  EXPECT_TRUE(LoadFails(Write("num.obj", "v 0 0 zero\n"), kInvalid,
                        "line 1: bad number 'zero' in a 'v' record"));
  EXPECT_TRUE(
      LoadFails(Write("short.obj", "v 0 0\n"), kInvalid,
                "line 1: a 'v' record needs 3 to 7 numbers (x y z, then w or a colour), found 2"));
  EXPECT_TRUE(LoadFails(Write("two.obj", "v 0 0 0\nv 1 0 0\nf 1 2\n"), kInvalid,
                        "line 3: a face has 2 vertices, at least 3 needed"));
  EXPECT_TRUE(LoadFails(Write("form.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2/x 3\n"), kInvalid,
                        "line 4: bad face vertex '2/x'"));
  EXPECT_TRUE(LoadFails(Write("big.obj", "v 0 0 0\nv 0 0 1e39\n"), kInvalid,
                        "line 2: vertex coordinate '1e39' is outside the float range"));
}

TEST_F(MeshIo, RejectsObjWithVerticesButNoFaces) {
  EXPECT_TRUE(LoadFails(Write("cloud.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\n"), kInvalid,
                        "has 3 vertices but no faces"));
  EXPECT_TRUE(LoadFails(Write("comments.obj", "# nothing\n\n"), kInvalid,
                        "holds no vertices and no faces"));
}

// --- PLY -------------------------------------------------------------------------------------

TEST_F(MeshIo, ChecksTheBigEndianHelperAgainstKnownBytes) {
  EXPECT_EQ(Bytes().Be(1.0f).str(), std::string("\x3F\x80\x00\x00", 4));
  EXPECT_EQ(Bytes().Be(-2.0).str(), std::string("\xC0\x00\x00\x00\x00\x00\x00\x00", 8));
  EXPECT_EQ(Bytes().Be(int16_t{-2}).str(), std::string("\xFF\xFE", 2));
  EXPECT_EQ(Bytes().Le(int32_t{258}).str(), std::string("\x02\x01\x00\x00", 4));
}

TEST_F(MeshIo, ReadsBigEndianPlyWrittenByteByByte) {
  // A square pyramid, base [0,2]^2, apex (1,1,2): volume 8/3. x float, y double, z short.
  Bytes b;
  b.Text(
      "ply\n"
      "format binary_big_endian 1.0\n"
      "comment a pyramid\n"
      "element vertex 5\n"
      "property float x\n"
      "property double y\n"
      "property short z\n"
      "element face 5\n"
      "property list uchar int vertex_indices\n"
      "end_header\n");
  b.Raw(std::string("\x00\x00\x00\x00", 4)).Raw(std::string(8, '\0')).Raw(std::string(2, '\0'));
  b.Raw(std::string("\x40\x00\x00\x00", 4)).Be(0.0).Be(int16_t{0});  // 2.0f
  b.Be(2.0f).Raw(std::string("\x40\x00\x00\x00\x00\x00\x00\x00", 8)).Be(int16_t{0});
  b.Be(0.0f).Be(2.0).Be(int16_t{0});
  b.Be(1.0f).Be(1.0).Raw(std::string("\x00\x02", 2));
  b.Raw(std::string("\x04", 1)).Be(int32_t{0}).Be(int32_t{3}).Be(int32_t{2}).Be(int32_t{1});
  b.Be(uint8_t{3}).Be(int32_t{0}).Be(int32_t{1}).Be(int32_t{4});
  b.Be(uint8_t{3}).Be(int32_t{1}).Be(int32_t{2}).Be(int32_t{4});
  b.Be(uint8_t{3}).Be(int32_t{2}).Be(int32_t{3}).Be(int32_t{4});
  b.Be(uint8_t{3}).Be(int32_t{3}).Be(int32_t{0}).Be(int32_t{4});
  const TriangleMesh mesh = LoadMesh(Write("pyramid.ply", b.str()));
  TriangleMesh expected;
  expected.vertices_mm = {{0, 0, 0}, {2, 0, 0}, {2, 2, 0}, {0, 2, 0}, {1, 1, 2}};
  expected.triangles = {{0, 3, 2}, {0, 2, 1}, {0, 1, 4}, {1, 2, 4}, {2, 3, 4}, {3, 0, 4}};
  ExpectIdentical(mesh, expected);
  EXPECT_NEAR(SignedVolume(mesh), 8.0 / 3.0, 1e-12);
}

// The header of a tetrahedron PLY with extra vertex properties, extra elements before and after
// the faces, extra face properties around the index list named vertex_index.
std::string ExtraPropertiesHeader(std::string_view format) {
  return "ply\n"
         "format " +
         std::string(format) +
         " 1.0\n"
         "comment made by hand\n"
         "obj_info scanner=none\n"
         "element vertex 4\n"
         "property float32 x\n"
         "property float32 y\n"
         "property float32 z\n"
         "property float nx\n"
         "property float ny\n"
         "property float nz\n"
         "property uchar red\n"
         "property uchar green\n"
         "property uint8 blue\n"
         "element edge 2\n"
         "property int vertex1\n"
         "property int32 vertex2\n"
         "element face 4\n"
         "property list uchar float texcoord\n"
         "property list ushort uint vertex_index\n"
         "property uchar flags\n"
         "element material 2\n"
         "property list int char name\n"
         "property double shininess\n"
         "end_header\n";
}

TEST_F(MeshIo, ReadsBinaryPlyWithExtraPropertiesAndElements) {
  const TriangleMesh tetra = Tetrahedron();
  Bytes b;
  b.Text(ExtraPropertiesHeader("binary_little_endian"));
  for (const Eigen::Vector3f& v : tetra.vertices_mm) {
    b.Le(v.x()).Le(v.y()).Le(v.z()).Le(0.5f).Le(0.5f).Le(0.5f);
    b.Le(uint8_t{255}).Le(uint8_t{128}).Le(uint8_t{0});
  }
  b.Le(int32_t{0}).Le(int32_t{1}).Le(int32_t{2}).Le(int32_t{3});  // edges
  for (size_t f = 0; f < tetra.triangles.size(); ++f) {
    b.Le(uint8_t{6});
    for (int k = 0; k < 6; ++k) b.Le(0.25f * static_cast<float>(k));
    b.Le(uint16_t{3});
    for (const uint32_t i : tetra.triangles[f]) b.Le(i);
    b.Le(uint8_t{7});
  }
  b.Le(int32_t{5}).Raw("steel").Le(0.5);
  b.Le(int32_t{0}).Le(2.0);
  ExpectIdentical(LoadMesh(Write("extra.ply", b.str())), tetra);
}

TEST_F(MeshIo, ReadsAsciiPlyWithExtraPropertiesAndElementsInAnyOrder) {
  // The same file in ASCII, with the face element before the vertex element, CRLF lines.
  std::string text =
      "ply\r\n"
      "format ascii 1.0\r\n"
      "comment faces first\r\n"
      "element material 1\r\n"
      "property list int char name\r\n"
      "element face 5\r\n"
      "property list uchar float texcoord\r\n"
      "property list int16 uint16 vertex_indices\r\n"
      "property uchar flags\r\n"
      "element vertex 4\r\n"
      "property double x\r\n"
      "property float nx\r\n"
      "property double y\r\n"
      "property double z\r\n"
      "property uchar red\r\n"
      "element edge 1\r\n"
      "property int vertex1\r\n"
      "property int vertex2\r\n"
      "end_header\r\n"
      "3 65 66 67\r\n"
      "2 0.5 0.5 3 0 2 1 7\r\n"
      "0 3 0 1 3 0\r\n"
      "0 3 0 3 2 0\r\n"
      "0 3 1 2 3 +1\r\n"
      "0 4 0 0 1 1 0\r\n"  // a degenerate quad: (0 0 1) and (0 1 1) repeat an index
      "0 1 0 0 255\r\n"
      "1 -1 0 0 0\r\n"
      "0 0 1 0 0\r\n"
      "0.0e0 0 0 1 0\r\n"
      "0 1\r\n";
  MeshLoadStats stats;
  const TriangleMesh mesh = LoadMesh(Write("extra.ply", text), &stats);
  ExpectIdentical(mesh, Tetrahedron());
  EXPECT_EQ(stats.dropped_degenerate, 2u);
}

TEST_F(MeshIo, ReadsPlyWithIntegerAndDoubleCoordinatesAndPolygons) {
  // A box as six quads; x uchar, y int, z double; list count uint, indices int8.
  const TriangleMesh box = Box();
  std::string text =
      "ply\nformat ascii 1.0\nelement vertex 8\nproperty uchar x\nproperty int y\n"
      "property double z\nelement face 6\nproperty list uint int8 vertex_indices\nend_header\n";
  for (const Eigen::Vector3f& v : box.vertices_mm) {
    text += std::to_string(static_cast<int>(v.x())) + " " +
            std::to_string(static_cast<int>(v.y())) + " " + std::to_string(v.z()) + "\n";
  }
  text += "4 0 3 2 1\n4 4 5 6 7\n4 0 1 5 4\n4 3 7 6 2\n4 0 4 7 3\n4 1 2 6 5\n";
  const TriangleMesh mesh = LoadMesh(Write("box.ply", text));
  EXPECT_EQ(mesh.vertices_mm.size(), 8u);
  EXPECT_EQ(CanonicalTriangles(mesh), CanonicalTriangles(box));
  EXPECT_DOUBLE_EQ(SignedVolume(mesh), 24.0);
}

TEST_F(MeshIo, RejectsPlyWithABadHeader) {
  const std::string body =
      "element vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
      "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
      "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n";
  EXPECT_TRUE(LoadFails(Write("magic.ply", "plx\nformat ascii 1.0\n" + body), kInvalid,
                        "does not start with the PLY magic line 'ply'"));
  EXPECT_TRUE(LoadFails(Write("format.ply", "ply\nformat binary_middle_endian 1.0\n" + body),
                        kInvalid, "line 2: unknown PLY format 'binary_middle_endian'"));
  EXPECT_TRUE(LoadFails(Write("version.ply", "ply\nformat ascii 2.0\n" + body), kInvalid,
                        "line 2: unsupported PLY version '2.0'"));
  EXPECT_TRUE(LoadFails(Write("noformat.ply", "ply\n" + body), kInvalid,
                        "line 2: an 'element' line before the 'format' line"));
  EXPECT_TRUE(LoadFails(Write("type.ply",
                              "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n"
                              "property float y\nproperty real z\nend_header\n"),
                        kInvalid, "line 6: unknown property type 'real'"));
  EXPECT_TRUE(LoadFails(Write("keyword.ply", "ply\nformat ascii 1.0\nelemnt vertex 3\n"), kInvalid,
                        "line 3: unknown PLY header keyword 'elemnt'"));
  EXPECT_TRUE(LoadFails(Write("count.ply", "ply\nformat ascii 1.0\nelement vertex -3\n"), kInvalid,
                        "line 3: element 'vertex' has a bad count '-3'"));
  EXPECT_TRUE(LoadFails(Write("orphan.ply", "ply\nformat ascii 1.0\nproperty float x\n"), kInvalid,
                        "line 3: a 'property' line before any 'element' line"));
  EXPECT_TRUE(LoadFails(Write("listcount.ply",
                              "ply\nformat ascii 1.0\nelement face 1\n"
                              "property list float int vertex_indices\nend_header\n"),
                        kInvalid, "line 4: list count type 'float' is not integer"));
  EXPECT_TRUE(
      LoadFails(Write("noend.ply", "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n"),
                kInvalid, "the PLY header has no 'end_header' line"));
  EXPECT_TRUE(LoadFails(Write("noz.ply",
                              "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n"
                              "property float y\nend_header\n0 0\n"),
                        kInvalid, "line 3: element 'vertex' has no property 'z'"));
  EXPECT_TRUE(LoadFails(Write("noindices.ply",
                              "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n"
                              "property float y\nproperty float z\nelement face 1\n"
                              "property list uchar int corners\nend_header\n"),
                        kInvalid,
                        "line 7: element 'face' has no property 'vertex_indices' or "
                        "'vertex_index'"));
  EXPECT_TRUE(LoadFails(Write("novertex.ply", "ply\nformat ascii 1.0\nend_header\n"), kInvalid,
                        "declares no 'vertex' element"));
}

// The tetrahedron as a little-endian binary PLY, bytes written here.
std::string TetraBinaryPly() {
  const TriangleMesh tetra = Tetrahedron();
  Bytes b;
  b.Text(
      "ply\nformat binary_little_endian 1.0\nelement vertex 4\nproperty float x\n"
      "property float y\nproperty float z\nelement face 4\n"
      "property list uchar int vertex_indices\nend_header\n");
  for (const Eigen::Vector3f& v : tetra.vertices_mm) b.Le(v.x()).Le(v.y()).Le(v.z());
  for (const Tri& t : tetra.triangles) {
    b.Le(uint8_t{3}).Le(static_cast<int32_t>(t[0])).Le(static_cast<int32_t>(t[1]));
    b.Le(static_cast<int32_t>(t[2]));
  }
  return b.str();
}

TEST_F(MeshIo, ReadsTetraBinaryPly) {
  ExpectIdentical(LoadMesh(Write("tetra.ply", TetraBinaryPly())), Tetrahedron());
}

TEST_F(MeshIo, RejectsPlyWithTruncatedBinaryData) {
  const std::string full = TetraBinaryPly();
  const size_t header = full.find("end_header\n") + 11;
  ASSERT_EQ(full.size(), header + 4 * 12 + 4 * 13);
  // Cut inside the last face's last index: the element sizes fit, the read runs out.
  EXPECT_TRUE(
      LoadFails(Write("cut.ply", full.substr(0, full.size() - 2)), kInvalid,
                "binary PLY data is truncated at byte offset " + std::to_string(full.size() - 4) +
                    ": element 'face' item 3, property 'vertex_indices' needs 1 x 4 bytes"));
  // The declared counts alone need more than the file has.
  EXPECT_TRUE(LoadFails(Write("short.ply", full.substr(0, header + 40)), kInvalid,
                        "binary PLY data is truncated: element 'vertex' declares 4 items of at "
                        "least 12 bytes each, but only 40 of the 40 bytes after the header are "
                        "left for it"));
  EXPECT_TRUE(LoadFails(Write("short2.ply", full.substr(0, header + 50)), kInvalid,
                        "binary PLY data is truncated: element 'face' declares 4 items of at "
                        "least 1 bytes each, but only 2 of the 50 bytes after the header are "
                        "left for it"));
  // Trailing bytes mean the header does not describe the data.
  EXPECT_TRUE(LoadFails(Write("long.ply", full + "abc"), kInvalid,
                        "binary PLY has 3 bytes after the last element"));
}

TEST_F(MeshIo, RejectsPlyWhoseHeaderClaimsBillionsOfItems) {
  // Must fail on the size check, before reserving memory for the claimed items.
  std::string bytes =
      "ply\nformat binary_big_endian 1.0\nelement vertex 4000000000\nproperty float x\n"
      "property float y\nproperty float z\nelement face 1\n"
      "property list uchar int vertex_indices\nend_header\n";
  bytes += std::string(100, '\0');
  EXPECT_TRUE(LoadFails(Write("huge.ply", bytes), kInvalid,
                        "element 'vertex' declares 4000000000 items of at least 12 bytes each"));
  std::string text =
      "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n"
      "property float y\nproperty float z\nelement face 3000000000\n"
      "property list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n";
  EXPECT_TRUE(LoadFails(Write("huge_ascii.ply", text), kInvalid,
                        "ASCII PLY data is truncated: element 'face' declares 3000000000 items"));
  // A hostile list count runs into the end of the data.
  Bytes b;
  b.Text(
      "ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n"
      "property float y\nproperty float z\nelement face 1\n"
      "property list uint int vertex_indices\nend_header\n");
  for (int i = 0; i < 9; ++i) b.Le(0.0f);
  b.Le(uint32_t{0xFFFFFFFF}).Le(int32_t{0}).Le(int32_t{1}).Le(int32_t{2});
  EXPECT_TRUE(LoadFails(Write("list.ply", b.str()), kInvalid, "binary PLY data is truncated"));
}

TEST_F(MeshIo, RejectsPlyFaceIndexOutOfRange) {
  std::string bytes = TetraBinaryPly();
  // Face 2's second index (the tetrahedron's face {0, 3, 2}) becomes 7.
  const size_t header = bytes.find("end_header\n") + 11;
  const size_t offset = header + 4 * 12 + 2 * 13 + 1 + 4;
  bytes[offset] = 7;
  EXPECT_TRUE(LoadFails(Write("range.ply", bytes), kInvalid,
                        "byte offset " + std::to_string(offset) +
                            ": face 2 has vertex index 7 out of range (the file has 4 vertices)"));
  const std::string text =
      "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
      "property float z\nelement face 4\nproperty list uchar int vertex_indices\nend_header\n"
      "0 0 0\n1 0 0\n0 1 0\n0 0 1\n"
      "3 0 2 1\n3 0 1 -1\n3 0 3 2\n3 1 2 3\n";
  EXPECT_TRUE(LoadFails(Write("range_ascii.ply", text), kInvalid,
                        "line 15: face 1 has vertex index -1 out of range (the file has 4 "
                        "vertices)"));
}

TEST_F(MeshIo, RejectsPlyWithBadValues) {
  const std::string header =
      "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
      "property float z\nproperty uchar red\nelement face 1\n"
      "property list uchar int vertex_indices\nend_header\n";
  EXPECT_TRUE(LoadFails(Write("nan.ply", header + "0 0 0 1\n1 0 nan 1\n0 1 0 1\n3 0 1 2\n"),
                        kInvalid, "line 12: vertex 1 has a non-finite coordinate (z = nan)"));
  EXPECT_TRUE(LoadFails(Write("red.ply", header + "0 0 0 1\n1 0 0 300\n0 1 0 1\n3 0 1 2\n"),
                        kInvalid,
                        "line 12: 300 is out of range for uchar (element 'vertex' item 1, "
                        "property 'red')"));
  EXPECT_TRUE(LoadFails(Write("word.ply", header + "0 0 0 1\n1 0 0 1\n0 one 0 1\n3 0 1 2\n"),
                        kInvalid,
                        "line 13: bad number 'one' for element 'vertex' item 2, property 'y'"));
  EXPECT_TRUE(LoadFails(Write("short.ply", header + "0 0 0 1\n1 0 0 1\n0 1 0 1\n3 0 1\n"), kInvalid,
                        "line 14: the data ends early: element 'face' item 0, property "
                        "'vertex_indices' is missing"));
  EXPECT_TRUE(LoadFails(Write("extra.ply", header + "0 0 0 1\n1 0 0 1\n0 1 0 1\n3 0 1 2\n5\n"),
                        kInvalid, "line 15: unexpected data '5' after the last element"));
  EXPECT_TRUE(LoadFails(Write("two.ply", header + "0 0 0 1\n1 0 0 1\n0 1 0 1\n2 0 1\n"), kInvalid,
                        "line 14: face 0 has 2 vertex indices, at least 3 needed"));
  Bytes b;
  b.Text(
      "ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty double x\n"
      "property double y\nproperty double z\nelement face 1\n"
      "property list uchar int vertex_indices\nend_header\n");
  b.Le(0.0).Le(0.0).Le(0.0).Le(1.0).Le(1e300).Le(0.0).Le(0.0).Le(1.0).Le(0.0);
  b.Le(uint8_t{3}).Le(int32_t{0}).Le(int32_t{1}).Le(int32_t{2});
  EXPECT_TRUE(LoadFails(Write("range.ply", b.str()), kInvalid,
                        "vertex 1 has coordinate y = 1e+300, outside the float range"));
}

TEST_F(MeshIo, RejectsPlyWithVerticesButNoFaces) {
  const std::string points =
      "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
      "property float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n";
  EXPECT_TRUE(LoadFails(Write("points.ply", points), kInvalid, "has 4 vertices but no faces"));
  const std::string empty_faces =
      "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
      "property float z\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n"
      "0 0 0\n1 0 0\n0 1 0\n";
  EXPECT_TRUE(
      LoadFails(Write("nofaces.ply", empty_faces), kInvalid, "has 3 vertices but no faces"));
}

// --- Errors common to all formats ------------------------------------------------------------

TEST_F(MeshIo, RejectsAMissingFileAsNotFound) {
  for (const char* name : {"missing.stl", "missing.obj", "missing.ply"}) {
    EXPECT_TRUE(LoadFails(dir_ / name, ErrorCode::kNotFound, "cannot be opened"));
  }
  fs::create_directories(dir_ / "folder.stl");
  EXPECT_TRUE(LoadFails(dir_ / "folder.stl", ErrorCode::kNotFound, "it is a directory"));
}

TEST_F(MeshIo, RejectsAnUnknownExtensionNamingTheAcceptedOnes) {
  const fs::path off = Write("mesh.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n");
  EXPECT_TRUE(LoadFails(off, kInvalid,
                        "has the unknown extension '.off'; accepted mesh formats are .stl, .obj "
                        "and .ply (case-insensitive)"));
  EXPECT_TRUE(LoadFails(Write("mesh", "solid\nendsolid\n"), kInvalid,
                        "has no file extension; accepted mesh formats are .stl, .obj and .ply"));
  // The extension is checked before the file is opened.
  EXPECT_TRUE(LoadFails(dir_ / "missing.3mf", kInvalid, "unknown extension '.3mf'"));
}

TEST_F(MeshIo, AcceptsExtensionsInAnyCase) {
  const std::string obj = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n";
  EXPECT_EQ(LoadMesh(Write("a.OBJ", obj)).triangles.size(), 1u);
  EXPECT_EQ(LoadMesh(Write("b.Obj", obj)).triangles.size(), 1u);
  EXPECT_EQ(LoadMesh(Write("c.PlY", TetraBinaryPly())).triangles.size(), 4u);
}

TEST_F(MeshIo, RejectsAnEmptyFile) {
  for (const char* name : {"empty.stl", "empty.obj", "empty.ply"}) {
    EXPECT_TRUE(LoadFails(Write(name, ""), kInvalid, "the file is empty"));
  }
}

TEST_F(MeshIo, RejectsAFileWithOnlyDegenerateTriangles) {
  // A triangle with a repeated corner and one with three collinear corners.
  TriangleMesh m;
  m.vertices_mm = {{0, 0, 0}, {1, 1, 1}, {2, 2, 2}, {5, 0, 0}};
  m.triangles = {{0, 3, 0}, {0, 1, 2}};
  const fs::path stl = Write("flat.stl", BinaryStlBytes(m, ""));
  EXPECT_TRUE(LoadFails(stl, kInvalid, "holds no non-degenerate triangle"));
  EXPECT_TRUE(LoadFails(Write("flat.obj", "v 0 0 0\nv 1 1 1\nv 2 2 2\nf 1 2 3\nf 1 1 2\n"),
                        kInvalid, "holds no non-degenerate triangle (all 2 triangles"));
}

TEST_F(MeshIo, DropsDegenerateTrianglesAndCountsThem) {
  const std::string text =
      "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nv 2 0 0\nv 0 0 0\n"
      "f 1 3 2\nf 1 2 4\n"
      "f 1 2 5\n"           // collinear
      "f 1 4 3\nf 2 2 3\n"  // repeated index
      "f 6 1 4\n"           // two vertices at the same position
      "f 2 3 4\n";
  MeshLoadStats stats;
  const TriangleMesh mesh = LoadMesh(Write("some.obj", text), &stats);
  EXPECT_EQ(stats.dropped_degenerate, 3u);
  EXPECT_EQ(mesh.triangles, (std::vector<Tri>{{0, 2, 1}, {0, 1, 3}, {0, 3, 2}, {1, 2, 3}}));
  EXPECT_EQ(mesh.vertices_mm.size(), 6u) << "vertices are kept as numbered";
}

// --- Writers ---------------------------------------------------------------------------------

TEST_F(MeshIo, RoundTripsThroughWriteStlBinary) {
  const TriangleMesh mesh = AwkwardTetrahedron();
  const fs::path path = dir_ / "t.stl";
  WriteStlBinary(path, mesh);
  const std::string bytes = ReadBytes(path);
  ASSERT_EQ(bytes.size(), 84u + 4 * 50u);
  EXPECT_NE(bytes.substr(0, 5), "solid") << "a binary STL header should not look like ASCII";
  EXPECT_EQ(bytes.substr(80, 4), std::string("\x04\x00\x00\x00", 4));
  // The first triangle's normal is the unit normal of its corners.
  float normal[3];
  std::memcpy(normal, bytes.data() + 84, 12);
  const Eigen::Vector3d a = mesh.vertices_mm[0].cast<double>();
  const Eigen::Vector3d n = (mesh.vertices_mm[2].cast<double>() - a)
                                .cross(mesh.vertices_mm[1].cast<double>() - a)
                                .normalized();
  for (int j = 0; j < 3; ++j) EXPECT_NEAR(normal[j], n[j], 1e-6);
  const TriangleMesh back = LoadMesh(path);
  EXPECT_EQ(back.vertices_mm.size(), 4u);
  EXPECT_EQ(CanonicalTriangles(back), CanonicalTriangles(mesh));
}

TEST_F(MeshIo, RoundTripsThroughWriteStlAscii) {
  const TriangleMesh mesh = AwkwardTetrahedron();
  const fs::path path = dir_ / "t.stl";
  WriteStlAscii(path, mesh);
  const std::string text = ReadBytes(path);
  EXPECT_EQ(text.substr(0, 6), "solid ");
  EXPECT_NE(text.find("endsolid"), std::string::npos);
  const TriangleMesh back = LoadMesh(path);
  EXPECT_EQ(back.vertices_mm.size(), 4u);
  EXPECT_EQ(CanonicalTriangles(back), CanonicalTriangles(mesh)) << "floats survive bit for bit";
}

TEST_F(MeshIo, RoundTripsThroughWriteObj) {
  const TriangleMesh mesh = AwkwardTetrahedron();
  const fs::path path = dir_ / "t.obj";
  WriteObj(path, mesh);
  ExpectIdentical(LoadMesh(path), mesh);
  const std::string text = ReadBytes(path);
  EXPECT_NE(text.find("\nf 1 3 2\n"), std::string::npos) << text;
}

TEST_F(MeshIo, RoundTripsThroughWritePlyBinary) {
  const TriangleMesh mesh = AwkwardTetrahedron();
  const fs::path path = dir_ / "t.ply";
  WritePlyBinary(path, mesh);
  ExpectIdentical(LoadMesh(path), mesh);
  const std::string bytes = ReadBytes(path);
  const size_t header = bytes.find("end_header\n");
  ASSERT_NE(header, std::string::npos);
  const std::string head = bytes.substr(0, header);
  EXPECT_EQ(head.substr(0, 4), "ply\n");
  EXPECT_NE(head.find("format binary_little_endian 1.0\n"), std::string::npos);
  EXPECT_NE(head.find("element vertex 4\nproperty float x\nproperty float y\nproperty float z\n"),
            std::string::npos);
  EXPECT_NE(head.find("element face 4\nproperty list uchar int vertex_indices\n"),
            std::string::npos);
  const size_t data = header + 11;
  ASSERT_EQ(bytes.size(), data + 4 * 12 + 4 * 13);
  EXPECT_EQ(bytes.substr(data + 4 * 12, 13),
            Bytes().Le(uint8_t{3}).Le(int32_t{0}).Le(int32_t{2}).Le(int32_t{1}).str());
}

TEST_F(MeshIo, RoundTripsALargeGridThroughEveryWriter) {
  const TriangleMesh grid = Grid(150);  // 45000 triangles, 22801 vertices
  const auto expected = CanonicalTriangles(grid);
  const fs::path stl = dir_ / "g.stl", ascii = dir_ / "ga.stl", obj = dir_ / "g.obj",
                 ply = dir_ / "g.ply";
  WriteStlBinary(stl, grid);
  WriteStlAscii(ascii, grid);
  WriteObj(obj, grid);
  WritePlyBinary(ply, grid);
  for (const fs::path& path : {stl, ascii}) {
    const TriangleMesh back = LoadMesh(path);
    EXPECT_EQ(back.vertices_mm.size(), 151u * 151u) << path;
    EXPECT_EQ(CanonicalTriangles(back), expected) << path;
  }
  ExpectIdentical(LoadMesh(obj), grid);
  ExpectIdentical(LoadMesh(ply), grid);
}

TEST_F(MeshIo, WritersRejectIndicesOutOfRange) {
  TriangleMesh mesh = Tetrahedron();
  mesh.triangles.push_back({0, 1, 4});
  const fs::path path = dir_ / "bad.stl";
  auto expect_rejected = [&](auto writer) {
    try {
      writer(path, mesh);
      ADD_FAILURE() << "wrote a mesh with an index out of range";
    } catch (const Error& e) {
      EXPECT_EQ(e.code(), kInvalid);
      EXPECT_EQ(e.where(), path.string());
      EXPECT_NE(e.reason().find("triangle 4 has vertex index 4 out of range (the mesh has 4 "
                                "vertices)"),
                std::string::npos)
          << e.reason();
    }
    EXPECT_FALSE(fs::exists(path));
  };
  expect_rejected(WriteStlBinary);
  expect_rejected(WriteStlAscii);
  expect_rejected(WriteObj);
  expect_rejected(WritePlyBinary);
}

TEST_F(MeshIo, WritersReportAPathThatCannotBeWritten) {
  const fs::path path = dir_ / "no such folder" / "t.ply";
  for (auto writer : {WriteStlBinary, WriteStlAscii, WriteObj, WritePlyBinary}) {
    try {
      writer(path, Tetrahedron());
      ADD_FAILURE() << "wrote into a missing folder";
    } catch (const Error& e) {
      EXPECT_EQ(e.code(), kInvalid);
      EXPECT_EQ(e.where(), path.string());
      EXPECT_NE(e.reason().find("cannot be written"), std::string::npos) << e.reason();
    }
  }
}

}  // namespace
}  // namespace surfgrind::sim
