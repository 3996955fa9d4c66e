# surfgrind::sim_core — the simulation library. It knows nothing of networks, buses or protobuf.
add_library(surfgrind_sim_core STATIC
  src/error.cc
  src/geometry/patch.cc
  src/geometry/nurbs.cc
  src/geometry/step_import.cc
  src/mesh/mesh_io.cc
  src/surfel/sampling.cc
  src/surfel/stock_caster.cc
  src/surfel/workpiece_model.cc
  src/surfel/surfel_state.cc
  src/assess/assessment.cc
  src/io/atomic_file.cc
  src/io/error_colors.cc
  src/io/error_map.cc
  src/io/ply_writer.cc
  src/contact/contact_solver.cc
  src/path/pose.cc
  src/process/surfel_index.cc
  src/process/simulation.cc
  src/process/scatter_avx2.cc
  src/process/scatter_avx512.cc
  src/process/fixture_check.cc
)
add_library(surfgrind::sim_core ALIAS surfgrind_sim_core)
target_include_directories(surfgrind_sim_core PUBLIC include PRIVATE src)
target_link_libraries(surfgrind_sim_core
  PUBLIC Eigen3::Eigen
  PRIVATE surfgrind::occt embree TBB::tbb PNG::PNG PkgConfig::FFTW3 spdlog::spdlog Threads::Threads surfgrind_warnings)
# omp simd pragmas vectorise the O(n) reductions without the OpenMP runtime.
target_compile_options(surfgrind_sim_core PRIVATE -fopenmp-simd)
# The contact step's scatter is compiled three times (src/process/scatter_kernel.h): for the
# baseline in simulation.cc and for AVX2 and AVX-512 in their own files, picked at run time. All
# three must give the same bits, and AVX-512 brings FMA, which GCC would contract a * b + c into.
set_source_files_properties(src/process/simulation.cc PROPERTIES COMPILE_OPTIONS -ffp-contract=off)
# The Winkler passes' AVX-512 clones likewise (src/contact/contact_solver.cc).
set_source_files_properties(src/contact/contact_solver.cc PROPERTIES COMPILE_OPTIONS
  -ffp-contract=off)
set_source_files_properties(src/process/scatter_avx2.cc PROPERTIES COMPILE_OPTIONS
  "-mavx2;-ffp-contract=off")
set_source_files_properties(src/process/scatter_avx512.cc PROPERTIES COMPILE_OPTIONS
  "-mavx512f;-mavx512dq;-mavx512vl;-ffp-contract=off")
