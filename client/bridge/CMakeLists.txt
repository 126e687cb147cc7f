# traceflow_bridge: the robot bridge (docs/bridge.md): RobotArm adapters, the SafetyStage,
# the fixed-rate ControlLoop, the simulated packing scene. Files named *_main.cc become
# executables. arx5_arm.cc needs arx5-sdk and is built only with TRACEFLOW_WITH_ARX5.
file(GLOB TRACEFLOW_BRIDGE_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cc)
list(FILTER TRACEFLOW_BRIDGE_SOURCES EXCLUDE REGEX ".*(_main|arx5_arm|ws_client|v4l2_camera)\\.cc$")

# websocketpp 0.8.2 does not compile as C++20 with GCC 12 (template-ids on constructors):
# the WebSocket client is its own C++17 target whose header uses std types only.
find_package(websocketpp CONFIG REQUIRED)
add_library(traceflow_bridge_wsclient STATIC ws_client.cc)
set_target_properties(traceflow_bridge_wsclient PROPERTIES CXX_STANDARD 17 CXX_STANDARD_REQUIRED ON)
target_compile_definitions(traceflow_bridge_wsclient PRIVATE ASIO_STANDALONE _WEBSOCKETPP_CPP11_STL_)
target_include_directories(traceflow_bridge_wsclient PUBLIC ${TRACEFLOW_INCLUDE_ROOT})
target_link_libraries(traceflow_bridge_wsclient PRIVATE websocketpp::websocketpp Threads::Threads traceflow_warnings)

add_library(traceflow_bridge ${TRACEFLOW_BRIDGE_SOURCES})
target_link_libraries(traceflow_bridge
  PUBLIC traceflow_common traceflow_mock traceflow_openpi_wire Threads::Threads
  PRIVATE traceflow_bridge_wsclient traceflow_warnings)

# V4l2Camera (docs/bridge.md, "Cameras"): Video4Linux2 through the kernel's own header
# linux/videodev2.h, no library. On by default where the header exists (Linux), so CI's
# build compiles it; traceflow-bridge then offers --camera KEY=v4l2:/dev/videoN.
include(CheckIncludeFileCXX)
check_include_file_cxx(linux/videodev2.h TRACEFLOW_HAVE_VIDEODEV2_H)
option(TRACEFLOW_WITH_V4L2 "Build the V4L2 camera backend (needs linux/videodev2.h)" ${TRACEFLOW_HAVE_VIDEODEV2_H})
if(TRACEFLOW_WITH_V4L2)
  if(NOT TRACEFLOW_HAVE_VIDEODEV2_H)
    message(FATAL_ERROR "TRACEFLOW_WITH_V4L2=ON needs linux/videodev2.h (Debian: linux-libc-dev)")
  endif()
  target_sources(traceflow_bridge PRIVATE v4l2_camera.cc)
  target_compile_definitions(traceflow_bridge PUBLIC TRACEFLOW_HAVE_V4L2=1)
endif()

# Arx5Arm. With the real SDK: -DTRACEFLOW_WITH_ARX5=ON -DARX5_SDK_DIR=<arx5-sdk checkout,
# built>; traceflow-bridge then offers --arm arx5. The tests build the same adapter against
# an SDK test double as traceflow_arx5_double (tests/CMakeLists.txt).
option(TRACEFLOW_WITH_ARX5 "Build the ARX5 robot adapter against arx5-sdk (needs ARX5_SDK_DIR)" OFF)
set(ARX5_SDK_DIR "" CACHE PATH "arx5-sdk checkout (include/, lib/<arch>/, build/libArxJointController.so)")
if(TRACEFLOW_WITH_ARX5)
  if(NOT ARX5_SDK_DIR)
    message(FATAL_ERROR "TRACEFLOW_WITH_ARX5=ON needs -DARX5_SDK_DIR=<arx5-sdk checkout>")
  endif()
  find_library(ARX5_JOINT_CONTROLLER ArxJointController PATHS ${ARX5_SDK_DIR}/build ${ARX5_SDK_DIR}/lib REQUIRED)
  add_library(traceflow_arx5 arx5_arm.cc)
  target_include_directories(traceflow_arx5 PRIVATE ${ARX5_SDK_DIR}/include)
  target_link_libraries(traceflow_arx5 PUBLIC traceflow_bridge PRIVATE ${ARX5_JOINT_CONTROLLER} Eigen3::Eigen spdlog::spdlog)
  target_compile_definitions(traceflow_arx5 PUBLIC TRACEFLOW_HAVE_ARX5=1)
endif()

# traceflow-bridge (docs/bridge.md). The trace-file writer comes from the admin CLI's library.
if(TARGET traceflow_admin)
  add_executable(traceflow-bridge traceflow_bridge_main.cc)
  target_link_libraries(traceflow-bridge PRIVATE traceflow_bridge traceflow_client traceflow_admin CLI11::CLI11
                        traceflow_warnings)
  if(TARGET traceflow_arx5)
    target_link_libraries(traceflow-bridge PRIVATE traceflow_arx5)
  endif()
endif()
if(TARGET traceflow_admin)
  add_executable(traceflow-sim-seed traceflow_sim_seed_main.cc)
  target_link_libraries(traceflow-sim-seed PRIVATE traceflow_mock traceflow_admin CLI11::CLI11 traceflow_warnings)
endif()
