// traceflow._core.Client: every RPC of traceflow.v1.TraceBank over the C++ TraceBankClient
// (same deadlines, retries and error codes). Requests and replies cross the boundary as
// serialized protobuf bytes; the Python side (traceflow/client.py) wraps them in the
// messages protoc generates at build time. The GIL is released for the whole call.
#include <pybind11/stl.h>

#include <chrono>
#include <functional>
#include <map>
#include <mutex>
#include <optional>
#include <string>

#include "client/trace_bank_client.h"
#include "python/src/bindings.h"

namespace traceflow::python {
namespace {

using client::CallOptions;
using client::TraceBankClient;
using std::chrono::milliseconds;

// One typed call: parses the request bytes, calls, serializes the reply.
using Rpc = std::function<Result<std::string>(TraceBankClient&, const std::string&, const CallOptions&)>;

template <typename Req, typename Reply>
Rpc Typed(Result<Reply> (TraceBankClient::*method)(const Req&, const CallOptions&)) {
  return [method](TraceBankClient& c, const std::string& payload, const CallOptions& call) -> Result<std::string> {
    Req req;
    if (!req.ParseFromString(payload)) return Status::InvalidArgument("request bytes do not parse as " + Req::descriptor()->full_name());
    TF_ASSIGN_OR_RETURN(Reply reply, (c.*method)(req, call));
    return reply.SerializeAsString();
  };
}

template <typename Reply>
Rpc NoRequest(Result<Reply> (TraceBankClient::*method)(const CallOptions&)) {
  return [method](TraceBankClient& c, const std::string&, const CallOptions& call) -> Result<std::string> {
    TF_ASSIGN_OR_RETURN(Reply reply, (c.*method)(call));
    return reply.SerializeAsString();
  };
}

const std::map<std::string, Rpc>& Rpcs() {
  static const std::map<std::string, Rpc> rpcs = {
      {"Health", NoRequest(&TraceBankClient::Health)},
      {"GetInfo", Typed(&TraceBankClient::GetInfo)},
      {"GetStats", NoRequest(&TraceBankClient::GetStats)},
      {"CreateBank", Typed(&TraceBankClient::CreateBank)},
      {"ImportTraces", Typed(&TraceBankClient::ImportTraces)},
      {"OpenSession", Typed(&TraceBankClient::OpenSession)},
      {"CloseSession",
       [](TraceBankClient& c, const std::string& payload, const CallOptions& call) -> Result<std::string> {
         v1::CloseSessionRequest req;
         if (!req.ParseFromString(payload)) return Status::InvalidArgument("request bytes do not parse as CloseSessionRequest");
         TF_RETURN_IF_ERROR(c.CloseSession(req.session_id(), call));
         return v1::CloseSessionReply().SerializeAsString();
       }},
      // The hot path: the reply bytes go to Python as they came (no parse and re-serialize
      // here); retried only when stateless, TraceBankClient::Retrieve's rule.
      {"Retrieve",
       [](TraceBankClient& c, const std::string& payload, const CallOptions& call) -> Result<std::string> {
         v1::RetrieveRequest req;
         if (!req.ParseFromString(payload)) return Status::InvalidArgument("request bytes do not parse as RetrieveRequest");
         return c.Call(client::FullMethodName("Retrieve"), payload, req.session_id() == 0, call);
       }},
      {"RecordSteps", Typed(&TraceBankClient::RecordSteps)},
      {"FinishEpisode", Typed(&TraceBankClient::FinishEpisode)},
      {"ListEpisodes", Typed(&TraceBankClient::ListEpisodes)},
      {"GetEpisode", Typed(&TraceBankClient::GetEpisode)},
      {"StackRound", Typed(&TraceBankClient::StackRound)},
      {"PinRound", Typed(&TraceBankClient::PinRound)},
      {"ForkBank", Typed(&TraceBankClient::ForkBank)},
      {"ExportTraces", Typed(&TraceBankClient::ExportTraces)},
      {"Backup", Typed(&TraceBankClient::Backup)},
      {"Verify", NoRequest(&TraceBankClient::Verify)},
  };
  return rpcs;
}

// The client and a mutex: the C++ client is one socket, not thread-safe, and the GIL is
// released during calls, so Python threads sharing one Client take turns here.
struct PyClient {
  std::optional<TraceBankClient> client;
  std::mutex mu;
};

CallOptions Call(std::optional<int> deadline_ms, std::optional<int> retries) {
  CallOptions call;
  if (deadline_ms) call.deadline = milliseconds(*deadline_ms);
  if (retries) call.retries = *retries;
  return call;
}

}  // namespace

void BindClient(py::module_& m) {
  py::class_<PyClient>(m, "Client")
      .def(py::init([](const std::string& endpoint, int deadline_ms, int retries, const std::string& server_public_key_file,
                       const std::string& client_secret_key_file, const std::string& client_public_key_file,
                       int reconnect_interval_ms) {
             client::ClientOptions o;
             o.endpoint = endpoint;
             o.deadline = milliseconds(deadline_ms);
             o.retries = retries;
             o.reconnect_interval = milliseconds(reconnect_interval_ms);
             if (!server_public_key_file.empty() || !client_secret_key_file.empty()) {
               auto keys = client::LoadCurveClientKeys(server_public_key_file, client_secret_key_file,
                                                       client_public_key_file);
               ThrowIfError(keys.status());
               o.curve = std::move(keys).value();
             }
             auto c = TraceBankClient::Create(std::move(o));
             ThrowIfError(c.status());
             auto out = std::make_unique<PyClient>();
             out->client.emplace(std::move(c).value());
             return out;
           }),
           py::arg("endpoint"), py::arg("deadline_ms"), py::arg("retries"), py::arg("server_public_key_file") = "",
           py::arg("client_secret_key_file") = "", py::arg("client_public_key_file") = "",
           py::arg("reconnect_interval_ms") = 10)
      .def(
          "rpc",
          [](PyClient& self, const std::string& method, const py::bytes& payload_obj, std::optional<int> deadline_ms,
             std::optional<int> retries) {
            const auto it = Rpcs().find(method);
            if (it == Rpcs().end()) ThrowInvalid("no TraceBank method named '" + method + "'");
            std::string payload = payload_obj;  // copied while the GIL is held
            Result<std::string> reply = Status::Internal("not called");
            {
              py::gil_scoped_release release;
              std::lock_guard<std::mutex> lock(self.mu);
              reply = it->second(*self.client, payload, Call(deadline_ms, retries));
            }
            ThrowIfError(reply.status());
            return py::bytes(*reply);
          },
          py::arg("method"), py::arg("payload"), py::arg("deadline_ms") = py::none(), py::arg("retries") = py::none(),
          "Calls TraceBank/<method> with a serialized request; returns the serialized reply.")
      .def("last_call",
           [](PyClient& self) {
             std::lock_guard<std::mutex> lock(self.mu);
             const client::CallInfo& i = self.client->last_call();
             py::dict d;
             d["method"] = i.method;
             d["request_id"] = i.request_id;
             d["attempts"] = i.attempts;
             d["stale_replies"] = i.stale_replies;
             d["sockets_rebuilt"] = i.sockets_rebuilt;
             d["elapsed_us"] = i.elapsed.count();
             d["server_time_us"] = i.server_time_us;
             return d;
           })
      .def_property_readonly("endpoint", [](PyClient& self) { return self.client->options().endpoint; })
      .def_property_readonly("current_endpoint", [](PyClient& self) { return self.client->current_endpoint(); })
      .def_property_readonly("failovers", [](PyClient& self) { return self.client->failovers(); })
      .def(
          "_cpp_retrieve_loop",
          [](PyClient& self, const py::bytes& payload_obj, int n, int deadline_ms) {
            // Benchmark helper (python/bench/retrieve_bench.py): n Retrieve calls timed in C++
            // on this same client, to compare with the same calls made from Python.
            v1::RetrieveRequest req;
            if (!req.ParseFromString(std::string(payload_obj))) ThrowInvalid("not a RetrieveRequest");
            std::vector<double> us;
            us.reserve(static_cast<std::size_t>(std::max(n, 0)));
            Status failed = Status::Ok();
            {
              py::gil_scoped_release release;
              std::lock_guard<std::mutex> lock(self.mu);
              for (int i = 0; i < n && failed.ok(); ++i) {
                const auto t0 = std::chrono::steady_clock::now();
                auto reply = self.client->Retrieve(req, CallOptions{milliseconds(deadline_ms), std::nullopt});
                const auto t1 = std::chrono::steady_clock::now();
                failed = reply.status();
                us.push_back(std::chrono::duration<double, std::micro>(t1 - t0).count());
              }
            }
            ThrowIfError(failed);
            return us;
          },
          py::arg("payload"), py::arg("n"), py::arg("deadline_ms") = 1000);
  m.def("_rpc_names", []() {
    std::vector<std::string> names;
    for (const auto& [name, rpc] : Rpcs()) names.push_back(name);
    return names;
  });
}

}  // namespace traceflow::python
