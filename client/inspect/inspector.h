// Inspector: the pages of tracebank-inspect (docs/inspector.md), built from the read-only
// calls of a BankReader. A request is (method, path, query parameters); the answer is a
// whole HTML page with its HTTP status: 200, 400 for a malformed name, id or parameter,
// 404 for an unknown path, bank, episode or page, 405 for a method other than GET or HEAD,
// 503 when the server cannot be reached, 502 when it answered with another error. Never
// throws; bad input never yields 500.
//
// Thread safety: Handle may be called from several threads at once (the /live page's
// previous sample is guarded by a mutex; the reader serializes its own calls).
#pragma once

#include <chrono>
#include <cstdint>
#include <mutex>
#include <optional>
#include <string>
#include <string_view>
#include <utility>
#include <vector>

#include "client/inspect/bank_reader.h"

namespace traceflow::inspect {

struct InspectorOptions {
  std::int64_t page_size = 50;   // episodes per page of /banks/NAME/episodes
  std::string server_label;      // the server's endpoint, shown in the footer
};

struct Response {
  int status = 200;
  std::string html;
};

using Params = std::vector<std::pair<std::string, std::string>>;

class Inspector {
 public:
  // `reader` must outlive the inspector.
  Inspector(BankReader* reader, InspectorOptions options);

  // The page for `method` `path` with query `params` (decoded).
  Response Handle(std::string_view method, std::string_view path, const Params& params);

 private:
  Response Banks();
  Response Rounds(const std::string& bank);
  Response Episodes(const std::string& bank, const Params& params);
  Response Episode(const std::string& bank, std::string_view id);
  // /banks/NAME/episodes/ID/explain?step=J[&k_pos=&k_neg=&horizon=]: a stateless
  // retrieval with the step's recorded key, the windows beside the executed actions.
  Response Explain(const std::string& bank, std::string_view id, const Params& params);
  Response Live();
  // The episode `id` of `bank` with its recorded steps; on failure, empty with `*failed` set
  // to its page (404 for an unknown episode or another bank's).
  std::optional<v1::GetEpisodeReply> EpisodeWithSteps(const std::string& bank, std::int64_t id, Response* failed);
  // The page of a failed call: 503 when the server is unreachable, 404 for NOT_FOUND.
  Response CallFailed(const Status& status, std::string_view what, const std::string& bank = "");
  // A whole page: the shared header (links to every page, and the bank's pages when `bank`
  // is set), the title as <title> and <h1>, then `body`.
  std::string Page(const std::string& title, const std::string& body, const std::string& bank = "",
                   bool refresh = false) const;
  Response ErrorPage(int status, const std::string& title, const std::string& detail, const std::string& bank = "");

  BankReader* reader_;
  InspectorOptions options_;

  // /live: the previous view's sample, for the request rate since then.
  struct Sample {
    std::chrono::steady_clock::time_point at;
    std::vector<std::pair<std::string, std::uint64_t>> requests;  // by method
    bool valid = false;
  };
  std::mutex live_mu_;
  Sample previous_;  // guarded by live_mu_
};

}  // namespace traceflow::inspect
