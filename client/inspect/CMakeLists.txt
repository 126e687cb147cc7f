# tracebank-inspect (docs/inspector.md): a read-only web inspector of a bank, a client of
# the server's contract. The library traceflow_inspect holds the pages (pure, unit-tested);
# tracebank_inspect_main.cc the HTTP server (cpp-httplib, found by the top-level file).
add_library(traceflow_inspect bank_reader.cc bind_address.cc html.cc inspector.cc inspector_bank_pages.cc inspector_explain.cc page_parts.cc)
target_link_libraries(traceflow_inspect
  PUBLIC traceflow_client traceflow_proto_codec
  PRIVATE traceflow_warnings)

add_executable(tracebank-inspect tracebank_inspect_main.cc)
target_link_libraries(tracebank-inspect PRIVATE traceflow_inspect PkgConfig::CPPHTTPLIB CLI11::CLI11 traceflow_warnings)
