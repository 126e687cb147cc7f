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

# The server's dependencies (deploy/install-deps.sh --server). Those of the other parts are
# found below, only when their folders are there (the container's build copies the server's).
find_package(Threads REQUIRED)
find_package(Eigen3 3.4 REQUIRED NO_MODULE)
find_package(spdlog REQUIRED)
find_package(SQLite3 REQUIRED)
# libpq: the PostgreSQL store (bank/postgres_db.*); the client library only, no server.
find_package(PostgreSQL REQUIRED)
find_package(nlohmann_json 3 REQUIRED)
find_package(OpenSSL REQUIRED)
find_package(cppzmq REQUIRED)
find_package(Protobuf REQUIRED)
find_package(CLI11 REQUIRED)
# cpp-httplib (Debian's libcpp-httplib-dev: a shared library and its header) serves the
# server's /metrics and the web inspector (client/inspect/).
find_package(PkgConfig REQUIRED)
pkg_check_modules(CPPHTTPLIB REQUIRED IMPORTED_TARGET cpp-httplib)
# HDF5 (C API) and libzip read and write trace files in the admin CLI (client/admin/); found
# here (not in client/admin/) so that their imported targets are visible to the tests too.
if(EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/client/admin/CMakeLists.txt)
  find_package(HDF5 REQUIRED COMPONENTS C)
  find_package(PkgConfig REQUIRED)
  pkg_check_modules(LIBZIP REQUIRED IMPORTED_TARGET libzip)
endif()
if(TRACEFLOW_BUILD_TESTS AND EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/tests/CMakeLists.txt)
  find_package(GTest REQUIRED)
endif()
if(TRACEFLOW_BUILD_BENCH AND EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/bench/CMakeLists.txt)
  find_package(benchmark REQUIRED)
endif()

# Every module's headers are included as "module/file.h" from the repository root.
set(TRACEFLOW_INCLUDE_ROOT ${CMAKE_CURRENT_SOURCE_DIR})

# traceflow_add_part(<folder> [NEEDS <target>...]): adds a part beyond the server's own when
# its folder is there and the parts it builds on were added; otherwise one status line says
# why it is skipped. A part that is there finds its own packages as REQUIRED, so a missing
# package is a configure error rather than tests quietly left out. (A function: no part
# sets variables in its parent's scope.)
function(traceflow_add_part dir)
  cmake_parse_arguments(PART "" "" "NEEDS" ${ARGN})
  if(NOT EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/${dir}/CMakeLists.txt)
    message(STATUS "TraceFlow: ${dir} not present, skipped")
    return()
  endif()
  foreach(target IN LISTS PART_NEEDS)
    if(NOT TARGET ${target})
      message(STATUS "TraceFlow: ${dir} skipped (needs ${target}, which is not built)")
      return()
    endif()
  endforeach()
  add_subdirectory(${dir})
endfunction()

# The server and what it is built from: always there (deploy/Dockerfile copies exactly these;
# tests/deploy/dockerfile_context_test.py checks that they suffice).
add_subdirectory(common)
add_subdirectory(proto)
add_subdirectory(bank)
add_subdirectory(client)
add_subdirectory(server)

# The openpi serving wire codec (policy server and robot bridge).
traceflow_add_part(proto/openpi)
traceflow_add_part(guidance)
traceflow_add_part(guidance/sidecar NEEDS traceflow_guidance)
# The packing mock (mock policy, ordered-packing task, VLM states, the simulations' random
# numbers): a simulated world like sim/mujoco_packing, run by the evaluator, the policy
# server, the bridge and the tests. Nothing outside tests/ builds from tests/
# (tests/source_layout_check.cmake checks it).
traceflow_add_part(sim/packing_mock NEEDS traceflow_guidance)
# The policy server: openpi's serving protocol with the sidecar inside.
traceflow_add_part(guidance/serving NEEDS traceflow_sidecar traceflow_openpi_wire traceflow_mock)
traceflow_add_part(client/admin)
# The read-only web inspector (docs/inspector.md); cpp-httplib is found above (/metrics).
traceflow_add_part(client/inspect NEEDS traceflow_client)
traceflow_add_part(client/eval NEEDS traceflow_sidecar traceflow_mock)
# The robot bridge (docs/bridge.md): RobotArm adapters, SafetyStage, control loop, traceflow-bridge.
traceflow_add_part(client/bridge NEEDS traceflow_mock traceflow_openpi_wire)
# The MuJoCo ordered-packing task (docs/mujoco-packing.md), built when MuJoCo is found.
traceflow_add_part(sim/mujoco_packing NEEDS traceflow_admin)
# The MuJoCo task's frozen flow-matching policy (docs/mujoco-policy.md).
traceflow_add_part(sim/policy NEEDS traceflow_guidance)
# The evaluator's MuJoCo task (needs sim/ above; docs/evaluation.md).
traceflow_add_part(client/eval/mujoco NEEDS traceflow_eval)
traceflow_add_part(examples NEEDS traceflow_guidance)
if(TRACEFLOW_BUILD_PYTHON AND NOT TRACEFLOW_SANITIZE)
  traceflow_add_part(python NEEDS traceflow_sidecar traceflow_mock_vlm)
endif()

if(TRACEFLOW_BUILD_TESTS)
  enable_testing()
  traceflow_add_part(tests NEEDS traceflow_guidance traceflow_mock)
endif()
if(TRACEFLOW_BUILD_BENCH)
  traceflow_add_part(bench NEEDS traceflow_guidance)
endif()
