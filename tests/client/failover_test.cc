// A client given several endpoints (replicas): while the first server answers, every call
// goes there; once it is killed, a retried call reaches the next one within its deadline,
// a call that is never retried fails UNAVAILABLE once and the next one goes on the other
// server; a server that is merely slow is never left. Real tracebank-server processes.
#include <chrono>
#include <string>

#include <gtest/gtest.h>

#include "client/trace_bank_client.h"
#include "tests/server/server_process.h"
#include "tests/support/temp_dir.h"

namespace traceflow::client {
namespace {

using std::chrono::milliseconds;

v1::CreateBankRequest Bank(const std::string& name) {
  v1::CreateBankRequest r;
  r.set_name(name);
  r.set_key_dim(8);
  r.set_action_dim(2);
  return r;
}

TEST(Failover, CallsMoveToTheNextEndpointWhenTheServerIsGone) {
  ::traceflow::testing::TempDir dir_a, dir_b;
  server::testing::ServerProcess a(dir_a.path().string()), b(dir_b.path().string());
  ASSERT_TRUE(a.Start({}));
  ASSERT_TRUE(b.Start({}));
  ClientOptions o;
  o.endpoint = a.endpoint();
  o.endpoints = {b.endpoint()};
  o.retries = 2;
  o.heartbeat_interval = milliseconds(50);
  auto made = TraceBankClient::Create(o);
  ASSERT_TRUE(made.ok()) << made.status().ToString();
  TraceBankClient& client = *made;
  for (int i = 0; i < 5; ++i) ASSERT_TRUE(client.Health(CallOptions{milliseconds(3000), {}}).ok());
  EXPECT_EQ(client.current_endpoint(), a.endpoint());
  EXPECT_EQ(client.failovers(), 0);
  // Slow is not gone: a tiny deadline misses on A and the client stays there.
  (void)client.Health(CallOptions{milliseconds(1), 0});
  ASSERT_TRUE(client.Health(CallOptions{milliseconds(3000), 0}).ok());
  EXPECT_EQ(client.current_endpoint(), a.endpoint());

  a.Kill();
  // Idempotent (retried): answered by B within one call.
  auto h = client.Health(CallOptions{milliseconds(3000), 4});
  ASSERT_TRUE(h.ok()) << h.status().ToString();
  EXPECT_EQ(client.current_endpoint(), b.endpoint());
  EXPECT_EQ(client.failovers(), 1);
  ASSERT_TRUE(client.Health().ok());

  // Back to A when B goes and A is up again: round robin.
  ASSERT_TRUE(a.Start({}, a.endpoint()));
  b.Kill();
  // Never retried: the first call fails UNAVAILABLE (it may or may not have reached B),
  // the next one goes to A.
  const auto first = client.CreateBank(Bank("x"), CallOptions{milliseconds(1000), {}});
  EXPECT_EQ(first.status().code(), StatusCode::kUnavailable) << first.status().ToString();
  EXPECT_EQ(client.current_endpoint(), a.endpoint());
  auto created = client.CreateBank(Bank("x"), CallOptions{milliseconds(3000), {}});
  ASSERT_TRUE(created.ok()) << created.status().ToString();
  EXPECT_EQ(client.failovers(), 2);

  ClientOptions bad = o;
  bad.endpoints = {""};
  EXPECT_EQ(TraceBankClient::Create(bad).status().code(), StatusCode::kInvalidArgument);
  // One string with a comma-separated list: what configuration files and flags pass.
  ClientOptions listed;
  listed.endpoint = b.endpoint() + ", " + a.endpoint();
  auto from_list = TraceBankClient::Create(listed);
  ASSERT_TRUE(from_list.ok()) << from_list.status().ToString();
  EXPECT_EQ(from_list->current_endpoint(), b.endpoint());
  ASSERT_EQ(from_list->options().endpoints.size(), 1u);
  EXPECT_EQ(from_list->options().endpoints[0], a.endpoint());
  auto via_list = from_list->Health(CallOptions{milliseconds(3000), 4});  // B is dead: answered by A
  ASSERT_TRUE(via_list.ok()) << via_list.status().ToString();
  EXPECT_EQ(from_list->current_endpoint(), a.endpoint());
  listed.endpoint = a.endpoint() + ",,";
  EXPECT_EQ(TraceBankClient::Create(listed).status().code(), StatusCode::kInvalidArgument);
}

}  // namespace
}  // namespace traceflow::client
