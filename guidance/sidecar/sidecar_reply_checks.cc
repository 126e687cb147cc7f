#include "guidance/sidecar/sidecar_reply_checks.h"

#include <string>

namespace traceflow::sidecar {

Status CheckRecordedLength(std::int64_t first_step, std::int64_t steps, std::int64_t length) {
  if (length == first_step + steps) return Status::Ok();
  return Status::Internal("RecordSteps: the bank reports length " + std::to_string(length) + " after " +
                          std::to_string(steps) + " steps sent from step " + std::to_string(first_step) +
                          " (expected " + std::to_string(first_step + steps) + "); the steps stay buffered");
}

Status CheckResumedRound(const v1::OpenSessionRequest& request, const v1::OpenSessionReply& reply,
                         std::int64_t episode_round) {
  if (request.resume_episode_id() == 0 || episode_round < 0 || reply.as_of_round() == episode_round) {
    return Status::Ok();
  }
  return Status::Internal("OpenSession: the session resuming episode " + std::to_string(request.resume_episode_id()) +
                          " sees round " + std::to_string(reply.as_of_round()) + ", not the episode's round " +
                          std::to_string(episode_round));
}

Status CheckSessionRound(const v1::RetrieveReply& reply, std::int64_t session_round) {
  if (session_round < 0 || reply.round() <= session_round) return Status::Ok();
  return Status::Internal("Retrieve: round " + std::to_string(reply.round()) + " is newer than the session's round " +
                          std::to_string(session_round));
}

}  // namespace traceflow::sidecar
