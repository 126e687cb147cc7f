# The repository's layout rules (docs/architecture.md, "Layout rules"), as a ctest that runs
# in well under a second (no build needed):
#   1. nothing outside tests/ includes a header under tests/ (#include "tests/..."): the
#      production binaries (evaluator, policy server, bridge, bank server, anything
#      installed) and the benchmarks never build from test code;
#   2. no CMakeLists.txt or *.cmake outside tests/ points a target at the top-level tests/
#      folder (${PROJECT_SOURCE_DIR}/tests/..., add_subdirectory(tests/...));
#   3. no source file (C/C++, Python, protobuf, shell, CMake) outside test folders and bench/
#      passes 1,000 lines: a module that grows past that is split by concept.
#
#   cmake -DROOT=<repository root> -P tests/source_layout_check.cmake
#   cmake -DSELF_TEST=<scratch dir> -P tests/source_layout_check.cmake   # the rules catch a bad tree
cmake_minimum_required(VERSION 3.25)

set(TRACEFLOW_MAX_SOURCE_LINES 1000)

# Appends to `out_var` one line per broken rule in the tree under `root`.
function(traceflow_check_layout root out_var)
  set(problems "")
  file(GLOB top RELATIVE ${root} LIST_DIRECTORIES true ${root}/*)
  set(dirs "")
  foreach(entry IN LISTS top)
    # Not scanned: test code, VCS data and build trees (any folder with a CMakeCache.txt).
    if(entry STREQUAL "tests" OR entry MATCHES "^\\." OR NOT IS_DIRECTORY ${root}/${entry}
       OR EXISTS ${root}/${entry}/CMakeCache.txt OR entry MATCHES "^build")
      continue()
    endif()
    list(APPEND dirs ${entry})
  endforeach()

  set(files "")
  foreach(dir IN LISTS dirs)
    file(GLOB_RECURSE found RELATIVE ${root} ${root}/${dir}/*)
    list(APPEND files ${found})
  endforeach()
  file(GLOB root_files RELATIVE ${root} ${root}/*.txt ${root}/*.cmake)
  list(APPEND files ${root_files})

  foreach(f IN LISTS files)
    set(path ${root}/${f})
    if(f MATCHES "\\.(h|hh|hpp|inc|c|cc|cpp)$")
      file(STRINGS ${path} bad REGEX "^[ \t]*#[ \t]*include[ \t]*[\"<]tests/")
      foreach(line IN LISTS bad)
        string(STRIP "${line}" line)
        list(APPEND problems "${f}: ${line} (code outside tests/ must not include test code)")
      endforeach()
    endif()
    if(f MATCHES "(^|/)CMakeLists\\.txt$" OR f MATCHES "\\.cmake$")
      file(STRINGS ${path} bad REGEX
           "^[^#]*((PROJECT_SOURCE_DIR|CMAKE_SOURCE_DIR|TRACEFLOW_INCLUDE_ROOT|traceflow_SOURCE_DIR)}/tests/|add_subdirectory\\([ \t]*tests/)")
      foreach(line IN LISTS bad)
        string(STRIP "${line}" line)
        list(APPEND problems "${f}: ${line} (a target outside tests/ must not build from tests/)")
      endforeach()
    endif()
    if((f MATCHES "\\.(h|hh|hpp|inc|c|cc|cpp|py|proto|sh|cmake)$" OR f MATCHES "(^|/)CMakeLists\\.txt$")
       AND NOT f MATCHES "^bench/" AND NOT f MATCHES "(^|/)tests/")
      file(READ ${path} text)
      string(REGEX MATCHALL "\n" newlines "${text}")
      list(LENGTH newlines n)
      if(n GREATER TRACEFLOW_MAX_SOURCE_LINES)
        list(APPEND problems "${f}: ${n} lines (more than ${TRACEFLOW_MAX_SOURCE_LINES}: split it by concept)")
      endif()
    endif()
  endforeach()
  set(${out_var} "${problems}" PARENT_SCOPE)
endfunction()

if(DEFINED SELF_TEST)
  # A scratch tree breaking each rule once, plus files the rules must leave alone.
  set(t ${SELF_TEST}/source_layout_tree)
  file(REMOVE_RECURSE ${t})
  file(WRITE ${t}/client/eval/uses_test_code.cc "#include <vector>\n#include \"tests/support/temp_dir.h\"\n")
  file(WRITE ${t}/client/eval/fine.cc "// tests/support/temp_dir.h is named in a comment only\n#include \"sim/x.h\"\n")
  file(WRITE ${t}/client/bridge/CMakeLists.txt
       "# \${PROJECT_SOURCE_DIR}/tests/ in a comment\nadd_library(x \${TRACEFLOW_INCLUDE_ROOT}/tests/x.cc)\n")
  string(REPEAT "int x;\n" 1001 long)
  file(WRITE ${t}/bank/too_long.cc "${long}")
  string(REPEAT "int x;\n" 1000 at_limit)
  file(WRITE ${t}/bank/at_limit.cc "${at_limit}")
  file(WRITE ${t}/bench/long_bench.cc "${long}")
  file(WRITE ${t}/tests/bank/long_test.cc "#include \"tests/support/temp_dir.h\"\n${long}")
  traceflow_check_layout(${t} problems)
  set(want "client/eval/uses_test_code.cc" "client/bridge/CMakeLists.txt" "bank/too_long.cc")
  list(LENGTH problems n)
  list(LENGTH want n_want)
  set(ok TRUE)
  if(NOT n EQUAL n_want)
    set(ok FALSE)
  endif()
  foreach(w IN LISTS want)
    set(hit ${problems})
    list(FILTER hit INCLUDE REGEX "^${w}: ")
    if(NOT hit)
      set(ok FALSE)
    endif()
  endforeach()
  file(REMOVE_RECURSE ${t})
  if(NOT ok)
    list(JOIN problems "\n  " text)
    message(FATAL_ERROR "the layout check missed or over-reported a rule on its scratch tree; it found:\n  ${text}")
  endif()
  message(STATUS "layout check self-test: ${n} problems found, as planted")
  return()
endif()

if(NOT DEFINED ROOT)
  message(FATAL_ERROR "usage: cmake -DROOT=<repository root> -P source_layout_check.cmake")
endif()
traceflow_check_layout(${ROOT} problems)
if(problems)
  list(LENGTH problems n)
  list(JOIN problems "\n  " text)
  message(FATAL_ERROR "${n} layout rule(s) broken:\n  ${text}")
endif()
message(STATUS "layout rules hold under ${ROOT}")
