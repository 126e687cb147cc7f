# Every bench/<name>_bench.cc becomes one benchmark binary (Google Benchmark or a bench
# that prints its own figures). Benchmarks never run under ctest.
file(GLOB TRACEFLOW_BENCH_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*_bench.cc)
foreach(src IN LISTS TRACEFLOW_BENCH_SOURCES)
  get_filename_component(name ${src} NAME_WE)
  add_executable(${name} ${src})
  target_link_libraries(${name} PRIVATE traceflow_warnings traceflow_guidance traceflow_bank
                        benchmark::benchmark)
endforeach()

# The load generator speaks the wire protocol itself (raw DEALER + protobuf envelopes); its
# parts are in loadgen/ (options, connection, workload, driver, report).
if(TARGET tracebank_loadgen_bench)
  file(GLOB TRACEFLOW_LOADGEN_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/loadgen/*.cc)
  target_sources(tracebank_loadgen_bench PRIVATE ${TRACEFLOW_LOADGEN_SOURCES})
  target_link_libraries(tracebank_loadgen_bench PRIVATE traceflow_proto traceflow_process cppzmq Threads::Threads)
endif()

# The bridge's control loop against the real servers (it starts them from the build tree).
if(TARGET bridge_loop_bench)
  if(TARGET traceflow_bridge)
    target_link_libraries(bridge_loop_bench PRIVATE traceflow_bridge traceflow_process)
  endif()
endif()

# PostgreSQL beside SQLite and a fleet of replicas under failover: it starts the server.
if(TARGET fleet_bench)
  target_link_libraries(fleet_bench PRIVATE traceflow_client traceflow_proto traceflow_process spdlog::spdlog)
  target_compile_definitions(fleet_bench PRIVATE TRACEFLOW_SERVER_BINARY="$<TARGET_FILE:tracebank-server>")
  add_dependencies(fleet_bench tracebank-server)
endif()

# The inspector's pages against a real server with a bank of 10^5 episodes.
if(TARGET inspect_bench)
  target_link_libraries(inspect_bench PRIVATE traceflow_inspect traceflow_process)
  target_compile_definitions(inspect_bench PRIVATE TRACEFLOW_SERVER_BINARY="$<TARGET_FILE:tracebank-server>")
  add_dependencies(inspect_bench tracebank-server)
endif()
