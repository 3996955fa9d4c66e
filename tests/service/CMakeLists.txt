surfgrind_add_test(job_test SOURCES job_test.cc LIBS surfgrind::job)
