# The evaluator's MuJoCo packing task (client/eval/mujoco/, docs/evaluation.md), added to
# traceflow_eval after sim/ is configured: built when the scene (MuJoCo), the policy and
# sim::PackingRollout (sim/policy/packing_rollout.{h,cc}) are there; traceflow_eval then
# gets TRACEFLOW_EVAL_MUJOCO and MakeTask knows "mujoco".
if(NOT TARGET traceflow_eval OR NOT TARGET traceflow_sim_packing OR NOT TARGET traceflow_policy
   OR NOT EXISTS ${PROJECT_SOURCE_DIR}/sim/policy/packing_rollout.h)
  message(STATUS "traceflow-eval: no MuJoCo task (needs MuJoCo and sim/policy/packing_rollout.h)")
  return()
endif()
target_sources(traceflow_eval PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/mujoco_task.cc)
# PackingRollout lives in sim/'s own target when sim/ builds it; otherwise its source is
# compiled here.
set(rollout_target "")
foreach(candidate traceflow_sim_rollout traceflow_policy)
  if(TARGET ${candidate} AND rollout_target STREQUAL "")
    get_target_property(srcs ${candidate} SOURCES)
    if(srcs MATCHES "packing_rollout\\.cc")
      set(rollout_target ${candidate})
    endif()
  endif()
endforeach()
if(rollout_target STREQUAL "")
  target_sources(traceflow_eval PRIVATE ${PROJECT_SOURCE_DIR}/sim/policy/packing_rollout.cc)
else()
  target_link_libraries(traceflow_eval PUBLIC ${rollout_target})
endif()
target_link_libraries(traceflow_eval PUBLIC traceflow_policy traceflow_sim_packing)
target_compile_definitions(traceflow_eval
  PUBLIC TRACEFLOW_EVAL_MUJOCO=1
  PRIVATE TRACEFLOW_EVAL_WEIGHTS_DIR="${PROJECT_SOURCE_DIR}/sim/policy/weights")
