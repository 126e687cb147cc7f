# The Python package `traceflow` (docs/python.md): the pybind11 extension traceflow._core and
# the Python protobuf modules traceflow/v1/*_pb2.py, both written to <build>/python/traceflow/.
# The package's .py files stay in python/traceflow/ (no copy): with
#   PYTHONPATH=<src>/python:<build>/python
# traceflow/__init__.py joins the two folders into one package (pkgutil.extend_path).
# Built when pybind11 is found and TRACEFLOW_SANITIZE is OFF (the top-level CMakeLists.txt).

# Debian's python3-* packages (numpy, pybind11, protobuf) belong to /usr/bin/python3: prefer
# it to another python3 first on PATH (pyenv, a venv), as tests/CMakeLists.txt does.
find_program(TRACEFLOW_PYTHON3 NAMES python3 PATHS /usr/bin NO_DEFAULT_PATH)
if(NOT TRACEFLOW_PYTHON3)
  find_program(TRACEFLOW_PYTHON3 NAMES python3)
endif()
if(NOT TRACEFLOW_PYTHON3)
  message(STATUS "traceflow Python package: no python3 found, not built")
  return()
endif()
set(Python_EXECUTABLE ${TRACEFLOW_PYTHON3})
set(PYBIND11_FINDPYTHON ON)
find_package(pybind11 CONFIG QUIET)
if(NOT pybind11_FOUND)
  message(STATUS "traceflow Python package: pybind11 not found (apt python3-pybind11), not built")
  return()
endif()
message(STATUS "traceflow Python package: pybind11 ${pybind11_VERSION}, ${Python_EXECUTABLE}")

# The C++ libraries linked into the shared module must be position-independent.
set_target_properties(traceflow_guidance traceflow_client traceflow_sidecar traceflow_proto_codec
                      PROPERTIES POSITION_INDEPENDENT_CODE ON)

set(TRACEFLOW_PY_OUT ${CMAKE_CURRENT_BINARY_DIR}/traceflow)
file(GLOB TRACEFLOW_PY_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/src/*.cc)
pybind11_add_module(traceflow_python MODULE ${TRACEFLOW_PY_SOURCES})
target_link_libraries(traceflow_python PRIVATE traceflow_sidecar traceflow_client traceflow_guidance
                      traceflow_mock_vlm traceflow_warnings)
# TorchGuidance's native step (src/fused_step.cc): its x86-64-v3 clones contract a·b + c
# into FMA (ISO C++ modes leave that off).
set_source_files_properties(${CMAKE_CURRENT_SOURCE_DIR}/src/fused_step.cc PROPERTIES COMPILE_OPTIONS -ffp-contract=fast)
set_target_properties(traceflow_python PROPERTIES
  OUTPUT_NAME _core
  LIBRARY_OUTPUT_DIRECTORY ${TRACEFLOW_PY_OUT})

# traceflow/v1/*_pb2.py, generated from the same .proto files as the C++ code.
set(TRACEFLOW_PROTO_DIR ${PROJECT_SOURCE_DIR}/proto)
set(TRACEFLOW_PB2)
foreach(name envelope tensor tracebank)
  list(APPEND TRACEFLOW_PB2 ${TRACEFLOW_PY_OUT}/v1/${name}_pb2.py)
endforeach()
add_custom_command(
  OUTPUT ${TRACEFLOW_PB2} ${TRACEFLOW_PY_OUT}/v1/__init__.py
  COMMAND ${CMAKE_COMMAND} -E make_directory ${CMAKE_CURRENT_BINARY_DIR}
  COMMAND ${Protobuf_PROTOC_EXECUTABLE} --python_out=${CMAKE_CURRENT_BINARY_DIR} -I ${TRACEFLOW_PROTO_DIR}
          ${TRACEFLOW_PROTO_DIR}/traceflow/v1/envelope.proto ${TRACEFLOW_PROTO_DIR}/traceflow/v1/tensor.proto
          ${TRACEFLOW_PROTO_DIR}/traceflow/v1/tracebank.proto
  COMMAND ${CMAKE_COMMAND} -E touch ${TRACEFLOW_PY_OUT}/v1/__init__.py
  DEPENDS ${TRACEFLOW_PROTO_DIR}/traceflow/v1/envelope.proto ${TRACEFLOW_PROTO_DIR}/traceflow/v1/tensor.proto
          ${TRACEFLOW_PROTO_DIR}/traceflow/v1/tracebank.proto
  COMMENT "protoc --python_out: traceflow/v1/*_pb2.py")
add_custom_target(traceflow_python_protos ALL DEPENDS ${TRACEFLOW_PB2})
add_dependencies(traceflow_python traceflow_python_protos)

# The wheel build (python/setup.py) installs these into the package folder.
install(TARGETS traceflow_python LIBRARY DESTINATION traceflow COMPONENT python EXCLUDE_FROM_ALL)
install(FILES ${TRACEFLOW_PB2} ${TRACEFLOW_PY_OUT}/v1/__init__.py DESTINATION traceflow/v1
        COMPONENT python EXCLUDE_FROM_ALL)

# The pytest suites (python/tests/test_*.py): one ctest entry per file, against the real
# server, with the build tree on PYTHONPATH. Labels "python;integration", never "unit".
# (This folder is added before the top level's enable_testing(), hence its own call.)
if(TRACEFLOW_BUILD_TESTS AND TARGET tracebank-server)
  enable_testing()
  file(GLOB TRACEFLOW_PYTESTS CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/tests/test_*.py)
  # The tools some suites run beside the server (test_build_bank.py: the C++ importer and
  # the MuJoCo demo writer); a suite skips what was not built.
  set(TRACEFLOW_PYTEST_TOOLS)
  if(TARGET tracebank-admin)
    list(APPEND TRACEFLOW_PYTEST_TOOLS "TRACEFLOW_ADMIN=$<TARGET_FILE:tracebank-admin>")
  endif()
  if(TARGET traceflow-sim-demos)
    list(APPEND TRACEFLOW_PYTEST_TOOLS "TRACEFLOW_SIM_DEMOS=$<TARGET_FILE:traceflow-sim-demos>")
  endif()
  set(TRACEFLOW_PYTEST_ENV "PYTHONPATH=${CMAKE_CURRENT_SOURCE_DIR}:${CMAKE_CURRENT_BINARY_DIR}"
      "TRACEFLOW_SERVER=$<TARGET_FILE:tracebank-server>" "PYTHONDONTWRITEBYTECODE=1" ${TRACEFLOW_PYTEST_TOOLS})
  foreach(test IN LISTS TRACEFLOW_PYTESTS)
    get_filename_component(name ${test} NAME_WE)
    add_test(NAME python_${name}
      COMMAND ${TRACEFLOW_PYTHON3} -m pytest -q -p no:cacheprovider ${test}
      WORKING_DIRECTORY ${CMAKE_CURRENT_SOURCE_DIR}/tests)
    set_tests_properties(python_${name} PROPERTIES
      LABELS "python;integration" TIMEOUT 120
      ENVIRONMENT "${TRACEFLOW_PYTEST_ENV}")
  endforeach()
endif()
