# The TraceBank engine: SQLite or PostgreSQL store, Similarity Gate, progress tracker, retrieval head.
# No networking: the server, the CLI and the tests all use this same library.
file(GLOB TRACEFLOW_BANK_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cc)
add_library(traceflow_bank ${TRACEFLOW_BANK_SOURCES})
target_link_libraries(traceflow_bank
  PUBLIC traceflow_common Eigen3::Eigen
  PRIVATE traceflow_warnings SQLite::SQLite3 PostgreSQL::PostgreSQL nlohmann_json::nlohmann_json OpenSSL::Crypto
          spdlog::spdlog Threads::Threads)
# The bf16 screen's kernel may fuse multiply-add (its error bound allows any rounding order);
# the exact kernel in gate_exact.cc must not, so the flag is set on this file alone.
set_source_files_properties(${CMAKE_CURRENT_SOURCE_DIR}/gate_screen.cc PROPERTIES COMPILE_OPTIONS -ffp-contract=fast)
# The exact kernel (gate_exact.cc) must give the same bits in every clone and for every
# batch size: no multiply-add may be fused there, whatever the target (AVX-512F has FMA).
# The search and the gate's bounds (similarity_gate*.cc) keep the flag they always had.
set_source_files_properties(${CMAKE_CURRENT_SOURCE_DIR}/gate_exact.cc ${CMAKE_CURRENT_SOURCE_DIR}/similarity_gate.cc
                            ${CMAKE_CURRENT_SOURCE_DIR}/similarity_gate_search.cc PROPERTIES COMPILE_OPTIONS -ffp-contract=off)
