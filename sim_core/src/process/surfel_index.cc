#include "surfgrind/sim/process/surfel_index.h"

#include <algorithm>
#include <cmath>

namespace surfgrind::sim {
namespace {

constexpr uint64_t kEmpty = ~uint64_t{0};

uint64_t Mix(uint64_t k) {  // splitmix64 finaliser
  k ^= k >> 30;
  k *= 0xbf58476d1ce4e5b9ULL;
  k ^= k >> 27;
  k *= 0x94d049bb133111ebULL;
  return k ^ (k >> 31);
}

}  // namespace

SurfelIndex::SurfelIndex(const WorkpieceModel& model, const SurfelState& state, double cell_mm)
    : model_(model), cell_mm_(cell_mm) {
  Eigen::Vector3f lo = Eigen::Vector3f::Constant(INFINITY);
  for (size_t i = 0; i < model.size(); ++i) lo = lo.cwiseMin(state.DisplacedPoint(model, i));
  // The origin sits well below every point, so cell coordinates stay non-negative even after
  // points move; 21 bits per axis cover 2 million cells, 2 km at 1 mm cells.
  origin_ = lo.cast<double>() - Eigen::Vector3d::Constant(64 * cell_mm_);
  size_t slots = 64;
  while (slots < 2 * model.size() + 64) slots *= 2;  // at most one occupied cell per surfel
  keys_.assign(slots, kEmpty);
  begin_.assign(slots, 0);
  end_.assign(slots, 0);
  mask_ = slots - 1;
  ids_.resize(model.size());
  surfel_key_.resize(model.size());
  d_build_.resize(model.size());
  Build(state);
}

uint64_t SurfelIndex::Key(int64_t ix, int64_t iy, int64_t iz) const {
  const uint64_t m = (1u << 21) - 1;
  return (static_cast<uint64_t>(ix) & m) | ((static_cast<uint64_t>(iy) & m) << 21) |
         ((static_cast<uint64_t>(iz) & m) << 42);
}

int64_t SurfelIndex::Find(uint64_t key) const {
  for (uint64_t slot = Mix(key) & mask_;; slot = (slot + 1) & mask_) {
    if (keys_[slot] == key) return static_cast<int64_t>(slot);
    if (keys_[slot] == kEmpty) return -1;
  }
}

void SurfelIndex::Build(const SurfelState& state) {
  const size_t n = model_.size();
  std::fill(keys_.begin(), keys_.end(), kEmpty);
  for (size_t i = 0; i < n; ++i) {
    const Eigen::Vector3d c = (state.DisplacedPoint(model_, i).cast<double>() - origin_) / cell_mm_;
    surfel_key_[i] =
        Key(static_cast<int64_t>(std::floor(c.x())), static_cast<int64_t>(std::floor(c.y())),
            static_cast<int64_t>(std::floor(c.z())));
  }
  // Count per cell (end_ holds the count), then prefix sums, then place the ids.
  for (size_t i = 0; i < n; ++i) {
    uint64_t slot = Mix(surfel_key_[i]) & mask_;
    while (keys_[slot] != kEmpty && keys_[slot] != surfel_key_[i]) slot = (slot + 1) & mask_;
    if (keys_[slot] == kEmpty) {
      keys_[slot] = surfel_key_[i];
      end_[slot] = 0;
    }
    ++end_[slot];
  }
  uint32_t at = 0;
  for (size_t slot = 0; slot < keys_.size(); ++slot) {
    if (keys_[slot] == kEmpty) continue;
    begin_[slot] = at;
    at += end_[slot];
    end_[slot] = begin_[slot];  // the fill cursor; ends at begin + count
  }
  for (size_t i = 0; i < n; ++i) {
    const int64_t slot = Find(surfel_key_[i]);
    ids_[end_[slot]++] = static_cast<uint32_t>(i);
  }
  std::copy(state.d_mm.begin(), state.d_mm.end(), d_build_.begin());
  moved_mm_ = 0;
}

void SurfelIndex::Refresh(const SurfelState& state) {
  if (moved_mm_ > 0.5 * cell_mm_) {
    Build(state);
    ++rebuilds_;
  }
}

void SurfelIndex::Query(const Eigen::Vector3f& lo, const Eigen::Vector3f& hi,
                        std::vector<uint32_t>& out) const {
  out.clear();
  const double pad = moved_mm_;
  const Eigen::Vector3d a =
      (lo.cast<double>() - origin_ - Eigen::Vector3d::Constant(pad)) / cell_mm_;
  const Eigen::Vector3d b =
      (hi.cast<double>() - origin_ + Eigen::Vector3d::Constant(pad)) / cell_mm_;
  const int64_t x0 = std::max<int64_t>(0, static_cast<int64_t>(std::floor(a.x())));
  const int64_t y0 = std::max<int64_t>(0, static_cast<int64_t>(std::floor(a.y())));
  const int64_t z0 = std::max<int64_t>(0, static_cast<int64_t>(std::floor(a.z())));
  const int64_t x1 = static_cast<int64_t>(std::floor(b.x()));
  const int64_t y1 = static_cast<int64_t>(std::floor(b.y()));
  const int64_t z1 = static_cast<int64_t>(std::floor(b.z()));
  for (int64_t iz = z0; iz <= z1; ++iz) {
    for (int64_t iy = y0; iy <= y1; ++iy) {
      for (int64_t ix = x0; ix <= x1; ++ix) {
        const int64_t slot = Find(Key(ix, iy, iz));
        if (slot < 0) continue;
        out.insert(out.end(), ids_.begin() + begin_[slot], ids_.begin() + end_[slot]);
      }
    }
  }
}

}  // namespace surfgrind::sim
