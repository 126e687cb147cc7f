# Status and Result: error values shared by every module (no exception crosses a module).
add_library(traceflow_common INTERFACE)
target_include_directories(traceflow_common INTERFACE ${TRACEFLOW_INCLUDE_ROOT})
target_compile_features(traceflow_common INTERFACE cxx_std_20)

add_subdirectory(process)
add_subdirectory(console)
