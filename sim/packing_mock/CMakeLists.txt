# traceflow_mock: the mock flow-matching policy (exact Gaussian-mixture velocity) and the
# simulated ordered-packing task with its scripted expert (docs/mock-policy.md). Used by the
# evaluator (client/eval/), the policy server (guidance/serving/), the bridge's simulated
# arm (client/bridge/) and the tests; nothing here touches a socket. random.h (SplitMix64)
# is also the MuJoCo task's (sim/mujoco_packing/, sim/policy/) source of random numbers.
#
# traceflow_mock_vlm: the mock VLM-state encoder alone (vlm_features.cc; it needs nothing from
# the bank), position-independent so that the Python extension (traceflow._core) links it:
# traceflow.packing sends the bank the same head inputs as the C++ packing mock.
add_library(traceflow_mock_vlm STATIC vlm_features.cc)
set_target_properties(traceflow_mock_vlm PROPERTIES POSITION_INDEPENDENT_CODE ON)
target_link_libraries(traceflow_mock_vlm PUBLIC traceflow_common PRIVATE traceflow_warnings)
file(GLOB TRACEFLOW_MOCK_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cc)
list(REMOVE_ITEM TRACEFLOW_MOCK_SOURCES ${CMAKE_CURRENT_SOURCE_DIR}/vlm_features.cc)
add_library(traceflow_mock ${TRACEFLOW_MOCK_SOURCES})
target_link_libraries(traceflow_mock PUBLIC traceflow_guidance traceflow_bank traceflow_mock_vlm
                      PRIVATE traceflow_warnings)
