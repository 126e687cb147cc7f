# traceflow_mock: the mock flow-matching policy (exact Gaussian-mixture velocity) and the
# simulated ordered-packing task with its scripted expert (docs/mock-policy.md). Used by the
# evaluator (client/eval/), the policy server (guidance/serving/), the bridge's simulated
# arm (client/bridge/) and the tests; nothing here touches a socket. random.h (SplitMix64)
# is also the MuJoCo task's (sim/mujoco_packing/, sim/policy/) source of random numbers.
file(GLOB TRACEFLOW_MOCK_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cc)
add_library(traceflow_mock ${TRACEFLOW_MOCK_SOURCES})
target_link_libraries(traceflow_mock PUBLIC traceflow_guidance traceflow_bank PRIVATE traceflow_warnings)
