# The guidance sidecar's math: the bounded success/failure field and the guided Euler sampler.
file(GLOB TRACEFLOW_GUIDANCE_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cc)
add_library(traceflow_guidance ${TRACEFLOW_GUIDANCE_SOURCES})
target_link_libraries(traceflow_guidance PUBLIC traceflow_common Eigen3::Eigen
                      PRIVATE traceflow_warnings nlohmann_json::nlohmann_json)
