# Generated protobuf code is its own target; surfgrind's warnings are not applied to it.
add_library(surfgrind_proto STATIC surfgrind/v1/job.proto surfgrind/v1/report.proto)
add_library(surfgrind::proto ALIAS surfgrind_proto)
protobuf_generate(TARGET surfgrind_proto LANGUAGE cpp IMPORT_DIRS ${CMAKE_CURRENT_SOURCE_DIR}
                  PROTOC_OUT_DIR ${CMAKE_CURRENT_BINARY_DIR})
target_include_directories(surfgrind_proto PUBLIC ${CMAKE_CURRENT_BINARY_DIR})
target_link_libraries(surfgrind_proto PUBLIC protobuf::libprotobuf)
set_target_properties(surfgrind_proto PROPERTIES POSITION_INDEPENDENT_CODE ON)
