# Every tests/<module>/<name>_test.cc becomes one GoogleTest binary, registered with ctest
# with the label "unit" (the sanitizer run selects them) or, for tests/integration,
# "integration". One label only: gtest_discover_tests flattens a list value into the
# property list, which silently dropped TIMEOUT and RUN_SERIAL. Select a module with -R.
include(GoogleTest)

add_library(traceflow_test_main INTERFACE)
target_link_libraries(traceflow_test_main INTERFACE GTest::gtest GTest::gmock GTest::gtest_main)

# Arx5Arm (client/bridge/arx5_arm.cc) built against the arx5-sdk test double in
# tests/arx5_double/sdk, for tests/arx5_double/: test code, so it is defined here.
if(TARGET traceflow_bridge)
  add_library(traceflow_arx5_double ${PROJECT_SOURCE_DIR}/client/bridge/arx5_arm.cc)
  target_include_directories(traceflow_arx5_double PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/arx5_double/sdk)
  target_include_directories(traceflow_arx5_double INTERFACE ${CMAKE_CURRENT_SOURCE_DIR}/arx5_double/sdk)
  target_link_libraries(traceflow_arx5_double PUBLIC traceflow_bridge Eigen3::Eigen PRIVATE traceflow_warnings)
endif()

file(GLOB_RECURSE TRACEFLOW_TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*_test.cc)
foreach(src IN LISTS TRACEFLOW_TEST_SOURCES)
  get_filename_component(name ${src} NAME_WE)
  get_filename_component(dir ${src} DIRECTORY)
  get_filename_component(module ${dir} NAME)
  add_executable(${name} ${src})
  # A module's unit tests link that module alone; integration tests link everything.
  if(TARGET traceflow_${module})
    set(libs traceflow_${module})
  else()
    set(libs traceflow_guidance traceflow_bank)
    foreach(optional traceflow_client traceflow_server traceflow_sidecar traceflow_admin traceflow_mock traceflow_eval
                     traceflow_serving_mock traceflow_bridge)
      if(TARGET ${optional})
        list(APPEND libs ${optional})
      endif()
    endforeach()
  endif()
  # Every test may run programs (common/process: tests/server/server_process.h uses it).
  target_link_libraries(${name} PRIVATE traceflow_test_main traceflow_warnings traceflow_process ${libs})
  target_compile_definitions(${name} PRIVATE TRACEFLOW_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
  # Tests that start the real server as a child process find it here.
  if(TARGET tracebank-server AND module MATCHES "^(integration|server|client|sidecar|admin|eval)$")
    target_compile_definitions(${name} PRIVATE TRACEFLOW_SERVER_BINARY="$<TARGET_FILE:tracebank-server>")
    add_dependencies(${name} tracebank-server)
  endif()
  # The server's tests fetch /metrics with cpp-httplib's client (the same library and
  # compile definitions as the server's endpoint).
  if(module STREQUAL "server")
    target_link_libraries(${name} PRIVATE PkgConfig::CPPHTTPLIB)
  endif()
  if(TARGET tracebank-admin AND module MATCHES "^(integration|admin)$")
    target_compile_definitions(${name} PRIVATE TRACEFLOW_ADMIN_BINARY="$<TARGET_FILE:tracebank-admin>")
    add_dependencies(${name} tracebank-admin)
  endif()
  # The policy server (guidance/serving/), for the tests that run it as a child process.
  if(TARGET traceflow-policy-server AND module MATCHES "^(integration)$")
    target_compile_definitions(${name} PRIVATE TRACEFLOW_POLICY_SERVER_BINARY="$<TARGET_FILE:traceflow-policy-server>")
    add_dependencies(${name} traceflow-policy-server)
    find_program(TRACEFLOW_PYTHON3 NAMES python3 PATHS /usr/bin NO_DEFAULT_PATH)
    if(TRACEFLOW_PYTHON3)
      target_compile_definitions(${name} PRIVATE TRACEFLOW_PYTHON3="${TRACEFLOW_PYTHON3}")
    endif()
  endif()
  # The robot bridge (client/bridge/), likewise.
  if(TARGET traceflow-bridge AND module MATCHES "^(integration)$")
    target_compile_definitions(${name} PRIVATE TRACEFLOW_BRIDGE_BINARY="$<TARGET_FILE:traceflow-bridge>")
    add_dependencies(${name} traceflow-bridge)
  endif()
  if(module STREQUAL "integration")
    set(kind integration)
  else()
    set(kind unit)
  endif()
  # The client and sidecar tests check that calls return within their deadline (+5 ms);
  # they run alone so that another test binary never takes their CPU.
  if(module MATCHES "^(client|sidecar)$")
    set(serial TRUE)
  else()
    set(serial FALSE)
  endif()
  # A suite that starts one PostgreSQL for all its tests (a global test environment) runs as
  # one ctest, so that the server starts once, not once per discovered test.
  if(name STREQUAL "postgres_store_test")
    add_test(NAME ${name} COMMAND ${name} WORKING_DIRECTORY ${CMAKE_CURRENT_BINARY_DIR})
    set_tests_properties(${name} PROPERTIES LABELS ${kind} TIMEOUT 300)
  else()
    gtest_discover_tests(${name}
      WORKING_DIRECTORY ${CMAKE_CURRENT_BINARY_DIR}
      PROPERTIES LABELS ${kind} TIMEOUT 300 RUN_SERIAL ${serial}
      DISCOVERY_TIMEOUT 60)
  endif()
endforeach()

# The Python interop test (tests/python/interop_test.py): a client written from the .proto
# files alone (protoc --python_out at test time, pyzmq, numpy) against the real server.
# Debian's python3-* packages belong to /usr/bin/python3, so that interpreter is preferred
# over another python3 first on PATH (pyenv, a venv).
if(TARGET tracebank-server)
  find_program(TRACEFLOW_PYTHON3 NAMES python3 PATHS /usr/bin NO_DEFAULT_PATH)
  if(NOT TRACEFLOW_PYTHON3)
    find_program(TRACEFLOW_PYTHON3 NAMES python3 REQUIRED)
  endif()
  add_test(NAME python_interop
    COMMAND ${TRACEFLOW_PYTHON3} ${CMAKE_CURRENT_SOURCE_DIR}/python/interop_test.py
            --server $<TARGET_FILE:tracebank-server> --proto-dir ${PROJECT_SOURCE_DIR}/proto
            --protoc ${Protobuf_PROTOC_EXECUTABLE})
  set_tests_properties(python_interop PROPERTIES LABELS "integration;python" TIMEOUT 120)
endif()

# The container's build context (tests/deploy/dockerfile_context_test.py): deploy/Dockerfile's
# build stage, recreated from its COPY lines in a temporary folder and configured, must
# define tracebank-server, and every quoted #include of its sources must be in the copy. A
# few seconds, so label "unit"; not in the sanitizer tree (it builds nothing).
if(NOT TRACEFLOW_SANITIZE)
  if(NOT TRACEFLOW_PYTHON3)
    find_program(TRACEFLOW_PYTHON3 NAMES python3 PATHS /usr/bin NO_DEFAULT_PATH)
  endif()
  if(NOT TRACEFLOW_PYTHON3)
    find_program(TRACEFLOW_PYTHON3 NAMES python3 REQUIRED)
  endif()
  add_test(NAME dockerfile_context
    COMMAND ${TRACEFLOW_PYTHON3} ${CMAKE_CURRENT_SOURCE_DIR}/deploy/dockerfile_context_test.py
            --source-dir ${PROJECT_SOURCE_DIR} --cmake ${CMAKE_COMMAND})
  set_tests_properties(dockerfile_context PROPERTIES LABELS unit TIMEOUT 120
    ENVIRONMENT "PYTHONDONTWRITEBYTECODE=1")
endif()

# tracebank-server's /metrics read by the reference parser of the Prometheus text format
# (tests/server/metrics_format_test.py, Debian's python3-prometheus-client): it runs the
# end-to-end case of server_metrics_test (a real server on loopback, requests from the C++
# client) and parses the two scrapes it leaves. A few seconds, so label "unit".
if(TARGET server_metrics_test AND NOT TRACEFLOW_SANITIZE)
  if(NOT TRACEFLOW_PYTHON3)
    find_program(TRACEFLOW_PYTHON3 NAMES python3 PATHS /usr/bin NO_DEFAULT_PATH)
  endif()
  add_test(NAME metrics_text_format
    COMMAND ${TRACEFLOW_PYTHON3} ${CMAKE_CURRENT_SOURCE_DIR}/server/metrics_format_test.py
            --test-binary $<TARGET_FILE:server_metrics_test>)
  set_tests_properties(metrics_text_format PROPERTIES LABELS "unit;python" TIMEOUT 120
    ENVIRONMENT "PYTHONDONTWRITEBYTECODE=1")
endif()

# The evaluator's --progress (tests/eval/progress_tty_test.py): the real traceflow-eval and
# traceflow-demo on the mock, a few episodes of two arms, with stderr on a pseudo-terminal
# (the updating line) and in a pipe (plain lines, no carriage return); stdout the same in
# every mode. Python's os.openpty, no package; a few seconds per run.
if(TARGET traceflow-eval AND TARGET traceflow-demo AND TARGET tracebank-server AND NOT TRACEFLOW_SANITIZE)
  if(NOT TRACEFLOW_PYTHON3)
    find_program(TRACEFLOW_PYTHON3 NAMES python3 PATHS /usr/bin NO_DEFAULT_PATH)
  endif()
  add_test(NAME eval_progress
    COMMAND ${TRACEFLOW_PYTHON3} ${CMAKE_CURRENT_SOURCE_DIR}/eval/progress_tty_test.py
            --eval $<TARGET_FILE:traceflow-eval> --demo $<TARGET_FILE:traceflow-demo>
            --server $<TARGET_FILE:tracebank-server>)
  set_tests_properties(eval_progress PROPERTIES LABELS "integration;python" TIMEOUT 180
    ENVIRONMENT "PYTHONDONTWRITEBYTECODE=1")
endif()

# One traceflow-bridge episode against the Python traceflow.serve (tests/bridge/
# bridge_python_serve_test.py): the packing policy of traceflow.packing, two cameras; then
# the same episode guided against a real bank, its rows checked in the bank.
if(TARGET traceflow-bridge AND TARGET traceflow-sim-seed AND TARGET traceflow_python AND NOT TRACEFLOW_SANITIZE)
  if(NOT TRACEFLOW_PYTHON3)
    find_program(TRACEFLOW_PYTHON3 NAMES python3 PATHS /usr/bin NO_DEFAULT_PATH)
  endif()
  add_test(NAME python_bridge_serve
    COMMAND ${TRACEFLOW_PYTHON3} -m pytest -q -p no:cacheprovider ${CMAKE_CURRENT_SOURCE_DIR}/bridge/bridge_python_serve_test.py)
  set_tests_properties(python_bridge_serve PROPERTIES LABELS "integration;python" TIMEOUT 120
    ENVIRONMENT "PYTHONPATH=${PROJECT_SOURCE_DIR}/python:${PROJECT_BINARY_DIR}/python;TRACEFLOW_BRIDGE=$<TARGET_FILE:traceflow-bridge>;TRACEFLOW_SERVER=$<TARGET_FILE:tracebank-server>;TRACEFLOW_ADMIN=$<TARGET_FILE:tracebank-admin>;TRACEFLOW_SIM_SEED=$<TARGET_FILE:traceflow-sim-seed>;PYTHONDONTWRITEBYTECODE=1")
endif()

# tracebank-inspect in headless Chromium (tests/inspect/inspector_browser_test.py): a real
# server and bank built with the Python client, every page checked against GetInfo and
# ListEpisodes, screenshots (into $TRACEFLOW_INSPECT_SCREENSHOTS when set), keyboard
# navigation, status codes. Chromium and chromedriver come with cpp-httplib from
# deploy/install-deps.sh, so they are required where the inspector is built.
if(TARGET tracebank-inspect AND TARGET tracebank-server AND TARGET traceflow_python AND NOT TRACEFLOW_SANITIZE)
  if(NOT TRACEFLOW_PYTHON3)
    find_program(TRACEFLOW_PYTHON3 NAMES python3 PATHS /usr/bin NO_DEFAULT_PATH)
  endif()
  find_program(TRACEFLOW_CHROMIUM NAMES chromium PATHS /usr/bin NO_DEFAULT_PATH REQUIRED)
  find_program(TRACEFLOW_CHROMEDRIVER NAMES chromedriver PATHS /usr/bin NO_DEFAULT_PATH REQUIRED)
  add_test(NAME inspector_browser
    COMMAND ${TRACEFLOW_PYTHON3} -m pytest -q -p no:cacheprovider ${CMAKE_CURRENT_SOURCE_DIR}/inspect/inspector_browser_test.py)
  set_tests_properties(inspector_browser PROPERTIES LABELS "integration;python" TIMEOUT 180
    ENVIRONMENT "PYTHONPATH=${PROJECT_SOURCE_DIR}/python:${PROJECT_BINARY_DIR}/python;TRACEFLOW_SERVER=$<TARGET_FILE:tracebank-server>;TRACEFLOW_INSPECT=$<TARGET_FILE:tracebank-inspect>;PYTHONDONTWRITEBYTECODE=1")
endif()

# The MuJoCo policy's training scripts (sim/training/): a few steps each on a tiny synthetic
# demo file, outputs checked by the C++ loaders (tests/policy/training_test.py).
if(TARGET flow-policy-tool AND NOT TRACEFLOW_SANITIZE)
  if(NOT TRACEFLOW_PYTHON3)
    find_program(TRACEFLOW_PYTHON3 NAMES python3 PATHS /usr/bin NO_DEFAULT_PATH)
  endif()
  add_test(NAME policy_training
    COMMAND ${TRACEFLOW_PYTHON3} -m pytest -q -p no:cacheprovider ${CMAKE_CURRENT_SOURCE_DIR}/policy/training_test.py)
  set_tests_properties(policy_training PROPERTIES LABELS "integration;python" TIMEOUT 300
    ENVIRONMENT "FLOW_POLICY_TOOL=$<TARGET_FILE:flow-policy-tool>")
endif()

# The layout rules (tests/source_layout_check.cmake): nothing outside tests/ builds from
# tests/, and no source outside tests/ and bench/ passes 1,000 lines. A script, no build;
# the self-test plants one break of each rule in a scratch tree and expects all of them.
add_test(NAME source_layout
  COMMAND ${CMAKE_COMMAND} -DROOT=${PROJECT_SOURCE_DIR} -P ${CMAKE_CURRENT_SOURCE_DIR}/source_layout_check.cmake)
add_test(NAME source_layout_self_test
  COMMAND ${CMAKE_COMMAND} -DSELF_TEST=${CMAKE_CURRENT_BINARY_DIR} -P ${CMAKE_CURRENT_SOURCE_DIR}/source_layout_check.cmake)
set_tests_properties(source_layout source_layout_self_test PROPERTIES LABELS unit TIMEOUT 30)
