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

# Arx5Arm against arx5-sdk (docs/bridge.md, "Building against the real arx5-sdk"; the
# project targets real-stanford/arx5-sdk at 79240ef). ARX5_SDK_DIR is either the SDK's
# checkout after its README's build (`mkdir build && cd build && cmake .. && make`:
# include/, build/libArxJointController.so, lib/<arch>/libhardware.so and libsolver.so)
# or its install prefix after `make install` (include/arx5-sdk/, lib/arx5-sdk/). The SDK's
# headers include <kdl/...>, <kdl_parser/...> and urdfdom's headers; its closed
# libhardware.so needs libsoem.so (SOEM 1.4, not in Debian: ARX5_SOEM_DIR or the conda
# environment) and libsolver.so orocos-kdl and kdl_parser. Link what the SDK's examples
# link. traceflow-bridge then offers --arm arx5. The tests build the same adapter against
# an SDK test double as traceflow_arx5_double (tests/CMakeLists.txt).
option(TRACEFLOW_WITH_ARX5 "Build the ARX5 robot adapter against arx5-sdk (needs ARX5_SDK_DIR)" OFF)
set(ARX5_SDK_DIR "" CACHE PATH "arx5-sdk: its checkout with build/ (as its README builds it) or its make-install prefix")
set(ARX5_SOEM_DIR "" CACHE PATH "prefix (or lib folder) holding libsoem.so, when not the conda environment or a system path")
if(TRACEFLOW_WITH_ARX5)
  if(NOT ARX5_SDK_DIR)
    message(FATAL_ERROR "TRACEFLOW_WITH_ARX5=ON needs -DARX5_SDK_DIR=<arx5-sdk checkout with build/, or its install prefix>")
  endif()
  if(CMAKE_SYSTEM_PROCESSOR MATCHES "aarch64|arm")
    set(_arx5_arch aarch64)
  else()
    set(_arx5_arch x86_64)
  endif()
  set(_conda "$ENV{CONDA_PREFIX}")
  find_path(ARX5_SDK_INCLUDE_DIR app/joint_controller.h
    PATHS ${ARX5_SDK_DIR}/include ${ARX5_SDK_DIR}/include/arx5-sdk NO_DEFAULT_PATH)
  find_library(ARX5_JOINT_CONTROLLER ArxJointController
    PATHS ${ARX5_SDK_DIR}/build ${ARX5_SDK_DIR}/lib/arx5-sdk NO_DEFAULT_PATH)
  find_library(ARX5_HARDWARE hardware PATHS ${ARX5_SDK_DIR}/lib/${_arx5_arch} ${ARX5_SDK_DIR}/lib/arx5-sdk NO_DEFAULT_PATH)
  find_library(ARX5_SOLVER solver PATHS ${ARX5_SDK_DIR}/lib/${_arx5_arch} ${ARX5_SDK_DIR}/lib/arx5-sdk NO_DEFAULT_PATH)
  find_library(ARX5_SOEM soem HINTS ${ARX5_SOEM_DIR}/lib ${ARX5_SOEM_DIR} ${_conda}/lib ${ARX5_SDK_DIR}/lib)
  # Debian's kdl_parserConfig.cmake pulls urdf -> pluginlib -> ament_cmake (and its Python
  # module): the headers and the library are looked up directly instead.
  find_package(orocos_kdl CONFIG REQUIRED HINTS ${_conda})
  find_path(ARX5_KDL_PARSER_INCLUDE_DIR kdl_parser/kdl_parser.hpp HINTS ${_conda}/include)
  find_library(ARX5_KDL_PARSER kdl_parser HINTS ${_conda}/lib)
  find_path(ARX5_URDFDOM_HEADERS_INCLUDE_DIR urdf_model/model.h HINTS ${_conda}/include PATH_SUFFIXES urdfdom_headers)
  foreach(var ARX5_SDK_INCLUDE_DIR ARX5_JOINT_CONTROLLER ARX5_HARDWARE ARX5_SOLVER ARX5_SOEM ARX5_KDL_PARSER_INCLUDE_DIR
              ARX5_KDL_PARSER ARX5_URDFDOM_HEADERS_INCLUDE_DIR)
    if(NOT ${var})
      message(FATAL_ERROR "arx5-sdk: ${var} not found (ARX5_SDK_DIR=${ARX5_SDK_DIR}, ARX5_SOEM_DIR=${ARX5_SOEM_DIR}); "
                          "Debian: liborocos-kdl-dev libkdl-parser-dev liburdfdom-headers-dev; SOEM 1.4 from source "
                          "(docs/bridge.md)")
    endif()
  endforeach()
  message(STATUS "arx5-sdk: ${ARX5_JOINT_CONTROLLER}, ${ARX5_HARDWARE}, ${ARX5_SOLVER}, ${ARX5_SOEM}")
  # The SDK finds its URDFs in <folder above libArxJointController.so>/models: the checkout's
  # models/ for build/, but <prefix>/lib/models for an install, which make install omits.
  get_filename_component(_arx5_lib_dir ${ARX5_JOINT_CONTROLLER} DIRECTORY)
  get_filename_component(_arx5_root ${_arx5_lib_dir} DIRECTORY)
  if(NOT EXISTS ${_arx5_root}/models/X5.urdf)
    message(WARNING "arx5-sdk: ${_arx5_root}/models/X5.urdf is missing: the SDK looks for its URDFs there and "
                    "make install does not put them there; copy the SDK's models/ folder to ${_arx5_root}/models")
  endif()
  add_library(traceflow_arx5 arx5_arm.cc)
  # SYSTEM: the SDK's headers are not held to our warnings.
  target_include_directories(traceflow_arx5 SYSTEM PRIVATE ${ARX5_SDK_INCLUDE_DIR} ${orocos_kdl_INCLUDE_DIRS}
                             ${ARX5_KDL_PARSER_INCLUDE_DIR} ${ARX5_URDFDOM_HEADERS_INCLUDE_DIR})
  target_link_libraries(traceflow_arx5
    PUBLIC traceflow_bridge
    PRIVATE ${ARX5_JOINT_CONTROLLER} ${ARX5_HARDWARE} ${ARX5_SOLVER} ${ARX5_SOEM} ${ARX5_KDL_PARSER} ${orocos_kdl_LIBRARIES}
            Eigen3::Eigen spdlog::spdlog Threads::Threads traceflow_warnings)
  target_compile_definitions(traceflow_arx5 PUBLIC TRACEFLOW_HAVE_ARX5=1)
  # The closed libhardware.so / libsolver.so carry an RPATH to their authors' machine
  # (/data/yihuai/miniforge3/envs/arx-src/lib) and need libsoem.so, orocos-kdl and
  # kdl_parser by bare name. The executable gets the SDK's and SOEM's folders as an old-style
  # DT_RPATH (--disable-new-dtags): unlike DT_RUNPATH it is also searched for the
  # libraries' own dependencies, so libsoem.so is found without LD_LIBRARY_PATH.
  set(ARX5_RUNTIME_DIRS "")
  foreach(lib ${ARX5_JOINT_CONTROLLER} ${ARX5_HARDWARE} ${ARX5_SOEM})
    get_filename_component(dir ${lib} DIRECTORY)
    list(APPEND ARX5_RUNTIME_DIRS ${dir})
  endforeach()
  list(REMOVE_DUPLICATES ARX5_RUNTIME_DIRS)
  target_link_options(traceflow_arx5 INTERFACE -Wl,--disable-new-dtags)
endif()

# traceflow-bridge (docs/bridge.md). The trace-file writer comes from the admin CLI's library.
if(TARGET traceflow_admin)
  add_executable(traceflow-bridge traceflow_bridge_main.cc)
  target_link_libraries(traceflow-bridge PRIVATE traceflow_bridge traceflow_client traceflow_admin CLI11::CLI11
                        traceflow_warnings)
  if(TARGET traceflow_arx5)
    target_link_libraries(traceflow-bridge PRIVATE traceflow_arx5)
    set_target_properties(traceflow-bridge PROPERTIES BUILD_RPATH "${ARX5_RUNTIME_DIRS}" INSTALL_RPATH "${ARX5_RUNTIME_DIRS}")
  endif()
endif()
if(TARGET traceflow_admin)
  add_executable(traceflow-sim-seed traceflow_sim_seed_main.cc)
  target_link_libraries(traceflow-sim-seed PRIVATE traceflow_mock traceflow_admin CLI11::CLI11 traceflow_warnings)
endif()
