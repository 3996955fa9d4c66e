surfgrind_add_test(daemon_test SOURCES daemon_test.cc LIBS surfgrind::daemon PkgConfig::MODBUS)
surfgrind_add_test(cell_link_test SOURCES cell_link_test.cc LIBS surfgrind::daemon PkgConfig::MODBUS)
surfgrind_add_test(live_runner_test SOURCES live_runner_test.cc LIBS surfgrind::daemon)
