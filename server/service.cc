#include "server/service.h"

#include <google/protobuf/io/coded_stream.h>

#include <algorithm>
#include <climits>
#include <exception>
#include <limits>

#include <spdlog/spdlog.h>

#include "proto/status_codec.h"
#include "proto/tensor_codec.h"
#include "server/version.h"
#include "traceflow/v1/tracebank.pb.h"

namespace traceflow::server {
namespace {

namespace v1 = traceflow::v1;
using Clock = std::chrono::steady_clock;

std::int64_t MicrosSince(Clock::time_point t0, Clock::time_point t1) {
  return std::chrono::duration_cast<std::chrono::microseconds>(t1 - t0).count();
}

// Unsigned wire values into the engine's int32 fields; a huge value stays huge (and is
// then refused by the engine's range checks) instead of wrapping to a negative one.
std::int32_t SaturateInt32(std::uint32_t v) {
  return static_cast<std::int32_t>(std::min<std::uint32_t>(v, static_cast<std::uint32_t>(INT32_MAX)));
}

// A method name fit for a log line: printable ASCII, at most 128 characters.
std::string Printable(std::string_view s) {
  std::string out;
  for (char ch : s.substr(0, 128)) out += (ch >= 0x20 && ch < 0x7f) ? ch : '?';
  if (s.size() > 128) out += "...";
  return out;
}

// ---- proto <-> engine ------------------------------------------------------------------

void FillOutcomeCounts(const bank::OutcomeCounts& in, v1::OutcomeCounts* out) {
  out->set_success(in.success);
  out->set_failure(in.failure);
}

Status FillBankInfo(const bank::TraceBank& engine, const bank::BankInfo& info, v1::BankInfo* out) {
  out->set_name(info.name);
  out->set_key_dim(static_cast<std::uint32_t>(info.key_dim));
  out->set_action_dim(static_cast<std::uint32_t>(info.action_dim));
  out->set_anchor_stride(static_cast<std::uint32_t>(info.anchor_stride));
  out->set_head_fingerprint(info.head_fingerprint);
  out->set_head_input_dim(static_cast<std::uint32_t>(info.head_input_dim));
  out->set_head_loaded(engine.Head(info.name) != nullptr);
  TF_ASSIGN_OR_RETURN(const std::vector<bank::RoundInfo> rounds, engine.store().ListRounds(info.name));
  std::int64_t latest = 0;
  for (const bank::RoundInfo& r : rounds) {
    v1::RoundInfo* ri = out->add_rounds();
    ri->set_round(r.round);
    ri->set_created_unix_s(r.created_unix_s);
    FillOutcomeCounts(r.traces, ri->mutable_traces());
    latest = std::max(latest, r.round);
  }
  out->set_latest_round(latest);
  TF_ASSIGN_OR_RETURN(const bank::BankStats stats, engine.store().Stats(info.name));
  FillOutcomeCounts(stats.traces, out->mutable_traces());
  FillOutcomeCounts(stats.anchors, out->mutable_anchors());
  out->set_truncated_episodes(stats.truncated_episodes);
  if (info.pinned_round.has_value()) out->set_pinned_round(*info.pinned_round);
  out->set_parent(info.parent);
  out->set_fork_round(info.fork_round);
  return Status::Ok();
}

v1::EpisodeState EpisodeStateToProto(bank::EpisodeState s) {
  switch (s) {
    case bank::EpisodeState::kRecording: return v1::EPISODE_STATE_RECORDING;
    case bank::EpisodeState::kLabeled: return v1::EPISODE_STATE_LABELED;
    case bank::EpisodeState::kAdmitted: return v1::EPISODE_STATE_ADMITTED;
    case bank::EpisodeState::kRejected: return v1::EPISODE_STATE_REJECTED;
  }
  return v1::EPISODE_STATE_UNSPECIFIED;
}

void FillEpisode(const bank::EpisodeInfo& e, bool unfinished, v1::Episode* out) {
  out->set_episode_id(e.episode_id);
  out->set_bank(e.bank);
  out->set_task(e.task);
  out->set_collected_round(e.collected_round);
  out->set_session_id(e.session_id);
  out->set_state(EpisodeStateToProto(e.state));
  if (e.outcome.has_value()) out->set_success(*e.outcome == bank::Outcome::kSuccess);
  out->set_length(e.length);
  out->set_metadata_json(e.metadata_json);
  if (e.decided_round.has_value()) out->set_decided_round(*e.decided_round);
  out->set_trace_id(e.trace_id);
  out->set_reason(e.reason);
  out->set_created_unix_s(e.created_unix_s);
  out->set_updated_unix_s(e.updated_unix_s);
  out->set_unfinished(unfinished);
  out->set_truncated(e.truncated);
  if (e.executed_steps.has_value()) out->set_executed_steps(*e.executed_steps);
  out->set_truncated_reason(e.truncated_reason);
}

void EncodeStoredTrace(const bank::StoredTrace& st, const bank::BankInfo& info, v1::StoredTrace* out) {
  out->set_trace_id(st.trace_id);
  out->set_round(st.round);
  const bank::TraceData& d = st.data;
  v1::Trace* t = out->mutable_trace();
  t->set_task(d.task);
  t->set_success(d.outcome == bank::Outcome::kSuccess);
  t->set_rollout(d.source == bank::Source::kRollout);
  t->set_metadata_json(d.metadata_json);
  proto::EncodeTensor(d.keys, {d.length, info.key_dim}, t->mutable_keys());
  proto::EncodeTensor(d.actions, {d.length, info.action_dim}, t->mutable_actions());
  proto::EncodeTensor(d.progress, {d.length}, t->mutable_progress());
  if (!d.gripper.empty()) proto::EncodeTensor(d.gripper, {d.length}, t->mutable_gripper());
  if (!d.head_inputs.empty()) proto::EncodeTensor(d.head_inputs, {d.length, info.head_input_dim}, t->mutable_head_inputs());
}

// One proto Trace into the engine's TraceData, with every tensor's shape checked against
// the bank's dimensions; L is taken from the actions.
Result<bank::TraceData> DecodeTrace(const v1::Trace& t, const bank::BankInfo& info, int index) {
  const std::string where = "traces[" + std::to_string(index) + "]";
  bank::TraceData d;
  d.task = t.task();
  d.outcome = t.success() ? bank::Outcome::kSuccess : bank::Outcome::kFailure;
  d.source = t.rollout() ? bank::Source::kRollout : bank::Source::kTrain;
  d.metadata_json = t.metadata_json().empty() ? "{}" : t.metadata_json();
  if (!t.has_actions()) return Status::InvalidArgument(where + ".actions is required ([L, action_dim])");
  TF_ASSIGN_OR_RETURN(proto::DecodedTensor actions,
                      proto::DecodeTensorShaped(t.actions(), where + ".actions", {-1, info.action_dim}));
  const std::int64_t length = actions.shape[0];
  d.length = length;
  d.actions = std::move(actions.values);
  if (t.has_keys()) {
    TF_ASSIGN_OR_RETURN(proto::DecodedTensor keys,
                        proto::DecodeTensorShaped(t.keys(), where + ".keys", {length, info.key_dim}));
    d.keys = std::move(keys.values);
  }
  if (t.has_progress()) {
    TF_ASSIGN_OR_RETURN(proto::DecodedTensor p, proto::DecodeTensorShaped(t.progress(), where + ".progress", {length}));
    d.progress = std::move(p.values);
  }
  if (t.has_gripper()) {
    TF_ASSIGN_OR_RETURN(proto::DecodedTensor g, proto::DecodeTensorShaped(t.gripper(), where + ".gripper", {length}));
    d.gripper = std::move(g.values);
  }
  if (t.has_head_inputs()) {
    if (info.head_input_dim == 0) {
      return Status::FailedPrecondition(where + ".head_inputs given, but bank '" + info.name +
                                        "' has no retrieval head (head_input_dim 0)");
    }
    TF_ASSIGN_OR_RETURN(proto::DecodedTensor h, proto::DecodeTensorShaped(t.head_inputs(), where + ".head_inputs",
                                                                           {length, info.head_input_dim}));
    d.head_inputs = std::move(h.values);
  }
  return d;
}

void FillWindowSet(const std::vector<bank::RetrievedWindow>& in, std::int32_t horizon, std::int32_t action_dim,
                   v1::WindowSet* out) {
  std::vector<float> data;
  data.reserve(in.size() * static_cast<std::size_t>(std::max(horizon, 0)) *
               static_cast<std::size_t>(std::max(action_dim, 0)));
  for (const bank::RetrievedWindow& w : in) {
    data.insert(data.end(), w.window.begin(), w.window.end());
    out->add_trace_id(w.trace_id);
    out->add_anchor_step(w.anchor_step);
    out->add_start_step(w.start_step);
    out->add_similarity(w.similarity);
    out->add_progress(w.progress);
  }
  proto::EncodeTensor(data, {static_cast<std::int64_t>(in.size()), horizon, action_dim}, out->mutable_windows());
}

// ---- handlers --------------------------------------------------------------------------

struct Env {
  bank::TraceBank& bank;
  ServerStats& stats;
  std::chrono::steady_clock::time_point deadline;  // the request's
};

Status DoHealth(Env& env, const v1::HealthRequest&, v1::HealthReply* reply) {
  reply->set_status("SERVING");
  reply->set_server_version(kServerVersion);
  reply->set_uptime_s(env.stats.uptime_s());
  return Status::Ok();
}

Status DoGetInfo(Env& env, const v1::GetInfoRequest& req, v1::GetInfoReply* reply) {
  reply->set_server_version(kServerVersion);
  std::vector<bank::BankInfo> banks;
  if (req.bank().empty()) {
    TF_ASSIGN_OR_RETURN(banks, env.bank.ListBanks());
  } else {
    TF_ASSIGN_OR_RETURN(bank::BankInfo info, env.bank.GetBank(req.bank()));
    banks.push_back(std::move(info));
  }
  for (const bank::BankInfo& b : banks) TF_RETURN_IF_ERROR(FillBankInfo(env.bank, b, reply->add_banks()));
  return Status::Ok();
}

Status DoCreateBank(Env& env, const v1::CreateBankRequest& req, v1::CreateBankReply* reply) {
  constexpr std::uint32_t kMaxDim = 1u << 20;
  if (req.key_dim() > kMaxDim || req.action_dim() > kMaxDim || req.anchor_stride() > kMaxDim) {
    return Status::InvalidArgument("key_dim, action_dim and anchor_stride must be at most " + std::to_string(kMaxDim));
  }
  if (req.action_dim() == 0) return Status::InvalidArgument("action_dim must be > 0");
  bank::BankInfo info;
  info.name = req.name();
  info.key_dim = static_cast<int>(req.key_dim());
  info.action_dim = static_cast<int>(req.action_dim());
  info.anchor_stride = req.anchor_stride() == 0 ? 5 : static_cast<int>(req.anchor_stride());
  TF_RETURN_IF_ERROR(env.bank.CreateBank(info, req.head_path()));
  TF_ASSIGN_OR_RETURN(const bank::BankInfo stored, env.bank.GetBank(req.name()));
  return FillBankInfo(env.bank, stored, reply->mutable_bank());
}

Status DoImportTraces(Env& env, const v1::ImportTracesRequest& req, v1::ImportTracesReply* reply) {
  TF_ASSIGN_OR_RETURN(const bank::BankInfo info, env.bank.GetBank(req.bank()));
  if (req.traces_size() == 0) return Status::InvalidArgument("no traces to import");
  std::vector<bank::TraceData> traces;
  traces.reserve(static_cast<std::size_t>(req.traces_size()));
  for (int i = 0; i < req.traces_size(); ++i) {
    TF_ASSIGN_OR_RETURN(bank::TraceData t, DecodeTrace(req.traces(i), info, i));
    traces.push_back(std::move(t));
  }
  TF_ASSIGN_OR_RETURN(const std::vector<std::int64_t> ids, env.bank.ImportTraces(req.bank(), std::move(traces)));
  for (std::int64_t id : ids) reply->add_trace_ids(id);
  return Status::Ok();
}

Status DoOpenSession(Env& env, const v1::OpenSessionRequest& req, v1::OpenSessionReply* reply) {
  if (req.has_report()) env.stats.client_reports().Update(req.report());
  bank::SessionOptions options;
  options.record = req.record();
  if (req.has_as_of_round()) options.as_of_round = req.as_of_round();
  options.resume_episode_id = req.resume_episode_id();
  TF_ASSIGN_OR_RETURN(const bank::SessionInfo s, env.bank.OpenSession(req.bank(), req.task(), options));
  reply->set_session_id(s.session_id);
  reply->set_as_of_round(s.as_of_round);
  reply->set_episode_id(s.episode_id);
  TF_ASSIGN_OR_RETURN(const bank::BankInfo info, env.bank.GetBank(s.bank));
  reply->set_head_fingerprint(info.head_fingerprint);
  const std::shared_ptr<const bank::RetrievalHead> head = env.bank.Head(s.bank);
  reply->set_head_input_dim(head != nullptr ? static_cast<std::uint32_t>(info.head_input_dim) : 0u);
  reply->set_key_dim(static_cast<std::uint32_t>(info.key_dim));
  if (head != nullptr && head->arch().input == bank::HeadInputKind::kT) {
    reply->set_head_state_dim(static_cast<std::uint32_t>(head->arch().state_dim));
  }
  return Status::Ok();
}

Status DoRecordSteps(Env& env, const v1::RecordStepsRequest& req, v1::RecordStepsReply* reply) {
  TF_ASSIGN_OR_RETURN(const bank::EpisodeInfo episode, env.bank.store().GetEpisode(req.episode_id()));
  TF_ASSIGN_OR_RETURN(const bank::BankInfo info, env.bank.GetBank(episode.bank));
  bank::RecordRequest r;
  r.episode_id = req.episode_id();
  r.first_step = req.first_step();
  if (!req.has_actions()) return Status::InvalidArgument("actions are required ([n, action_dim])");
  TF_ASSIGN_OR_RETURN(proto::DecodedTensor actions,
                      proto::DecodeTensorShaped(req.actions(), "actions", {-1, info.action_dim}));
  const std::int64_t n = actions.shape[0];
  r.actions = std::move(actions.values);
  if (req.has_keys()) {
    TF_ASSIGN_OR_RETURN(proto::DecodedTensor keys, proto::DecodeTensorShaped(req.keys(), "keys", {-1, info.key_dim}));
    r.keys = std::move(keys.values);
  }
  r.token_fingerprint = req.token_fingerprint();
  if (req.has_head_inputs()) {
    TF_ASSIGN_OR_RETURN(proto::DecodedTensor h, proto::DecodeTensorShaped(req.head_inputs(), "head_inputs", {-1, -1}));
    r.head_inputs = std::move(h.values);
  }
  if (req.has_gripper()) {
    TF_ASSIGN_OR_RETURN(proto::DecodedTensor g, proto::DecodeTensorShaped(req.gripper(), "gripper", {n}));
    r.gripper = std::move(g.values);
  }
  TF_ASSIGN_OR_RETURN(const std::int64_t length, env.bank.RecordSteps(r));
  reply->set_length(length);
  return Status::Ok();
}

Status DoFinishEpisode(Env& env, const v1::FinishEpisodeRequest& req, v1::FinishEpisodeReply* reply) {
  TF_ASSIGN_OR_RETURN(const bank::EpisodeInfo e,
                      env.bank.FinishEpisode(req.episode_id(),
                                             req.success() ? bank::Outcome::kSuccess : bank::Outcome::kFailure,
                                             req.metadata_json(), req.relabel(),
                                             bank::EpisodeCompleteness{
                                                 req.has_executed_steps() ? std::optional<std::int64_t>(req.executed_steps())
                                                                          : std::nullopt,
                                                 req.truncated(), req.truncated_reason()}));
  FillEpisode(e, false, reply->mutable_episode());
  return Status::Ok();
}

Status DoListEpisodes(Env& env, const v1::ListEpisodesRequest& req, v1::ListEpisodesReply* reply) {
  bank::EpisodeFilter filter;
  bool every_state = false;  // UNSPECIFIED in the list means every state
  for (int s : req.states()) {
    switch (s) {
      case v1::EPISODE_STATE_RECORDING: filter.states.push_back(bank::EpisodeState::kRecording); break;
      case v1::EPISODE_STATE_LABELED: filter.states.push_back(bank::EpisodeState::kLabeled); break;
      case v1::EPISODE_STATE_ADMITTED: filter.states.push_back(bank::EpisodeState::kAdmitted); break;
      case v1::EPISODE_STATE_REJECTED: filter.states.push_back(bank::EpisodeState::kRejected); break;
      case v1::EPISODE_STATE_UNSPECIFIED: every_state = true; break;
      default: return Status::InvalidArgument("unknown episode state " + std::to_string(s));
    }
  }
  if (every_state) filter.states.clear();
  if (req.has_collected_round()) filter.collected_round = req.collected_round();
  constexpr std::uint64_t kMaxPaging = std::uint64_t{1} << 62;
  if (req.offset() > kMaxPaging || (req.has_limit() && req.limit() > kMaxPaging)) {
    return Status::InvalidArgument("offset and limit must be below 2^62");
  }
  filter.offset = static_cast<std::int64_t>(req.offset());
  if (req.has_limit()) filter.limit = static_cast<std::int64_t>(req.limit());
  std::vector<std::int64_t> unfinished;
  TF_ASSIGN_OR_RETURN(const bank::EpisodePage page,
                      env.bank.ListEpisodesPage(req.bank(), filter, req.counts(), &unfinished));
  for (const bank::EpisodeInfo& e : page.episodes) {
    const bool gone = std::find(unfinished.begin(), unfinished.end(), e.episode_id) != unfinished.end();
    FillEpisode(e, gone, reply->add_episodes());
  }
  reply->set_total(page.total);
  for (const bank::EpisodeCount& c : page.counts) {
    v1::EpisodeCount* out = reply->add_counts();
    out->set_collected_round(c.collected_round);
    out->set_state(EpisodeStateToProto(c.state));
    if (c.outcome.has_value()) out->set_success(*c.outcome == bank::Outcome::kSuccess);
    out->set_truncated(c.truncated);
    out->set_count(c.count);
  }
  return Status::Ok();
}

Status DoGetEpisode(Env& env, const v1::GetEpisodeRequest& req, v1::GetEpisodeReply* reply) {
  if (req.episode_id() <= 0) return Status::InvalidArgument("episode_id must be a positive episode id");
  bool unfinished = false;
  TF_ASSIGN_OR_RETURN(const bank::EpisodeData d, env.bank.GetEpisode(req.episode_id(), req.steps(), &unfinished));
  // Another bank's episode reads as absent, as ExportTraces treats another bank's trace.
  if (!req.bank().empty() && d.info.bank != req.bank()) {
    return Status::NotFound("bank '" + req.bank() + "' has no episode " + std::to_string(req.episode_id()));
  }
  FillEpisode(d.info, unfinished, reply->mutable_episode());
  if (!req.steps()) return Status::Ok();
  TF_ASSIGN_OR_RETURN(const bank::BankInfo info, env.bank.GetBank(d.info.bank));
  const std::int64_t L = d.info.length;
  proto::EncodeTensor(d.keys, {L, info.key_dim}, reply->mutable_keys());
  proto::EncodeTensor(d.actions, {L, info.action_dim}, reply->mutable_actions());
  if (!d.gripper.empty()) proto::EncodeTensor(d.gripper, {L}, reply->mutable_gripper());
  if (!d.head_inputs.empty()) proto::EncodeTensor(d.head_inputs, {L, info.head_input_dim}, reply->mutable_head_inputs());
  return Status::Ok();
}

Status DoStackRound(Env& env, const v1::StackRoundRequest& req, v1::StackRoundReply* reply) {
  bank::StackOptions o;
  switch (req.rule()) {
    case v1::ADMISSION_RULE_SUCCESS: o.rule = bank::AdmissionRule::kSuccess; break;
    case v1::ADMISSION_RULE_FAILURE: o.rule = bank::AdmissionRule::kFailure; break;
    case v1::ADMISSION_RULE_JOINT: o.rule = bank::AdmissionRule::kJoint; break;
    default: return Status::InvalidArgument("name an admission rule: success, failure or joint");
  }
  o.dry_run = req.dry_run();
  if (req.has_expected_round()) o.expected_round = req.expected_round();
  const v1::AlignmentOptions& a = req.alignment();
  if (a.has_vote_neighbors()) o.aligner.vote_neighbors = SaturateInt32(a.vote_neighbors());  // > 1024: refused
  if (a.has_runtime_blend()) o.aligner.runtime_blend = a.runtime_blend();
  if (a.has_runtime_clip()) o.aligner.runtime_clip = a.runtime_clip();
  if (a.has_max_forward_factor()) o.aligner.max_forward_factor = a.max_forward_factor();
  if (a.has_gripper_landmarks()) o.aligner.gripper_landmarks = a.gripper_landmarks();
  if (a.has_gripper_threshold()) o.aligner.gripper_threshold = a.gripper_threshold();
  TF_ASSIGN_OR_RETURN(const bank::StackReport r, env.bank.StackRound(req.bank(), o));
  reply->set_from_round(r.from_round);
  reply->set_round(r.round);
  reply->set_committed(r.committed);
  reply->set_still_recording(r.still_recording);
  reply->set_stale_labeled(r.stale_labeled);
  reply->set_truncated(r.truncated);
  for (const bank::StackedEpisode& e : r.episodes) {
    v1::StackedEpisode* out = reply->add_episodes();
    out->set_episode_id(e.episode_id);
    out->set_task(e.task);
    out->set_success(e.outcome == bank::Outcome::kSuccess);
    out->set_admitted(e.admitted);
    out->set_reason(e.reason);
    out->set_length(e.length);
    out->set_normalized_length(e.normalized_length);
    out->set_holds_removed(e.holds_removed);
    out->set_final_progress(e.final_progress);
    out->set_trace_id(e.trace_id);
  }
  return Status::Ok();
}

Status DoPinRound(Env& env, const v1::PinRoundRequest& req, v1::PinRoundReply* reply) {
  std::optional<std::int64_t> round;
  if (req.has_round()) round = req.round();
  TF_RETURN_IF_ERROR(env.bank.PinRound(req.bank(), round));
  TF_ASSIGN_OR_RETURN(const bank::BankInfo info, env.bank.GetBank(req.bank()));
  return FillBankInfo(env.bank, info, reply->mutable_bank());
}

Status DoForkBank(Env& env, const v1::ForkBankRequest& req, v1::ForkBankReply* reply) {
  TF_RETURN_IF_ERROR(env.bank.ForkBank(req.bank(), req.has_round() ? req.round() : bank::kLatestRound, req.new_name()));
  TF_ASSIGN_OR_RETURN(const bank::BankInfo info, env.bank.GetBank(req.new_name()));
  return FillBankInfo(env.bank, info, reply->mutable_bank());
}

Status DoExportTraces(Env& env, const v1::ExportTracesRequest& req, v1::ExportTracesReply* reply) {
  TF_ASSIGN_OR_RETURN(const bank::BankInfo info, env.bank.GetBank(req.bank()));
  TF_ASSIGN_OR_RETURN(const std::vector<bank::TraceSummary> visible, env.bank.store().ListTraces(req.bank()));
  const std::size_t max = req.max_traces() == 0 ? 1000 : req.max_traces();
  std::vector<std::int64_t> ids;
  if (req.trace_ids_size() > 0) {
    for (std::int64_t id : req.trace_ids()) {
      const bool seen = std::any_of(visible.begin(), visible.end(), [&](const bank::TraceSummary& t) { return t.trace_id == id; });
      if (!seen) return Status::NotFound("bank '" + req.bank() + "' has no trace " + std::to_string(id));
      if (std::find(ids.begin(), ids.end(), id) != ids.end()) {
        return Status::InvalidArgument("trace_ids names trace " + std::to_string(id) + " twice");
      }
      ids.push_back(id);
    }
  } else if (req.has_round()) {
    for (const bank::TraceSummary& t : visible) {
      if (t.round == req.round()) ids.push_back(t.trace_id);
    }
  } else {
    return Status::InvalidArgument("name the traces (trace_ids) or a round to export");
  }
  if (ids.size() > max) {
    return Status::ResourceExhausted(std::to_string(ids.size()) + " traces exceed max_traces " + std::to_string(max) +
                                     "; export them in pages by trace id");
  }
  for (std::int64_t id : ids) {
    TF_ASSIGN_OR_RETURN(const bank::StoredTrace t, req.metadata_only() ? env.bank.store().ReadTraceHeader(id)
                                                                      : env.bank.store().ReadTrace(id));
    v1::StoredTrace* out = reply->add_traces();
    if (req.metadata_only()) {
      out->set_trace_id(t.trace_id);
      out->set_round(t.round);
      v1::Trace* m = out->mutable_trace();
      m->set_task(t.data.task);
      m->set_success(t.data.outcome == bank::Outcome::kSuccess);
      m->set_rollout(t.data.source == bank::Source::kRollout);
      m->set_metadata_json(t.data.metadata_json);
      continue;
    }
    EncodeStoredTrace(t, info, out);
  }
  return Status::Ok();
}

Status DoBackup(Env& env, const v1::BackupRequest& req, v1::BackupReply* reply) {
  if (req.path().empty()) return Status::InvalidArgument("name the backup file");
  TF_ASSIGN_OR_RETURN(const std::int64_t bytes, env.bank.Backup(req.path()));
  reply->set_bytes(bytes);
  return Status::Ok();
}

Status DoVerify(Env& env, const v1::VerifyRequest&, v1::VerifyReply* reply) {
  TF_ASSIGN_OR_RETURN(const bank::VerifyReport r, env.bank.Verify());
  reply->set_ok(r.problems.empty());
  for (const std::string& p : r.problems) reply->add_problems(p);
  reply->set_banks(r.banks);
  reply->set_traces(r.traces);
  reply->set_episodes(r.episodes);
  return Status::Ok();
}

Status DoCloseSession(Env& env, const v1::CloseSessionRequest& req, v1::CloseSessionReply*) {
  return env.bank.CloseSession(req.session_id());
}

Status DoRetrieve(Env& env, const v1::RetrieveRequest& req, v1::RetrieveReply* reply) {
  if (req.has_report()) env.stats.client_reports().Update(req.report());
  bank::RetrieveRequest r;
  r.bank = req.bank();
  r.session_id = req.session_id();
  if (req.has_token()) {
    TF_ASSIGN_OR_RETURN(proto::DecodedTensor token, proto::DecodeTensorShaped(req.token(), "token", {-1}));
    r.token = std::move(token.values);
  }
  r.token_fingerprint = req.token_fingerprint();
  if (req.has_head_input()) {
    TF_ASSIGN_OR_RETURN(proto::DecodedTensor input, proto::DecodeTensorShaped(req.head_input(), "head_input", {-1}));
    r.head_input = std::move(input.values);
  }
  if (req.n_exec() > static_cast<std::uint32_t>(INT32_MAX)) {
    return Status::InvalidArgument("n_exec " + std::to_string(req.n_exec()) + " is above 2^31-1");
  }
  r.n_exec = static_cast<std::int32_t>(req.n_exec());
  if (req.has_k_pos()) r.k_pos = SaturateInt32(req.k_pos());
  if (req.has_k_neg()) r.k_neg = SaturateInt32(req.k_neg());
  if (req.has_horizon()) r.horizon = SaturateInt32(req.horizon());
  switch (req.scope()) {
    case v1::SCOPE_SAME_TASK: r.scope = bank::TaskScope::kSameTask; break;
    case v1::SCOPE_TASKS: r.scope = bank::TaskScope::kTasks; break;
    case v1::SCOPE_WHOLE_BANK: r.scope = bank::TaskScope::kWholeBank; break;
    default: return Status::InvalidArgument("unknown scope " + std::to_string(req.scope()));
  }
  r.tasks.assign(req.tasks().begin(), req.tasks().end());
  if (req.has_as_of_round()) r.as_of_round = req.as_of_round();
  r.deadline = env.deadline;
  TF_ASSIGN_OR_RETURN(const bank::RetrieveResult result, env.bank.Retrieve(r));
  FillWindowSet(result.windows.success, result.horizon, result.action_dim, reply->mutable_success());
  FillWindowSet(result.windows.failure, result.horizon, result.action_dim, reply->mutable_failure());
  if (result.windows.progress.has_value()) reply->set_progress_estimate(*result.windows.progress);
  reply->set_round(result.round);
  proto::EncodeTensor(result.token, {static_cast<std::int64_t>(result.token.size())}, reply->mutable_token());
  reply->set_compute_us(static_cast<std::uint64_t>(std::max<std::int64_t>(result.compute_us, 0)));
  constexpr std::string_view kMethod = "Retrieve";
  const bank::RetrievalTimings& t = result.windows.timings;
  env.stats.RecordStage(kMethod, "engine.session_wait", result.session_wait_us);
  env.stats.RecordStage(kMethod, "engine.advance", t.advance_us);
  env.stats.RecordStage(kMethod, "engine.success_search", t.success_search_us);
  env.stats.RecordStage(kMethod, "engine.failure_search", t.failure_search_us);
  env.stats.RecordStage(kMethod, "engine.windows", t.windows_us);
  env.stats.RecordStage(kMethod, "engine.total", result.compute_us);
  return Status::Ok();
}

Status DoGetStats(Env& env, const v1::GetStatsRequest&, v1::GetStatsReply* reply) {
  reply->set_uptime_s(env.stats.uptime_s());
  for (const MethodSnapshot& m : env.stats.Snapshot()) {
    v1::MethodStats* out = reply->add_methods();
    out->set_method(m.method);
    out->set_requests(m.requests);
    for (const auto& [code, n] : m.errors_by_code) (*out->mutable_errors_by_code())[code] = n;
    out->set_p50_ms(m.p50_ms);
    out->set_p90_ms(m.p90_ms);
    out->set_p99_ms(m.p99_ms);
    out->set_max_ms(m.max_ms);
  }
  reply->set_open_sessions(static_cast<std::int64_t>(env.bank.SessionCount()));
  reply->set_malformed_requests(env.stats.malformed());
  reply->set_late_reads(env.stats.late_reads());
  if (const auto c = env.bank.SearchCombinerStats()) {
    reply->set_searches(c->searches);
    reply->set_search_passes(c->batches);
    reply->set_batched_searches(c->batched_searches);
    reply->set_largest_batch(c->largest_batch);
  }
  for (const StageSnapshot& st : env.stats.StageSnapshots()) {
    v1::StageStats* out = reply->add_stages();
    out->set_stage(st.stage);
    out->set_count(st.count);
    out->set_mean_ms(st.mean_ms);
    out->set_p50_ms(st.p50_ms);
    out->set_p90_ms(st.p90_ms);
    out->set_p99_ms(st.p99_ms);
    out->set_max_ms(st.max_ms);
    out->set_total_ms(st.total_ms);
  }
  return Status::Ok();
}

// Parses the payload as Req, runs fn, serializes the Reply into `out`.
template <typename Req, typename Rep>
Status Run(Env& env, const std::string& payload, std::string* out, Status (*fn)(Env&, const Req&, Rep*)) {
  Req req;
  if (!req.ParseFromString(payload)) {
    return Status::InvalidArgument("payload is not a valid " + Req().GetTypeName());
  }
  Rep rep;
  TF_RETURN_IF_ERROR(fn(env, req, &rep));
  if (!rep.SerializeToString(out)) return Status::Internal("cannot serialize " + Rep().GetTypeName());
  return Status::Ok();
}

struct Method {
  std::string name;
  Role role;
  Status (*call)(Env&, const std::string&, std::string*);
};

template <typename Req, typename Rep, Status (*Fn)(Env&, const Req&, Rep*)>
Status Call(Env& env, const std::string& payload, std::string* out) {
  return Run<Req, Rep>(env, payload, out, Fn);
}

const std::vector<Method>& Methods() {
  static const std::vector<Method> kMethods = [] {
    const std::string p(kMethodPrefix);
    return std::vector<Method>{
        {p + "Health", Role::kReader, &Call<v1::HealthRequest, v1::HealthReply, &DoHealth>},
        {p + "GetInfo", Role::kReader, &Call<v1::GetInfoRequest, v1::GetInfoReply, &DoGetInfo>},
        {p + "CreateBank", Role::kAdmin, &Call<v1::CreateBankRequest, v1::CreateBankReply, &DoCreateBank>},
        {p + "ImportTraces", Role::kAdmin, &Call<v1::ImportTracesRequest, v1::ImportTracesReply, &DoImportTraces>},
        {p + "OpenSession", Role::kReader, &Call<v1::OpenSessionRequest, v1::OpenSessionReply, &DoOpenSession>},
        {p + "CloseSession", Role::kReader, &Call<v1::CloseSessionRequest, v1::CloseSessionReply, &DoCloseSession>},
        {p + "Retrieve", Role::kReader, &Call<v1::RetrieveRequest, v1::RetrieveReply, &DoRetrieve>},
        {p + "GetStats", Role::kReader, &Call<v1::GetStatsRequest, v1::GetStatsReply, &DoGetStats>},
        {p + "RecordSteps", Role::kReader, &Call<v1::RecordStepsRequest, v1::RecordStepsReply, &DoRecordSteps>},
        {p + "FinishEpisode", Role::kReader,
         &Call<v1::FinishEpisodeRequest, v1::FinishEpisodeReply, &DoFinishEpisode>},
        {p + "ListEpisodes", Role::kReader, &Call<v1::ListEpisodesRequest, v1::ListEpisodesReply, &DoListEpisodes>},
        {p + "GetEpisode", Role::kReader, &Call<v1::GetEpisodeRequest, v1::GetEpisodeReply, &DoGetEpisode>},
        {p + "StackRound", Role::kAdmin, &Call<v1::StackRoundRequest, v1::StackRoundReply, &DoStackRound>},
        {p + "PinRound", Role::kAdmin, &Call<v1::PinRoundRequest, v1::PinRoundReply, &DoPinRound>},
        {p + "ForkBank", Role::kAdmin, &Call<v1::ForkBankRequest, v1::ForkBankReply, &DoForkBank>},
        {p + "ExportTraces", Role::kReader, &Call<v1::ExportTracesRequest, v1::ExportTracesReply, &DoExportTraces>},
        {p + "Backup", Role::kAdmin, &Call<v1::BackupRequest, v1::BackupReply, &DoBackup>},
        {p + "Verify", Role::kAdmin, &Call<v1::VerifyRequest, v1::VerifyReply, &DoVerify>},
    };
  }();
  return kMethods;
}

const Method* FindMethod(std::string_view name) {
  for (const Method& m : Methods()) {
    if (m.name == name) return &m;
  }
  return nullptr;
}

std::string MethodList() {
  std::string s;
  for (const Method& m : Methods()) s += (s.empty() ? "" : ", ") + m.name.substr(kMethodPrefix.size());
  return s;
}

}  // namespace

// ---- Service ---------------------------------------------------------------------------

const std::vector<std::string>& Service::MethodNames() {
  static const std::vector<std::string> kNames = [] {
    std::vector<std::string> names;
    for (const Method& m : Methods()) names.push_back(m.name);
    return names;
  }();
  return kNames;
}

std::optional<Role> Service::RequiredRole(std::string_view method) {
  const Method* m = FindMethod(method);
  if (m == nullptr) return std::nullopt;
  return m->role;
}

Service::Service(bank::TraceBank* bank, ServiceOptions options)
    : bank_(bank), options_(options), stats_(MethodNames()) {}

v1::ReplyEnvelope Service::Handle(const v1::RequestEnvelope& request, Role role) {
  CallContext context;
  context.role = role;
  return Handle(request, context);
}

v1::ReplyEnvelope Service::Handle(const v1::RequestEnvelope& request, const CallContext& context) {
  const Clock::time_point started = Clock::now();
  const std::uint32_t deadline_ms = request.deadline_ms() == 0 ? options_.default_deadline_ms : request.deadline_ms();
  const Clock::time_point deadline = context.received + std::chrono::milliseconds(deadline_ms);
  const Method* method = FindMethod(request.method());

  std::string payload;
  Status status;
  if (request.protocol_version() > kProtocolVersion) {
    status = {StatusCode::kUnimplemented, "protocol version " + std::to_string(request.protocol_version()) +
                                              " is not supported; this server speaks version " +
                                              std::to_string(kProtocolVersion)};
  } else if (request.method().empty()) {
    status = Status::InvalidArgument("the envelope names no method (e.g. \"traceflow.v1.TraceBank/Health\")");
  } else if (method == nullptr) {
    status = {StatusCode::kUnimplemented, "unknown method '" + Printable(request.method()) + "'; this server (" +
                                              kServerVersion + ") implements " + std::string(kMethodPrefix) + "{" +
                                              MethodList() + "}"};
  } else if (started > deadline) {
    status = Status::DeadlineExceeded("deadline of " + std::to_string(deadline_ms) +
                                      " ms passed before the request started (it waited " +
                                      std::to_string(MicrosSince(context.received, started) / 1000) + " ms in the queue)");
  } else if (method->role == Role::kAdmin && context.role != Role::kAdmin) {
    status = Status::PermissionDenied(method->name + " needs the admin role; this client is a " +
                                      RoleName(context.role));
  } else {
    Env env{*bank_, stats_, deadline};
    const Clock::time_point call_start = Clock::now();
    try {
      status = method->call(env, request.payload(), &payload);
    } catch (const std::exception& e) {
      status = Status::Internal(std::string("unexpected error: ") + e.what());
    }
    const Clock::time_point finished = Clock::now();
    stats_.RecordStage(method->name, "handle", MicrosSince(call_start, finished));
    if (finished > deadline) {
      status = Status::DeadlineExceeded(
          "deadline of " + std::to_string(deadline_ms) + " ms passed while the request ran (" +
          std::to_string(MicrosSince(context.received, finished) / 1000) + " ms since receipt); the reply was dropped" +
          (status.ok() ? "; a change it made stands (read it back before retrying a write)" : ""));
    }
  }

  v1::ReplyEnvelope reply;
  reply.set_request_id(request.request_id());
  reply.set_code(proto::ToWire(status.code()));
  if (status.ok()) {
    reply.set_payload(std::move(payload));
  } else {
    reply.set_message(status.message());
  }
  const std::int64_t latency_us = MicrosSince(context.received, Clock::now());
  reply.set_server_time_us(static_cast<std::uint64_t>(std::max<std::int64_t>(latency_us, 0)));
  const std::string_view stats_name = method != nullptr ? std::string_view(method->name) : kUnknownMethod;
  stats_.Record(stats_name, status.code(), latency_us);
  spdlog::debug("request method={} code={} latency_us={} request_id={} peer={}", Printable(request.method()),
                StatusCodeName(status.code()), latency_us, request.request_id(), context.peer);
  return reply;
}

v1::ReplyEnvelope Service::HandleBytes(const void* data, std::size_t size, const CallContext& context,
                                       std::string* method) {
  const Clock::time_point started = Clock::now();
  if (size > options_.max_request_bytes) {
    return Refuse(data, size,
                  Status::ResourceExhausted("request of " + std::to_string(size) + " bytes exceeds the limit of " +
                                            std::to_string(options_.max_request_bytes) + " bytes"),
                  context);
  }
  v1::RequestEnvelope request;
  if (!request.ParseFromArray(data, static_cast<int>(size))) {
    stats_.RecordMalformed();
    const EnvelopeHeader header = PeekEnvelopeHeader(data, size);
    v1::ReplyEnvelope reply;
    reply.set_request_id(header.request_id);
    reply.set_code(v1::INVALID_ARGUMENT);
    reply.set_message("the request (" + std::to_string(size) + " bytes) is not a valid traceflow.v1.RequestEnvelope");
    const std::int64_t latency_us = MicrosSince(context.received, Clock::now());
    reply.set_server_time_us(static_cast<std::uint64_t>(std::max<std::int64_t>(latency_us, 0)));
    spdlog::debug("request method=<malformed> code=INVALID_ARGUMENT latency_us={} request_id={} peer={} bytes={}",
                  latency_us, header.request_id, context.peer, size);
    return reply;
  }
  const Method* known = FindMethod(request.method());
  if (known != nullptr) {
    stats_.RecordStage(known->name, "queue", MicrosSince(context.received, started));
    stats_.RecordStage(known->name, "parse", MicrosSince(started, Clock::now()));
    if (method != nullptr) *method = known->name;
  }
  return Handle(request, context);
}

v1::ReplyEnvelope Service::Refuse(const void* data, std::size_t size, const Status& status,
                                  const CallContext& context) {
  const EnvelopeHeader header = PeekEnvelopeHeader(data, size);
  const Status s = status.ok() ? Status::Internal("refused with an OK status") : status;
  v1::ReplyEnvelope reply;
  reply.set_request_id(header.request_id);
  reply.set_code(proto::ToWire(s.code()));
  reply.set_message(s.message());
  const std::int64_t latency_us = MicrosSince(context.received, Clock::now());
  reply.set_server_time_us(static_cast<std::uint64_t>(std::max<std::int64_t>(latency_us, 0)));
  stats_.Record(header.method, s.code(), latency_us);
  spdlog::debug("request method={} code={} latency_us={} request_id={} peer={} bytes={}", Printable(header.method),
                StatusCodeName(s.code()), latency_us, header.request_id, context.peer, size);
  return reply;
}

EnvelopeHeader PeekEnvelopeHeader(const void* data, std::size_t size) {
  EnvelopeHeader h;
  if (data == nullptr || size == 0) return h;
  namespace io = google::protobuf::io;
  io::CodedInputStream in(static_cast<const std::uint8_t*>(data),
                          static_cast<int>(std::min<std::size_t>(size, static_cast<std::size_t>(INT_MAX))));
  while (true) {
    const std::uint32_t tag = in.ReadTag();
    if (tag == 0) return h;
    const std::uint32_t field = tag >> 3;
    switch (tag & 7) {
      case 0: {  // varint
        std::uint64_t v = 0;
        if (!in.ReadVarint64(&v)) return h;
        if (field == 2) h.request_id = v;
        break;
      }
      case 1: {  // fixed64
        std::uint64_t v = 0;
        if (!in.ReadLittleEndian64(&v)) return h;
        break;
      }
      case 2: {  // length-delimited
        std::uint32_t len = 0;
        if (!in.ReadVarint32(&len)) return h;
        if (field == 1 && len <= 1024) {
          std::string method;
          if (!in.ReadString(&method, static_cast<int>(len))) return h;
          h.method = std::move(method);
        } else if (len > static_cast<std::uint32_t>(INT_MAX) || !in.Skip(static_cast<int>(len))) {
          return h;
        }
        break;
      }
      case 5: {  // fixed32
        std::uint32_t v = 0;
        if (!in.ReadLittleEndian32(&v)) return h;
        break;
      }
      default:
        return h;  // groups or garbage: stop here
    }
  }
}

}  // namespace traceflow::server
