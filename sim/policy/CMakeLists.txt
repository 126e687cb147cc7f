# traceflow_policy: the MuJoCo task's frozen flow-matching base policy, run in C++ (Eigen,
# float32) from the safetensors file sim/training/train_policy.py writes
# (docs/mujoco-policy.md). No I/O beyond loading the weights.
add_library(traceflow_policy flow_policy.cc)
target_link_libraries(traceflow_policy PUBLIC traceflow_guidance traceflow_bank traceflow_common Eigen3::Eigen
                      PRIVATE traceflow_warnings nlohmann_json::nlohmann_json)
# PackingRollout (packing_rollout.h): the policy's closed-loop episode in the MuJoCo scene, part
# of traceflow_policy when sim/mujoco_packing is built (MuJoCo found).
if(TARGET traceflow_sim_packing)
  target_sources(traceflow_policy PRIVATE packing_rollout.cc)
  target_link_libraries(traceflow_policy PUBLIC traceflow_sim_packing)
endif()

# flow-policy-tool: checks a policy file against a torch fixture and times one evaluation.
add_executable(flow-policy-tool flow_policy_tool.cc)
target_link_libraries(flow-policy-tool PRIVATE traceflow_policy traceflow_warnings CLI11::CLI11
                      nlohmann_json::nlohmann_json)

# traceflow-policy-rollout: the policy closed-loop in the MuJoCo scene (needs sim/mujoco_packing,
# which is built only when MuJoCo is found).
if(TARGET traceflow_sim_packing)
  add_executable(traceflow-policy-rollout policy_rollout_main.cc)
  target_link_libraries(traceflow-policy-rollout PRIVATE traceflow_policy traceflow_sim_packing traceflow_warnings
                        CLI11::CLI11 nlohmann_json::nlohmann_json)
endif()
