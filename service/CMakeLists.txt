# surfgrind::job — the one conversion module from the proto job format to sim_core's plain types,
# shared by the CLI and (from the daemon issue on) the daemon.
add_library(surfgrind_job STATIC job/job_file.cc job/from_proto.cc job/report.cc job/process.cc
                          job/simulate.cc)
add_library(surfgrind::job ALIAS surfgrind_job)
target_include_directories(surfgrind_job PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include
                                         PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(surfgrind_job PUBLIC surfgrind::proto surfgrind::sim_core
                                     PRIVATE surfgrind_warnings)

# The CLI `surfgrind`.
add_executable(surfgrind cli/main.cc cli/model_command.cc cli/simulate_command.cc
                         cli/client_commands.cc cli/client_channel.cc cli/client_print.cc)
target_include_directories(surfgrind PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(surfgrind PRIVATE surfgrind::job surfgrind::grpc OpenSSL::Crypto CLI11::CLI11
                                        spdlog::spdlog surfgrind_warnings)

# The daemon's parts: the job store, its configuration and its metrics.
add_subdirectory(store)
add_subdirectory(config)
add_subdirectory(metrics)

# Live mode: the online simulation of a running program from measured poses and forces.
add_library(surfgrind_live STATIC live/live_simulation.cc)
add_library(surfgrind::live ALIAS surfgrind_live)
target_include_directories(surfgrind_live PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(surfgrind_live PUBLIC surfgrind::job PRIVATE surfgrind_warnings)

# The daemon: the gRPC services over the job manager, the store and the controller link.
add_library(surfgrind_daemon STATIC daemon/job_manager.cc daemon/server.cc daemon/log_context.cc
                             daemon/live_runner.cc daemon/plc_handshake.cc
                             daemon/cell_link.cc)
add_library(surfgrind::daemon ALIAS surfgrind_daemon)
target_include_directories(surfgrind_daemon PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(surfgrind_daemon
  PUBLIC surfgrind::job surfgrind::live surfgrind::grpc surfgrind::store surfgrind::drivers
         surfgrind::drivers_modbus surfgrind::drivers_can surfgrind::config surfgrind::metrics
         gRPC::grpc++ gRPC::grpc++_reflection spdlog::spdlog
  PRIVATE surfgrind_warnings)

add_executable(surfgrindd daemon/main.cc)
target_link_libraries(surfgrindd PRIVATE surfgrind::daemon surfgrind::config surfgrind::drivers_can
                                         CLI11::CLI11 PkgConfig::SYSTEMD surfgrind_warnings)

# The live-mode test rig, surfgrind-rig.
add_subdirectory(rig)
