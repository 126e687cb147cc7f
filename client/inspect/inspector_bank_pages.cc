// The pages of one bank: its rounds (/banks/NAME), its episodes (/banks/NAME/episodes) and
// one episode (/banks/NAME/episodes/ID).
#include <algorithm>
#include <map>
#include <set>

#include "client/inspect/html.h"
#include "client/inspect/inspector.h"
#include "client/inspect/page_parts.h"
#include "proto/tensor_codec.h"

namespace traceflow::inspect {

namespace {

// Episodes collected under one round, by state, and the labeled ones' outcomes.
struct RoundEpisodes {
  std::int64_t by_state[5] = {0, 0, 0, 0, 0};  // indexed by v1::EpisodeState
  std::int64_t labeled = 0;                    // labeled, admitted or rejected, with a terminal bit
  std::int64_t successes = 0;
  std::int64_t truncated = 0;
};

std::string EpisodesLink(const std::string& bank, const std::string& state, std::int64_t round,
                         std::int64_t page = 1) {
  std::string q;
  if (!state.empty()) q += "state=" + state;
  if (round >= 0) q += std::string(q.empty() ? "" : "&amp;") + "round=" + std::to_string(round);
  if (page > 1) q += std::string(q.empty() ? "" : "&amp;") + "page=" + std::to_string(page);
  return "/banks/" + Escape(bank) + "/episodes" + (q.empty() ? "" : "?" + q);
}

// The recorded steps of an episode (GetEpisode): its executed actions per dimension over
// the step index, and links that explain a step's retrieval.
std::string RecordedSteps(const std::string& bank, const v1::Episode& e, const v1::GetEpisodeReply& got) {
  const std::string base = "/banks/" + Escape(bank) + "/episodes/" + Num(e.episode_id());
  std::string s = "<h2>Recorded steps</h2>";
  if (e.length() == 0) return s + "<p class=\"note\" id=\"no-steps\">No step was recorded.</p>";
  auto actions = proto::DecodeTensor(got.actions(), "actions");
  if (!actions.ok() || actions->shape.size() != 2 || actions->shape[0] != e.length()) {
    return s + "<p role=\"alert\">The recorded actions could not be read: " +
           Escape(actions.ok() ? std::string("their shape is not [length, action_dim]") : actions.status().ToString()) +
           "</p>";
  }
  const std::int64_t L = actions->shape[0], d = actions->shape[1];
  std::vector<Series> dims;
  for (std::int64_t k = 0; k < d; ++k) {
    Series a{"dim " + std::to_string(k), {}, {}};
    for (std::int64_t i = 0; i < L; ++i) {
      a.x.push_back(static_cast<double>(i));
      a.y.push_back(actions->values[static_cast<std::size_t>(i * d + k)]);
    }
    dims.push_back(std::move(a));
  }
  ChartOptions c;
  c.title = "Executed actions of episode " + std::to_string(e.episode_id()) + " per dimension over its steps";
  c.x_label = "step";
  c.y_label = "action (robot units)";
  s += "<p>" + Num(L) + " steps recorded, " + Num(d) + " action dimensions" +
       (got.has_gripper() ? ", with gripper values" : "") + (got.has_head_inputs() ? ", with head inputs" : "") + ".</p>";
  s += "<figure id=\"steps-chart\">" + LineChart(dims, c) + "<figcaption>" + Escape(c.title) + "</figcaption></figure>";
  // Explain: a few evenly spaced steps, and any step through the form.
  s += "<h3>Explain a step's retrieval</h3><nav aria-label=\"Explain a step\"><p id=\"explain-links\">";
  const std::int64_t n = std::min<std::int64_t>(L, 8);
  std::int64_t last = -1;
  for (std::int64_t i = 0; i < n; ++i) {
    const std::int64_t step = n == 1 ? 0 : i * (L - 1) / (n - 1);
    if (step == last) continue;
    last = step;
    s += "<a href=\"" + base + "/explain?step=" + Num(step) + "\">step " + Num(step) + "</a> ";
  }
  s += "</p></nav><form method=\"get\" action=\"" + base + "/explain\"><label>Step <input name=\"step\" "
       "inputmode=\"numeric\" size=\"6\" value=\"0\"></label><button type=\"submit\">Explain</button></form>";
  return s;
}

std::string Outcome(const v1::Episode& e) {
  if (!e.has_success()) return "\u2014";
  return e.success() ? "success" : "failure";
}

}  // namespace

Response Inspector::Rounds(const std::string& bank) {
  v1::GetInfoRequest info_request;
  info_request.set_bank(bank);
  auto info = reader_->GetInfo(info_request);
  if (!info.ok()) return CallFailed(info.status(), "GetInfo", bank);
  if (info->banks_size() != 1) return ErrorPage(404, "Not found", "No bank named " + bank + ".");
  const v1::BankInfo& b = info->banks(0);
  // Counts only: the server groups the episodes (no list crosses the wire).
  v1::ListEpisodesRequest list_request;
  list_request.set_bank(bank);
  list_request.set_limit(0);
  list_request.set_counts(true);
  auto episodes = reader_->ListEpisodes(list_request);
  if (!episodes.ok()) return CallFailed(episodes.status(), "ListEpisodes", bank);

  std::map<std::int64_t, RoundEpisodes> by_round;
  for (const v1::RoundInfo& r : b.rounds()) by_round[r.round()];
  for (const v1::EpisodeCount& c : episodes->counts()) {
    RoundEpisodes& r = by_round[c.collected_round()];
    const int state = std::clamp(static_cast<int>(c.state()), 0, 4);
    r.by_state[state] += c.count();
    if (c.truncated()) r.truncated += c.count();
    if (state != v1::EPISODE_STATE_RECORDING && state != v1::EPISODE_STATE_UNSPECIFIED && c.has_success()) {
      r.labeled += c.count();
      if (c.success()) r.successes += c.count();
    }
  }

  std::string s = "<p>Key dimension " + Num(std::int64_t{b.key_dim()}) + ", action dimension " +
                  Num(std::int64_t{b.action_dim()}) + ", anchor stride " + Num(std::int64_t{b.anchor_stride()}) +
                  "; head " + ShortFingerprint(b.head_fingerprint()) + "; latest round " + Num(b.latest_round()) +
                  ", new sessions see " +
                  (b.has_pinned_round() ? "the pinned round " + Num(b.pinned_round()) : std::string("the latest round")) +
                  "; " + Num(episodes->total()) + " episodes recorded.</p>";
  s += "<h2>Traces per round</h2><table id=\"rounds\"><thead><tr><th scope=\"col\">Round</th>"
       "<th class=\"l\" scope=\"col\">Committed</th><th scope=\"col\">Success traces</th>"
       "<th scope=\"col\">Failure traces</th></tr></thead><tbody>";
  for (const v1::RoundInfo& r : b.rounds()) {
    s += "<tr data-round=\"" + Num(r.round()) + "\"><td>" + Num(r.round()) + "</td><td class=\"l\">" +
         UnixTime(r.created_unix_s()) + "</td><td class=\"ts\">" + Num(r.traces().success()) + "</td><td class=\"tf\">" +
         Num(r.traces().failure()) + "</td></tr>";
  }
  s += "</tbody></table>";

  s += "<h2>Task success rate of the episodes collected under each round</h2>"
       "<p class=\"note\">Labeled, admitted and rejected episodes whose session saw round r: successes / labeled, "
       "with a 95 % Wilson interval.</p>";
  std::vector<IntervalPoint> points;
  s += "<table id=\"tsr\"><thead><tr><th scope=\"col\">Collected round</th><th scope=\"col\">Labeled</th>"
       "<th scope=\"col\">Successes</th><th scope=\"col\">TSR</th><th scope=\"col\">95 % low</th>"
       "<th scope=\"col\">95 % high</th></tr></thead><tbody>";
  for (const auto& [round, r] : by_round) {
    const auto w = WilsonInterval(r.successes, r.labeled);
    s += "<tr data-round=\"" + Num(round) + "\"><td>" + Num(round) + "</td><td class=\"labeled\">" + Num(r.labeled) +
         "</td><td class=\"successes\">" + Num(r.successes) + "</td><td class=\"tsr\">" +
         (w ? Num(w->rate, 3) : "\u2014") + "</td><td>" + (w ? Num(w->low, 3) : "\u2014") + "</td><td>" +
         (w ? Num(w->high, 3) : "\u2014") + "</td></tr>";
    if (w) points.push_back({static_cast<double>(round), w->rate, w->low, w->high, "round " + std::to_string(round)});
  }
  s += "</tbody></table>";
  ChartOptions chart;
  chart.title = "Task success rate per collected round of bank " + bank + ", 95 % Wilson intervals";
  chart.x_label = "collected round";
  chart.y_label = "TSR";
  chart.integer_x = true;
  s += "<figure>" + IntervalChart(points, chart) + "<figcaption>" + Escape(chart.title) + "</figcaption></figure>";

  s += "<h2>Episodes by state per collected round</h2><table id=\"states\"><thead><tr><th scope=\"col\">Collected round</th>"
       "<th scope=\"col\">Recording</th><th scope=\"col\">Labeled</th><th scope=\"col\">Admitted</th>"
       "<th scope=\"col\">Rejected</th><th scope=\"col\">Truncated</th></tr></thead><tbody>";
  for (const auto& [round, r] : by_round) {
    s += "<tr data-round=\"" + Num(round) + "\"><td>" + Num(round) + "</td>";
    for (int st = 1; st <= 4; ++st) {
      const auto state = static_cast<v1::EpisodeState>(st);
      s += "<td class=\"" + std::string(StateName(state)) + "\"><a href=\"" +
           EpisodesLink(bank, std::string(StateName(state)), round) + "\">" + Num(r.by_state[st]) + "</a></td>";
    }
    s += "<td>" + Num(r.truncated) + "</td></tr>";
  }
  s += "</tbody></table>";
  return {200, Page("Bank " + bank + ": rounds", s, bank)};
}

Response Inspector::Episodes(const std::string& bank, const Params& params) {
  std::string state_text, round_text, page_text;
  std::set<std::string> seen;
  for (const auto& [key, value] : params) {
    if (!seen.insert(key).second) return ErrorPage(400, "Bad request", "Parameter " + key + " given twice.", bank);
    if (key == "state") state_text = value;
    else if (key == "round") round_text = value;
    else if (key == "page") page_text = value;
    else return ErrorPage(400, "Bad request", "Unknown parameter " + key + " (state, round, page).", bank);
  }
  v1::ListEpisodesRequest request;
  request.set_bank(bank);
  if (!state_text.empty()) {
    const auto state = ParseStateName(state_text);
    if (!state) return ErrorPage(400, "Bad request", "state must be recording, labeled, admitted or rejected.", bank);
    request.add_states(*state);
  }
  std::int64_t round = -1;
  if (!round_text.empty()) {
    const auto r = ParseInt(round_text, 0, std::int64_t{1} << 53);
    if (!r) return ErrorPage(400, "Bad request", "round must be a round number (an integer >= 0).", bank);
    round = *r;
    request.set_collected_round(round);
  }
  std::int64_t page = 1;
  if (!page_text.empty()) {
    const auto p = ParseInt(page_text, 1, std::int64_t{1} << 40);
    if (!p) return ErrorPage(400, "Bad request", "page must be an integer >= 1.", bank);
    page = *p;
  }
  // One page from the server (offset and limit), with the number of matches.
  if (page > (std::int64_t{1} << 62) / options_.page_size) {
    return ErrorPage(404, "Not found", "No page " + std::to_string(page) + " of these episodes.", bank);
  }
  request.set_offset(static_cast<std::uint64_t>((page - 1) * options_.page_size));
  request.set_limit(static_cast<std::uint64_t>(options_.page_size));
  auto episodes = reader_->ListEpisodes(request);
  if (!episodes.ok()) return CallFailed(episodes.status(), "ListEpisodes", bank);
  const auto span = Paginate(episodes->total(), options_.page_size, page);
  if (!span) return ErrorPage(404, "Not found", "No page " + std::to_string(page) + " of these episodes.", bank);

  std::string s = "<form method=\"get\" action=\"/banks/" + Escape(bank) + "/episodes\">"
                  "<label>State <select name=\"state\"><option value=\"\">any</option>";
  for (int st = 1; st <= 4; ++st) {
    const std::string name(StateName(static_cast<v1::EpisodeState>(st)));
    s += "<option value=\"" + name + "\"" + (name == state_text ? " selected" : "") + ">" + name + "</option>";
  }
  s += "</select></label><label>Collected round <input name=\"round\" inputmode=\"numeric\" size=\"6\" value=\"" +
       (round >= 0 ? Num(round) : std::string()) + "\"></label><button type=\"submit\">Filter</button></form>";
  s += "<p id=\"summary\"><span id=\"count\">" + Num(episodes->total()) + "</span> episodes" +
       (state_text.empty() ? "" : ", state " + Escape(state_text)) +
       (round >= 0 ? ", collected under round " + Num(round) : std::string()) + "; page <span id=\"page\">" +
       Num(span->page) + "</span> of <span id=\"pages\">" + Num(span->pages) + "</span>.</p>";
  s += "<table id=\"episodes\"><thead><tr><th scope=\"col\">Episode</th><th class=\"l\" scope=\"col\">Task</th>"
       "<th class=\"l\" scope=\"col\">State</th><th class=\"l\" scope=\"col\">Label</th><th scope=\"col\">Length</th>"
       "<th scope=\"col\">Collected round</th><th scope=\"col\">Decided round</th><th scope=\"col\">Trace</th>"
       "<th class=\"l\" scope=\"col\">Truncated</th></tr></thead><tbody>";
  for (const v1::Episode& e : episodes->episodes()) {
    s += "<tr data-episode=\"" + Num(e.episode_id()) + "\"><td><a href=\"/banks/" + Escape(bank) + "/episodes/" +
         Num(e.episode_id()) + "\">" + Num(e.episode_id()) + "</a></td><td class=\"l\">" + Escape(e.task()) +
         "</td><td class=\"l state\">" + std::string(StateName(e.state())) + "</td><td class=\"l\">" + Outcome(e) +
         "</td><td>" + Num(e.length()) + "</td><td>" + Num(e.collected_round()) + "</td><td>" +
         (e.has_decided_round() ? Num(e.decided_round()) : "\u2014") + "</td><td>" +
         (e.trace_id() != 0 ? Num(e.trace_id()) : "\u2014") + "</td><td class=\"l\">" +
         (e.truncated() ? "yes" : "no") + "</td></tr>";
  }
  s += "</tbody></table><nav aria-label=\"Pages of episodes\"><p>";
  if (span->page > 1) s += "<a rel=\"prev\" href=\"" + EpisodesLink(bank, state_text, round, span->page - 1) + "\">Previous page</a> ";
  if (span->page < span->pages) s += "<a rel=\"next\" href=\"" + EpisodesLink(bank, state_text, round, span->page + 1) + "\">Next page</a>";
  s += "</p></nav>";
  return {200, Page("Bank " + bank + ": episodes", s, bank)};
}

std::optional<v1::GetEpisodeReply> Inspector::EpisodeWithSteps(const std::string& bank, std::int64_t id,
                                                               Response* failed) {
  v1::GetEpisodeRequest request;
  request.set_episode_id(id);
  request.set_bank(bank);
  request.set_steps(true);
  auto got = reader_->GetEpisode(request);
  if (got.ok()) return std::move(got).value();
  *failed = got.status().code() == StatusCode::kNotFound
                ? ErrorPage(404, "Not found", "Bank " + bank + " has no episode " + std::to_string(id) + ".", bank)
                : CallFailed(got.status(), "GetEpisode", bank);
  return std::nullopt;
}

Response Inspector::Episode(const std::string& bank, std::string_view id_text) {
  const auto id = ParseInt(id_text, 1, INT64_MAX);
  if (!id) return ErrorPage(400, "Bad request", "An episode id is a positive integer.", bank);
  Response failed;
  const std::optional<v1::GetEpisodeReply> got = EpisodeWithSteps(bank, *id, &failed);
  if (!got) return failed;
  const v1::Episode& e = got->episode();

  auto row = [](const std::string& name, const std::string& value) {
    return "<tr><th class=\"l\" scope=\"row\">" + Escape(name) + "</th><td class=\"l\">" + value + "</td></tr>";
  };
  std::string s = "<table id=\"episode\"><tbody>";
  s += row("Task", Escape(e.task())) + row("State", std::string(StateName(e.state())) + (e.unfinished() ? " (unfinished: its session is gone)" : ""));
  s += row("Label", Outcome(e)) + row("Length", Num(e.length()) + " steps");
  if (e.has_executed_steps()) s += row("Executed steps", Num(e.executed_steps()));
  s += row("Collected round", Num(e.collected_round()));
  s += row("Decided round", e.has_decided_round() ? Num(e.decided_round()) : "\u2014");
  s += row("Trace", e.trace_id() != 0 ? Num(e.trace_id()) : "\u2014");
  if (!e.reason().empty()) s += row("Rejected because", Escape(e.reason()));
  s += row("Truncated", e.truncated() ? "yes" + (e.truncated_reason().empty() ? std::string() : ": " + Escape(e.truncated_reason())) : "no");
  s += row("Created", UnixTime(e.created_unix_s())) + row("Updated", UnixTime(e.updated_unix_s()));
  s += "</tbody></table><h2>Metadata</h2><pre id=\"metadata\">" +
       Escape(e.metadata_json().empty() ? "{}" : e.metadata_json()) + "</pre>";

  s += RecordedSteps(bank, e, *got);
  if (e.trace_id() == 0) return {200, Page("Episode " + std::to_string(*id) + " of bank " + bank, s, bank)};
  v1::ExportTracesRequest export_request;
  export_request.set_bank(bank);
  export_request.add_trace_ids(e.trace_id());
  auto exported = reader_->ExportTraces(export_request);
  if (!exported.ok()) return CallFailed(exported.status(), "ExportTraces", bank);
  if (exported->traces_size() != 1) return ErrorPage(502, "Bank server error", "ExportTraces returned no trace.", bank);
  const v1::StoredTrace& t = exported->traces(0);
  auto progress = proto::DecodeTensor(t.trace().progress(), "progress");
  auto actions = proto::DecodeTensor(t.trace().actions(), "actions");
  s += "<h2>Trace " + Num(t.trace_id()) + " (round " + Num(t.round()) + ")</h2>";
  if (!progress.ok() || !actions.ok() || actions->shape.size() != 2 || progress->shape.size() != 1 ||
      progress->shape[0] != actions->shape[0]) {
    s += "<p role=\"alert\">The exported trace's progress or actions could not be read: " +
         Escape(!progress.ok() ? progress.status().ToString() : !actions.ok() ? actions.status().ToString() : "shapes differ") +
         "</p>";
    return {200, Page("Episode " + std::to_string(*id) + " of bank " + bank, s, bank)};
  }
  const std::int64_t L = actions->shape[0], d = actions->shape[1];
  Series clock{"progress", {}, {}};
  for (std::int64_t i = 0; i < L; ++i) {
    clock.x.push_back(static_cast<double>(i));
    clock.y.push_back(progress->values[static_cast<std::size_t>(i)]);
  }
  ChartOptions c1;
  c1.title = "Aligned progress of trace " + std::to_string(t.trace_id()) + " per step";
  c1.x_label = "step";
  c1.y_label = "progress";
  c1.y_min = 0.0;
  c1.y_max = 1.0;
  s += "<p>" + Num(L) + " steps, " + Num(d) + " action dimensions.</p>";
  s += "<figure id=\"progress-chart\">" + LineChart({clock}, c1) + "<figcaption>" + Escape(c1.title) + "</figcaption></figure>";
  std::vector<Series> dims;
  for (std::int64_t k = 0; k < d; ++k) {
    Series a{"dim " + std::to_string(k), clock.y, {}};
    for (std::int64_t i = 0; i < L; ++i) a.y.push_back(actions->values[static_cast<std::size_t>(i * d + k)]);
    dims.push_back(std::move(a));
  }
  ChartOptions c2;
  c2.title = "Actions of trace " + std::to_string(t.trace_id()) + " per dimension over the progress clock";
  c2.x_label = "progress";
  c2.y_label = "action (robot units)";
  s += "<figure id=\"actions-chart\">" + LineChart(dims, c2) + "<figcaption>" + Escape(c2.title) + "</figcaption></figure>";
  return {200, Page("Episode " + std::to_string(*id) + " of bank " + bank, s, bank)};
}

}  // namespace traceflow::inspect
