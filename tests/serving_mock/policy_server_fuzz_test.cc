// The C++ policy server's request path under mutated openpi frames (docs/policy-server.md):
// - in process, PolicyService::HandleFrame on mutated packing-mock requests (a fresh
//   connection after each refusal, as the transport closes it): every frame is answered or
//   refused with a status, a reply's actions are finite, memory stays bounded;
// - live, over real WebSockets to a PolicyServer on a free port: a frame announced larger
//   than max_message_bytes closes the connection (1009) from its header, a few hundred
//   mutated frames each get a text frame or a reply, and the next client is served.
// TRACEFLOW_FUZZ_FRAMES=N sets the in-process count (a bench run).
#include <arpa/inet.h>
#include <netinet/in.h>
#include <poll.h>
#include <sys/resource.h>
#include <sys/socket.h>
#include <unistd.h>

#include <chrono>
#include <cmath>
#include <cstring>
#include <random>
#include <string>
#include <thread>

#include <gtest/gtest.h>

#include "guidance/serving/packing_mock_policy.h"
#include "guidance/serving/policy_server.h"
#include "tests/support/openpi_mutator.h"

namespace traceflow::serving {
namespace {

using openpi::Value;

int ClosedPort() {
  const int fd = socket(AF_INET, SOCK_STREAM, 0);
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  socklen_t len = sizeof(addr);
  EXPECT_EQ(bind(fd, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)), 0);
  EXPECT_EQ(getsockname(fd, reinterpret_cast<sockaddr*>(&addr), &len), 0);
  close(fd);
  return ntohs(addr.sin_port);
}

std::unique_ptr<PolicyService> MakeService() {
  Result<std::unique_ptr<PackingMockPolicy>> policy = PackingMockPolicy::Create(PackingMockOptions{});
  EXPECT_TRUE(policy.ok()) << policy.status().ToString();
  PolicyServiceOptions o;
  o.sidecar.client.endpoint = "tcp://127.0.0.1:" + std::to_string(ClosedPort());
  o.sidecar.bank = "fuzz";
  o.sidecar.deadline = std::chrono::milliseconds(2);
  o.sidecar.session_deadline = std::chrono::milliseconds(2);
  o.max_connections = 4;
  Result<std::unique_ptr<PolicyService>> s = PolicyService::Create(std::move(o), std::move(*policy));
  EXPECT_TRUE(s.ok()) << s.status().ToString();
  return s.ok() ? std::move(*s) : nullptr;
}

std::string SeedFrame() {
  const mock::PackingTaskConfig task;
  mock::PackingEnv env(task, mock::MakeLayout(task, 3));
  Value obs = PackingMockPolicy::ObservationToValue(env.Observe());
  obs.Set("traceflow/episode", Value::String("fuzz")).Set("traceflow/n_exec", Value::Int(0));
  return openpi::EncodeValue(obs);
}

long PeakRssKb() {
  rusage u{};
  getrusage(RUSAGE_SELF, &u);
  return u.ru_maxrss;
}

TEST(PolicyServerFuzz, HandleFrameAnswersOrRefusesEveryMutatedFrame) {
  std::unique_ptr<PolicyService> service = MakeService();
  ASSERT_NE(service, nullptr);
  const std::string seed = SeedFrame();
  std::mt19937_64 rng(11);
  const std::int64_t frames = testing::FuzzFrames(100000) / 20;  // each may run a policy query
  Result<std::unique_ptr<PolicyService::Connection>> conn = service->Open();
  ASSERT_TRUE(conn.ok());
  std::int64_t served = 0, refused = 0;
  const long rss_before = PeakRssKb();
  for (std::int64_t n = 0; n < frames; ++n) {
    Result<std::string> reply = service->HandleFrame(**conn, testing::MutateFrame(seed, rng));
    if (reply.ok()) {
      ++served;
      Result<Value> v = openpi::DecodeValue(*reply);
      ASSERT_TRUE(v.ok());
      if (const Value* actions = v->Find("actions")) {
        ASSERT_TRUE(openpi::ToFloatMatrix(*actions, openpi::Finite::kRequire, "actions").ok());
      }
      continue;
    }
    ++refused;
    const StatusCode code = reply.status().code();
    ASSERT_TRUE(code == StatusCode::kInvalidArgument || code == StatusCode::kFailedPrecondition ||
                code == StatusCode::kResourceExhausted)
        << reply.status().ToString();
    service->Close(std::move(*conn));  // the transport closes a connection whose request failed
    conn = service->Open();
    ASSERT_TRUE(conn.ok());
  }
  EXPECT_GT(refused, 0);
  EXPECT_LT(static_cast<double>(PeakRssKb() - rss_before) / 1024.0, testing::kFuzzRssGrowthLimitMb);
  std::printf("%lld frames: %lld served, %lld refused\n", static_cast<long long>(frames),
              static_cast<long long>(served), static_cast<long long>(refused));
}

// A minimal WebSocket client on a raw socket (masked client frames), so that a test can
// send just a frame header or any bytes at all.
class RawWs {
 public:
  explicit RawWs(int port) {
    fd_ = socket(AF_INET, SOCK_STREAM, 0);
    sockaddr_in addr{};
    addr.sin_family = AF_INET;
    addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    addr.sin_port = htons(static_cast<std::uint16_t>(port));
    if (connect(fd_, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)) != 0) return;
    const std::string hello = "GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                              "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n";
    if (!SendAll(hello)) return;
    while (buf_.find("\r\n\r\n") == std::string::npos) {
      if (!Fill()) return;
    }
    buf_.erase(0, buf_.find("\r\n\r\n") + 4);
    ok_ = true;
  }
  ~RawWs() {
    if (fd_ >= 0) close(fd_);
  }
  bool ok() const { return ok_; }

  // Sends the header of a binary frame of `length` bytes, then `payload` (masked).
  bool SendFrame(std::uint64_t length, const std::string& payload) {
    std::string h;
    h += static_cast<char>(0x82);
    if (length < 126) {
      h += static_cast<char>(0x80 | length);
    } else if (length < 65536) {
      h += static_cast<char>(0x80 | 126);
      h += static_cast<char>(length >> 8);
      h += static_cast<char>(length & 0xff);
    } else {
      h += static_cast<char>(0x80 | 127);
      for (int i = 7; i >= 0; --i) h += static_cast<char>((length >> (8 * i)) & 0xff);
    }
    h += std::string("\x01\x02\x03\x04", 4);
    std::string body = payload;
    for (std::size_t i = 0; i < body.size(); ++i) body[i] = static_cast<char>(body[i] ^ "\x01\x02\x03\x04"[i % 4]);
    return SendAll(h + body);
  }
  // The next frame's opcode (-1: closed or timed out) and payload.
  int Next(std::string* payload, int timeout_ms = 10000) {
    while (true) {
      if (buf_.size() >= 2) {
        std::uint64_t n = static_cast<unsigned char>(buf_[1]) & 0x7f;
        std::size_t at = 2;
        bool have = true;
        if (n == 126) {
          have = buf_.size() >= 4;
          if (have) n = (static_cast<std::uint64_t>(static_cast<unsigned char>(buf_[2])) << 8) | static_cast<unsigned char>(buf_[3]);
          at = 4;
        } else if (n == 127) {
          have = buf_.size() >= 10;
          if (have) {
            n = 0;
            for (int i = 0; i < 8; ++i) n = (n << 8) | static_cast<unsigned char>(buf_[2 + static_cast<std::size_t>(i)]);
          }
          at = 10;
        }
        if (have && buf_.size() >= at + n) {
          const int opcode = static_cast<unsigned char>(buf_[0]) & 0x0f;
          *payload = buf_.substr(at, n);
          buf_.erase(0, at + n);
          return opcode;
        }
      }
      if (!Fill(timeout_ms)) return -1;
    }
  }

 private:
  bool SendAll(const std::string& s) {
    std::size_t sent = 0;
    while (sent < s.size()) {
      const ssize_t n = send(fd_, s.data() + sent, s.size() - sent, MSG_NOSIGNAL);
      if (n <= 0) return false;
      sent += static_cast<std::size_t>(n);
    }
    return true;
  }
  bool Fill(int timeout_ms = 10000) {
    pollfd p{fd_, POLLIN, 0};
    if (poll(&p, 1, timeout_ms) <= 0) return false;
    char chunk[65536];
    const ssize_t n = recv(fd_, chunk, sizeof(chunk), 0);
    if (n <= 0) return false;
    buf_.append(chunk, static_cast<std::size_t>(n));
    return true;
  }

  int fd_ = -1;
  bool ok_ = false;
  std::string buf_;
};

TEST(PolicyServerFuzz, LiveBadFramesThenTheNextClientIsServed) {
  PolicyServerOptions options;
  options.port = 0;
  Result<std::unique_ptr<PolicyServer>> server = PolicyServer::Create(options, MakeService());
  ASSERT_TRUE(server.ok()) << server.status().ToString();
  std::thread loop([&] { (void)(*server)->Run(); });
  const int port = (*server)->port();
  const std::string seed = SeedFrame();
  std::string payload;

  // A frame announced over the limit is refused from its header: close 1009, no payload read.
  {
    RawWs ws(port);
    ASSERT_TRUE(ws.ok());
    ASSERT_EQ(ws.Next(&payload), 2);  // metadata
    ASSERT_TRUE(ws.SendFrame(70'000'000, std::string(16, '\0')));
    ASSERT_EQ(ws.Next(&payload), 8);  // close
    ASSERT_GE(payload.size(), 2u);
    EXPECT_EQ((static_cast<unsigned char>(payload[0]) << 8) | static_cast<unsigned char>(payload[1]), 1009);
  }
  std::mt19937_64 rng(5);
  int texts = 0, replies = 0;
  for (int n = 0; n < 300; ++n) {
    RawWs ws(port);
    ASSERT_TRUE(ws.ok());
    ASSERT_EQ(ws.Next(&payload), 2);
    const std::string frame = testing::MutateFrame(seed, rng);
    ASSERT_TRUE(ws.SendFrame(frame.size(), frame));
    const int op = ws.Next(&payload);
    ASSERT_TRUE(op == 1 || op == 2) << op;
    (op == 1 ? texts : replies) += 1;
  }
  EXPECT_GT(texts, 0);
  RawWs good(port);
  ASSERT_TRUE(good.ok());
  ASSERT_EQ(good.Next(&payload), 2);
  ASSERT_TRUE(good.SendFrame(seed.size(), seed));
  ASSERT_EQ(good.Next(&payload), 2);
  Result<Value> reply = openpi::DecodeValue(payload);
  ASSERT_TRUE(reply.ok());
  EXPECT_NE(reply->Find("actions"), nullptr);
  (*server)->Stop();
  loop.join();
}

}  // namespace
}  // namespace traceflow::serving
