#include "client/admin/admin_backend.h"

#include <utility>

#include "bank/trace_bank.h"
#include "proto/status_codec.h"
#include "server/service.h"
#include "traceflow/v1/envelope.pb.h"

namespace traceflow::admin {
namespace {

class ServerBackend : public AdminBackend {
 public:
  explicit ServerBackend(client::TraceBankClient client) : client_(std::move(client)) {}
  Result<std::string> Call(std::string_view method, const std::string& payload, bool idempotent) override {
    return client_.Call(client::FullMethodName(method), payload, idempotent);
  }
  std::string Describe() const override { return "server " + client_.options().endpoint; }

 private:
  client::TraceBankClient client_;
};

class DatabaseBackend : public AdminBackend {
 public:
  DatabaseBackend(std::string path, std::unique_ptr<bank::TraceBank> bank)
      : path_(std::move(path)), bank_(std::move(bank)), service_(bank_.get(), Options()) {}
  Result<std::string> Call(std::string_view method, const std::string& payload, bool) override {
    v1::RequestEnvelope request;
    request.set_method(client::FullMethodName(method));
    request.set_request_id(++next_id_);
    request.set_payload(payload);
    const v1::ReplyEnvelope reply = service_.Handle(request, server::Role::kAdmin);
    const StatusCode code = proto::FromWire(reply.code());
    if (code != StatusCode::kOk) return Status(code, reply.message());
    return reply.payload();
  }
  std::string Describe() const override { return "database " + path_; }

 private:
  static server::ServiceOptions Options() {
    server::ServiceOptions o;
    o.default_deadline_ms = 24u * 3600u * 1000u;  // an operator's import or stack may take long
    o.max_request_bytes = std::size_t{1} << 30;
    return o;
  }
  std::string path_;
  std::unique_ptr<bank::TraceBank> bank_;
  server::Service service_;
  std::uint64_t next_id_ = 0;
};

}  // namespace

Result<std::unique_ptr<AdminBackend>> ConnectServer(client::ClientOptions options) {
  TF_ASSIGN_OR_RETURN(client::TraceBankClient c, client::TraceBankClient::Create(std::move(options)));
  return std::unique_ptr<AdminBackend>(new ServerBackend(std::move(c)));
}

Result<std::unique_ptr<AdminBackend>> OpenDatabase(const std::string& path, bool create) {
  bank::TraceBankOptions options;
  options.store.create_if_missing = create;
  auto bank = bank::TraceBank::Open(path, options);
  if (!bank.ok()) return bank.status().WithContext("opening database '" + path + "'");
  return std::unique_ptr<AdminBackend>(new DatabaseBackend(path, std::move(bank).value()));
}

}  // namespace traceflow::admin
