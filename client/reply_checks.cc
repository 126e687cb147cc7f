#include "client/reply_checks.h"

#include <cmath>
#include <set>
#include <string>

#include "proto/tensor_codec.h"

namespace traceflow::client {
namespace {

Status Bad(const std::string& what) { return Status::InvalidArgument(what); }

// Every per-window field holds `k` entries.
Status CheckWindowFields(const v1::WindowSet& set, std::int64_t k, const std::string& what) {
  const auto sizes = {std::pair<const char*, int>{"trace_id", set.trace_id_size()},
                      {"anchor_step", set.anchor_step_size()},
                      {"start_step", set.start_step_size()},
                      {"similarity", set.similarity_size()},
                      {"progress", set.progress_size()}};
  for (const auto& [field, n] : sizes) {
    if (n != k) {
      return Bad(what + ": " + std::to_string(k) + " windows but " + std::to_string(n) + " " + field + " entries");
    }
  }
  return Status::Ok();
}

// One outcome's windows; sets *k and *action_dim (0 when absent).
Status CheckWindowSet(const v1::WindowSet& set, std::int64_t k_max, std::int64_t horizon, bool success,
                      std::int64_t* k, std::int64_t* action_dim) {
  const std::string what = success ? "success windows" : "failure windows";
  *k = 0;
  *action_dim = 0;
  const v1::Tensor& t = set.windows();
  if (t.shape_size() != 0 || !t.data().empty()) {
    TF_ASSIGN_OR_RETURN(proto::DecodedTensor decoded, proto::DecodeTensorShaped(t, what, {-1, horizon, -1}));
    *k = decoded.shape[0];
    *action_dim = decoded.shape[2];
    if (*action_dim < 1) return Bad(what + ": action_dim " + std::to_string(*action_dim) + " is not positive");
  }
  if (*k > k_max) {
    return Bad(what + ": " + std::to_string(*k) + " windows, more than the " + std::to_string(k_max) + " asked for");
  }
  TF_RETURN_IF_ERROR(CheckWindowFields(set, *k, what));
  std::set<std::int64_t> traces;
  for (int i = 0; i < *k; ++i) {
    const std::string at = what + " [" + std::to_string(i) + "]: ";
    if (set.trace_id(i) <= 0) return Bad(at + "trace_id " + std::to_string(set.trace_id(i)) + " is not positive");
    if (success && !traces.insert(set.trace_id(i)).second) {
      return Bad(at + "trace " + std::to_string(set.trace_id(i)) + " appears twice (one success window per trace)");
    }
    if (set.anchor_step(i) < 0 || set.start_step(i) < 0) {
      return Bad(at + "negative step (anchor " + std::to_string(set.anchor_step(i)) + ", start " +
                 std::to_string(set.start_step(i)) + ")");
    }
    const float s = set.similarity(i);
    if (!std::isfinite(s) || std::fabs(s) > kMaxAbsSimilarity) {
      return Bad(at + "similarity " + std::to_string(s) + " is not a cosine similarity");
    }
    const float p = set.progress(i);
    if (!(p >= 0.0f && p <= 1.0f)) return Bad(at + "progress " + std::to_string(p) + " is not in [0, 1]");
  }
  return Status::Ok();
}

}  // namespace

Status CheckRetrieveReply(const v1::RetrieveRequest& request, const v1::RetrieveReply& reply) {
  const std::int64_t horizon = request.has_horizon() ? request.horizon() : 10;
  const std::int64_t k_pos = request.has_k_pos() ? request.k_pos() : 16;
  const std::int64_t k_neg = request.has_k_neg() ? request.k_neg() : 8;
  std::int64_t k_s = 0, k_f = 0, a_s = 0, a_f = 0;
  TF_RETURN_IF_ERROR(CheckWindowSet(reply.success(), k_pos, horizon, true, &k_s, &a_s));
  TF_RETURN_IF_ERROR(CheckWindowSet(reply.failure(), k_neg, horizon, false, &k_f, &a_f));
  if (a_s != 0 && a_f != 0 && a_s != a_f) {
    return Bad("success windows hold " + std::to_string(a_s) + " action dims, failure windows " + std::to_string(a_f));
  }
  if (reply.has_progress_estimate()) {
    const float p = reply.progress_estimate();
    if (!(p >= 0.0f && p <= 1.0f)) return Bad("progress_estimate " + std::to_string(p) + " is not in [0, 1]");
  }
  if (reply.round() < 0) return Bad("round " + std::to_string(reply.round()) + " is negative");
  if (request.session_id() == 0 && request.has_as_of_round() && reply.round() > request.as_of_round()) {
    return Bad("round " + std::to_string(reply.round()) + " is newer than the as_of_round " +
               std::to_string(request.as_of_round()) + " asked for");
  }
  const v1::Tensor& t = reply.token();
  if (t.shape_size() != 0 || !t.data().empty()) {
    TF_ASSIGN_OR_RETURN(proto::DecodedTensor token, proto::DecodeTensorShaped(t, "reply token", {-1}));
    if (token.values.empty()) return Bad("reply token is empty");
    if (request.has_token() && request.token().shape_size() == 1 && token.shape[0] != request.token().shape(0)) {
      return Bad("reply token has " + std::to_string(token.shape[0]) + " values, the query token " +
                 std::to_string(request.token().shape(0)));
    }
    double sq = 0.0;
    for (float x : token.values) sq += static_cast<double>(x) * static_cast<double>(x);
    if (std::fabs(std::sqrt(sq) - 1.0) > kUnitNormTolerance) {
      return Bad("reply token norm " + std::to_string(std::sqrt(sq)) + " is not 1");
    }
  }
  return Status::Ok();
}

Status CheckRecordStepsReply(const v1::RecordStepsRequest& request, const v1::RecordStepsReply& reply) {
  const std::int64_t n = request.actions().shape_size() > 0 ? request.actions().shape(0) : 0;
  if (reply.length() < request.first_step() + n) {
    return Bad("length " + std::to_string(reply.length()) + " but " + std::to_string(n) + " steps were sent from step " +
               std::to_string(request.first_step()));
  }
  return Status::Ok();
}

Status CheckOpenSessionReply(const v1::OpenSessionRequest& request, const v1::OpenSessionReply& reply) {
  if (reply.session_id() == 0) return Bad("session_id 0");
  if (reply.as_of_round() < 0) return Bad("as_of_round " + std::to_string(reply.as_of_round()) + " is negative");
  const std::string episode = "episode_id " + std::to_string(reply.episode_id());
  if (request.resume_episode_id() != 0) {
    if (reply.episode_id() != request.resume_episode_id()) {
      return Bad(episode + ", not the episode " + std::to_string(request.resume_episode_id()) + " resumed");
    }
    return Status::Ok();
  }
  if (request.has_as_of_round() && reply.as_of_round() != request.as_of_round()) {
    return Bad("as_of_round " + std::to_string(reply.as_of_round()) + ", not the " +
               std::to_string(request.as_of_round()) + " asked for");
  }
  if (request.record() && reply.episode_id() <= 0) return Bad(episode + " for a recording session");
  if (!request.record() && reply.episode_id() != 0) return Bad(episode + " for a session that does not record");
  return Status::Ok();
}

Status CheckFinishEpisodeReply(const v1::FinishEpisodeRequest& request, const v1::FinishEpisodeReply& reply) {
  const v1::Episode& e = reply.episode();
  if (e.episode_id() != request.episode_id()) {
    return Bad("episode " + std::to_string(e.episode_id()) + ", not the " + std::to_string(request.episode_id()) +
               " labeled");
  }
  if (!e.has_success() || e.success() != request.success()) {
    return Bad(std::string("episode ") + std::to_string(e.episode_id()) + " does not carry the bit sent (" +
               (request.success() ? "success" : "failure") + ")");
  }
  if (e.state() != v1::EPISODE_STATE_LABELED && e.state() != v1::EPISODE_STATE_ADMITTED &&
      e.state() != v1::EPISODE_STATE_REJECTED) {
    return Bad("episode " + std::to_string(e.episode_id()) + " is in state " + v1::EpisodeState_Name(e.state()) +
               " after labeling");
  }
  if (e.length() < 0) return Bad("episode length " + std::to_string(e.length()) + " is negative");
  return Status::Ok();
}

Status CheckImportTracesReply(const v1::ImportTracesRequest& request, const v1::ImportTracesReply& reply) {
  if (reply.trace_ids_size() != request.traces_size()) {
    return Bad(std::to_string(reply.trace_ids_size()) + " trace ids for " + std::to_string(request.traces_size()) +
               " traces");
  }
  std::set<std::int64_t> ids;
  for (std::int64_t id : reply.trace_ids()) {
    if (id <= 0 || !ids.insert(id).second) return Bad("trace id " + std::to_string(id) + " is not positive and unique");
  }
  return Status::Ok();
}

}  // namespace traceflow::client
