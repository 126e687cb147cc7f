# traceflow_bridge: the robot bridge (docs/bridge.md): RobotArm adapters, the SafetyStage,
# the fixed-rate ControlLoop, the simulated packing scene. Files named *_main.cc become
# executables. arx5_arm.cc needs arx5-sdk and is built only with TRACEFLOW_WITH_ARX5.
file(GLOB TRACEFLOW_BRIDGE_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cc)
list(FILTER TRACEFLOW_BRIDGE_SOURCES EXCLUDE REGEX ".*(_main|arx5_arm)\\.cc$")
add_library(traceflow_bridge ${TRACEFLOW_BRIDGE_SOURCES})
target_link_libraries(traceflow_bridge
  PUBLIC traceflow_common traceflow_mock Threads::Threads
  PRIVATE traceflow_warnings)
