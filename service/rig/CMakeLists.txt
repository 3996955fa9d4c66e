# `surfgrind-rig`: the test rig for live mode, a simulated robot controller and force sensor that
# plays a job's program on a cannelloni (CAN over UDP) bus or as a Modbus TCP robot controller,
# and a simulated cell PLC that runs the daemon's validate-and-release handshake.
add_executable(surfgrind-rig rig_main.cc rig_plc.cc rig_modbus.cc)
target_include_directories(surfgrind-rig PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/..)
target_link_libraries(surfgrind-rig PRIVATE surfgrind::live surfgrind::job surfgrind::drivers_can
                                            surfgrind::drivers_modbus PkgConfig::MODBUS
                                            CLI11::CLI11 surfgrind_warnings)
