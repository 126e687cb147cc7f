# tracebank-server: the TraceBank engine behind a ZeroMQ ROUTER front end.
# Everything but main.cc forms traceflow_server, so that tests can drive the pieces. The
# `health` subcommand (health_probe.cc) calls the server through the client library; the
# optional /metrics endpoint (metrics_http.cc) is cpp-httplib's.
file(GLOB TRACEFLOW_SERVER_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cc)
list(FILTER TRACEFLOW_SERVER_SOURCES EXCLUDE REGEX ".*/main\\.cc$")
if(NOT TRACEFLOW_SERVER_SOURCES OR NOT EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/main.cc)
  return()
endif()
add_library(traceflow_server ${TRACEFLOW_SERVER_SOURCES})
target_link_libraries(traceflow_server
  PUBLIC traceflow_bank traceflow_proto traceflow_proto_codec cppzmq spdlog::spdlog Threads::Threads
  PRIVATE traceflow_client traceflow_warnings nlohmann_json::nlohmann_json CLI11::CLI11 PkgConfig::CPPHTTPLIB)
add_executable(tracebank-server main.cc)
target_link_libraries(tracebank-server PRIVATE traceflow_server traceflow_warnings CLI11::CLI11)
