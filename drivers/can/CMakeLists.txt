# surfgrind::drivers_can — the CAN side of the cell link: the CanBus interface and its SocketCAN,
# cannelloni (UDP), in-process loopback and candump-replay implementations, the surfgrind frame
# layout (pose, force, heartbeat) and the link lifecycle. Plain C++: no simulation inside.
add_library(surfgrind_drivers_can STATIC
  src/can_bus.cc
  src/can_frame.cc
  src/can_link.cc
  src/candump.cc
  src/cannelloni_bus.cc
  src/frames.cc
  src/loopback_bus.cc
  src/socketcan_bus.cc
)
add_library(surfgrind::drivers_can ALIAS surfgrind_drivers_can)
target_include_directories(surfgrind_drivers_can PUBLIC include)
target_link_libraries(surfgrind_drivers_can
  PUBLIC surfgrind::drivers Eigen3::Eigen Threads::Threads
  PRIVATE spdlog::spdlog surfgrind_warnings)
