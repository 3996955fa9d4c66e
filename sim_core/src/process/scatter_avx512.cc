// The narrow Shepard scatter with sixteen lanes, compiled for AVX-512 F, DQ and VL (this file's
// flags, sim_core/CMakeLists.txt); called only where the CPU has them.
#include "process/scatter_kernel.h"

namespace surfgrind::sim::internal {

void ScatterNarrowAvx512(const float* xs, const float* ys, const float* zs, size_t stride, size_t n,
                         const ScatterLayout& g, float* wsum, float* zsum, float* slots) {
  ScatterNarrowT<16>(xs, ys, zs, stride, n, g, wsum, zsum, slots);
}

}  // namespace surfgrind::sim::internal
