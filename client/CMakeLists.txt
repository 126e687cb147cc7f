# The C++ client library (typed calls, deadlines, Lazy-Pirate retries, CurveZMQ) and the
# command-line clients. Files named *_main.cc become executables; the rest the library.
file(GLOB TRACEFLOW_CLIENT_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cc)
list(FILTER TRACEFLOW_CLIENT_SOURCES EXCLUDE REGEX ".*_main\\.cc$")
if(NOT TRACEFLOW_CLIENT_SOURCES)
  return()
endif()
add_library(traceflow_client ${TRACEFLOW_CLIENT_SOURCES})
target_link_libraries(traceflow_client
  PUBLIC traceflow_common traceflow_proto traceflow_proto_codec cppzmq Threads::Threads
  PRIVATE traceflow_warnings)
file(GLOB TRACEFLOW_CLIENT_MAINS CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*_main.cc)
foreach(src IN LISTS TRACEFLOW_CLIENT_MAINS)
  get_filename_component(name ${src} NAME_WE)
  string(REGEX REPLACE "_main$" "" name ${name})
  string(REPLACE "_" "-" exe ${name})
  add_executable(${exe} ${src})
  target_link_libraries(${exe} PRIVATE traceflow_client traceflow_warnings CLI11::CLI11)
endforeach()
