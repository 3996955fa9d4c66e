# Warnings and sanitizers for surfgrind's own targets (never for generated code).
add_library(surfgrind_warnings INTERFACE)
target_compile_options(surfgrind_warnings INTERFACE -Wall -Wextra -Wpedantic -Wshadow
                                                    -Wnon-virtual-dtor -Wno-missing-field-initializers)
if(SURFGRIND_WERROR)
  target_compile_options(surfgrind_warnings INTERFACE -Werror)
endif()

set(SURFGRIND_SANITIZE "" CACHE STRING "Sanitizers to build with, e.g. address,undefined")
if(SURFGRIND_SANITIZE)
  add_compile_options(-fsanitize=${SURFGRIND_SANITIZE} -fno-omit-frame-pointer
                      -fno-sanitize-recover=undefined)
  add_link_options(-fsanitize=${SURFGRIND_SANITIZE})
endif()
