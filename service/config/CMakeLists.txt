# surfgrind::config — the daemon's configuration: the TOML file, its override flags, validation,
# --print-config, the SIGHUP reload plan and the token/role lookup; the Modbus keys as the
# drivers' configs.
add_library(surfgrind_config STATIC config.cc listen_address.cc auth.cc flags.cc reload.cc
                                   modbus.cc)
add_library(surfgrind::config ALIAS surfgrind_config)
target_include_directories(surfgrind_config PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include
                                            PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
# sim_core for surfgrind::Error (thrown through the interface); CLI11 because AddFlags takes an app;
# drivers_modbus for the poller's and the handshake server's configs (modbus.h), whose own
# validation is the rule for their keys.
target_link_libraries(surfgrind_config PUBLIC surfgrind::sim_core surfgrind::drivers_modbus
                                              CLI11::CLI11
                                       PRIVATE tomlplusplus::tomlplusplus surfgrind_warnings)
