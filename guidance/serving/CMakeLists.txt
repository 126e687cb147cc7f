# The policy server (SPEC §11, docs/policy-server.md): a PolicyService (requests, episodes,
# the Sidecar inside) behind openpi's WebSocket + msgpack protocol.
find_package(websocketpp CONFIG REQUIRED)
if(NOT TARGET traceflow_sidecar)
  return()
endif()

# websocketpp 0.8.2 does not compile as C++20 with GCC 12 (template-ids on constructors):
# the transport is its own C++17 target whose header uses std types only.
add_library(traceflow_serving_ws STATIC ws_transport.cc)
set_target_properties(traceflow_serving_ws PROPERTIES CXX_STANDARD 17 CXX_STANDARD_REQUIRED ON)
target_compile_definitions(traceflow_serving_ws PRIVATE ASIO_STANDALONE _WEBSOCKETPP_CPP11_STL_)
target_include_directories(traceflow_serving_ws PUBLIC ${TRACEFLOW_INCLUDE_ROOT})
target_link_libraries(traceflow_serving_ws PRIVATE websocketpp::websocketpp Threads::Threads traceflow_warnings)

add_library(traceflow_serving policy_service.cc policy_server.cc)
target_link_libraries(traceflow_serving PUBLIC traceflow_sidecar traceflow_openpi_wire
                      PRIVATE traceflow_serving_ws traceflow_warnings)

# The packing task's mock policy as a ServedPolicy (the server's default, for demos and
# tests), the config file and the binary.
add_library(traceflow_serving_mock packing_mock_policy.cc policy_server_config.cc)
target_link_libraries(traceflow_serving_mock PUBLIC traceflow_serving traceflow_mock
                      PRIVATE traceflow_warnings nlohmann_json::nlohmann_json)
add_executable(traceflow-policy-server traceflow_policy_server_main.cc)
target_link_libraries(traceflow-policy-server PRIVATE traceflow_serving_mock traceflow_warnings CLI11::CLI11)
