# traceflow_console: progress of long work on stderr (ProgressLine: one updating line on a
# terminal, plain periodic lines otherwise); used by the evaluator and the admin CLI.
add_library(traceflow_console progress_line.cc)
target_link_libraries(traceflow_console PUBLIC traceflow_common Threads::Threads PRIVATE traceflow_warnings)
