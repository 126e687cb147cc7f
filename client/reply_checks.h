// Reply checks: what a TraceBank reply must satisfy, given the request it answers, before
// a caller may act on it (docs/client.md, "Reply checks"). The typed calls of
// TraceBankClient run them; a reply that does not fit is reported as an error of the bank
// (INTERNAL, CallInfo::reply_rejected) and never reaches the caller as a value.
// The checks are request-only: what a caller knows beyond the request (the sidecar's
// chunk shape, the round of its session) it checks itself. Each returns OK, or
// INVALID_ARGUMENT naming the field that does not fit.
// Pure functions: safe to call from several threads at once.
#pragma once

#include "common/status.h"
#include "traceflow/v1/tracebank.pb.h"

namespace traceflow::client {

// Cosine similarities of unit keys lie in [-1, 1]; keys are unit within 1e-3, so a stored
// pair may reach 1.002. Anything beyond this bound is not a similarity.
inline constexpr float kMaxAbsSimilarity = 1.01f;
// A query token is a unit vector: |‖z‖ − 1| ≤ this (the store's tolerance for keys).
inline constexpr double kUnitNormTolerance = 1e-3;

// Windows [K, H, A] per outcome with K ≤ the request's k_pos / k_neg (16 / 8 when unset),
// H = its horizon (10 when unset), one A ≥ 1 for both outcomes, finite values; per window
// one trace_id (> 0; distinct among successes), anchor_step and start_step (≥ 0),
// similarity (finite, |s| ≤ kMaxAbsSimilarity) and progress (in [0, 1]); the progress
// estimate, if present, in [0, 1]; round ≥ 0 and, for a stateless query with as_of_round,
// ≤ that round; the token, if present, a finite unit vector [key_dim] (the request's size
// when the request carried a token).
Status CheckRetrieveReply(const v1::RetrieveRequest& request, const v1::RetrieveReply& reply);

// length ≥ first_step + n (n = the request's action rows): the steps sent are stored.
// (A caller that is the episode's only writer may demand equality.)
Status CheckRecordStepsReply(const v1::RecordStepsRequest& request, const v1::RecordStepsReply& reply);

// session_id ≠ 0; as_of_round ≥ 0 and, when asked for (and not resuming), equal to it;
// episode_id = resume_episode_id when resuming, > 0 when recording, 0 otherwise.
Status CheckOpenSessionReply(const v1::OpenSessionRequest& request, const v1::OpenSessionReply& reply);

// The episode is the one named, carries the bit sent, and is no longer recording.
Status CheckFinishEpisodeReply(const v1::FinishEpisodeRequest& request, const v1::FinishEpisodeReply& reply);

// One trace id per trace sent, each > 0, all distinct.
Status CheckImportTracesReply(const v1::ImportTracesRequest& request, const v1::ImportTracesReply& reply);

}  // namespace traceflow::client
