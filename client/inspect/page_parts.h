// Small pieces of the inspector's pages that know the contract's types: episode state
// names as the URL spells them, short fingerprints, times. Pure; safe from several threads.
#pragma once

#include <cstdint>
#include <optional>
#include <string>
#include <string_view>

#include "traceflow/v1/tracebank.pb.h"

namespace traceflow::inspect {

// "recording", "labeled", "admitted", "rejected" (the ?state= values), "unspecified".
std::string_view StateName(v1::EpisodeState state);
// The state a ?state= value names; empty for anything else (also for "").
std::optional<v1::EpisodeState> ParseStateName(std::string_view name);
// The first 12 hex digits of a head fingerprint, escaped, with the whole one as a tooltip;
// "none" for an empty fingerprint.
std::string ShortFingerprint(const std::string& fingerprint);
// "2026-12-25 07:25:33 UTC"; "—" for 0.
std::string UnixTime(std::int64_t seconds);

}  // namespace traceflow::inspect
