#include "client/inspect/page_parts.h"

#include <ctime>

#include "client/inspect/html.h"

namespace traceflow::inspect {

std::string_view StateName(v1::EpisodeState state) {
  switch (state) {
    case v1::EPISODE_STATE_RECORDING: return "recording";
    case v1::EPISODE_STATE_LABELED: return "labeled";
    case v1::EPISODE_STATE_ADMITTED: return "admitted";
    case v1::EPISODE_STATE_REJECTED: return "rejected";
    default: return "unspecified";
  }
}

std::optional<v1::EpisodeState> ParseStateName(std::string_view name) {
  for (v1::EpisodeState s : {v1::EPISODE_STATE_RECORDING, v1::EPISODE_STATE_LABELED, v1::EPISODE_STATE_ADMITTED,
                             v1::EPISODE_STATE_REJECTED}) {
    if (name == StateName(s)) return s;
  }
  return std::nullopt;
}

std::string ShortFingerprint(const std::string& fingerprint) {
  if (fingerprint.empty()) return "none";
  return "<abbr title=\"" + Escape(fingerprint) + "\">" + Escape(fingerprint.substr(0, 12)) + "</abbr>";
}

std::string UnixTime(std::int64_t seconds) {
  if (seconds == 0) return "\u2014";
  const std::time_t t = static_cast<std::time_t>(seconds);
  std::tm tm{};
  if (gmtime_r(&t, &tm) == nullptr) return "\u2014";
  char buf[40];
  if (std::strftime(buf, sizeof buf, "%Y-%m-%d %H:%M:%S UTC", &tm) == 0) return "\u2014";
  return Escape(buf);
}

}  // namespace traceflow::inspect
