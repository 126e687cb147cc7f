# The admin CLI (tracebank-admin): trace-file import/export (HDF5 robomimic/LIBERO
# layout, numpy .npz/.npy) on top of the bank and client libraries. Files named *_main.cc
# become executables; the rest the library traceflow_admin.
file(GLOB TRACEFLOW_ADMIN_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cc)
list(FILTER TRACEFLOW_ADMIN_SOURCES EXCLUDE REGEX ".*_main\\.cc$")
if(NOT TRACEFLOW_ADMIN_SOURCES)
  return()
endif()
add_library(traceflow_admin ${TRACEFLOW_ADMIN_SOURCES})
# HDF5 is PUBLIC although no header of ours includes it: the tests (which link this
# library alone) write their HDF5 fixtures with the C API. CMake >= 3.19's FindHDF5 defines
# HDF5::HDF5 (include dirs /usr/include/hdf5/serial on Debian); older ones only variables.
if(TARGET HDF5::HDF5)
  target_link_libraries(traceflow_admin PUBLIC HDF5::HDF5)
else()
  target_include_directories(traceflow_admin SYSTEM PUBLIC ${HDF5_INCLUDE_DIRS})
  target_compile_definitions(traceflow_admin PUBLIC ${HDF5_DEFINITIONS})
  target_link_libraries(traceflow_admin PUBLIC ${HDF5_C_LIBRARIES})
endif()
target_link_libraries(traceflow_admin
  PUBLIC traceflow_bank traceflow_common traceflow_console traceflow_client traceflow_server
  PRIVATE traceflow_warnings PkgConfig::LIBZIP nlohmann_json::nlohmann_json)

if(EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/tracebank_admin_main.cc)
  add_executable(tracebank-admin ${CMAKE_CURRENT_SOURCE_DIR}/tracebank_admin_main.cc)
  target_link_libraries(tracebank-admin PRIVATE traceflow_admin CLI11::CLI11 spdlog::spdlog traceflow_warnings)
endif()
