# traceflow_process: running other programs (spawn with a log, wait until ready, stop with
# SIGTERM then SIGKILL, find binaries); used by the evaluator, the benchmarks and the tests.
add_library(traceflow_process child_process.cc)
target_link_libraries(traceflow_process PUBLIC traceflow_common PRIVATE traceflow_warnings)
