cmake_minimum_required(VERSION 3.25)
project(traceflow VERSION 0.1.0 LANGUAGES C CXX)  # C: FindHDF5 test-compiles in C

# TraceFlow: training-free success/failure guidance for frozen flow-matching policies.
# One library target per module; tests and benchmarks are discovered by file name.

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE RelWithDebInfo CACHE STRING "Build type" FORCE)
endif()

option(TRACEFLOW_WERROR "Treat compiler warnings as errors (CI builds)" OFF)
option(TRACEFLOW_SANITIZE "Build with AddressSanitizer and UndefinedBehaviorSanitizer" OFF)
option(TRACEFLOW_BUILD_TESTS "Build the unit and integration tests" ON)
option(TRACEFLOW_BUILD_BENCH "Build the benchmarks" ON)
option(TRACEFLOW_BUILD_PYTHON "Build the Python package traceflow (needs pybind11; never with TRACEFLOW_SANITIZE)" ON)

# Warnings apply to project targets only, through this interface target.
add_library(traceflow_warnings INTERFACE)
target_compile_options(traceflow_warnings INTERFACE
  -Wall -Wextra -Wpedantic -Wshadow -Wnon-virtual-dtor -Wold-style-cast -Wcast-align
  -Woverloaded-virtual -Wimplicit-fallthrough -Wformat=2)
if(TRACEFLOW_WERROR)
  target_compile_options(traceflow_warnings INTERFACE -Werror)
endif()
# GCC 12 reports false -Wrestrict positives inside libstdc++'s std::string at -O3
# (GCC bug 105329); they are not about our code.
if(CMAKE_CXX_COMPILER_ID STREQUAL "GNU" AND CMAKE_CXX_COMPILER_VERSION VERSION_LESS 13)
  target_compile_options(traceflow_warnings INTERFACE -Wno-restrict)
endif()

if(TRACEFLOW_SANITIZE)
  add_compile_options(-fsanitize=address,undefined -fno-omit-frame-pointer -fno-sanitize-recover=all)
  add_link_options(-fsanitize=address,undefined)
endif()

find_package(Threads REQUIRED)
find_package(Eigen3 3.4 REQUIRED NO_MODULE)
find_package(spdlog REQUIRED)
find_package(SQLite3 REQUIRED)
find_package(nlohmann_json 3 REQUIRED)
find_package(OpenSSL REQUIRED)
find_package(cppzmq REQUIRED)
find_package(Protobuf REQUIRED)
find_package(CLI11 REQUIRED)
# HDF5 (C API) and libzip read and write trace files in the admin CLI (client/admin/).
find_package(HDF5 REQUIRED COMPONENTS C)
find_package(PkgConfig REQUIRED)
pkg_check_modules(LIBZIP REQUIRED IMPORTED_TARGET libzip)
if(TRACEFLOW_BUILD_TESTS)
  find_package(GTest REQUIRED)
endif()
if(TRACEFLOW_BUILD_BENCH)
  find_package(benchmark REQUIRED)
endif()

# Every module's headers are included as "module/file.h" from the repository root.
set(TRACEFLOW_INCLUDE_ROOT ${CMAKE_CURRENT_SOURCE_DIR})

add_subdirectory(common)
add_subdirectory(proto)
# The openpi serving wire codec (policy server and robot bridge).
add_subdirectory(proto/openpi)
add_subdirectory(guidance)
add_subdirectory(bank)
add_subdirectory(client)
add_subdirectory(server)
add_subdirectory(guidance/sidecar)
# The policy server: openpi's serving protocol with the sidecar inside.
add_subdirectory(guidance/serving)
# The packing mock (mock policy, ordered-packing task, VLM states, the simulations' random
# numbers): a simulated world like sim/mujoco_packing, run by the evaluator, the policy
# server, the bridge and the tests. Nothing outside tests/ builds from tests/
# (tests/source_layout_check.cmake checks it).
add_subdirectory(sim/packing_mock)
add_subdirectory(client/admin)
add_subdirectory(client/eval)
# The robot bridge (docs/bridge.md): RobotArm adapters, SafetyStage, control loop, traceflow-bridge.
add_subdirectory(client/bridge)
# The MuJoCo ordered-packing task (docs/mujoco-packing.md), built when MuJoCo is found.
add_subdirectory(sim/mujoco_packing)
# The MuJoCo task's frozen flow-matching policy (docs/mujoco-policy.md).
add_subdirectory(sim/policy)
# The evaluator's MuJoCo task (needs sim/ above; docs/evaluation.md).
add_subdirectory(client/eval/mujoco)
add_subdirectory(examples)
if(TRACEFLOW_BUILD_PYTHON AND NOT TRACEFLOW_SANITIZE)
  add_subdirectory(python)
endif()

if(TRACEFLOW_BUILD_TESTS)
  enable_testing()
  add_subdirectory(tests)
endif()
if(TRACEFLOW_BUILD_BENCH)
  add_subdirectory(bench)
endif()
