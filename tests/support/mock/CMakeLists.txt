# traceflow_mock: the mock flow-matching policy (exact Gaussian-mixture velocity) and the
# simulated ordered-packing task with its scripted expert (docs/mock-policy.md). Used by the
# evaluator (client/eval/) and the tests; nothing here touches a socket.
file(GLOB TRACEFLOW_MOCK_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cc)
add_library(traceflow_mock ${TRACEFLOW_MOCK_SOURCES})
target_link_libraries(traceflow_mock PUBLIC traceflow_guidance traceflow_bank PRIVATE traceflow_warnings)
