# The evaluator: the ordered-packing mock task under paired arms through a real
# tracebank-server (docs/evaluation.md). traceflow_eval is the library; *_main.cc files
# become the executables traceflow-eval and traceflow-demo.
if(NOT TARGET traceflow_sidecar OR NOT TARGET traceflow_mock)
  return()
endif()
file(GLOB TRACEFLOW_EVAL_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cc)
list(FILTER TRACEFLOW_EVAL_SOURCES EXCLUDE REGEX ".*_main\\.cc$")
add_library(traceflow_eval ${TRACEFLOW_EVAL_SOURCES})
target_link_libraries(traceflow_eval
  PUBLIC traceflow_mock traceflow_sidecar traceflow_client traceflow_bank CLI11::CLI11
  PRIVATE traceflow_warnings nlohmann_json::nlohmann_json Threads::Threads)
foreach(exe traceflow-eval traceflow-demo)
  string(REPLACE "-" "_" src ${exe})
  add_executable(${exe} ${src}_main.cc)
  target_link_libraries(${exe} PRIVATE traceflow_eval traceflow_warnings)
  # The evaluator starts the server found next to it or in the build tree's server/.
  if(TARGET tracebank-server)
    add_dependencies(${exe} tracebank-server)
  endif()
endforeach()
target_link_libraries(traceflow_eval PUBLIC traceflow_process traceflow_console)
