# surfgrind::drivers — the controller link: the ControllerLink lifecycle, the loopback and
# directory links, and the ABB RAPID / KUKA KRL program writers; the sample sources and the field
# buses' one BusError. Plain C++ (Eigen, spdlog): it knows nothing of sim_core or protobuf.
add_library(surfgrind_drivers STATIC
  src/bus_error.cc
  src/controller_link.cc
  src/directory_link.cc
  src/krl_program.cc
  src/link_error.cc
  src/loopback_link.cc
  src/loopback_sources.cc
  src/program_text.cc
  src/rapid_module.cc
  src/released_program.cc
  src/robot_program_common.cc
)
add_library(surfgrind::drivers ALIAS surfgrind_drivers)
target_include_directories(surfgrind_drivers PUBLIC include PRIVATE src)
target_link_libraries(surfgrind_drivers
  PUBLIC Eigen3::Eigen
  PRIVATE spdlog::spdlog surfgrind_warnings)

# The field buses, each its own library (no simulation inside).
add_subdirectory(modbus)
add_subdirectory(can)
