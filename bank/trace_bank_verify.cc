// TraceBank::Verify: the store's integrity, the rounds, the in-memory anchors, traces and
// episodes checked against each other.
#include "bank/trace_bank_impl.h"

#include <algorithm>

namespace traceflow::bank {

Result<VerifyReport> TraceBank::Verify() {
  VerifyReport report;
  auto problem = [&](std::string what) {
    if (report.problems.size() < 200) report.problems.push_back(std::move(what));
  };
  if (Status s = impl_->store->IntegrityCheck(); !s.ok()) problem(s.ToString());
  TF_ASSIGN_OR_RETURN(std::vector<BankInfo> banks, impl_->store->ListBanks());
  std::unordered_map<std::int64_t, bool> checked;  // forks share traces: check each once
  for (const BankInfo& info : banks) {
    ++report.banks;
    const std::string b = "bank '" + info.name + "': ";
    TF_ASSIGN_OR_RETURN(std::vector<RoundInfo> rounds, impl_->store->ListRounds(info.name));
    for (std::size_t i = 0; i < rounds.size(); ++i) {
      if (rounds[i].round != static_cast<std::int64_t>(i)) {
        problem(b + "rounds are not contiguous from 0 (found " + std::to_string(rounds[i].round) + " at position " +
                std::to_string(i) + ")");
        break;
      }
    }
    const std::int64_t latest = rounds.empty() ? -1 : rounds.back().round;
    if (info.pinned_round && (*info.pinned_round < 0 || *info.pinned_round > latest)) {
      problem(b + "pinned to round " + std::to_string(*info.pinned_round) + ", which is not committed");
    }
    if (!info.parent.empty()) {
      auto parent = impl_->store->ListRounds(info.parent);
      if (!parent.ok() || parent->empty() || parent->back().round < info.fork_round) {
        problem(b + "forked at round " + std::to_string(info.fork_round) + " of '" + info.parent +
                "', which does not have it");
      }
    }
    // In-memory anchors against the store.
    TF_ASSIGN_OR_RETURN(BankStats stats, impl_->store->Stats(info.name));
    if (auto state = impl_->FindBank(info.name)) {
      std::shared_lock lock(state->mu);
      if (static_cast<std::int64_t>(state->gate.size(Outcome::kSuccess)) != stats.anchors.success ||
          static_cast<std::int64_t>(state->gate.size(Outcome::kFailure)) != stats.anchors.failure) {
        problem(b + "in-memory anchors (" + std::to_string(state->gate.size(Outcome::kSuccess)) + " / " +
                std::to_string(state->gate.size(Outcome::kFailure)) + ") differ from the store's (" +
                std::to_string(stats.anchors.success) + " / " + std::to_string(stats.anchors.failure) + ")");
      }
      if (state->latest_round != latest) {
        problem(b + "served latest round " + std::to_string(state->latest_round) + " is not the stored " +
                std::to_string(latest));
      }
    } else {
      problem(b + "is in the store but not loaded");
    }
    // Every trace this bank owns or sees: progress in range, admitted successes monotone 0 -> 1.
    TF_ASSIGN_OR_RETURN(std::vector<TraceSummary> traces, impl_->store->ListTraces(info.name));
    for (const TraceSummary& t : traces) {
      if (!checked.emplace(t.trace_id, true).second) continue;
      ++report.traces;
      auto trace = impl_->store->ReadTrace(t.trace_id);
      const std::string tl = b + "trace " + std::to_string(t.trace_id) + ": ";
      if (!trace.ok()) {
        problem(tl + trace.status().ToString());
        continue;
      }
      const std::vector<float>& p = trace->data.progress;
      bool in_range = true, monotone = true;
      for (std::size_t j = 0; j < p.size(); ++j) {
        in_range = in_range && p[j] >= 0.0f && p[j] <= 1.0f;
        monotone = monotone && (j == 0 || p[j] >= p[j - 1]);
      }
      if (!in_range) problem(tl + "progress outside [0,1]");
      if (t.round > 0 && t.outcome == Outcome::kSuccess &&
          (!monotone || p.empty() || p.front() != 0.0f || (p.size() > 1 && p.back() != 1.0f))) {
        problem(tl + "an admitted success whose progress is not monotone from 0 to 1");
      }
    }
    // Episodes against the traces they became.
    TF_ASSIGN_OR_RETURN(std::vector<EpisodeInfo> episodes, impl_->store->ListEpisodes(info.name));
    for (const EpisodeInfo& e : episodes) {
      ++report.episodes;
      const std::string el = b + "episode " + std::to_string(e.episode_id) + ": ";
      const bool decided = e.state == EpisodeState::kAdmitted || e.state == EpisodeState::kRejected;
      if (e.state == EpisodeState::kRecording && e.outcome.has_value()) problem(el + "recording but labeled");
      if (e.state != EpisodeState::kRecording && !e.outcome.has_value()) problem(el + "has no terminal bit");
      if (decided != e.decided_round.has_value()) problem(el + "decision round inconsistent with its state");
      if (e.decided_round && *e.decided_round != e.collected_round + 1) {
        problem(el + "collected under round " + std::to_string(e.collected_round) + " but decided in round " +
                std::to_string(*e.decided_round));
      }
      if (e.state == EpisodeState::kAdmitted) {
        auto trace = std::find_if(traces.begin(), traces.end(),
                                  [&](const TraceSummary& t) { return t.trace_id == e.trace_id; });
        if (trace == traces.end() || trace->round != e.decided_round.value_or(-1) ||
            trace->outcome != e.outcome.value_or(Outcome::kFailure)) {
          problem(el + "admitted, but its trace " + std::to_string(e.trace_id) +
                  " is missing or has another round or outcome");
        }
      }
    }
  }
  return report;
}

}  // namespace traceflow::bank
