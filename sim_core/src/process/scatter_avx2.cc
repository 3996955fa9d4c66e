// The narrow Shepard scatter with eight lanes, compiled for AVX2 (this file's flags,
// sim_core/CMakeLists.txt); called only where the CPU has it.
#include "process/scatter_kernel.h"

namespace surfgrind::sim::internal {

void ScatterNarrowAvx2(const float* xs, const float* ys, const float* zs, size_t stride, size_t n,
                       const ScatterLayout& g, float* wsum, float* zsum, float* slots) {
  ScatterNarrowT<8>(xs, ys, zs, stride, n, g, wsum, zsum, slots);
}

}  // namespace surfgrind::sim::internal
