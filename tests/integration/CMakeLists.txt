# End-to-end tests: the real CLI on real files, read back by third-party readers (VTK's PLY reader,
# the one ParaView uses; meshio; pypng) from Debian's python3 packages.
add_executable(make_step_fixture make_step_fixture.cc)
target_link_libraries(make_step_fixture PRIVATE surfgrind::occt)

add_test(NAME cli_end_to_end
         COMMAND /usr/bin/python3 ${CMAKE_CURRENT_SOURCE_DIR}/cli_test.py
                 --cli $<TARGET_FILE:surfgrind> --step-fixture $<TARGET_FILE:make_step_fixture>
                 --source ${PROJECT_SOURCE_DIR})
set_tests_properties(cli_end_to_end PROPERTIES TIMEOUT 600)
