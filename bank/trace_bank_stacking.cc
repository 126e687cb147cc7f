// TraceBank: recording rollouts (RecordSteps, FinishEpisode, ListEpisodes) and stacking
// them into the next round (StackRound, paper Sec. 3).
#include "bank/trace_bank_impl.h"

#include <algorithm>
#include <map>
#include <optional>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>
#include <spdlog/spdlog.h>

#include "common/finite.h"

namespace traceflow::bank {

// ---- Recording and stacking ----------------------------------------------------------

Result<std::int64_t> TraceBank::RecordSteps(const RecordRequest& r) {
  TF_ASSIGN_OR_RETURN(EpisodeInfo episode, impl_->store->GetEpisode(r.episode_id));
  TF_ASSIGN_OR_RETURN(auto bank, impl_->RequireBank(episode.bank));
  const BankInfo& info = bank->info;
  const std::string label = "episode " + std::to_string(r.episode_id);
  const auto ad = static_cast<std::size_t>(info.action_dim);
  if (r.actions.empty() || r.actions.size() % ad != 0) {
    return Status::InvalidArgument(label + ": actions hold " + std::to_string(r.actions.size()) +
                                   " floats, not a positive multiple of action_dim " + std::to_string(ad));
  }
  const std::size_t n = r.actions.size() / ad;
  // n rows, or one row repeated over the n steps.
  auto expand = [&](const std::vector<float>& rows, std::size_t width, const char* what) -> Result<std::vector<float>> {
    if (rows.size() == n * width) return rows;
    if (rows.size() == width) {
      std::vector<float> out(n * width);
      for (std::size_t i = 0; i < n; ++i) std::copy(rows.begin(), rows.end(), out.begin() + static_cast<std::ptrdiff_t>(i * width));
      return out;
    }
    return Status::InvalidArgument(label + ": " + what + " hold " + std::to_string(rows.size()) + " floats; expected " +
                                   std::to_string(n) + " or 1 rows of " + std::to_string(width));
  };
  EpisodeSteps steps;
  steps.first_step = r.first_step;
  steps.count = static_cast<std::int64_t>(n);
  steps.actions = r.actions;
  steps.gripper = r.gripper;
  if (!r.gripper.empty() && r.gripper.size() != n) {
    return Status::InvalidArgument(label + ": " + std::to_string(r.gripper.size()) + " gripper values for " +
                                   std::to_string(n) + " steps");
  }
  const auto kd = static_cast<std::size_t>(info.key_dim);
  if (!r.keys.empty() && !r.head_inputs.empty()) {
    return Status::InvalidArgument(label + ": send keys or head inputs, not both");
  }
  if (!r.keys.empty()) {
    TF_RETURN_IF_ERROR(CheckFingerprint(info.head_fingerprint, r.token_fingerprint));
    TF_ASSIGN_OR_RETURN(steps.keys, expand(r.keys, kd, "keys"));
  } else if (!r.head_inputs.empty()) {
    TF_RETURN_IF_ERROR(CheckRawInputHead(info.head_fingerprint, bank->head.get()));
    const auto hd = static_cast<std::size_t>(bank->head->input_dim());
    TF_ASSIGN_OR_RETURN(std::vector<float> inputs, expand(r.head_inputs, hd, "head inputs"));
    TF_RETURN_IF_ERROR(CheckFinite(inputs.data(), inputs.size(), "head inputs"));
    steps.keys.resize(n * kd);
    TF_RETURN_IF_ERROR(bank->head->ApplyBatch(inputs.data(), n, steps.keys.data()).WithContext(label));
    if (info.head_input_dim == bank->head->input_dim()) steps.head_inputs = std::move(inputs);
  } else {
    return Status::InvalidArgument(label + ": steps need keys (a token) or head inputs");
  }
  return impl_->store->AppendEpisodeSteps(r.episode_id, steps);
}

Result<EpisodeInfo> TraceBank::FinishEpisode(std::int64_t episode_id, Outcome outcome,
                                             const std::string& metadata_json, bool relabel,
                                             const EpisodeCompleteness& completeness) {
  return impl_->store->FinishEpisode(episode_id, outcome, metadata_json, relabel, completeness);
}

Result<std::vector<EpisodeInfo>> TraceBank::ListEpisodes(const std::string& bank, const EpisodeFilter& filter,
                                                         std::vector<std::int64_t>* unfinished) {
  TF_ASSIGN_OR_RETURN(EpisodePage page, ListEpisodesPage(bank, filter, false, unfinished));
  return std::move(page.episodes);
}

Result<EpisodePage> TraceBank::ListEpisodesPage(const std::string& bank, const EpisodeFilter& filter,
                                                bool with_counts, std::vector<std::int64_t>* unfinished) {
  TF_ASSIGN_OR_RETURN(EpisodePage page, impl_->store->ListEpisodesPage(bank, filter, with_counts));
  if (unfinished != nullptr) {
    unfinished->clear();
    const std::unordered_set<std::int64_t> open = impl_->RecordingEpisodes();
    for (const EpisodeInfo& e : page.episodes) {
      if (e.state == EpisodeState::kRecording && !open.count(e.episode_id)) unfinished->push_back(e.episode_id);
    }
  }
  return page;
}

Result<EpisodeData> TraceBank::GetEpisode(std::int64_t episode_id, bool steps, bool* unfinished) {
  EpisodeData data;
  if (steps) {
    TF_ASSIGN_OR_RETURN(data, impl_->store->ReadEpisode(episode_id));
  } else {
    TF_ASSIGN_OR_RETURN(data.info, impl_->store->GetEpisode(episode_id));
  }
  if (unfinished != nullptr) {
    *unfinished = data.info.state == EpisodeState::kRecording && !impl_->RecordingEpisodes().count(episode_id);
  }
  return data;
}

namespace {

// Metadata of an admitted trace: the episode's own, plus where it came from.
std::string AdmittedMetadata(const EpisodeInfo& e) {
  auto j = nlohmann::json::parse(e.metadata_json, nullptr, /*allow_exceptions=*/false);
  if (j.is_discarded() || !j.is_object()) j = nlohmann::json::object();
  j["episode_id"] = e.episode_id;
  j["collected_round"] = e.collected_round;
  return j.dump();
}

// The round-0 rule p_j = j/(L−1), rounded to float as the store rounds it for imported
// traces (0 for L = 1).
std::vector<float> RoundZeroProgress(std::int64_t length) {
  std::vector<float> p(static_cast<std::size_t>(length), 0.0f);
  for (std::int64_t j = 0; j < length && length > 1; ++j) {
    p[static_cast<std::size_t>(j)] =
        static_cast<float>(static_cast<double>(j) / static_cast<double>(length - 1));
  }
  return p;
}

}  // namespace

Result<StackReport> TraceBank::StackRound(const std::string& bank_name, const StackOptions& options) {
  TF_ASSIGN_OR_RETURN(auto bank, impl_->RequireBank(bank_name));
  TF_ASSIGN_OR_RETURN(ProgressAligner aligner, ProgressAligner::Create(options.aligner));
  std::lock_guard stack_lock(bank->stack_mu);
  const BankInfo& info = bank->info;
  StackReport report;
  {
    std::shared_lock lock(bank->mu);
    report.from_round = bank->latest_round;
  }
  if (options.expected_round.has_value() && *options.expected_round != report.from_round) {
    return Status::FailedPrecondition("bank '" + bank_name + "' is at round " + std::to_string(report.from_round) +
                                      ", not the expected " + std::to_string(*options.expected_round));
  }
  report.round = report.from_round + 1;
  TF_ASSIGN_OR_RETURN(std::vector<EpisodeInfo> episodes,
                      impl_->store->ListEpisodes(bank_name, {{EpisodeState::kRecording, EpisodeState::kLabeled}, {}}));

  // The reference round: round 0 for a bank with demonstrations; for one that started
  // empty, the first round (over the lineage, up to from_round) holding any trace. With
  // none yet, the episodes the rule admits enter as recorded, on the round-0 rule
  // step/(L−1), and their round becomes the reference (docs/stacking.md, "Empty banks").
  TF_ASSIGN_OR_RETURN(std::vector<TraceSummary> visible, impl_->store->ListTraces(bank_name, 0));
  if (visible.empty() && report.from_round > 0) {
    TF_ASSIGN_OR_RETURN(visible, impl_->store->ListTraces(bank_name, report.from_round));
  }
  std::optional<std::int64_t> reference_round;
  for (const TraceSummary& t : visible) {
    if (!reference_round || t.round < *reference_round) reference_round = t.round;
  }

  // References from the reference round, built once per task on first use.
  std::map<std::string, Result<AlignmentReference>> references;
  auto reference_of = [&](const std::string& task) -> const Result<AlignmentReference>& {
    auto it = references.find(task);
    if (it != references.end()) return it->second;
    auto build = [&]() -> Result<AlignmentReference> {
      const std::string none =
          "task '" + task + "' has no round-" + std::to_string(*reference_round) + " traces to align against";
      TF_ASSIGN_OR_RETURN(auto id, impl_->LookupTask(task));
      if (!id) return Status::FailedPrecondition(none);
      std::vector<StoredTrace> stored;
      for (const TraceSummary& t : visible) {
        if (t.task_id != *id || t.round != *reference_round) continue;
        TF_ASSIGN_OR_RETURN(StoredTrace trace, impl_->store->ReadTrace(t.trace_id));
        stored.push_back(std::move(trace));
      }
      if (stored.empty()) return Status::FailedPrecondition(none);
      std::vector<ReferenceTrace> refs;
      for (const StoredTrace& t : stored) {
        refs.push_back({t.data.length, t.data.keys.data(), t.data.progress.data(),
                        t.data.gripper.empty() ? nullptr : t.data.gripper.data()});
      }
      return BuildAlignmentReference(info.key_dim, info.anchor_stride, refs, options.aligner.gripper_threshold);
    };
    return references.emplace(task, build()).first->second;
  };

  std::vector<TraceData> traces;
  std::vector<EpisodeDecision> decisions;
  for (const EpisodeInfo& e : episodes) {
    if (e.collected_round != report.from_round) {
      if (e.state == EpisodeState::kLabeled) ++report.stale_labeled;
      continue;
    }
    if (e.state == EpisodeState::kRecording) {
      ++report.still_recording;
      continue;
    }
    StackedEpisode out;
    out.episode_id = e.episode_id;
    out.task = e.task;
    out.outcome = e.outcome.value_or(Outcome::kFailure);
    out.length = e.length;
    EpisodeDecision decision;
    decision.episode_id = e.episode_id;
    auto reject = [&](std::string why) {
      out.reason = std::move(why);
      decision.reason = out.reason;
    };
    if (e.truncated) {
      // A partial trace with a terminal bit must never reach Align_[0,1] or any rule.
      ++report.truncated;
      reject("truncated: " + e.truncated_reason);
    } else if (!Admits(options.rule, out.outcome)) {
      reject(std::string("rule '") + AdmissionRuleName(options.rule) + "' does not admit " +
             (out.outcome == Outcome::kSuccess ? "successes" : "failures"));
    } else if (e.length == 0) {
      reject("no steps were recorded");
    } else if (!reference_round) {
      // Nothing to align to: admitted as recorded (every step, p = step/(L−1)).
      TF_ASSIGN_OR_RETURN(EpisodeData data, impl_->store->ReadEpisode(e.episode_id));
      TraceData t;
      t.task = e.task;
      t.outcome = out.outcome;
      t.source = Source::kRollout;
      t.metadata_json = AdmittedMetadata(e);
      t.length = data.info.length;
      t.keys = std::move(data.keys);
      t.actions = std::move(data.actions);
      t.progress = RoundZeroProgress(t.length);
      t.gripper = std::move(data.gripper);
      t.head_inputs = std::move(data.head_inputs);
      out.admitted = true;
      out.normalized_length = t.length;
      out.final_progress = t.progress.back();
      decision.trace_index = static_cast<int>(traces.size());
      traces.push_back(std::move(t));
    } else if (const auto& ref = reference_of(e.task); !ref.ok()) {
      reject(ref.status().message());
    } else {
      TF_ASSIGN_OR_RETURN(EpisodeData data, impl_->store->ReadEpisode(e.episode_id));
      EpisodeArrays arrays;
      arrays.length = data.info.length;
      arrays.key_dim = info.key_dim;
      arrays.action_dim = info.action_dim;
      arrays.head_input_dim = data.head_inputs.empty() ? 0 : info.head_input_dim;
      arrays.keys = data.keys.data();
      arrays.actions = data.actions.data();
      arrays.gripper = data.gripper.empty() ? nullptr : data.gripper.data();
      arrays.head_inputs = data.head_inputs.empty() ? nullptr : data.head_inputs.data();
      auto aligned = aligner.Align(*ref, out.outcome, arrays);
      if (!aligned.ok()) {
        reject("alignment failed: " + aligned.status().message());
      } else {
        TraceData t;
        t.task = e.task;
        t.outcome = out.outcome;
        t.source = Source::kRollout;
        t.metadata_json = AdmittedMetadata(e);
        t.length = aligned->length;
        t.keys = std::move(aligned->keys);
        t.actions = std::move(aligned->actions);
        t.progress = std::move(aligned->progress);
        t.gripper = std::move(aligned->gripper);
        t.head_inputs = std::move(aligned->head_inputs);
        out.admitted = true;
        out.normalized_length = t.length;
        out.holds_removed = aligned->holds_removed;
        out.final_progress = t.progress.empty() ? 0.0f : t.progress.back();
        decision.trace_index = static_cast<int>(traces.size());
        traces.push_back(std::move(t));
      }
    }
    decisions.push_back(decision);
    report.episodes.push_back(std::move(out));
  }
  if (options.dry_run) return report;

  TF_ASSIGN_OR_RETURN(CommittedRound committed,
                      impl_->store->CommitStackedRound(bank_name, report.from_round, traces, decisions));
  TF_RETURN_IF_ERROR(impl_->AppendAnchors(*bank, committed.trace_ids));
  {
    std::unique_lock lock(bank->mu);
    bank->latest_round = std::max(bank->latest_round, committed.round);
  }
  report.round = committed.round;
  report.committed = true;
  for (StackedEpisode& e : report.episodes) {
    for (std::size_t i = 0; i < decisions.size(); ++i) {
      if (decisions[i].episode_id == e.episode_id && decisions[i].trace_index >= 0) {
        e.trace_id = committed.trace_ids[static_cast<std::size_t>(decisions[i].trace_index)];
      }
    }
  }
  spdlog::info("bank '{}': stacked round {} ({} rule): {} of {} labeled episodes admitted", bank_name,
               committed.round, AdmissionRuleName(options.rule), committed.trace_ids.size(), report.episodes.size());
  return report;
}

}  // namespace traceflow::bank
