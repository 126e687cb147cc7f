#include "client/inspect/bank_reader.h"

#include <memory>
#include <utility>

namespace traceflow::inspect {

Result<std::unique_ptr<ReadOnlyBank>> ReadOnlyBank::Create(client::ClientOptions options) {
  TF_ASSIGN_OR_RETURN(auto c, client::TraceBankClient::Create(std::move(options)));
  return std::unique_ptr<ReadOnlyBank>(new ReadOnlyBank(std::move(c)));
}

Result<v1::HealthReply> ReadOnlyBank::Health() {
  std::lock_guard<std::mutex> lock(mu_);
  return client_.Health();
}

Result<v1::GetInfoReply> ReadOnlyBank::GetInfo(const v1::GetInfoRequest& request) {
  std::lock_guard<std::mutex> lock(mu_);
  return client_.GetInfo(request);
}

Result<v1::GetStatsReply> ReadOnlyBank::GetStats() {
  std::lock_guard<std::mutex> lock(mu_);
  return client_.GetStats();
}

Result<v1::ListEpisodesReply> ReadOnlyBank::ListEpisodes(const v1::ListEpisodesRequest& request) {
  std::lock_guard<std::mutex> lock(mu_);
  return client_.ListEpisodes(request);
}

Result<v1::ExportTracesReply> ReadOnlyBank::ExportTraces(const v1::ExportTracesRequest& request) {
  std::lock_guard<std::mutex> lock(mu_);
  return client_.ExportTraces(request);
}

Result<v1::GetEpisodeReply> ReadOnlyBank::GetEpisode(const v1::GetEpisodeRequest& request) {
  std::lock_guard<std::mutex> lock(mu_);
  return client_.GetEpisode(request);
}

Result<v1::RetrieveReply> ReadOnlyBank::Retrieve(const v1::RetrieveRequest& request) {
  if (request.session_id() != 0) return Status::InvalidArgument("the inspector retrieves without a session");
  std::lock_guard<std::mutex> lock(mu_);
  return client_.Retrieve(request);
}

}  // namespace traceflow::inspect
