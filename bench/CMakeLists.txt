# Google Benchmark programs. Figures go to docs/PERFORMANCE.md; timing never goes into tests.
add_executable(model_bench model_bench.cc)
target_link_libraries(model_bench PRIVATE surfgrind::sim_core benchmark::benchmark surfgrind_warnings)
target_include_directories(model_bench PRIVATE ${PROJECT_SOURCE_DIR}/tests)

add_executable(contact_bench contact_bench.cc)
target_link_libraries(contact_bench PRIVATE surfgrind::sim_core benchmark::benchmark surfgrind_warnings)

add_executable(process_bench process_bench.cc)
target_link_libraries(process_bench PRIVATE surfgrind::sim_core benchmark::benchmark surfgrind_warnings)
target_include_directories(process_bench PRIVATE ${PROJECT_SOURCE_DIR}/tests)

add_executable(service_bench service_bench.cc)
target_link_libraries(service_bench PRIVATE surfgrind::daemon benchmark::benchmark surfgrind_warnings)
target_compile_definitions(service_bench PRIVATE SURFGRIND_SOURCE_DIR="${PROJECT_SOURCE_DIR}")

# The cell link (issue 5): CAN frame-to-state latency, the 250 Hz Modbus poll against a real
# libmodbus server (the tests' one, tests/drivers/modbus/modbus_test_support.h), live updates.
add_executable(cell_link_bench cell_link_bench.cc)
target_link_libraries(cell_link_bench PRIVATE surfgrind::live surfgrind::drivers_can
                                              surfgrind::drivers_modbus PkgConfig::MODBUS
                                              spdlog::spdlog benchmark::benchmark surfgrind_warnings)
target_include_directories(cell_link_bench PRIVATE ${PROJECT_SOURCE_DIR}/tests)
target_compile_definitions(cell_link_bench PRIVATE SURFGRIND_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
