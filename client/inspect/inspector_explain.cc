// Explaining a recorded step (/banks/NAME/episodes/ID/explain?step=J): the retrieval that
// the step's recorded key gets now, stateless and as of the round the episode's session saw,
// beside the actions the robot executed from that step on.
#include <algorithm>
#include <cmath>
#include <set>

#include "client/inspect/html.h"
#include "client/inspect/inspector.h"
#include "client/inspect/page_parts.h"
#include "guidance/guidance_config.h"
#include "proto/tensor_codec.h"

namespace traceflow::inspect {

namespace {

// Windows drawn in the per-dimension charts (the tables list every window).
constexpr int kChartSuccess = 5;
constexpr int kChartFailure = 3;

struct DecodedWindows {
  std::vector<float> values;  // K × H × d
  std::int64_t count = 0, horizon = 0, dim = 0;
};

Result<DecodedWindows> Windows(const v1::WindowSet& set, std::int64_t action_dim, const std::string& what) {
  DecodedWindows w;
  if (!set.has_windows() || set.trace_id_size() == 0) return w;
  TF_ASSIGN_OR_RETURN(proto::DecodedTensor t, proto::DecodeTensor(set.windows(), what));
  if (t.shape.size() != 3 || t.shape[0] != set.trace_id_size() || t.shape[2] != action_dim ||
      set.similarity_size() != set.trace_id_size() || set.progress_size() != set.trace_id_size() ||
      set.anchor_step_size() != set.trace_id_size() || set.start_step_size() != set.trace_id_size()) {
    return Status::DataLoss(what + " do not match their descriptions");
  }
  w.values = std::move(t.values);
  w.count = t.shape[0];
  w.horizon = t.shape[1];
  w.dim = t.shape[2];
  return w;
}

// Root mean square difference between window i and the executed rows (the first `rows`,
// at most the window's own: a reply whose two sets had different horizons reads no further).
double Rms(const DecodedWindows& w, std::int64_t i, const std::vector<float>& executed, std::int64_t rows) {
  rows = std::min(rows, w.horizon);
  if (rows <= 0) return std::nan("");
  double sum = 0;
  for (std::int64_t h = 0; h < rows; ++h) {
    for (std::int64_t k = 0; k < w.dim; ++k) {
      const double diff = w.values[static_cast<std::size_t>((i * w.horizon + h) * w.dim + k)] -
                          executed[static_cast<std::size_t>(h * w.dim + k)];
      sum += diff * diff;
    }
  }
  return std::sqrt(sum / static_cast<double>(rows * w.dim));
}

// The success prior of the guidance (SPEC §2): w_i = softmax_i(temperature · a_i), by
// log-sum-exp.
std::vector<double> SuccessPrior(const v1::WindowSet& set, double temperature) {
  std::vector<double> w(static_cast<std::size_t>(set.similarity_size()));
  if (w.empty()) return w;
  double m = -INFINITY;
  for (float a : set.similarity()) m = std::max(m, temperature * a);
  double sum = 0;
  for (int i = 0; i < set.similarity_size(); ++i) sum += w[static_cast<std::size_t>(i)] = std::exp(temperature * set.similarity(i) - m);
  for (double& x : w) x /= sum;
  return w;
}

std::string WindowTable(const std::string& id, const v1::WindowSet& set, const DecodedWindows& w,
                        const std::vector<double>& weights, const std::vector<float>& executed, std::int64_t rows) {
  std::string s = "<table id=\"" + id + "\"><thead><tr><th scope=\"col\">#</th><th scope=\"col\">Trace</th>"
                  "<th scope=\"col\">Anchor step</th><th scope=\"col\">Window start</th><th scope=\"col\">Similarity</th>"
                  "<th scope=\"col\">Prior weight</th><th scope=\"col\">Progress</th>"
                  "<th scope=\"col\">RMS to executed</th></tr></thead><tbody>";
  for (int i = 0; i < set.trace_id_size(); ++i) {
    s += "<tr data-trace=\"" + Num(set.trace_id(i)) + "\"><td>" + Num(std::int64_t{i}) + "</td><td>" + Num(set.trace_id(i)) +
         "</td><td>" + Num(std::int64_t{set.anchor_step(i)}) + "</td><td>" + Num(std::int64_t{set.start_step(i)}) +
         "</td><td class=\"similarity\">" + Num(static_cast<double>(set.similarity(i)), 4) + "</td><td class=\"weight\">" +
         Num(weights[static_cast<std::size_t>(i)], 4) + "</td><td>" + Num(static_cast<double>(set.progress(i)), 3) +
         "</td><td>" + Num(Rms(w, i, executed, rows), 4) + "</td></tr>";
  }
  return s + "</tbody></table>";
}

}  // namespace

Response Inspector::Explain(const std::string& bank, std::string_view id_text, const Params& params) {
  const auto id = ParseInt(id_text, 1, INT64_MAX);
  if (!id) return ErrorPage(400, "Bad request", "An episode id is a positive integer.", bank);
  std::optional<std::int64_t> step, k_pos, k_neg, horizon;
  std::set<std::string> seen;
  for (const auto& [key, value] : params) {
    if (!seen.insert(key).second) return ErrorPage(400, "Bad request", "Parameter " + key + " given twice.", bank);
    std::optional<std::int64_t>* slot = key == "step" ? &step : key == "k_pos" ? &k_pos : key == "k_neg" ? &k_neg
                                        : key == "horizon" ? &horizon : nullptr;
    if (slot == nullptr) {
      return ErrorPage(400, "Bad request", "Unknown parameter " + key + " (step, k_pos, k_neg, horizon).", bank);
    }
    *slot = key == "step" ? ParseInt(value, 0, INT64_MAX) : ParseInt(value, key == "k_neg" ? 0 : 1, 256);
    if (!*slot) {
      return ErrorPage(400, "Bad request",
                       key == "step" ? std::string("step must be a step number (an integer >= 0).")
                                     : key + " must be an integer in [" + (key == "k_neg" ? "0" : "1") + ", 256].",
                       bank);
    }
  }
  if (!step) return ErrorPage(400, "Bad request", "Name the step to explain: ?step=J.", bank);

  Response failed;
  const std::optional<v1::GetEpisodeReply> got = EpisodeWithSteps(bank, *id, &failed);
  if (!got) return failed;
  const v1::Episode& e = got->episode();
  if (*step >= e.length()) {
    return ErrorPage(404, "Not found", "Episode " + std::to_string(*id) + " has " + std::to_string(e.length()) +
                                           " recorded steps: no step " + std::to_string(*step) + ".", bank);
  }
  auto keys = proto::DecodeTensor(got->keys(), "keys");
  auto actions = proto::DecodeTensor(got->actions(), "actions");
  if (!keys.ok() || !actions.ok() || keys->shape.size() != 2 || actions->shape.size() != 2 ||
      keys->shape[0] != e.length() || actions->shape[0] != e.length()) {
    return ErrorPage(502, "Bank server error", "GetEpisode returned steps of the wrong shape.", bank);
  }
  const std::int64_t kd = keys->shape[1], d = actions->shape[1];

  v1::GetInfoRequest info_request;
  info_request.set_bank(bank);
  auto info = reader_->GetInfo(info_request);
  if (!info.ok()) return CallFailed(info.status(), "GetInfo", bank);
  if (info->banks_size() != 1) return ErrorPage(404, "Not found", "No bank named " + bank + ".", bank);

  v1::RetrieveRequest retrieve;
  retrieve.set_bank(bank);
  const std::size_t j = static_cast<std::size_t>(*step);
  proto::EncodeTensor(keys->values.data() + j * static_cast<std::size_t>(kd), static_cast<std::size_t>(kd), {kd},
                      retrieve.mutable_token());
  retrieve.set_token_fingerprint(info->banks(0).head_fingerprint());
  if (k_pos) retrieve.set_k_pos(static_cast<std::uint32_t>(*k_pos));
  if (k_neg) retrieve.set_k_neg(static_cast<std::uint32_t>(*k_neg));
  if (horizon) retrieve.set_horizon(static_cast<std::uint32_t>(*horizon));
  retrieve.set_scope(v1::SCOPE_TASKS);
  retrieve.add_tasks(e.task());
  retrieve.set_as_of_round(e.collected_round());
  auto reply = reader_->Retrieve(retrieve);
  if (!reply.ok()) return CallFailed(reply.status(), "Retrieve", bank);
  auto success = Windows(reply->success(), d, "success windows");
  auto failure = Windows(reply->failure(), d, "failure windows");
  if (!success.ok() || !failure.ok()) {
    return ErrorPage(502, "Bank server error", (!success.ok() ? success.status() : failure.status()).ToString(), bank);
  }
  const std::int64_t H = std::max(success->horizon, failure->horizon);
  // The actions executed from the step on: as many of the horizon's rows as were recorded.
  const std::int64_t rows = std::min<std::int64_t>(H, e.length() - *step);
  std::vector<float> executed(actions->values.begin() + static_cast<std::ptrdiff_t>(j * static_cast<std::size_t>(d)),
                              actions->values.begin() + static_cast<std::ptrdiff_t>((j + static_cast<std::size_t>(rows)) *
                                                                                    static_cast<std::size_t>(d)));

  const double temperature = guidance::GuidanceConfig{}.temperature;
  const std::vector<double> w_pos = SuccessPrior(reply->success(), temperature);
  const std::vector<double> w_neg(static_cast<std::size_t>(reply->failure().trace_id_size()),
                                  reply->failure().trace_id_size() > 0 ? 1.0 / reply->failure().trace_id_size() : 0.0);
  double mean_similarity = 0, entropy = 0;
  for (std::size_t i = 0; i < w_pos.size(); ++i) {
    mean_similarity += w_pos[i] * reply->success().similarity(static_cast<int>(i));
    if (w_pos[i] > 0) entropy -= w_pos[i] * std::log(w_pos[i]);
  }

  const std::string base = "/banks/" + Escape(bank) + "/episodes/" + Num(*id);
  std::string s = "<p>Episode <a href=\"" + base + "\">" + Num(*id) + "</a> (task " + Escape(e.task()) + ", " +
                  std::string(StateName(e.state())) + "), step <span id=\"step\">" + Num(*step) + "</span> of " +
                  Num(e.length()) + ": its recorded key (" + Num(kd) + " floats) retrieved again, as of round " +
                  Num(reply->round()) + " (the round its session saw), over the task's traces.</p>";
  s += "<p class=\"note\">A stateless retrieval (docs/inspector.md): success windows start at the gate's matched "
       "anchors, not at a session's progress cursor, so a live query that had tracked its progress may have "
       "started them later in the same traces. Prior weights are the guidance's success prior softmax(" +
       Num(temperature, 1) + " \u00b7 similarity) (the default temperature) and a uniform failure prior. "
       "Windows and executed actions are in robot units.</p>";
  s += "<table id=\"diagnostics\"><tbody>";
  auto row = [](const std::string& name, const std::string& value, const std::string& cls) {
    return "<tr><th class=\"l\" scope=\"row\">" + name + "</th><td class=\"" + cls + "\">" + value + "</td></tr>";
  };
  s += row("Success windows", Num(success->count), "n-success") + row("Failure windows", Num(failure->count), "n-failure");
  s += row("Horizon H", Num(H), "horizon");
  s += row("Prior-weighted mean success similarity \u0101", w_pos.empty() ? "\u2014" : Num(mean_similarity, 4), "abar");
  s += row("Effective success windows exp(entropy)", w_pos.empty() ? "\u2014" : Num(std::exp(entropy), 2), "eff");
  s += row("Progress estimate", reply->has_progress_estimate() ? Num(static_cast<double>(reply->progress_estimate()), 3)
                                                                : "\u2014",
           "progress");
  s += row("Executed rows compared", Num(rows), "rows");
  s += row("Engine time", Num(static_cast<std::int64_t>(reply->compute_us())) + " \u00b5s", "compute");
  s += "</tbody></table>";

  s += "<h2>Success windows</h2>";
  s += success->count == 0 ? "<p id=\"no-success\">No success window.</p>"
                           : WindowTable("success", reply->success(), *success, w_pos, executed, rows);
  s += "<h2>Failure windows</h2>";
  s += failure->count == 0 ? "<p id=\"no-failure\">No failure window.</p>"
                           : WindowTable("failure", reply->failure(), *failure, w_neg, executed, rows);

  s += "<h2>Per action dimension</h2><p class=\"note\">The executed actions from step " + Num(*step) +
       " on, the best " + Num(std::int64_t{kChartSuccess}) + " success windows and the best " +
       Num(std::int64_t{kChartFailure}) + " failure windows, over the window's rows.</p>";
  for (std::int64_t k = 0; k < d; ++k) {
    std::vector<Series> series;
    Series ex{"executed", {}, {}};
    for (std::int64_t h = 0; h < rows; ++h) {
      ex.x.push_back(static_cast<double>(h));
      ex.y.push_back(executed[static_cast<std::size_t>(h * d + k)]);
    }
    series.push_back(std::move(ex));
    auto add = [&](const DecodedWindows& w, const v1::WindowSet& set, int most, const std::string& label) {
      for (std::int64_t i = 0; i < std::min<std::int64_t>(w.count, most); ++i) {
        Series sw{label + " " + std::to_string(i) + " (trace " + std::to_string(set.trace_id(static_cast<int>(i))) + ")",
                  {}, {}};
        for (std::int64_t h = 0; h < w.horizon; ++h) {
          sw.x.push_back(static_cast<double>(h));
          sw.y.push_back(w.values[static_cast<std::size_t>((i * w.horizon + h) * w.dim + k)]);
        }
        series.push_back(std::move(sw));
      }
    };
    add(*success, reply->success(), kChartSuccess, "success");
    add(*failure, reply->failure(), kChartFailure, "failure");
    ChartOptions c;
    c.title = "Action dimension " + std::to_string(k) + ": executed from step " + std::to_string(*step) +
              " and the retrieved windows";
    c.x_label = "row of the window";
    c.y_label = "action (robot units)";
    c.height = 220;
    s += "<figure class=\"dim-chart\">" + LineChart(series, c) + "<figcaption>" + Escape(c.title) + "</figcaption></figure>";
  }
  return {200, Page("Explain step " + std::to_string(*step) + " of episode " + std::to_string(*id), s, bank)};
}

}  // namespace traceflow::inspect
