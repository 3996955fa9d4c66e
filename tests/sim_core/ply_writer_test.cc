// The surfel PLY, parsed byte by byte here (header, 32-byte little-endian records).
#include "surfgrind/sim/io/ply_writer.h"

#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <fstream>
#include <limits>
#include <sstream>

#include "surfgrind/sim/error.h"
#include "surfgrind/sim/io/error_colors.h"

namespace surfgrind::sim {
namespace {

std::filesystem::path TempDir(const std::string& name) {
  auto dir = std::filesystem::temp_directory_path() /
             ("surfgrind_" + name + "_" + std::to_string(::getpid()));
  std::filesystem::create_directories(dir);
  return dir;
}

TEST(PlyWriter, WritesDisplacedPointsNormalsDisplacementClassAndColour) {
  WorkpieceModel m;
  m.p_WB = {{0, 0, 0}, {1, 0, 0}, {2, 0, 0}, {3, 0, 0}};
  m.n_W.assign(4, Eigen::Vector3f::UnitZ());
  SurfelState s;
  s.d_mm = {0.1f, -0.1f, 0.0f, std::numeric_limits<float>::quiet_NaN()};
  s.n_WD = {{0, 0, 1}, {0, 0.6f, 0.8f}, {0, 0, 1}, {0, 0, 1}};
  s.flags = {0, 0, 0, kFlagNoStock};
  const ToleranceBand band{-0.02, 0.02};
  const auto path = TempDir("ply") / "surfels.ply";
  WriteSurfelsPly(path, m, s, band);

  std::ifstream in(path, std::ios::binary);
  std::string line, header;
  while (std::getline(in, line)) {
    header += line + "\n";
    if (line == "end_header") break;
  }
  EXPECT_NE(header.find("format binary_little_endian 1.0"), std::string::npos);
  EXPECT_NE(header.find("element vertex 4\n"), std::string::npos);
  const char* props[] = {"float x",   "float y",     "float z",   "float nx",
                         "float ny",  "float nz",    "float d",   "uchar cls",
                         "uchar red", "uchar green", "uchar blue"};
  size_t at = 0;
  for (const char* p : props) {  // in this order
    const size_t k = header.find(std::string("property ") + p + "\n", at);
    ASSERT_NE(k, std::string::npos) << p;
    at = k;
  }
  const ColorScale scale = MakeColorScale(band, -0.1, 0.1);
  const uint8_t expected_cls[] = {1, 2, 0, 3};
  for (int i = 0; i < 4; ++i) {
    unsigned char rec[32];
    ASSERT_TRUE(in.read(reinterpret_cast<char*>(rec), sizeof rec)) << "record " << i;
    float f[7];
    std::memcpy(f, rec, sizeof f);
    const float d = s.d_mm[i];
    const float z = std::isnan(d) ? 0.0f : d;  // no stock: the base point
    EXPECT_FLOAT_EQ(f[0], static_cast<float>(i));
    EXPECT_FLOAT_EQ(f[2], z);
    EXPECT_FLOAT_EQ(f[4], s.n_WD[i].y());
    EXPECT_FLOAT_EQ(f[5], s.n_WD[i].z());
    if (std::isnan(d)) {
      EXPECT_TRUE(std::isnan(f[6]));
    } else {
      EXPECT_FLOAT_EQ(f[6], d);
    }
    EXPECT_EQ(rec[28], expected_cls[i]);
    const Rgb c = ErrorColor(scale, d);
    EXPECT_EQ(rec[29], c[0]);
    EXPECT_EQ(rec[30], c[1]);
    EXPECT_EQ(rec[31], c[2]);
  }
  char extra;
  EXPECT_FALSE(in.read(&extra, 1)) << "nothing after the last record";
}

TEST(PlyWriter, NamesTheFileWhenItCannotBeWritten) {
  WorkpieceModel m;
  SurfelState s;
  try {
    WriteSurfelsPly("/nonexistent-dir/x/surfels.ply", m, s, {-0.02, 0.02});
    FAIL();
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("/nonexistent-dir/x/surfels.ply"), std::string::npos);
  }
}

}  // namespace
}  // namespace surfgrind::sim
