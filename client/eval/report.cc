// The evaluator's outputs (docs/evaluation.md): the Table III-style text table and the
// result files (CSV, JSON, rounds, gnuplot PNG). Declared in evaluation.h.
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <sstream>

#include <nlohmann/json.hpp>

#include "client/eval/evaluation.h"
#include "client/eval/mcnemar.h"
#include "common/process/child_process.h"

namespace traceflow::eval {
namespace {

// "k/n pp.p% [lo,hi]" with the 95 % Wilson interval in percent.
std::string RateCell(int k, int n) {
  const Interval ci = WilsonInterval(k, n);
  char buf[96];
  std::snprintf(buf, sizeof buf, "%d/%d %5.1f%% [%.1f,%.1f]", k, n, n > 0 ? 100.0 * k / n : 0.0,
                100.0 * ci.low, 100.0 * ci.high);
  return buf;
}

std::string PValue(double p) {
  char buf[32];
  if (p < 1e-4) {
    std::snprintf(buf, sizeof buf, "%.1e", p);
  } else {
    std::snprintf(buf, sizeof buf, "%.4f", p);
  }
  return buf;
}

std::string CsvEscape(const std::string& s) {
  if (s.find_first_of(",\"\n") == std::string::npos) return s;
  std::string out = "\"";
  for (char c : s) out += c == '"' ? std::string("\"\"") : std::string(1, c);
  return out + "\"";
}

std::string ArmKindName(ArmKind kind) {
  switch (kind) {
    case ArmKind::kBase:
      return "base";
    case ArmKind::kTraceFlow:
      return "traceflow";
    case ArmKind::kStacking:
      return "stacking";
  }
  return "unknown";
}

double MsPerQuery(const ArmResult& r) {
  return r.chunk_queries > 0 ? 1e3 * r.query_seconds / static_cast<double>(r.chunk_queries) : 0.0;
}

std::string SeedsText(const EvalReport& report) {
  const std::vector<std::uint64_t>& s = report.run_seeds;
  if (s.empty()) return std::to_string(report.seed);
  if (s.size() == 1) return std::to_string(s[0]);
  bool contiguous = true;
  for (std::size_t i = 1; i < s.size(); ++i) contiguous = contiguous && s[i] == s[i - 1] + 1;
  if (contiguous) return std::to_string(s.front()) + ".." + std::to_string(s.back());
  std::string out;
  for (std::size_t i = 0; i < s.size(); ++i) out += (i == 0 ? "" : ",") + std::to_string(s[i]);
  return out;
}

nlohmann::json RateJson(int k, int n) {
  const Interval ci = WilsonInterval(k, n);
  return {{"k", k},
          {"n", n},
          {"rate", n > 0 ? static_cast<double>(k) / n : 0.0},
          {"wilson95", {ci.low, ci.high}}};
}

// The means of an arm's guidance diagnostics, as JSON (empty object when it had none).
nlohmann::json DiagnosticsJson(const ArmResult::Diagnostics& d) {
  nlohmann::json j = nlohmann::json::object();
  const auto mean = [](double sum, std::uint64_t n) { return n > 0 ? sum / static_cast<double>(n) : 0.0; };
  j["active_steps"] = d.active_steps;
  j["cap_binding_share"] = mean(static_cast<double>(d.capped_steps), d.active_steps);
  j["g_over_v_mean"] = mean(d.g_over_v, d.active_steps);
  j["effective_success_windows_mean"] = mean(d.eff_pos, d.active_steps);
  j["success_similarity_mean"] = mean(d.similarity, d.active_steps);
  j["cap_scale_mean"] = mean(d.cap_scale, d.active_steps);
  j["progress_queries"] = d.progress_queries;
  j["progress_spread_mean"] = mean(d.progress_spread, d.progress_queries);
  j["compared_queries"] = d.compared;
  j["chunk_shift_mean"] = mean(d.chunk_shift, d.compared);
  j["target_queries"] = d.targets;
  j["target_changed_share"] = mean(static_cast<double>(d.target_changed), d.targets);
  j["consecutive_queries"] = d.consecutive;
  j["windows_changed_share"] = mean(static_cast<double>(d.windows_changed), d.consecutive);
  j["consecutive_token_cosine_mean"] = mean(d.token_cosine, d.consecutive);
  return j;
}

}  // namespace

std::string DiagnosticsLine(const ArmResult& r) {
  const ArmResult::Diagnostics& d = r.diagnostics;
  if (r.spec.kind == ArmKind::kBase || d.active_steps == 0) return "";
  const nlohmann::json j = DiagnosticsJson(d);
  char line[512];
  std::snprintf(line, sizeof line,
                "  %-26s caps bind %5.1f %% of %llu active steps (cap x%.2f), |g|/|v| %.3f, effective success "
                "windows %.1f, similarity %.3f, |p_i - p| %.3f, chunk moved %.3f, target changed %.1f %% of %llu "
                "queries\n",
                r.spec.name.c_str(), 100.0 * j["cap_binding_share"].get<double>(),
                static_cast<unsigned long long>(d.active_steps), j["cap_scale_mean"].get<double>(),
                j["g_over_v_mean"].get<double>(), j["effective_success_windows_mean"].get<double>(),
                j["success_similarity_mean"].get<double>(), j["progress_spread_mean"].get<double>(),
                j["chunk_shift_mean"].get<double>(), 100.0 * j["target_changed_share"].get<double>(),
                static_cast<unsigned long long>(d.targets));
  return line;
}

std::string FormatTable(const EvalReport& report) {
  std::ostringstream out;
  out << report.title << ", " << (report.split.empty() ? "" : report.split + " split, ") << "run seed"
      << (report.run_seeds.size() > 1 ? "s " : " ") << SeedsText(report) << ", " << report.episodes
      << " paired episodes per arm, " << report.demos << " demos in round 0\n";
  char line[640];
#define TRACEFLOW_EVAL_ROW "%-28s %-28s %-28s %-30s %-9s %-9s %-9s %-13s %-7s %s\n"
  std::snprintf(line, sizeof line, TRACEFLOW_EVAL_ROW, "Arm", "TSR (up) [95% Wilson]", "WS (down)",
                "CSR (up)", "p TSR", "p WS", "p CSR", "guided", "misses", "ms/query");
  out << line;
  out << std::string(172, '-') << "\n";
  for (const ArmResult& r : report.arms) {
    if (!r.ran) {
      std::snprintf(line, sizeof line, "%-28s not run: %s\n", r.spec.name.c_str(), r.not_run_reason.c_str());
      out << line;
      continue;
    }
    const bool base = r.spec.kind == ArmKind::kBase;
    const std::string guided =
        base ? std::string("-") : std::to_string(r.guided) + "/" + std::to_string(r.queries);
    char ms[32];
    std::snprintf(ms, sizeof ms, "%.2f", MsPerQuery(r));
    std::snprintf(line, sizeof line, TRACEFLOW_EVAL_ROW, r.spec.name.c_str(), RateCell(r.tsr, r.n).c_str(),
                  RateCell(r.ws, r.n).c_str(), RateCell(r.stages, r.stages_total).c_str(),
                  base ? "-" : PValue(r.p_tsr).c_str(), base ? "-" : PValue(r.p_ws).c_str(),
                  base ? "-" : PValue(r.p_csr).c_str(), guided.c_str(),
                  base ? "-" : std::to_string(r.misses).c_str(), ms);
    out << line;
  }
#undef TRACEFLOW_EVAL_ROW
  out << "p: exact two-sided paired tests vs Base (TSR, WS: McNemar; CSR: sign test on the stages placed per "
         "episode). CSR counts stages done, any order.\n";
  std::string diagnostics;
  for (const ArmResult& r : report.arms) diagnostics += DiagnosticsLine(r);
  if (!diagnostics.empty()) {
    out << "Diagnostics (means over the guided queries' active Euler steps; chunk moved: |A - A_unguided| / "
           "|A_unguided| at the same noise; target: what the chunk heads for):\n"
        << diagnostics;
  }
  // With a lagged arm: how much consecutive queries' retrieval differs (docs/evaluation.md,
  // "Retrieval lag"); absent otherwise, so that tables without a lag read as before.
  bool lagged = false;
  for (const ArmResult& r : report.arms) lagged = lagged || (r.ran && r.spec.retrieval_lag > 0);
  if (lagged) {
    out << "Consecutive guided queries of an episode (windows changed: the success windows differ; key cosine: "
           "of the two query tokens):\n";
    for (const ArmResult& r : report.arms) {
      const ArmResult::Diagnostics& d = r.diagnostics;
      if (!r.ran || r.spec.kind == ArmKind::kBase || d.consecutive == 0) continue;
      std::snprintf(line, sizeof line, "  %-34s lag %d: windows changed %5.1f %% of %llu pairs, key cosine %.4f\n",
                    r.spec.name.c_str(), r.spec.retrieval_lag,
                    100.0 * static_cast<double>(d.windows_changed) / static_cast<double>(d.consecutive),
                    static_cast<unsigned long long>(d.consecutive),
                    d.token_cosine / static_cast<double>(d.consecutive));
      out << line;
    }
  }
  return out.str();
}

Status WriteReportFiles(const EvalReport& report, const std::string& out_dir, std::ostream* log) {
  std::error_code ec;
  std::filesystem::create_directories(out_dir, ec);
  if (ec) return Status::Unavailable("cannot create " + out_dir + ": " + ec.message());

  std::ofstream csv(out_dir + "/results.csv");
  csv << "arm,kind,ran,n,tsr,ws,stages,stages_total,complete,tsr_rate,tsr_lo,tsr_hi,ws_rate,ws_lo,ws_hi,csr_"
         "rate,"
         "csr_lo,csr_hi,tsr_b,tsr_c,p_tsr,ws_b,ws_c,p_ws,csr_b,csr_c,p_csr,complete_b,complete_c,p_complete,"
         "queries,guided,misses,ms_per_query,seconds,note,cap_binding_share,g_over_v_mean,"
         "effective_success_windows_mean,progress_spread_mean,chunk_shift_mean,target_changed_share,"
         "success_similarity_mean,cap_scale_mean\n";
  nlohmann::json j;
  j["task"] = report.task;
  j["title"] = report.title;
  j["description"] = report.description;
  j["bank_task"] = report.bank_task;
  j["stages_per_episode"] = report.stages;
  j["split"] = report.split;
  j["run_seeds"] = report.run_seeds;
  j["seed"] = report.seed;
  j["episodes"] = report.episodes;
  j["demos"] = report.demos;
  j["demo_successes"] = report.demo_successes;
  j["demo_steps"] = report.demo_steps;
  j["head_fingerprint"] = report.head_fingerprint;
  j["seconds"] = report.seconds;
  j["arms"] = nlohmann::json::array();
  for (const ArmResult& r : report.arms) {
    const Interval t = WilsonInterval(r.tsr, r.n), w = WilsonInterval(r.ws, r.n),
                   c = WilsonInterval(r.stages, r.stages_total);
    const double n = std::max(r.n, 1);
    const double st = std::max(r.stages_total, 1);
    csv << CsvEscape(r.spec.name) << "," << ArmKindName(r.spec.kind) << "," << (r.ran ? 1 : 0) << "," << r.n
        << "," << r.tsr << "," << r.ws << "," << r.stages << "," << r.stages_total << "," << r.complete << ","
        << r.tsr / n << "," << t.low << "," << t.high << "," << r.ws / n << "," << w.low << "," << w.high
        << "," << r.stages / st << "," << c.low << "," << c.high << "," << r.tsr_b << "," << r.tsr_c << ","
        << r.p_tsr << "," << r.ws_b << "," << r.ws_c << "," << r.p_ws << "," << r.csr_b << "," << r.csr_c
        << "," << r.p_csr << "," << r.complete_b << "," << r.complete_c << "," << r.p_complete << ","
        << r.queries << "," << r.guided << "," << r.misses << "," << MsPerQuery(r) << "," << r.seconds << ","
        << CsvEscape(r.not_run_reason);
    const nlohmann::json diag = DiagnosticsJson(r.diagnostics);
    for (const char* key : {"cap_binding_share", "g_over_v_mean", "effective_success_windows_mean",
                            "progress_spread_mean", "chunk_shift_mean", "target_changed_share",
                            "success_similarity_mean", "cap_scale_mean"}) {
      csv << "," << diag[key].get<double>();
    }
    csv << "\n";
    nlohmann::json a;
    a["name"] = r.spec.name;
    a["kind"] = ArmKindName(r.spec.kind);
    a["ran"] = r.ran;
    if (!r.ran) a["not_run_reason"] = r.not_run_reason;
    a["n"] = r.n;
    a["tsr"] = r.tsr;
    a["ws"] = r.ws;
    a["stages"] = r.stages;
    a["stages_total"] = r.stages_total;
    a["complete"] = r.complete;
    a["tsr_rate"] = RateJson(r.tsr, r.n);
    a["ws_rate"] = RateJson(r.ws, r.n);
    a["csr_rate"] = RateJson(r.stages, r.stages_total);
    a["complete_rate"] = RateJson(r.complete, r.n);
    a["mcnemar_tsr"] = {{"b", r.tsr_b}, {"c", r.tsr_c}, {"p", r.p_tsr}};
    a["mcnemar_ws"] = {{"b", r.ws_b}, {"c", r.ws_c}, {"p", r.p_ws}};
    a["mcnemar_complete"] = {{"b", r.complete_b}, {"c", r.complete_c}, {"p", r.p_complete}};
    a["sign_test_csr"] = {{"b", r.csr_b}, {"c", r.csr_c}, {"p", r.p_csr}};
    a["queries"] = r.queries;
    a["guided"] = r.guided;
    a["misses"] = r.misses;
    a["session_errors"] = r.session_errors;
    a["max_retrieval_latency_us"] = r.max_retrieval_latency.count();
    a["chunk_queries"] = r.chunk_queries;
    a["ms_per_query"] = MsPerQuery(r);
    a["seconds"] = r.seconds;
    a["episodes_per_second"] = r.seconds > 0.0 ? r.n / r.seconds : 0.0;
    a["guidance_mode"] = std::string(guidance::GuidanceModeName(r.spec.guidance.mode));
    a["retrieval_lag"] = r.spec.retrieval_lag;
    // Per paired episode (table order), for paired tests between any two arms.
    nlohmann::json success = nlohmann::json::array(), wrong = nlohmann::json::array();
    for (const TaskOutcome& e : r.episodes) {
      success.push_back(e.success ? 1 : 0);
      wrong.push_back(e.wrong_order ? 1 : 0);
    }
    a["episode_success"] = success;
    a["episode_wrong_order"] = wrong;
    a["guidance"] = {{"k_pos", r.spec.guidance.k_pos},     {"k_neg", r.spec.guidance.k_neg},
                     {"c_pos", r.spec.guidance.c_pos},     {"c_neg", r.spec.guidance.c_neg},
                     {"c_total", r.spec.guidance.c_total}, {"lambda_max", r.spec.guidance.lambda_max},
                     {"sigma_pos", r.spec.guidance.sigma_pos}, {"t_cut", r.spec.guidance.t_cut},
                     {"trust_gain", r.spec.guidance.trust_gain},
                     {"trust_similarity", r.spec.guidance.trust_similarity}};
    a["diagnostics"] = diag;
    // How the arm's episodes entered the box, as a histogram of entry orders ("0213": 12).
    nlohmann::json orders = nlohmann::json::object();
    for (const TaskOutcome& e : r.episodes) {
      std::string key;
      for (int k : e.entry_order) key += std::to_string(k);
      orders[key.empty() ? "-" : key] = orders.value(key.empty() ? "-" : key, 0) + 1;
    }
    a["entry_orders"] = orders;
    nlohmann::json rounds = nlohmann::json::array();
    for (const RoundPoint& p : r.rounds)
      rounds.push_back({{"round", p.round}, {"tsr", p.success}, {"n", p.episodes}});
    a["rounds"] = rounds;
    nlohmann::json stacked = nlohmann::json::array();
    for (const ArmResult::StackedRound& s : r.stacked)
      stacked.push_back(
          {{"round", s.round}, {"collected", s.collected}, {"labeled", s.labeled}, {"admitted", s.admitted}});
    a["stacked"] = stacked;
    j["arms"].push_back(a);
  }
  std::ofstream(out_dir + "/results.json") << j.dump(2) << "\n";

  // TSR per round with Wilson intervals; arms without stacking are a flat reference line.
  int max_round = 1;
  for (const ArmResult& r : report.arms) {
    if (r.spec.kind == ArmKind::kStacking) max_round = std::max(max_round, r.spec.rounds);
  }
  std::ofstream rounds(out_dir + "/rounds.csv");
  rounds << "arm,round,tsr,n,tsr_rate,tsr_lo,tsr_hi\n";
  std::ofstream dat(out_dir + "/tsr_rounds.dat");
  std::vector<std::string> series;
  for (const ArmResult& r : report.arms) {
    if (!r.ran) continue;
    for (const RoundPoint& p : r.rounds) {
      const Interval ci = WilsonInterval(p.success, p.episodes);
      rounds << CsvEscape(r.spec.name) << "," << p.round << "," << p.success << "," << p.episodes << ","
             << (p.episodes > 0 ? static_cast<double>(p.success) / p.episodes : 0.0) << "," << ci.low << ","
             << ci.high << "\n";
    }
    dat << "# " << r.spec.name << "\n";
    const auto point = [&dat](double x, int k, int n) {
      const Interval ci = WilsonInterval(k, n);
      dat << x << " " << 100.0 * k / std::max(n, 1) << " " << 100.0 * ci.low << " " << 100.0 * ci.high
          << "\n";
    };
    if (r.spec.kind == ArmKind::kStacking) {
      for (const RoundPoint& p : r.rounds) point(p.round, p.success, p.episodes);
    } else {
      point(0, r.tsr, r.n);
      point(max_round, r.tsr, r.n);
    }
    dat << "\n\n";
    series.push_back(r.spec.name);
  }
  dat.close();
  rounds.close();
  csv.close();
  if (!csv || !rounds) return Status::Unavailable("cannot write the result files in " + out_dir);

  const Result<std::string> found = process::FindOnPath("gnuplot");
  const std::string gnuplot = found.ok() ? *found : "";
  if (gnuplot.empty()) {
    if (log != nullptr) *log << "gnuplot not found on PATH: skipping the PNGs\n";
    return Status::Ok();
  }
  // Plots: TSR per round (the stacking study) and TSR / WS / CSR per arm (the table), both
  // with 95 % Wilson intervals.
  std::string title = report.title;
  std::replace(title.begin(), title.end(), '\'', ' ');
  // Line 2: what was run; line 3 (when the setup differs from the task's default): how.
  std::string subtitle = "seeds " + SeedsText(report) + ", n = " + std::to_string(report.episodes) +
                         " paired episodes, " + std::to_string(report.demos) + " demos, 95% Wilson intervals";
  if (!report.setup_label.empty()) subtitle += "\\n" + report.setup_label;
  std::replace(subtitle.begin(), subtitle.end(), '\'', ' ');
  std::replace(subtitle.begin(), subtitle.end(), '"', ' ');
  {
    std::ofstream arms(out_dir + "/arms.dat");
    int i = 0;
    for (const ArmResult& r : report.arms) {
      if (!r.ran) continue;
      const Interval t = WilsonInterval(r.tsr, r.n), w = WilsonInterval(r.ws, r.n),
                     c = WilsonInterval(r.stages, r.stages_total);
      std::string name = r.spec.name;
      std::replace(name.begin(), name.end(), '"', '\'');
      arms << i++ << " \"" << name << "\" " << 100.0 * r.tsr / std::max(r.n, 1) << " " << 100.0 * t.low << " "
           << 100.0 * t.high << " " << 100.0 * r.ws / std::max(r.n, 1) << " " << 100.0 * w.low << " "
           << 100.0 * w.high << " " << 100.0 * r.stages / std::max(r.stages_total, 1) << " " << 100.0 * c.low
           << " " << 100.0 * c.high << "\n";
    }
  }
  const std::string script = out_dir + "/plots.gp";
  {
    std::ofstream gp(script);
    gp << "set terminal pngcairo size 900,520\n"
       << "set output '" << out_dir << "/tsr_rounds.png'\n"
       << "set title \"" << title << ": TSR per round\\n"
       << subtitle << "\"\n"
       << "set xlabel 'round'\nset ylabel 'TSR (%)'\nset yrange [0:100]\nset xrange [-0.2:" << max_round + 0.2
       << "]\nset xtics 1\nset key outside right\nset grid\nset bars 2\n"
       << "plot ";
    for (std::size_t i = 0; i < series.size(); ++i) {
      std::string name = series[i];
      std::replace(name.begin(), name.end(), '\'', ' ');
      gp << (i == 0 ? "" : ", ") << "'" << out_dir << "/tsr_rounds.dat' index " << i
         << " using 1:2:3:4 with yerrorlines lw 2 title '" << name << "'";
    }
    gp << "\n";
    gp << "reset\nset terminal pngcairo size 900,520\n"
       << "set output '" << out_dir << "/arms.png'\n"
       << "set title \"" << title << ": TSR, WS, CSR per arm\\n"
       << subtitle << "\"\n"
       << "set ylabel '%'\nset yrange [0:100]\nset xrange [-0.5:"
       << std::max<std::size_t>(series.size(), 1) - 0.5
       << "]\nset grid ytics\nset key outside right\nset bars 3\nset xtics rotate by -15\n"
       << "plot '" << out_dir
       << "/arms.dat' using ($1-0.2):3:4:5:xtic(2) with yerrorbars pt 7 ps 1.5 lw 2 title 'TSR (up)', "
       << "'' using 1:6:7:8 with yerrorbars pt 5 ps 1.5 lw 2 title 'WS (down)', "
       << "'' using ($1+0.2):9:10:11 with yerrorbars pt 9 ps 1.5 lw 2 title 'CSR (up)'\n";
  }
  process::SpawnOptions plot;
  plot.argv = {gnuplot, script};
  plot.log_path = out_dir + "/gnuplot.log";
  plot.truncate_log = true;
  const Result<int> ran = process::RunToExit(plot, std::chrono::seconds(60));
  const int rc = ran.ok() ? *ran : -1;
  if (rc != 0 && log != nullptr) {
    *log << "gnuplot failed (exit " << rc << ", see " << out_dir << "/gnuplot.log): no PNG\n";
  }
  return Status::Ok();
}

}  // namespace traceflow::eval
