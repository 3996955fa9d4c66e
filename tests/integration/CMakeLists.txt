# End-to-end tests: the real CLI on real files, read back by third-party readers (VTK's PLY reader,
# the one ParaView uses; meshio; pypng) from Debian's python3 packages.
add_executable(make_step_fixture make_step_fixture.cc)
target_link_libraries(make_step_fixture PRIVATE surfgrind::occt)

add_test(NAME cli_end_to_end
         COMMAND /usr/bin/python3 ${CMAKE_CURRENT_SOURCE_DIR}/cli_test.py
                 --cli $<TARGET_FILE:surfgrind> --step-fixture $<TARGET_FILE:make_step_fixture>
                 --source ${PROJECT_SOURCE_DIR})
set_tests_properties(cli_end_to_end PROPERTIES TIMEOUT 600)

# The daemon as a third-party client drives it: Debian's python3-grpcio with stubs generated from
# proto/ at test time, the CLI's client subcommands, and a kill -9 in the middle of a job.
add_test(NAME daemon_end_to_end
         COMMAND /usr/bin/python3 ${CMAKE_CURRENT_SOURCE_DIR}/daemon_e2e_test.py
                 --daemon $<TARGET_FILE:surfgrindd> --source ${PROJECT_SOURCE_DIR})
add_test(NAME daemon_recovery
         COMMAND /usr/bin/python3 ${CMAKE_CURRENT_SOURCE_DIR}/daemon_recovery_test.py
                 --daemon $<TARGET_FILE:surfgrindd> --source ${PROJECT_SOURCE_DIR})
add_test(NAME daemon_reload
         COMMAND /usr/bin/python3 ${CMAKE_CURRENT_SOURCE_DIR}/daemon_reload_test.py
                 --daemon $<TARGET_FILE:surfgrindd> --source ${PROJECT_SOURCE_DIR})
add_test(NAME cli_client_end_to_end
         COMMAND /usr/bin/python3 ${CMAKE_CURRENT_SOURCE_DIR}/cli_client_test.py
                 --cli $<TARGET_FILE:surfgrind> --daemon $<TARGET_FILE:surfgrindd>
                 --source ${PROJECT_SOURCE_DIR})
set_tests_properties(daemon_end_to_end daemon_recovery daemon_reload cli_client_end_to_end
                     PROPERTIES TIMEOUT 600)

# Live mode over CAN-over-UDP: surfgrindd's cannelloni cell link fed by surfgrind-rig.
add_test(NAME rig_live_end_to_end
         COMMAND /usr/bin/python3 ${CMAKE_CURRENT_SOURCE_DIR}/rig_live_test.py
                 --daemon $<TARGET_FILE:surfgrindd> --rig $<TARGET_FILE:surfgrind-rig>
                 --source ${PROJECT_SOURCE_DIR})
set_tests_properties(rig_live_end_to_end PROPERTIES TIMEOUT 300)

# Live mode under faults: kill -9 during live mode (the as-ground checkpoints survive), and the
# rig's dropout, latency, silence and heartbeat fault.
add_test(NAME live_faults_end_to_end
         COMMAND /usr/bin/python3 ${CMAKE_CURRENT_SOURCE_DIR}/live_faults_test.py
                 --daemon $<TARGET_FILE:surfgrindd> --rig $<TARGET_FILE:surfgrind-rig>
                 --source ${PROJECT_SOURCE_DIR})
set_tests_properties(live_faults_end_to_end PROPERTIES TIMEOUT 300)

# The Modbus cell link: surfgrindd polling a robot controller played by Debian's pymodbus; its
# state over GetLinkStatus, grpc health and /metrics, stale when the controller goes, reconnected
# when it comes back.
add_test(NAME daemon_modbus_link
         COMMAND /usr/bin/python3 ${CMAKE_CURRENT_SOURCE_DIR}/daemon_modbus_link_test.py
                 --daemon $<TARGET_FILE:surfgrindd> --source ${PROJECT_SOURCE_DIR})
set_tests_properties(daemon_modbus_link PROPERTIES TIMEOUT 300)

# The cell PLC's validate-and-release handshake over Modbus TCP, with pymodbus as the PLC.
add_test(NAME plc_handshake_end_to_end
         COMMAND /usr/bin/python3 ${CMAKE_CURRENT_SOURCE_DIR}/plc_handshake_test.py
                 --daemon $<TARGET_FILE:surfgrindd> --source ${PROJECT_SOURCE_DIR})
set_tests_properties(plc_handshake_end_to_end PROPERTIES TIMEOUT 300)

# A whole cell on virtual buses: surfgrind-rig as the PLC (Modbus handshake) releasing a program
# and playing it over cannelloni, and as a Modbus TCP robot controller polled by the daemon.
add_test(NAME rig_cell_end_to_end
         COMMAND /usr/bin/python3 ${CMAKE_CURRENT_SOURCE_DIR}/rig_cell_test.py
                 --daemon $<TARGET_FILE:surfgrindd> --rig $<TARGET_FILE:surfgrind-rig>
                 --source ${PROJECT_SOURCE_DIR})
set_tests_properties(rig_cell_end_to_end PROPERTIES TIMEOUT 300)

# The README's cell cycle, examples/cell_cycle.sh, as a user runs it.
add_test(NAME example_cell_cycle
         COMMAND ${CMAKE_CURRENT_SOURCE_DIR}/example_cell_cycle_test.sh ${PROJECT_SOURCE_DIR}
                 ${PROJECT_BINARY_DIR})
set_tests_properties(example_cell_cycle PROPERTIES TIMEOUT 180)
