// The routing, the shared layout, the error pages, and the / and /live pages. The bank's
// own pages (rounds, episodes, one episode) are in inspector_bank_pages.cc.
#include "client/inspect/inspector.h"

#include <algorithm>
#include <map>

#include "client/inspect/html.h"
#include "client/inspect/page_parts.h"

namespace traceflow::inspect {

Inspector::Inspector(BankReader* reader, InspectorOptions options)
    : reader_(reader), options_(std::move(options)) {
  if (options_.page_size < 1) options_.page_size = 50;
}

namespace {

std::vector<std::string_view> Segments(std::string_view path) {
  std::vector<std::string_view> out;
  if (path.empty() || path[0] != '/') return out;
  path.remove_prefix(1);
  if (path.empty()) return out;
  while (true) {
    const auto slash = path.find('/');
    out.push_back(path.substr(0, slash));
    if (slash == std::string_view::npos) break;
    path.remove_prefix(slash + 1);
  }
  return out;
}

constexpr const char* kStyle =
    "body{font-family:system-ui,sans-serif;margin:0;color:#1a1a1a;background:#fafafa}"
    "header{background:#17324d;padding:.5rem 1rem}header nav a{color:#fff;margin-right:1.2rem;"
    "text-decoration:none;font-weight:600}header nav a:hover{text-decoration:underline}"
    "a:focus{outline:3px solid #f5a623;outline-offset:2px}main{padding:1rem 1.5rem}"
    "h1{font-size:1.5rem}h2{font-size:1.15rem;margin-top:1.6rem}"
    "table{border-collapse:collapse;margin:.5rem 0;background:#fff}th,td{border:1px solid #ccc;"
    "padding:.25rem .6rem;text-align:right}th{background:#eef2f6}td.l,th.l{text-align:left}"
    "pre{background:#fff;border:1px solid #ccc;padding:.5rem;overflow:auto}"
    "footer{color:#555;font-size:.85rem;padding:1rem 1.5rem}.note{color:#555}"
    "form label{margin-right:.8rem}";

}  // namespace

std::string Inspector::Page(const std::string& title, const std::string& body, const std::string& bank,
                            bool refresh) const {
  std::string s = "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">";
  if (refresh) s += "<meta http-equiv=\"refresh\" content=\"2\">";
  // No favicon request (a 404 the browser would log as an error).
  s += "<link rel=\"icon\" href=\"data:,\">";
  s += "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">";
  s += "<title>" + Escape(title) + " \u2014 tracebank-inspect</title><style>" + kStyle + "</style></head><body>";
  s += "<header><nav aria-label=\"Pages\"><a href=\"/\">Banks</a><a href=\"/live\">Live</a>";
  if (!bank.empty()) {
    s += "<a href=\"/banks/" + Escape(bank) + "\">Rounds of " + Escape(bank) + "</a>";
    s += "<a href=\"/banks/" + Escape(bank) + "/episodes\">Episodes of " + Escape(bank) + "</a>";
  }
  s += "</nav></header><main><h1>" + Escape(title) + "</h1>" + body + "</main>";
  s += "<footer>tracebank-inspect: a read-only view of the bank server " + Escape(options_.server_label) +
       " (GetInfo, GetStats, ListEpisodes, GetEpisode, ExportTraces, Retrieve without a session).</footer></body></html>\n";
  return s;
}

Response Inspector::ErrorPage(int status, const std::string& title, const std::string& detail,
                              const std::string& bank) {
  return {status, Page(title, "<p role=\"alert\">" + Escape(detail) + "</p><p><a href=\"/\">Back to the banks</a></p>",
                       bank)};
}

Response Inspector::CallFailed(const Status& status, std::string_view what, const std::string& bank) {
  const std::string detail = std::string(what) + ": " + status.ToString();
  switch (status.code()) {
    case StatusCode::kUnavailable:
    case StatusCode::kDeadlineExceeded:
      return ErrorPage(503, "Bank server unavailable",
                       "The bank server " + options_.server_label + " is down or not answering. " + detail);
    case StatusCode::kNotFound: return ErrorPage(404, "Not found", detail, "");
    case StatusCode::kInvalidArgument: return ErrorPage(400, "Bad request", detail, bank);
    default: return ErrorPage(502, "Bank server error", detail, bank);
  }
}

Response Inspector::Handle(std::string_view method, std::string_view path, const Params& params) {
  if (method != "GET" && method != "HEAD") {
    return ErrorPage(405, "Method not allowed", "The inspector is read-only: only GET and HEAD are served.");
  }
  const auto seg = Segments(path);
  auto no_params = [&]() { return params.empty(); };
  if (path == "/") {
    if (!no_params()) return ErrorPage(400, "Bad request", "This page takes no query parameters.");
    return Banks();
  }
  if (seg.size() == 1 && seg[0] == "live") {
    if (!no_params()) return ErrorPage(400, "Bad request", "This page takes no query parameters.");
    return Live();
  }
  if (seg.size() >= 2 && seg.size() <= 5 && seg[0] == "banks") {
    if (!ValidBankName(seg[1])) {
      return ErrorPage(400, "Bad request", "Not a bank name: 1-128 characters of [A-Za-z0-9_.-], "
                                           "starting with a letter or digit.");
    }
    const std::string bank(seg[1]);
    if (seg.size() == 2) {
      if (!no_params()) return ErrorPage(400, "Bad request", "This page takes no query parameters.", bank);
      return Rounds(bank);
    }
    if (seg[2] == "episodes") {
      if (seg.size() == 3) return Episodes(bank, params);
      if (seg.size() == 5) {
        if (seg[4] != "explain") return ErrorPage(404, "Not found", "No page at this address.");
        return Explain(bank, seg[3], params);
      }
      if (!no_params()) return ErrorPage(400, "Bad request", "This page takes no query parameters.", bank);
      return Episode(bank, seg[3]);
    }
  }
  return ErrorPage(404, "Not found", "No page at this address.");
}

Response Inspector::Banks() {
  auto info = reader_->GetInfo(v1::GetInfoRequest());
  if (!info.ok()) return CallFailed(info.status(), "GetInfo");
  std::string b = "<p>Server version " + Escape(info->server_version()) + ", " + Num(std::int64_t{info->banks_size()}) +
                  " bank(s).</p>";
  b += "<table id=\"banks\"><thead><tr><th class=\"l\" scope=\"col\">Bank</th><th class=\"l\" scope=\"col\">Head</th>"
       "<th scope=\"col\">Latest round</th><th scope=\"col\">Pinned round</th><th class=\"l\" scope=\"col\">Forked from</th>"
       "<th scope=\"col\">Success traces</th><th scope=\"col\">Failure traces</th><th scope=\"col\">Success anchors</th>"
       "<th scope=\"col\">Failure anchors</th><th scope=\"col\">Truncated episodes</th></tr></thead><tbody>";
  for (const v1::BankInfo& bank : info->banks()) {
    b += "<tr data-bank=\"" + Escape(bank.name()) + "\"><td class=\"l\"><a href=\"/banks/" + Escape(bank.name()) + "\">" +
         Escape(bank.name()) + "</a></td>";
    b += "<td class=\"l\">" + ShortFingerprint(bank.head_fingerprint()) + "</td>";
    b += "<td class=\"latest\">" + Num(bank.latest_round()) + "</td>";
    b += "<td class=\"pinned\">" + (bank.has_pinned_round() ? Num(bank.pinned_round()) : std::string("latest")) + "</td>";
    b += "<td class=\"l\">" + (bank.parent().empty() ? std::string("\u2014")
                                                      : Escape(bank.parent()) + " at round " + Num(bank.fork_round())) +
         "</td>";
    b += "<td class=\"ts\">" + Num(bank.traces().success()) + "</td><td class=\"tf\">" + Num(bank.traces().failure()) +
         "</td><td class=\"as\">" + Num(bank.anchors().success()) + "</td><td class=\"af\">" +
         Num(bank.anchors().failure()) + "</td><td class=\"trunc\">" + Num(bank.truncated_episodes()) + "</td></tr>";
  }
  b += "</tbody></table>";
  return {200, Page("Banks", b)};
}

Response Inspector::Live() {
  auto stats = reader_->GetStats();
  if (!stats.ok()) return CallFailed(stats.status(), "GetStats");
  const auto now = std::chrono::steady_clock::now();
  Sample current{now, {}, true};
  for (const v1::MethodStats& m : stats->methods()) current.requests.emplace_back(m.method(), m.requests());
  Sample previous;
  {
    std::lock_guard<std::mutex> lock(live_mu_);
    previous = previous_;
    previous_ = current;
  }
  const double dt = previous.valid ? std::chrono::duration<double>(now - previous.at).count() : 0.0;
  auto rate = [&](const std::string& method, std::uint64_t requests) -> std::string {
    if (!(dt > 0)) return "\u2014";
    for (const auto& [name, before] : previous.requests) {
      if (name == method) return requests >= before ? Num(static_cast<double>(requests - before) / dt, 2) : "\u2014";
    }
    return Num(static_cast<double>(requests) / dt, 2);
  };

  std::string b = "<p>Refreshes every 2 s. Uptime <span id=\"uptime\">" + Num(static_cast<std::int64_t>(stats->uptime_s())) +
                  "</span> s; open sessions <span id=\"open-sessions\">" + Num(stats->open_sessions()) +
                  "</span>; late reads <span id=\"late-reads\">" + Num(static_cast<std::int64_t>(stats->late_reads())) +
                  "</span>; malformed requests " + Num(static_cast<std::int64_t>(stats->malformed_requests())) +
                  "; gate searches " + Num(static_cast<std::int64_t>(stats->searches())) + " in " +
                  Num(static_cast<std::int64_t>(stats->search_passes())) + " passes (" +
                  Num(static_cast<std::int64_t>(stats->batched_searches())) + " batched, largest batch " +
                  Num(static_cast<std::int64_t>(stats->largest_batch())) + ").</p>";
  b += "<p class=\"note\">" +
       (previous.valid ? "Request rates over the " + Num(dt, 1) + " s since the previous view of this page."
                       : std::string("Request rates appear from the second view of this page on.")) +
       "</p>";
  b += "<h2>Methods</h2><table id=\"methods\"><thead><tr><th class=\"l\" scope=\"col\">Method</th>"
       "<th scope=\"col\">Requests</th><th scope=\"col\">Requests/s</th><th scope=\"col\">p50 ms</th>"
       "<th scope=\"col\">p90 ms</th><th scope=\"col\">p99 ms</th><th scope=\"col\">max ms</th>"
       "<th class=\"l\" scope=\"col\">Errors by code</th></tr></thead><tbody>";
  for (const v1::MethodStats& m : stats->methods()) {
    std::map<std::string, std::uint64_t> errors(m.errors_by_code().begin(), m.errors_by_code().end());
    std::string errs;
    for (const auto& [code, n] : errors) errs += (errs.empty() ? "" : ", ") + Escape(code) + " " + Num(static_cast<std::int64_t>(n));
    b += "<tr data-method=\"" + Escape(m.method()) + "\"><td class=\"l\">" + Escape(m.method()) + "</td><td class=\"req\">" +
         Num(static_cast<std::int64_t>(m.requests())) + "</td><td>" + rate(m.method(), m.requests()) + "</td><td>" +
         Num(m.p50_ms(), 3) + "</td><td>" + Num(m.p90_ms(), 3) + "</td><td>" + Num(m.p99_ms(), 3) + "</td><td>" +
         Num(m.max_ms(), 3) + "</td><td class=\"l\">" + (errs.empty() ? std::string("none") : errs) + "</td></tr>";
  }
  b += "</tbody></table><h2>Stages</h2><table id=\"stages\"><thead><tr><th class=\"l\" scope=\"col\">Stage</th>"
       "<th scope=\"col\">Count</th><th scope=\"col\">mean ms</th><th scope=\"col\">p50 ms</th><th scope=\"col\">p90 ms</th>"
       "<th scope=\"col\">p99 ms</th><th scope=\"col\">max ms</th><th scope=\"col\">total ms</th></tr></thead><tbody>";
  for (const v1::StageStats& s : stats->stages()) {
    b += "<tr><td class=\"l\">" + Escape(s.stage()) + "</td><td>" + Num(static_cast<std::int64_t>(s.count())) + "</td><td>" +
         Num(s.mean_ms(), 3) + "</td><td>" + Num(s.p50_ms(), 3) + "</td><td>" + Num(s.p90_ms(), 3) + "</td><td>" +
         Num(s.p99_ms(), 3) + "</td><td>" + Num(s.max_ms(), 3) + "</td><td>" + Num(s.total_ms(), 1) + "</td></tr>";
  }
  b += "</tbody></table>";
  return {200, Page("Live server statistics", b, "", /*refresh=*/true)};
}

}  // namespace traceflow::inspect
