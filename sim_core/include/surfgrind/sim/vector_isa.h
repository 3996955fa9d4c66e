// Which vector instructions sim_core's hand-vectorised kernels use.
#pragma once

namespace surfgrind::sim {

// The contact step's and the Winkler solver's vector kernels come in versions for the build's
// baseline (SSE2), AVX2 and AVX-512 (F, DQ, VL), picked at run time by what the CPU has; all give
// the same bits. Tests and benchmarks may cap the choice to compare them on one machine
// (process-wide; not meant to change while steps run). Returns the cap before.
enum class VectorIsa { kBaseline = 0, kAvx2 = 1, kAvx512 = 2 };
VectorIsa LimitVectorIsa(VectorIsa cap);
// The version the kernels use now: the best the CPU has, within the cap.
VectorIsa VectorIsaInUse();

}  // namespace surfgrind::sim
