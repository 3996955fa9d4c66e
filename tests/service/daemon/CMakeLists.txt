surfgrind_add_test(daemon_test SOURCES daemon_test.cc LIBS surfgrind::daemon)
surfgrind_add_test(live_runner_test SOURCES live_runner_test.cc LIBS surfgrind::daemon)
