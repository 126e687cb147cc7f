// BankReader: the read-only half of the TraceBank contract, all the inspector may call
// (Health, GetInfo, GetStats, ListEpisodes, GetEpisode, ExportTraces, and Retrieve without a
// session).
// ReadOnlyBank implements it over a TraceBankClient it owns and never exposes, so no write
// (CreateBank, ImportTraces, RecordSteps, FinishEpisode, StackRound, PinRound, ForkBank,
// Backup) can be issued through it: the inspector is read-only by construction.
//
// Thread safety: ReadOnlyBank serializes its calls with a mutex (one TraceBankClient, one
// socket), so the HTTP server's worker threads may share one instance.
#pragma once

#include <memory>
#include <mutex>

#include "client/trace_bank_client.h"
#include "common/status.h"
#include "traceflow/v1/tracebank.pb.h"

namespace traceflow::inspect {

class BankReader {
 public:
  virtual ~BankReader() = default;
  // Liveness of the server.
  virtual Result<v1::HealthReply> Health() = 0;
  // Banks and their counts (one bank, or every bank when `bank` is empty).
  virtual Result<v1::GetInfoReply> GetInfo(const v1::GetInfoRequest& request) = 0;
  // The server's request counters and latency percentiles.
  virtual Result<v1::GetStatsReply> GetStats() = 0;
  // A bank's episodes, filtered by state and collected round.
  virtual Result<v1::ListEpisodesReply> ListEpisodes(const v1::ListEpisodesRequest& request) = 0;
  // Whole stored traces (keys, actions, progress).
  virtual Result<v1::ExportTracesReply> ExportTraces(const v1::ExportTracesRequest& request) = 0;
  // One episode, with its recorded steps when asked.
  virtual Result<v1::GetEpisodeReply> GetEpisode(const v1::GetEpisodeRequest& request) = 0;
  // A stateless retrieval (session_id 0: no session is opened, advanced or recorded into);
  // a request naming a session is INVALID_ARGUMENT before anything is sent.
  virtual Result<v1::RetrieveReply> Retrieve(const v1::RetrieveRequest& request) = 0;
};

class ReadOnlyBank final : public BankReader {
 public:
  // Creates the client (it connects in the background; an absent server is not an error
  // here). INVALID_ARGUMENT for malformed options.
  static Result<std::unique_ptr<ReadOnlyBank>> Create(client::ClientOptions options);

  Result<v1::HealthReply> Health() override;
  Result<v1::GetInfoReply> GetInfo(const v1::GetInfoRequest& request) override;
  Result<v1::GetStatsReply> GetStats() override;
  Result<v1::ListEpisodesReply> ListEpisodes(const v1::ListEpisodesRequest& request) override;
  Result<v1::ExportTracesReply> ExportTraces(const v1::ExportTracesRequest& request) override;
  Result<v1::GetEpisodeReply> GetEpisode(const v1::GetEpisodeRequest& request) override;
  Result<v1::RetrieveReply> Retrieve(const v1::RetrieveRequest& request) override;

 private:
  explicit ReadOnlyBank(client::TraceBankClient client) : client_(std::move(client)) {}
  std::mutex mu_;
  client::TraceBankClient client_;  // guarded by mu_
};

}  // namespace traceflow::inspect
