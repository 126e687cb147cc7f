#include "guidance/serving/policy_server.h"

#include <atomic>
#include <map>
#include <utility>

#include "guidance/serving/ws_transport.h"

namespace traceflow::serving {

struct PolicyServer::Impl {
  std::unique_ptr<PolicyService> service;
  std::map<std::uint64_t, std::unique_ptr<PolicyService::Connection>> connections;
  std::unique_ptr<ws::WsServer> ws;
  std::function<void(const std::string&)> log;
  std::atomic<std::uint64_t> requests{0};
  std::atomic<std::uint64_t> failed{0};

  ~Impl() {
    ws.reset();  // reports the connections still open as gone
    for (auto& [id, c] : connections) {
      (void)id;
      service->Close(std::move(c));
    }
  }

  bool OnOpen(std::uint64_t id, std::string* first, std::string* error) {
    Result<std::unique_ptr<PolicyService::Connection>> c = service->Open();
    if (!c.ok()) {
      *error = c.status().ToString();
      return false;
    }
    connections[id] = std::move(c).value();
    *first = service->encoded_metadata();
    return true;
  }

  bool OnMessage(std::uint64_t id, const std::string& payload, bool binary, std::string* reply) {
    ++requests;
    const auto it = connections.find(id);
    if (it == connections.end()) {
      *reply = "INTERNAL: unknown connection";
      ++failed;
      return false;
    }
    if (!binary) {
      *reply = "INVALID_ARGUMENT: requests are binary msgpack frames, got a text frame";
      ++failed;
      return false;
    }
    Result<std::string> r = service->HandleFrame(*it->second, payload);
    if (!r.ok()) {
      *reply = r.status().ToString();
      ++failed;
      return false;
    }
    *reply = std::move(r).value();
    return true;
  }

  void OnClose(std::uint64_t id) {
    const auto it = connections.find(id);
    if (it == connections.end()) return;
    std::unique_ptr<PolicyService::Connection> c = std::move(it->second);
    connections.erase(it);
    service->Close(std::move(c));
  }
};

PolicyServer::PolicyServer(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
PolicyServer::~PolicyServer() = default;

Result<std::unique_ptr<PolicyServer>> PolicyServer::Create(const PolicyServerOptions& options,
                                                           std::unique_ptr<PolicyService> service) {
  if (service == nullptr) return Status::InvalidArgument("policy server: no service");
  if (options.port < 0 || options.port > 65535) {
    return Status::InvalidArgument("port must be in [0, 65535], got " + std::to_string(options.port));
  }
  auto impl = std::make_unique<Impl>();
  impl->service = std::move(service);
  impl->log = options.log;
  Impl* p = impl.get();
  ws::Callbacks callbacks;
  callbacks.on_open = [p](std::uint64_t id, std::string* first, std::string* error) {
    return p->OnOpen(id, first, error);
  };
  callbacks.on_message = [p](std::uint64_t id, const std::string& payload, bool binary, std::string* reply) {
    return p->OnMessage(id, payload, binary, reply);
  };
  callbacks.on_close = [p](std::uint64_t id) { p->OnClose(id); };
  callbacks.log = options.log;
  ws::WsOptions wo;
  wo.host = options.host;
  wo.port = options.port;
  wo.max_message_bytes = options.max_message_bytes;
  std::string error;
  impl->ws = ws::WsServer::Create(wo, std::move(callbacks), &error);
  if (impl->ws == nullptr) return Status::Unavailable("policy server: " + error);
  return std::unique_ptr<PolicyServer>(new PolicyServer(std::move(impl)));
}

int PolicyServer::port() const { return impl_->ws->port(); }

Status PolicyServer::Run() {
  const std::string error = impl_->ws->Run();
  if (!error.empty()) return Status::Internal(error);
  return Status::Ok();
}

void PolicyServer::Stop() { impl_->ws->Stop(); }

std::uint64_t PolicyServer::requests() const { return impl_->requests.load(); }
std::uint64_t PolicyServer::failed_requests() const { return impl_->failed.load(); }

}  // namespace traceflow::serving
