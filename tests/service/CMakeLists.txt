surfgrind_add_test(job_test SOURCES job_test.cc LIBS surfgrind::job)
surfgrind_add_test(process_job_test SOURCES process_test.cc LIBS surfgrind::job)
