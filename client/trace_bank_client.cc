#include "client/trace_bank_client.h"

#include <algorithm>
#include <array>
#include <atomic>
#include <cerrno>
#include <cstring>
#include <fstream>
#include <limits>
#include <random>
#include <sstream>
#include <utility>
#include <vector>

#include <sys/timerfd.h>
#include <unistd.h>

#include <zmq.hpp>

#include "client/reply_checks.h"
#include "proto/status_codec.h"

namespace traceflow::client {
namespace {

using Clock = std::chrono::steady_clock;

constexpr std::uint32_t kProtocolVersion = 1;
constexpr int kMonitorEvents = ZMQ_EVENT_CONNECTED | ZMQ_EVENT_HANDSHAKE_SUCCEEDED | ZMQ_EVENT_DISCONNECTED |
                               ZMQ_EVENT_HANDSHAKE_FAILED_AUTH | ZMQ_EVENT_HANDSHAKE_FAILED_PROTOCOL |
                               ZMQ_EVENT_HANDSHAKE_FAILED_NO_DETAIL;

// Milliseconds in `d`, rounded up, at least 1: poll timeouts and envelope deadlines never
// undercut the budget they stand for.
long CeilMillis(Clock::duration d) {
  const auto us = std::chrono::duration_cast<std::chrono::microseconds>(d).count();
  if (us <= 0) return 1;
  return static_cast<long>((us + 999) / 1000);
}

std::string Trim(const std::string& s) {
  const auto b = s.find_first_not_of(" \t\r\n");
  if (b == std::string::npos) return "";
  const auto e = s.find_last_not_of(" \t\r\n");
  return s.substr(b, e - b + 1);
}

Status CheckZ85Key(const std::string& key, std::string_view what) {
  std::array<std::uint8_t, 32> raw{};
  if (key.size() != 40 || zmq_z85_decode(raw.data(), key.c_str()) == nullptr) {
    return Status::InvalidArgument(std::string(what) + " is not a 40-character Z85 CurveZMQ key");
  }
  return Status::Ok();
}

// A process-wide counter makes every monitor's inproc address unique.
std::atomic<std::uint64_t> g_monitor_serial{0};

}  // namespace

std::string FullMethodName(std::string_view method) {
  std::string out = "traceflow.v1.TraceBank/";
  out += method;
  return out;
}

Result<std::string> ReadZ85Key(const std::string& path, std::string_view field) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return Status::NotFound("cannot read Curve key file " + path);
  std::stringstream buf;
  buf << in.rdbuf();
  const std::string text = buf.str();
  const std::string bare = Trim(text);
  if (bare.size() == 40 && bare.find('\n') == std::string::npos) {
    TF_RETURN_IF_ERROR(CheckZ85Key(bare, "key in " + path));
    return bare;
  }
  // zcert format: `    public-key = "..."` (ZPL; the value may be quoted with ' or ").
  std::istringstream lines(text);
  std::string line;
  while (std::getline(lines, line)) {
    const std::string t = Trim(line);
    if (t.rfind(field, 0) != 0) continue;
    std::string rest = Trim(t.substr(field.size()));
    if (rest.empty() || rest[0] != '=') continue;
    rest = Trim(rest.substr(1));
    if (rest.size() >= 2 && (rest.front() == '"' || rest.front() == '\'') && rest.back() == rest.front()) {
      rest = rest.substr(1, rest.size() - 2);
    }
    TF_RETURN_IF_ERROR(CheckZ85Key(rest, std::string(field) + " in " + path));
    return rest;
  }
  return Status::NotFound("Curve key file " + path + " holds neither a bare Z85 key nor a `" +
                          std::string(field) + " = \"...\"` line");
}

Result<CurveClientKeys> LoadCurveClientKeys(const std::string& server_public_path,
                                            const std::string& client_secret_path,
                                            const std::string& client_public_path) {
  CurveClientKeys keys;
  TF_ASSIGN_OR_RETURN(keys.server_public_key, ReadZ85Key(server_public_path, "public-key"));
  TF_ASSIGN_OR_RETURN(keys.client_secret_key, ReadZ85Key(client_secret_path, "secret-key"));
  if (!client_public_path.empty()) {
    TF_ASSIGN_OR_RETURN(keys.client_public_key, ReadZ85Key(client_public_path, "public-key"));
  } else {
    std::array<char, 41> pub{};
    if (zmq_curve_public(pub.data(), keys.client_secret_key.c_str()) != 0) {
      return Status::FailedPrecondition("cannot derive the client public key (libzmq without CURVE?): " +
                                        std::string(zmq_strerror(zmq_errno())));
    }
    keys.client_public_key.assign(pub.data(), 40);
  }
  return keys;
}

struct TraceBankClient::Impl {
  Impl() = default;
  Impl(const Impl&) = delete;
  Impl& operator=(const Impl&) = delete;
  ~Impl() {
    if (timer_fd >= 0) ::close(timer_fd);
  }

  ClientOptions options;
  std::size_t current = 0;  // index into endpoint, endpoints...: where calls go
  int failovers = 0;
  const std::string& Endpoint() const { return current == 0 ? options.endpoint : options.endpoints[current - 1]; }
  // Moves to the next endpoint, if there is another one.
  void Failover() {
    const std::size_t n = 1 + options.endpoints.size();
    if (n == 1) return;
    current = (current + 1) % n;
    ++failovers;
  }
  // A timerfd armed at the end of each attempt: zmq_poll waits in whole milliseconds, the
  // timer wakes it at the exact instant (-1: none could be made; the poll alone then waits,
  // rounded up to whole milliseconds).
  int timer_fd = -1;
  zmq::context_t context{1};
  std::unique_ptr<zmq::socket_t> socket;   // null after a timeout until the next attempt
  std::unique_ptr<zmq::socket_t> monitor;  // PAIR receiving the socket's connection events
  std::uint64_t next_request_id = 1;
  CallInfo last;
  // Connection state of the current socket, kept up to date from its monitor.
  bool connected = false;      // a ZMTP handshake completed and no disconnect since
  int disconnects = 0;         // disconnect events of the current socket
  // The socket of a timed-out attempt is closed at the start of the next call, inside that
  // call's deadline: closing it (and its monitor) can take milliseconds, which must never
  // be added to the call that just ran out of time.
  bool close_pending = false;
  bool auth_rejected = false;  // the server refused our Curve credentials
  int handshake_failures = 0;  // protocol-level handshake failures (e.g. a wrong server key)
  // A TCP connection is up but its ZMTP handshake has not completed. With Curve, a server
  // that cannot open our HELLO (we hold the wrong server key) drops the connection here
  // without telling us why, so a disconnect in this state counts as a handshake failure.
  bool awaiting_handshake = false;

  Status BuildSocket();
  void CloseSocket();
  // Arms the timer to fire at `at` (absolute, CLOCK_MONOTONIC = steady_clock on Linux).
  bool ArmTimer(Clock::time_point at);
  void ClearTimer();
  void DrainMonitor();
  Result<std::string> CallOnce(const std::string& method, const std::string& payload, bool idempotent,
                               const CallOptions& call);
};

Status TraceBankClient::Impl::BuildSocket() {
  auto s = std::make_unique<zmq::socket_t>(context, zmq::socket_type::dealer);
  s->set(zmq::sockopt::linger, 0);
  s->set(zmq::sockopt::reconnect_ivl,
         static_cast<int>(std::max<std::int64_t>(1, options.reconnect_interval.count())));
  if (options.heartbeat_interval.count() > 0) {
    // A peer that stops answering ZMTP PINGs (frozen, or its host gone without a reset) is
    // disconnected by libzmq: the monitor then says so, and a timed-out call rebuilds.
    const auto ivl = static_cast<int>(std::min<std::int64_t>(options.heartbeat_interval.count(), 1 << 24));
    s->set(zmq::sockopt::heartbeat_ivl, ivl);
    s->set(zmq::sockopt::heartbeat_timeout, 4 * ivl);
  }
  if (options.curve) {
    s->set(zmq::sockopt::curve_serverkey, options.curve->server_public_key);
    s->set(zmq::sockopt::curve_publickey, options.curve->client_public_key);
    s->set(zmq::sockopt::curve_secretkey, options.curve->client_secret_key);
  }
  const std::string addr =
      "inproc://traceflow-client-monitor-" + std::to_string(g_monitor_serial.fetch_add(1));
  if (zmq_socket_monitor(s->handle(), addr.c_str(), kMonitorEvents) != 0) {
    return Status::Internal("cannot monitor the client socket: " + std::string(zmq_strerror(zmq_errno())));
  }
  auto m = std::make_unique<zmq::socket_t>(context, zmq::socket_type::pair);
  m->set(zmq::sockopt::linger, 0);
  m->connect(addr);
  try {
    s->connect(Endpoint());
  } catch (const zmq::error_t& e) {
    zmq_socket_monitor(s->handle(), nullptr, 0);
    return Status::InvalidArgument("cannot connect to endpoint '" + Endpoint() + "': " + e.what());
  }
  socket = std::move(s);
  monitor = std::move(m);
  connected = false;
  disconnects = 0;
  auth_rejected = false;
  handshake_failures = 0;
  awaiting_handshake = false;
  return Status::Ok();
}

void TraceBankClient::Impl::CloseSocket() {
  if (socket) zmq_socket_monitor(socket->handle(), nullptr, 0);
  monitor.reset();  // linger 0: pending events are discarded
  socket.reset();   // linger 0: queued requests are discarded, late replies have nowhere to go
  connected = false;
}

void TraceBankClient::Impl::DrainMonitor() {
  if (!monitor) return;
  while (true) {
    zmq::message_t event;
    if (!monitor->recv(event, zmq::recv_flags::dontwait)) return;
    std::uint16_t id = 0;
    if (event.size() >= sizeof id) std::memcpy(&id, event.data(), sizeof id);
    while (event.more()) {  // the second frame names the endpoint
      zmq::message_t rest;
      if (!monitor->recv(rest, zmq::recv_flags::dontwait)) break;
      event = std::move(rest);
    }
    switch (id) {
      case ZMQ_EVENT_CONNECTED:
        awaiting_handshake = true;
        break;
      case ZMQ_EVENT_HANDSHAKE_SUCCEEDED:
        connected = true;
        awaiting_handshake = false;
        break;
      case ZMQ_EVENT_DISCONNECTED:
        if (awaiting_handshake && options.curve) ++handshake_failures;
        connected = false;
        ++disconnects;
        awaiting_handshake = false;
        break;
      case ZMQ_EVENT_HANDSHAKE_FAILED_AUTH:
        auth_rejected = true;
        break;
      case ZMQ_EVENT_HANDSHAKE_FAILED_PROTOCOL:
      case ZMQ_EVENT_HANDSHAKE_FAILED_NO_DETAIL:
        ++handshake_failures;
        break;
      default:
        break;
    }
  }
}

bool TraceBankClient::Impl::ArmTimer(Clock::time_point at) {
  if (timer_fd < 0) return false;
  const auto ns = std::chrono::duration_cast<std::chrono::nanoseconds>(at.time_since_epoch()).count();
  if (ns <= 0) return false;
  itimerspec spec{};
  spec.it_value.tv_sec = static_cast<time_t>(ns / 1000000000);
  spec.it_value.tv_nsec = static_cast<long>(ns % 1000000000);
  return timerfd_settime(timer_fd, TFD_TIMER_ABSTIME, &spec, nullptr) == 0;  // resets a pending expiry
}

void TraceBankClient::Impl::ClearTimer() {
  if (timer_fd < 0) return;
  std::uint64_t expirations = 0;
  while (::read(timer_fd, &expirations, sizeof expirations) == static_cast<ssize_t>(sizeof expirations)) {
  }
}

Result<std::string> TraceBankClient::Impl::CallOnce(const std::string& method, const std::string& payload,
                                                    bool idempotent, const CallOptions& call) {
  const auto start = Clock::now();
  const std::chrono::milliseconds deadline = call.deadline.value_or(options.deadline);
  const int retries = idempotent ? std::max(0, call.retries.value_or(options.retries)) : 0;
  last = CallInfo{};
  last.method = method;
  auto finish = [&](Result<std::string> r) {
    last.elapsed = std::chrono::duration_cast<std::chrono::microseconds>(Clock::now() - start);
    return r;
  };
  if (deadline.count() <= 0) {
    return finish(Status::InvalidArgument(method + ": deadline must be positive, got " +
                                          std::to_string(deadline.count()) + " ms"));
  }
  const auto end = start + deadline;
  const int attempts = 1 + retries;
  if (close_pending) {
    CloseSocket();
    close_pending = false;
  }
  bool had_connection = false;
  Status miss = Status::DeadlineExceeded(method + " to " + Endpoint() + ": deadline of " +
                                         std::to_string(deadline.count()) + " ms spent");

  v1::RequestEnvelope request;
  request.set_method(method);
  request.set_payload(payload);
  request.set_protocol_version(kProtocolVersion);
  std::string wire;

  for (int attempt = 0; attempt < attempts; ++attempt) {
    const auto now = Clock::now();
    if (now >= end) break;
    // Split what is left evenly over the attempts still to come.
    const auto budget = (end - now) / (attempts - attempt);
    const auto attempt_end = now + budget;
    if (!socket) {
      Status built = BuildSocket();
      if (!built.ok()) return finish(built);
    }
    DrainMonitor();
    had_connection = connected;
    const int disconnects_at_send = disconnects;

    const std::uint64_t id = next_request_id++;
    if (next_request_id == 0) next_request_id = 1;
    request.set_request_id(id);
    request.set_deadline_ms(static_cast<std::uint32_t>(
        std::min<long>(CeilMillis(budget), std::numeric_limits<std::uint32_t>::max())));
    request.SerializeToString(&wire);
    last.request_id = id;
    ++last.attempts;
    const bool sent = socket->send(zmq::buffer(wire), zmq::send_flags::dontwait).has_value();
    const bool timed = sent && ArmTimer(attempt_end);

    while (sent) {
      const auto t = Clock::now();
      if (t >= attempt_end) break;
      // With the timer the poll's own timeout (1 ms beyond the end) is only a safety net.
      std::array<zmq::pollitem_t, 3> items{{{socket->handle(), 0, ZMQ_POLLIN, 0},
                                            {monitor->handle(), 0, ZMQ_POLLIN, 0},
                                            {nullptr, timer_fd, ZMQ_POLLIN, 0}}};
      zmq::poll(items.data(), timed ? 3 : 2, std::chrono::milliseconds(CeilMillis(attempt_end - t) + (timed ? 1 : 0)));
      if (timed && (items[2].revents & ZMQ_POLLIN)) ClearTimer();
      if (items[1].revents & ZMQ_POLLIN) {
        DrainMonitor();
        had_connection = had_connection || connected;
        if (auth_rejected) {
          CloseSocket();
          ++last.sockets_rebuilt;
          return finish(Status::Unauthenticated(method + " to " + Endpoint() +
                                                ": the server rejected this client's CurveZMQ credentials"));
        }
      }
      if (!(items[0].revents & ZMQ_POLLIN)) continue;
      while (true) {
        std::vector<zmq::message_t> frames;
        zmq::message_t frame;
        if (!socket->recv(frame, zmq::recv_flags::dontwait)) break;
        frames.push_back(std::move(frame));
        while (frames.back().more()) {
          zmq::message_t next;
          if (!socket->recv(next, zmq::recv_flags::dontwait)) break;
          frames.push_back(std::move(next));
        }
        // One frame is the contract; tolerate a leading empty delimiter from a REQ-style peer.
        const zmq::message_t& body = frames.back();
        v1::ReplyEnvelope reply;
        if (!reply.ParseFromArray(body.data(), static_cast<int>(body.size()))) {
          CloseSocket();
          ++last.sockets_rebuilt;
          return finish(Status::Internal(method + " to " + Endpoint() +
                                         ": unparseable reply envelope (" + std::to_string(body.size()) +
                                         " bytes)"));
        }
        if (reply.request_id() != id) {
          ++last.stale_replies;  // a late answer to an earlier request: never this call's
          continue;
        }
        last.server_time_us = reply.server_time_us();
        if (reply.code() != v1::OK) {
          return finish(Status(proto::FromWire(reply.code()), method + ": " + reply.message()));
        }
        return finish(std::move(*reply.mutable_payload()));
      }
    }
    // No reply in this attempt. A server that is connected (and stayed so since the send) is
    // merely late: the socket is kept, and its late reply will be dropped by id. Otherwise
    // the server is judged gone: the socket is dropped so that nothing queued for it survives
    // to reach a restarted server, and rebuilt (a new handshake) by the next attempt.
    DrainMonitor();
    had_connection = had_connection || connected;
    const bool still_connected = connected;
    const bool keep = still_connected && disconnects == disconnects_at_send;
    if (!keep) ++last.sockets_rebuilt;
    const std::string what = method + " to " + Endpoint() + ": no reply within " +
                             std::to_string(deadline.count()) + " ms (" + std::to_string(last.attempts) +
                             (last.attempts == 1 ? " attempt" : " attempts") + ")";
    if (!sent) {
      miss = Status::Unavailable(what + "; the send queue was full");
    } else if (still_connected) {
      miss = Status::DeadlineExceeded(what + "; the server is connected but slow");
    } else if (handshake_failures > 0 && !had_connection) {
      // The server took the TCP connection and dropped it during the Curve handshake: it
      // is up, and it does not accept these credentials.
      miss = Status::Unauthenticated(
          what + "; the server closed every connection during the CurveZMQ handshake: check the server's "
                 "public key, and that this client's key is in its authorized keys");
    } else if (had_connection) {
      miss = Status::Unavailable(what + "; the connection to the server was lost");
    } else {
      miss = Status::Unavailable(what + "; no connection to the server");
    }
    // Gone (not merely slow, not refusing our keys): the next attempt or call tries the
    // next replica, if there is one.
    const bool gone = !keep && sent && !still_connected && miss.code() == StatusCode::kUnavailable;
    if (attempt + 1 == attempts || Clock::now() >= end) {
      if (!keep) close_pending = true;  // closed before the next send, inside that call's deadline
      if (gone) Failover();
      return finish(miss);
    }
    if (!keep) CloseSocket();  // a retry follows, with budget left for the rebuild
    if (gone) Failover();
  }
  // The budget ran out between attempts: the last attempt's miss says why.
  return finish(miss);
}

TraceBankClient::TraceBankClient(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
TraceBankClient::TraceBankClient(TraceBankClient&&) noexcept = default;
TraceBankClient& TraceBankClient::operator=(TraceBankClient&&) noexcept = default;
TraceBankClient::~TraceBankClient() {
  if (impl_) impl_->CloseSocket();
}

Result<TraceBankClient> TraceBankClient::Create(ClientOptions options) {
  if (const std::size_t comma = options.endpoint.find(','); comma != std::string::npos) {
    std::vector<std::string> listed;
    std::size_t at = 0;
    for (;;) {
      const std::size_t next = options.endpoint.find(',', at);
      listed.push_back(Trim(options.endpoint.substr(at, next == std::string::npos ? std::string::npos : next - at)));
      if (next == std::string::npos) break;
      at = next + 1;
    }
    for (const std::string& e : listed) {
      if (e.empty()) return Status::InvalidArgument("client endpoint list '" + options.endpoint + "' has an empty entry");
    }
    options.endpoint = listed.front();
    options.endpoints.insert(options.endpoints.begin(), listed.begin() + 1, listed.end());
  }
  if (options.endpoint.empty()) return Status::InvalidArgument("client endpoint is empty");
  for (const std::string& e : options.endpoints) {
    if (e.empty()) return Status::InvalidArgument("a client fallback endpoint is empty");
  }
  if (options.deadline.count() <= 0) {
    return Status::InvalidArgument("client deadline must be positive, got " +
                                   std::to_string(options.deadline.count()) + " ms");
  }
  if (options.retries < 0) return Status::InvalidArgument("client retries must be >= 0");
  if (options.curve) {
    if (!zmq_has("curve")) return Status::FailedPrecondition("this libzmq is built without CURVE support");
    TF_RETURN_IF_ERROR(CheckZ85Key(options.curve->server_public_key, "server public key"));
    TF_RETURN_IF_ERROR(CheckZ85Key(options.curve->client_public_key, "client public key"));
    TF_RETURN_IF_ERROR(CheckZ85Key(options.curve->client_secret_key, "client secret key"));
  }
  try {
    auto impl = std::make_unique<Impl>();
    impl->options = std::move(options);
    std::random_device rd;
    impl->next_request_id = ((static_cast<std::uint64_t>(rd()) << 32) | rd()) >> 1;  // room before wrap
    if (impl->next_request_id == 0) impl->next_request_id = 1;
    impl->timer_fd = timerfd_create(CLOCK_MONOTONIC, TFD_NONBLOCK | TFD_CLOEXEC);
    TF_RETURN_IF_ERROR(impl->BuildSocket());
    return TraceBankClient(std::move(impl));
  } catch (const zmq::error_t& e) {
    return Status::Internal(std::string("cannot create the ZeroMQ client: ") + e.what());
  }
}

Result<std::string> TraceBankClient::Call(std::string_view method, const std::string& payload,
                                          bool idempotent, const CallOptions& call) {
  if (!impl_) return Status::FailedPrecondition("client was moved from");
  try {
    return impl_->CallOnce(std::string(method), payload, idempotent, call);
  } catch (const zmq::error_t& e) {
    impl_->CloseSocket();
    return Status::Internal(std::string(method) + " to " + impl_->Endpoint() +
                            ": ZeroMQ error: " + e.what());
  }
}

bool TraceBankClient::ConnectionUp() {
  if (!impl_) return false;
  try {
    if (impl_->close_pending) {
      impl_->CloseSocket();
      impl_->close_pending = false;
    }
    if (!impl_->socket && !impl_->BuildSocket().ok()) return false;
    impl_->DrainMonitor();
    return impl_->connected && !impl_->auth_rejected;
  } catch (const zmq::error_t&) {
    impl_->CloseSocket();
    return false;
  }
}

const CallInfo& TraceBankClient::last_call() const {
  static const CallInfo kNone;
  return impl_ ? impl_->last : kNone;
}

const std::string& TraceBankClient::current_endpoint() const {
  static const std::string kNone;
  return impl_ ? impl_->Endpoint() : kNone;
}

int TraceBankClient::failovers() const { return impl_ ? impl_->failovers : 0; }

const ClientOptions& TraceBankClient::options() const {
  static const ClientOptions kNone;
  return impl_ ? impl_->options : kNone;
}

namespace {

// Replies with nothing to check against their request (diagnostics and admin listings,
// returned as they came).
template <typename Request, typename Reply>
Status CheckReplyFits(const Request&, const Reply&) {
  return Status::Ok();
}
Status CheckReplyFits(const v1::RetrieveRequest& q, const v1::RetrieveReply& r) { return CheckRetrieveReply(q, r); }
Status CheckReplyFits(const v1::RecordStepsRequest& q, const v1::RecordStepsReply& r) {
  return CheckRecordStepsReply(q, r);
}
Status CheckReplyFits(const v1::OpenSessionRequest& q, const v1::OpenSessionReply& r) {
  return CheckOpenSessionReply(q, r);
}
Status CheckReplyFits(const v1::FinishEpisodeRequest& q, const v1::FinishEpisodeReply& r) {
  return CheckFinishEpisodeReply(q, r);
}
Status CheckReplyFits(const v1::ImportTracesRequest& q, const v1::ImportTracesReply& r) {
  return CheckImportTracesReply(q, r);
}

}  // namespace

template <typename Reply, typename Request>
Result<Reply> TraceBankClient::TypedCall(std::string_view method, const Request& request, bool idempotent,
                                         const CallOptions& call) {
  std::string payload;
  if (!request.SerializeToString(&payload)) {
    return Status::InvalidArgument(std::string(method) + ": request cannot be serialized (missing field?)");
  }
  const std::string full = FullMethodName(method);
  TF_ASSIGN_OR_RETURN(std::string bytes, Call(full, payload, idempotent, call));
  Reply reply;
  if (!reply.ParseFromString(bytes)) {
    return Status::Internal(full + ": unparseable " + Reply::descriptor()->full_name() + " from " +
                            current_endpoint());
  }
  if (Status fits = CheckReplyFits(request, reply); !fits.ok()) {
    impl_->last.reply_rejected = true;
    return Status::Internal(full + " from " + current_endpoint() +
                            ": the reply does not fit the request: " + fits.message());
  }
  return reply;
}

Result<v1::HealthReply> TraceBankClient::Health(const CallOptions& call) {
  return TypedCall<v1::HealthReply>("Health", v1::HealthRequest(), true, call);
}

Result<v1::GetInfoReply> TraceBankClient::GetInfo(const v1::GetInfoRequest& request,
                                                  const CallOptions& call) {
  return TypedCall<v1::GetInfoReply>("GetInfo", request, true, call);
}

Result<v1::GetStatsReply> TraceBankClient::GetStats(const CallOptions& call) {
  return TypedCall<v1::GetStatsReply>("GetStats", v1::GetStatsRequest(), true, call);
}

Result<v1::CreateBankReply> TraceBankClient::CreateBank(const v1::CreateBankRequest& request,
                                                        const CallOptions& call) {
  return TypedCall<v1::CreateBankReply>("CreateBank", request, false, call);
}

Result<v1::ImportTracesReply> TraceBankClient::ImportTraces(const v1::ImportTracesRequest& request,
                                                            const CallOptions& call) {
  return TypedCall<v1::ImportTracesReply>("ImportTraces", request, false, call);
}

Result<v1::OpenSessionReply> TraceBankClient::OpenSession(const v1::OpenSessionRequest& request,
                                                          const CallOptions& call) {
  return TypedCall<v1::OpenSessionReply>("OpenSession", request, false, call);
}

Status TraceBankClient::CloseSession(std::uint64_t session_id, const CallOptions& call) {
  v1::CloseSessionRequest request;
  request.set_session_id(session_id);
  auto reply = TypedCall<v1::CloseSessionReply>("CloseSession", request, true, call);
  if (reply.ok()) return Status::Ok();
  if (reply.status().code() == StatusCode::kNotFound && last_call().attempts > 1) return Status::Ok();
  return reply.status();
}

Result<v1::RetrieveReply> TraceBankClient::Retrieve(const v1::RetrieveRequest& request,
                                                    const CallOptions& call) {
  return TypedCall<v1::RetrieveReply>("Retrieve", request, request.session_id() == 0, call);
}

Result<v1::RecordStepsReply> TraceBankClient::RecordSteps(const v1::RecordStepsRequest& request,
                                                          const CallOptions& call) {
  return TypedCall<v1::RecordStepsReply>("RecordSteps", request, true, call);
}

Result<v1::FinishEpisodeReply> TraceBankClient::FinishEpisode(const v1::FinishEpisodeRequest& request,
                                                              const CallOptions& call) {
  return TypedCall<v1::FinishEpisodeReply>("FinishEpisode", request, true, call);
}

Result<v1::ListEpisodesReply> TraceBankClient::ListEpisodes(const v1::ListEpisodesRequest& request,
                                                            const CallOptions& call) {
  return TypedCall<v1::ListEpisodesReply>("ListEpisodes", request, true, call);
}

Result<v1::GetEpisodeReply> TraceBankClient::GetEpisode(const v1::GetEpisodeRequest& request,
                                                        const CallOptions& call) {
  return TypedCall<v1::GetEpisodeReply>("GetEpisode", request, true, call);
}

Result<v1::StackRoundReply> TraceBankClient::StackRound(const v1::StackRoundRequest& request,
                                                        const CallOptions& call) {
  return TypedCall<v1::StackRoundReply>("StackRound", request, request.dry_run(), call);
}

Result<v1::PinRoundReply> TraceBankClient::PinRound(const v1::PinRoundRequest& request, const CallOptions& call) {
  return TypedCall<v1::PinRoundReply>("PinRound", request, true, call);
}

Result<v1::ForkBankReply> TraceBankClient::ForkBank(const v1::ForkBankRequest& request, const CallOptions& call) {
  return TypedCall<v1::ForkBankReply>("ForkBank", request, false, call);
}

Result<v1::ExportTracesReply> TraceBankClient::ExportTraces(const v1::ExportTracesRequest& request,
                                                            const CallOptions& call) {
  return TypedCall<v1::ExportTracesReply>("ExportTraces", request, true, call);
}

Result<v1::BackupReply> TraceBankClient::Backup(const v1::BackupRequest& request, const CallOptions& call) {
  return TypedCall<v1::BackupReply>("Backup", request, false, call);
}

Result<v1::VerifyReply> TraceBankClient::Verify(const CallOptions& call) {
  return TypedCall<v1::VerifyReply>("Verify", v1::VerifyRequest(), true, call);
}

}  // namespace traceflow::client
