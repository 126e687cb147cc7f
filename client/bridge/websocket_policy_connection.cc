#include "client/bridge/websocket_policy_connection.h"

#include <algorithm>
#include <chrono>

#include "client/bridge/ws_client.h"
#include "proto/openpi/openpi_wire.h"

namespace traceflow::bridge {
namespace {

using Clock = std::chrono::steady_clock;

openpi::Value EncodeRequest(const ChunkRequest& r) {
  openpi::Value map = openpi::Value::Map();
  if (!r.end_episode) {
    for (const ObservationArray& a : r.observation.arrays) {
      openpi::NdArray nd;
      nd.shape = a.shape;
      if (a.dtype == ObservationArray::Dtype::kFloat32) {
        nd = openpi::NdArray::Float32(a.shape, a.f32.data());
      } else {
        nd.dtype = openpi::DType::kUInt8;
        nd.data.assign(reinterpret_cast<const char*>(a.u8.data()), a.u8.size());
      }
      map.Set(a.key, openpi::Value::Array(std::move(nd)));
    }
    for (const auto& [key, value] : r.observation.strings) map.Set(key, openpi::Value::String(value));
    for (const auto& [key, value] : r.observation.ints) map.Set(key, openpi::Value::Int(value));
  } else {
    map.Set("traceflow/control", openpi::Value::String("end_episode"));
  }
  map.Set("traceflow/episode", openpi::Value::String(r.episode));
  // end_episode carries only the episode, n_exec and the executed rows (SPEC §11).
  if (!r.task.empty() && !r.end_episode) map.Set("traceflow/task", openpi::Value::String(r.task));
  if (!r.guidance.empty() && !r.end_episode) map.Set("traceflow/guidance", openpi::Value::String(r.guidance));
  map.Set("traceflow/n_exec", openpi::Value::Int(r.n_exec));
  if (r.n_exec > 0 && r.row_dim > 0) {
    map.Set("traceflow/executed_actions",
            openpi::Value::Array(openpi::NdArray::Float32({r.n_exec, r.row_dim}, r.executed.data())));
  }
  return map;
}

// Fills `reply` from a reply frame. Actions may be absent (a control message's reply).
Status DecodeReply(const std::string& frame, ChunkReply* reply) {
  Result<openpi::Value> value = openpi::DecodeValue(frame);
  if (!value.ok()) return value.status();
  if (!value->is_map()) return Status::InvalidArgument("policy reply is not a map");
  reply->horizon = 0;
  reply->row_dim = 0;
  reply->actions.clear();
  if (const openpi::Value* actions = value->Find("actions")) {
    // NaN/Inf are allowed here: the SafetyStage refuses those rows one by one.
    Result<openpi::FloatMatrix> m = openpi::ToFloatMatrix(*actions, openpi::Finite::kAllow, "actions");
    if (!m.ok()) return m.status();
    reply->horizon = static_cast<int>(m->rows);
    reply->row_dim = static_cast<int>(m->cols);
    reply->actions.swap(m->data);
  }
  reply->episode_id = -1;
  reply->guided = false;
  reply->reason.clear();
  reply->retrieval_ms = 0.0;
  reply->success_windows = 0;
  reply->failure_windows = 0;
  if (const openpi::Value* tf = value->Find("traceflow"); tf != nullptr && tf->is_map()) {
    if (const openpi::Value* id = tf->Find("episode_id")) {
      if (Result<std::int64_t> i = openpi::ToInt(*id, "traceflow.episode_id"); i.ok()) reply->episode_id = *i;
    }
    if (const openpi::Value* g = tf->Find("guided"); g != nullptr && g->kind() == openpi::Value::Kind::kBool) {
      reply->guided = g->as_bool();
    }
    if (const openpi::Value* why = tf->Find("reason"); why != nullptr && why->kind() == openpi::Value::Kind::kString) {
      reply->reason = why->as_string();
    }
    if (const openpi::Value* n = tf->Find("success_windows")) {
      if (Result<std::int64_t> i = openpi::ToInt(*n, "traceflow.success_windows"); i.ok()) {
        reply->success_windows = static_cast<int>(*i);
      }
    }
    if (const openpi::Value* n = tf->Find("failure_windows")) {
      if (Result<std::int64_t> i = openpi::ToInt(*n, "traceflow.failure_windows"); i.ok()) {
        reply->failure_windows = static_cast<int>(*i);
      }
    }
    if (const openpi::Value* ms = tf->Find("retrieval_ms"); ms != nullptr && ms->kind() == openpi::Value::Kind::kFloat) {
      reply->retrieval_ms = ms->as_float();
    }
  }
  return Status::Ok();
}

PolicyMetadata DecodeMetadata(const openpi::Value& value) {
  PolicyMetadata m;
  auto int_of = [](const openpi::Value* v) -> int {
    if (v == nullptr) return -1;
    Result<std::int64_t> i = openpi::ToInt(*v);
    return i.ok() ? static_cast<int>(*i) : -1;
  };
  m.action_horizon = int_of(value.Find("action_horizon"));
  m.action_dim = int_of(value.Find("action_dim"));
  if (const openpi::Value* tf = value.Find("traceflow"); tf != nullptr && tf->is_map()) {
    m.traceflow = true;
    if (int h = int_of(tf->Find("action_horizon")); h > 0) m.action_horizon = h;
    if (int d = int_of(tf->Find("action_dim")); d > 0) m.action_dim = d;
    if (const openpi::Value* b = tf->Find("bank"); b != nullptr && b->kind() == openpi::Value::Kind::kString) {
      m.bank = b->as_string();
    }
  }
  return m;
}

}  // namespace

Status WebSocketPolicyOptions::Validate() const {
  if (uri.rfind("ws://", 0) != 0) return Status::InvalidArgument("policy uri must start with ws://, got " + uri);
  if (!(connect_timeout_s > 0) || !(backoff_initial_s > 0) || !(backoff_max_s >= backoff_initial_s) ||
      !(request_timeout_s > 0)) {
    return Status::InvalidArgument("policy connection: timeouts and backoff must be > 0 (backoff_max >= initial)");
  }
  return Status::Ok();
}

WebSocketPolicyConnection::WebSocketPolicyConnection(WebSocketPolicyOptions options) : options_(std::move(options)) {}

WebSocketPolicyConnection::~WebSocketPolicyConnection() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    stop_ = true;
  }
  cv_.notify_all();
  if (thread_.joinable()) thread_.join();
}

Status WebSocketPolicyConnection::Start() {
  if (Status s = options_.Validate(); !s.ok()) return s;
  if (thread_.joinable()) return Status::FailedPrecondition("policy connection: already started");
  thread_ = std::thread([this] { Run(); });
  return Status::Ok();
}

bool WebSocketPolicyConnection::WaitConnected(double timeout_s) {
  std::unique_lock<std::mutex> lock(mu_);
  return cv_.wait_for(lock, std::chrono::duration<double>(timeout_s), [this] { return connected() || stop_; }) &&
         connected();
}

Status WebSocketPolicyConnection::Submit(const ChunkRequest& request) {
  std::lock_guard<std::mutex> lock(mu_);
  if (!connected()) return Status::FailedPrecondition("policy connection: not connected");
  request_ = request;  // copy into buffers whose capacity is reused
  request_generation_ = generation();
  has_request_ = true;
  cv_.notify_all();
  return Status::Ok();
}

bool WebSocketPolicyConnection::TryTakeReply(ChunkReply* reply) {
  std::lock_guard<std::mutex> lock(mu_);
  if (replies_.empty()) return false;
  std::swap(*reply, replies_.front());
  spare_.push_back(std::move(replies_.front()));  // the caller's old buffers, for reuse
  replies_.pop_front();
  return true;
}

PolicyMetadata WebSocketPolicyConnection::metadata() const {
  std::lock_guard<std::mutex> lock(mu_);
  return metadata_;
}

std::string WebSocketPolicyConnection::last_error() const {
  std::lock_guard<std::mutex> lock(mu_);
  return last_error_;
}

void WebSocketPolicyConnection::Run() {
  double backoff = options_.backoff_initial_s;
  ChunkRequest sending;
  std::string frame;
  auto stopped = [this] {
    std::lock_guard<std::mutex> lock(mu_);
    return stop_;
  };
  auto fail = [this](const std::string& what) {
    std::lock_guard<std::mutex> lock(mu_);
    last_error_ = what;
  };
  // Waits the current backoff (a Stop ends the wait) and doubles it, up to backoff_max_s.
  auto wait_backoff = [&] {
    std::unique_lock<std::mutex> lock(mu_);
    cv_.wait_for(lock, std::chrono::duration<double>(backoff), [this] { return stop_; });
    backoff = std::min(backoff * 2.0, options_.backoff_max_s);
  };
  while (!stopped()) {
    ws::WsClient client;
    std::string error = client.Connect(options_.uri, options_.connect_timeout_s);
    bool ok = error.empty();
    if (ok) {
      // The server speaks first: its metadata map.
      const ws::Frame kind = client.Receive(&frame, options_.connect_timeout_s);
      if (kind != ws::Frame::kBinary) {
        ok = false;
        error = kind == ws::Frame::kText ? "server refused: " + frame : "no metadata frame from the server";
      } else if (Result<openpi::Value> meta = openpi::DecodeValue(frame); !meta.ok() || !meta->is_map()) {
        ok = false;
        error = "bad metadata frame: " + (meta.ok() ? std::string("not a map") : meta.status().ToString());
      } else {
        std::lock_guard<std::mutex> lock(mu_);
        metadata_ = DecodeMetadata(*meta);
        has_request_ = false;  // anything queued belonged to the previous connection
        generation_.fetch_add(1, std::memory_order_acq_rel);
        connected_.store(true, std::memory_order_release);
        cv_.notify_all();
      }
    }
    if (!ok) {
      failed_attempts_.fetch_add(1);
      fail(error);
      wait_backoff();
      continue;
    }
    // The backoff is not reset here: a server that accepts connections and refuses every
    // request must not be reconnected to once a tick. A good reply resets it.

    // Serve requests, one at a time, until the connection fails.
    bool refused = false;
    while (true) {
      {
        std::unique_lock<std::mutex> lock(mu_);
        cv_.wait_for(lock, std::chrono::milliseconds(20), [this] { return stop_ || has_request_; });
        if (stop_) break;
        if (!has_request_) {
          if (!client.open()) {
            lock.unlock();
            fail("the server closed the connection");
            break;
          }
          continue;
        }
        std::swap(sending, request_);
        has_request_ = false;
      }
      const Clock::time_point sent_at = Clock::now();
      if (std::string e = client.SendBinary(openpi::EncodeValue(EncodeRequest(sending))); !e.empty()) {
        fail(e);
        break;
      }
      ChunkReply reply;
      {
        std::lock_guard<std::mutex> lock(mu_);
        if (!spare_.empty()) {
          reply = std::move(spare_.front());
          spare_.pop_front();
        }
      }
      reply.seq = sending.seq;
      const ws::Frame kind = client.Receive(&frame, options_.request_timeout_s);
      reply.latency_ms = std::chrono::duration<double, std::milli>(Clock::now() - sent_at).count();
      bool keep = true;
      if (kind == ws::Frame::kBinary) {
        reply.status = DecodeReply(frame, &reply);
        if (reply.status.ok()) {
          backoff = options_.backoff_initial_s;
        } else {
          failed_requests_.fetch_add(1);
        }
      } else if (kind == ws::Frame::kText) {
        failed_requests_.fetch_add(1);
        reply.status = Status::Internal("policy server: " + frame);  // it closes the connection next
        keep = false;
      } else {
        fail(kind == ws::Frame::kTimeout ? "no reply within the request timeout" : "connection closed: " + frame);
        break;
      }
      const bool failed = !reply.status.ok();
      {
        std::lock_guard<std::mutex> lock(mu_);
        replies_.push_back(std::move(reply));
      }
      if (!keep) {
        fail("the server refused a request");
        refused = true;
        break;
      }
      if (failed) wait_backoff();  // a reply that does not decode: the next request waits
    }
    connected_.store(false, std::memory_order_release);
    client.Close();
    if (refused) wait_backoff();
  }
  connected_.store(false, std::memory_order_release);
}

}  // namespace traceflow::bridge
