// What the sidecar demands of a reply beyond what its request alone implies
// (client/reply_checks.h checks that part inside the client): the sidecar is the only
// writer of its episode and knows the round of its session. docs/sidecar.md, "Reply checks".
// Pure functions.
#pragma once

#include <cstdint>

#include "common/status.h"
#include "traceflow/v1/tracebank.pb.h"

namespace traceflow::sidecar {

// The bank's length after `steps` steps sent from `first_step` to an episode nobody else
// writes: exactly first_step + steps. INTERNAL otherwise (the bank's error: the steps stay
// buffered).
Status CheckRecordedLength(std::int64_t first_step, std::int64_t steps, std::int64_t length);

// A session reopened to resume an episode sees the round the episode was collected under
// (`episode_round`, from the episode's first session). INTERNAL otherwise.
Status CheckResumedRound(const v1::OpenSessionRequest& request, const v1::OpenSessionReply& reply,
                         std::int64_t episode_round);

// A session's Retrieve sees no round newer than the session's (`session_round`, from its
// OpenSession; < 0: unknown, nothing checked). INTERNAL otherwise.
Status CheckSessionRound(const v1::RetrieveReply& reply, std::int64_t session_round);

}  // namespace traceflow::sidecar
