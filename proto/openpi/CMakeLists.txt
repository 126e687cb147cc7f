# The openpi serving wire codec (SPEC §11): msgpack values with msgpack_numpy arrays. Shared
# by the policy server (guidance/serving/) and the robot bridge (client/bridge/); it depends
# on msgpack-cxx (header-only, Debian's libmsgpack-cxx-dev) and common/ only.
find_package(msgpack-cxx CONFIG QUIET)
if(NOT TARGET msgpack-cxx)
  # Debian 12 ships msgpack-cxx 4.1 as package "msgpack" (cmake/msgpackc-cxx/msgpack-config.cmake)
  # with the target msgpackc-cxx.
  find_package(msgpack CONFIG REQUIRED)
endif()
add_library(traceflow_openpi_wire openpi_wire.cc)
if(TARGET msgpack-cxx)
  set(TRACEFLOW_MSGPACK_TARGET msgpack-cxx)
else()
  set(TRACEFLOW_MSGPACK_TARGET msgpackc-cxx)
endif()
target_link_libraries(traceflow_openpi_wire PUBLIC traceflow_common PRIVATE ${TRACEFLOW_MSGPACK_TARGET} traceflow_warnings)
set_target_properties(traceflow_openpi_wire PROPERTIES POSITION_INDEPENDENT_CODE ON)
