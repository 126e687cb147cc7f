// A connected server that freezes (SIGSTOP): the real tracebank-server as a child process.
// While it is frozen the TCP connection stands, so the first misses are DEADLINE_EXCEEDED
// on the kept socket; once the ZMTP heartbeat goes unanswered the server is judged gone
// (UNAVAILABLE, socket rebuilt); after SIGCONT the client reaches it again. Every wait is
// bounded; the child is killed (SIGKILL also ends a stopped process) whatever happens.
#include <signal.h>

#include <chrono>
#include <string>

#include <gtest/gtest.h>

#include "client/trace_bank_client.h"
#include "tests/support/temp_dir.h"

#ifdef TRACEFLOW_SERVER_BINARY
#include "tests/server/server_process.h"
#endif

namespace traceflow::client {
namespace {

#ifdef TRACEFLOW_SERVER_BINARY

using std::chrono::milliseconds;
using Clock = std::chrono::steady_clock;

TEST(FrozenServer, IsLateFirstThenJudgedGoneByTheHeartbeatAndReachedAgainAfterSIGCONT) {
  ::traceflow::testing::TempDir dir;
  server::testing::ServerProcess server(dir.path().string());
  ASSERT_TRUE(server.Start({}));
  ClientOptions o;
  o.endpoint = server.endpoint();
  o.retries = 0;
  o.heartbeat_interval = milliseconds(50);  // judged gone after 4 silent intervals: 200 ms
  auto made = TraceBankClient::Create(o);
  ASSERT_TRUE(made.ok()) << made.status().ToString();
  TraceBankClient& client = *made;
  ASSERT_TRUE(client.Health(CallOptions{milliseconds(5000), 0}).ok());

  ASSERT_TRUE(server::testing::FreezeProcess(server.pid()));
  const CallOptions call{milliseconds(30), 0};
  int deadline_first = 0, rebuilt = 0;
  bool unavailable = false;
  const auto frozen_at = Clock::now();
  for (int i = 0; i < 100 && !unavailable; ++i) {  // 100 × 30 ms bounds the wait
    const Status s = client.Health(call).status();
    rebuilt += client.last_call().sockets_rebuilt;
    if (s.code() == StatusCode::kDeadlineExceeded && !unavailable && rebuilt == 0) ++deadline_first;
    unavailable = s.code() == StatusCode::kUnavailable;
    ASSERT_TRUE(s.code() == StatusCode::kDeadlineExceeded || s.code() == StatusCode::kUnavailable) << s.ToString();
  }
  const auto judged_after = std::chrono::duration_cast<milliseconds>(Clock::now() - frozen_at);
  std::printf("frozen server: %d deadline misses on the kept socket, judged gone after %lld ms\n", deadline_first,
              static_cast<long long>(judged_after.count()));
  EXPECT_GE(deadline_first, 1) << "merely late at first: the connection stood";
  EXPECT_TRUE(unavailable) << "a frozen server must be judged gone";
  EXPECT_GE(rebuilt, 1);
  EXPECT_LT(judged_after, milliseconds(2000));

  ASSERT_EQ(kill(server.pid(), SIGCONT), 0);
  bool back = false;
  for (int i = 0; i < 40 && !back; ++i) back = client.Health(CallOptions{milliseconds(100), 0}).ok();
  EXPECT_TRUE(back) << "reached again after SIGCONT";
}

#else

TEST(FrozenServer, NeedsTheServer) { GTEST_SKIP() << "tracebank-server is not built"; }

#endif

}  // namespace
}  // namespace traceflow::client
