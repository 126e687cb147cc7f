# traceflow_sim_packing: the MuJoCo ordered-packing scene, its scripted expert, the VLA-like
# observation model and the demo writer (docs/mujoco-packing.md); traceflow-sim-demos writes
# scripted episodes to HDF5 (robomimic layout, read by tracebank-admin import). Built when
# MuJoCo (Debian libmujoco-dev) is found; tests/sim/ links it through the alias traceflow_sim.
# Debian's mujocoConfig.cmake (2.2.2) names /usr/include/libqhull_r/ as an include
# directory, which libmujoco-dev does not install, so the imported target fails to generate;
# the header and the library are found directly instead.
find_library(TRACEFLOW_MUJOCO_LIBRARY mujoco)
find_path(TRACEFLOW_MUJOCO_INCLUDE mujoco/mujoco.h)
if(NOT TRACEFLOW_MUJOCO_LIBRARY OR NOT TRACEFLOW_MUJOCO_INCLUDE)
  message(STATUS "MuJoCo not found: sim/mujoco_packing is not built")
  return()
endif()
add_library(traceflow_mujoco INTERFACE)
target_include_directories(traceflow_mujoco SYSTEM INTERFACE ${TRACEFLOW_MUJOCO_INCLUDE})
target_link_libraries(traceflow_mujoco INTERFACE ${TRACEFLOW_MUJOCO_LIBRARY})

file(GLOB TRACEFLOW_SIM_PACKING_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cc)
list(FILTER TRACEFLOW_SIM_PACKING_SOURCES EXCLUDE REGEX ".*_main\\.cc$")
add_library(traceflow_sim_packing ${TRACEFLOW_SIM_PACKING_SOURCES})
target_link_libraries(traceflow_sim_packing
  PUBLIC traceflow_common traceflow_bank traceflow_admin
  PRIVATE traceflow_warnings traceflow_mujoco nlohmann_json::nlohmann_json)
target_include_directories(traceflow_sim_packing PUBLIC ${TRACEFLOW_INCLUDE_ROOT})
# The MJCF files: found beside the executable (copied there below) or in the source tree.
target_compile_definitions(traceflow_sim_packing
  PRIVATE TRACEFLOW_SIM_ASSET_DIR="${CMAKE_CURRENT_SOURCE_DIR}/assets"
  PUBLIC TRACEFLOW_HAVE_MUJOCO=1)
add_library(traceflow_sim ALIAS traceflow_sim_packing)

add_executable(traceflow-sim-demos ${CMAKE_CURRENT_SOURCE_DIR}/sim_demos_main.cc)
target_link_libraries(traceflow-sim-demos PRIVATE traceflow_sim_packing CLI11::CLI11 traceflow_warnings)
add_custom_command(TARGET traceflow-sim-demos POST_BUILD
  COMMAND ${CMAKE_COMMAND} -E copy_directory ${CMAKE_CURRENT_SOURCE_DIR}/assets
          $<TARGET_FILE_DIR:traceflow-sim-demos>/assets)
