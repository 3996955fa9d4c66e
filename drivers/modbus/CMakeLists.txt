# surfgrind::drivers_modbus — the Modbus side of the cell link: the register codec, the polled
# register map, the ModbusPoller client (TCP, RTU) and the HandshakeServer for the cell PLC.
# Plain C++ on libmodbus (no simulation, no protobuf); docs/PROTOCOLS.md, "# Modbus", has the
# register map and the handshake.
add_library(surfgrind_drivers_modbus STATIC
  src/codec.cc
  src/handshake_server.cc
  src/poller.cc
  src/register_map.cc
)
add_library(surfgrind::drivers_modbus ALIAS surfgrind_drivers_modbus)
target_include_directories(surfgrind_drivers_modbus PUBLIC include)
target_link_libraries(surfgrind_drivers_modbus
  PUBLIC surfgrind::drivers Eigen3::Eigen Threads::Threads
  PRIVATE PkgConfig::MODBUS spdlog::spdlog surfgrind_warnings)
