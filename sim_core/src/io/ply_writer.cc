#include "surfgrind/sim/io/ply_writer.h"

#include <bit>
#include <cmath>
#include <cstring>
#include <string>
#include <vector>

#include "surfgrind/sim/io/atomic_file.h"
#include "surfgrind/sim/io/error_colors.h"

namespace surfgrind::sim {

void WriteSurfelsPly(const std::filesystem::path& path, const WorkpieceModel& model,
                     const SurfelState& state, const ToleranceBand& band) {
  const size_t n = model.size();
  float lo = INFINITY, hi = -INFINITY;
  for (float d : state.d_mm) {
    if (std::isfinite(d)) {
      lo = std::min(lo, d);
      hi = std::max(hi, d);
    }
  }
  const ColorScale scale = MakeColorScale(band, lo, hi);
  AtomicFile out(path);
  const std::string header =
      "ply\nformat binary_little_endian 1.0\ncomment surfgrind surfels: displaced points, "
      "displaced normals, displacement d in mm, cls 0 ok 1 undercut 2 gouge 3 no stock\n"
      "comment tolerance band [" +
      std::to_string(band.lower_mm) + ", " + std::to_string(band.upper_mm) +
      "] mm\nelement vertex " + std::to_string(n) +
      "\nproperty float x\nproperty float y\nproperty float z\nproperty float nx\nproperty float "
      "ny\nproperty float nz\nproperty float d\nproperty uchar cls\nproperty uchar red\nproperty "
      "uchar green\nproperty uchar blue\nend_header\n";
  out.Write(header);
  constexpr size_t kRecord = 7 * sizeof(float) + 4;
  static_assert(std::endian::native == std::endian::little, "the PLY is written little-endian");
  std::vector<unsigned char> buf;
  constexpr size_t kChunk = 1 << 15;
  buf.resize(kChunk * kRecord);
  for (size_t begin = 0; begin < n; begin += kChunk) {
    const size_t end = std::min(n, begin + kChunk);
    unsigned char* w = buf.data();
    for (size_t i = begin; i < end; ++i, w += kRecord) {
      const Eigen::Vector3f p = state.DisplacedPoint(model, i);
      const Eigen::Vector3f& nd = state.n_WD[i];
      const float f[7] = {p.x(), p.y(), p.z(), nd.x(), nd.y(), nd.z(), state.d_mm[i]};
      std::memcpy(w, f, sizeof f);
      const Rgb c = ErrorColor(scale, state.d_mm[i]);
      w[28] = static_cast<unsigned char>(Classify(state.d_mm[i], band));
      w[29] = c[0];
      w[30] = c[1];
      w[31] = c[2];
    }
    out.Write(buf.data(), (end - begin) * kRecord);
  }
  out.Commit();
}

}  // namespace surfgrind::sim
