# The guidance sidecar: a client and a session inside the policy process. Kept apart from
# traceflow_guidance so that the guidance math never pulls in sockets.
file(GLOB TRACEFLOW_SIDECAR_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cc)
if(TRACEFLOW_SIDECAR_SOURCES AND TARGET traceflow_client)
  add_library(traceflow_sidecar ${TRACEFLOW_SIDECAR_SOURCES})
  target_link_libraries(traceflow_sidecar PUBLIC traceflow_guidance traceflow_client
                        PRIVATE traceflow_warnings nlohmann_json::nlohmann_json)
endif()
