# traceflow_policy: the MuJoCo task's frozen flow-matching base policy, run in C++ (Eigen,
# float32) from the safetensors file sim/training/train_policy.py writes
# (docs/mujoco-policy.md). No I/O beyond loading the weights.
add_library(traceflow_policy flow_policy.cc)
target_link_libraries(traceflow_policy PUBLIC traceflow_guidance traceflow_bank traceflow_common Eigen3::Eigen
                      PRIVATE traceflow_warnings)

# flow-policy-tool: checks a policy file against a torch fixture and times one evaluation.
add_executable(flow-policy-tool flow_policy_tool.cc)
target_link_libraries(flow-policy-tool PRIVATE traceflow_policy traceflow_warnings CLI11::CLI11
                      nlohmann_json::nlohmann_json)
