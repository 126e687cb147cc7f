# Every tests/<module>/<name>_test.cc becomes one GoogleTest binary, registered with ctest
# under the label of its module. Unit tests carry the label "unit" (the sanitizer run
# selects them); integration tests live in tests/integration and carry "integration".
include(GoogleTest)

add_library(traceflow_test_main INTERFACE)
target_link_libraries(traceflow_test_main INTERFACE GTest::gtest GTest::gmock GTest::gtest_main)

file(GLOB_RECURSE TRACEFLOW_TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*_test.cc)
foreach(src IN LISTS TRACEFLOW_TEST_SOURCES)
  get_filename_component(name ${src} NAME_WE)
  get_filename_component(dir ${src} DIRECTORY)
  get_filename_component(module ${dir} NAME)
  add_executable(${name} ${src})
  # A module's unit tests link that module alone; integration tests link everything.
  if(TARGET traceflow_${module})
    set(libs traceflow_${module})
  else()
    set(libs traceflow_guidance traceflow_bank)
    foreach(optional traceflow_client traceflow_server traceflow_sidecar)
      if(TARGET ${optional})
        list(APPEND libs ${optional})
      endif()
    endforeach()
  endif()
  target_link_libraries(${name} PRIVATE traceflow_test_main traceflow_warnings ${libs})
  target_compile_definitions(${name} PRIVATE TRACEFLOW_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
  # Tests that start the real server as a child process find it here.
  if(TARGET tracebank-server AND module MATCHES "^(integration|server|client|sidecar)$")
    target_compile_definitions(${name} PRIVATE TRACEFLOW_SERVER_BINARY="$<TARGET_FILE:tracebank-server>")
    add_dependencies(${name} tracebank-server)
  endif()
  if(module STREQUAL "integration")
    set(kind integration)
  else()
    set(kind unit)
  endif()
  gtest_discover_tests(${name}
    WORKING_DIRECTORY ${CMAKE_CURRENT_BINARY_DIR}
    PROPERTIES LABELS "${kind};${module}" TIMEOUT 300
    DISCOVERY_TIMEOUT 60)
endforeach()
