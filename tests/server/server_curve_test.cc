// CurveZMQ on loopback: keys made by `tracebank-server keygen`, an authorized-keys file with
// a reader and an admin; roles enforced per method; unknown or missing keys get no answer.
#include <sys/stat.h>

#include <gtest/gtest.h>

#include "tests/server/server_process.h"
#include "tests/server/server_test_util.h"

namespace traceflow::server {
namespace {

using namespace traceflow::server::testing;  // NOLINT

std::string Trimmed(std::string s) {
  while (!s.empty() && (s.back() == '\n' || s.back() == ' ')) s.pop_back();
  return s;
}

class ServerCurveTest : public ::testing::Test {
 protected:
  void SetUp() override {
    if (!zmq_has("curve")) GTEST_SKIP() << "libzmq without Curve";
    const std::string log = dir_.File("keygen.log");
    for (const char* who : {"server", "reader", "admin", "stranger"}) {
      ASSERT_EQ(RunToExit({TRACEFLOW_SERVER_BINARY, "keygen", "--out", dir_.File(who)}, log), 0) << ReadFile(log);
    }
    struct stat st {};
    ASSERT_EQ(::stat(dir_.File("server.key").c_str(), &st), 0);
    EXPECT_EQ(st.st_mode & 0777, 0600u);
    std::ofstream(dir_.File("authorized_keys")) << "# role public-key name\n"
                                                << "reader " << Public("reader") << " robot-1\n"
                                                << "admin  " << Public("admin") << " ops\n";
    ASSERT_TRUE(server_.Start({"--curve-secret-key", dir_.File("server.key"), "--curve-authorized-keys",
                               dir_.File("authorized_keys"), "--threads", "2"}));
  }
  void TearDown() override { server_.Kill(); }

  std::string Public(const std::string& who) { return Trimmed(ReadFile(dir_.File(who + ".pub"))); }
  ClientKeys Keys(const std::string& who) {
    return {Public("server"), Public(who), Trimmed(ReadFile(dir_.File(who + ".key")))};
  }

  TempDir dir_;
  ServerProcess server_{dir_.path().string()};
  zmq::context_t ctx_{1};
};

TEST_F(ServerCurveTest, RolesAreEnforcedPerMethod) {
  const ClientKeys admin_keys = Keys("admin");
  const ClientKeys reader_keys = Keys("reader");
  RawClient admin(ctx_, server_.endpoint(), &admin_keys);
  RawClient reader(ctx_, server_.endpoint(), &reader_keys);

  auto r = reader.Call(Envelope("Health", v1::HealthRequest(), 1));
  ASSERT_TRUE(r.has_value()) << ReadFile(server_.log());
  EXPECT_EQ(r->code(), v1::OK);
  r = reader.Call(Envelope("CreateBank", CreateBankRequest(), 2));
  ASSERT_TRUE(r.has_value());
  EXPECT_EQ(r->code(), v1::PERMISSION_DENIED) << r->message();

  r = admin.Call(Envelope("CreateBank", CreateBankRequest(), 3));
  ASSERT_TRUE(r.has_value());
  EXPECT_EQ(r->code(), v1::OK) << r->message();
  const std::vector<bank::TraceData> traces = MixedTraces(2, 6);
  r = reader.Call(Envelope("ImportTraces", ImportRequest(traces), 4));
  ASSERT_TRUE(r.has_value());
  EXPECT_EQ(r->code(), v1::PERMISSION_DENIED) << r->message();
  r = admin.Call(Envelope("ImportTraces", ImportRequest(traces), 5));
  ASSERT_TRUE(r.has_value());
  EXPECT_EQ(r->code(), v1::OK) << r->message();

  // Readers retrieve.
  std::mt19937 rng(1);
  r = reader.Call(Envelope("Retrieve", RetrieveRequest(UnitVector(rng, kKeyDim)), 6));
  ASSERT_TRUE(r.has_value());
  EXPECT_EQ(r->code(), v1::OK) << r->message();
  v1::OpenSessionRequest open;
  open.set_bank("b");
  open.set_task("pick");
  r = reader.Call(Envelope("OpenSession", open, 7));
  ASSERT_TRUE(r.has_value());
  EXPECT_EQ(r->code(), v1::OK) << r->message();
  EXPECT_NE(ReadFile(server_.log()).find("reader:robot-1"), std::string::npos);  // the per-request log names the key
}

TEST_F(ServerCurveTest, UnknownOrMissingKeysGetNoAnswer) {
  const ClientKeys stranger_keys = Keys("stranger");
  {
    RawClient stranger(ctx_, server_.endpoint(), &stranger_keys);
    EXPECT_FALSE(stranger.Call(Envelope("Health", v1::HealthRequest(), 1), 700ms).has_value());
  }
  {
    RawClient plain(ctx_, server_.endpoint());  // no Curve at all
    EXPECT_FALSE(plain.Call(Envelope("Health", v1::HealthRequest(), 2), 700ms).has_value());
  }
  {
    ClientKeys wrong_server = Keys("admin");
    wrong_server.server_public = Public("stranger");  // an admin key, but the wrong server key
    RawClient confused(ctx_, server_.endpoint(), &wrong_server);
    EXPECT_FALSE(confused.Call(Envelope("Health", v1::HealthRequest(), 3), 700ms).has_value());
  }
  const ClientKeys admin_keys = Keys("admin");
  RawClient admin(ctx_, server_.endpoint(), &admin_keys);
  auto r = admin.Call(Envelope("Health", v1::HealthRequest(), 4));
  ASSERT_TRUE(r.has_value()) << "the server stopped answering";
  EXPECT_EQ(r->code(), v1::OK);
  EXPECT_NE(ReadFile(server_.log()).find("zap refuse"), std::string::npos);
}

TEST_F(ServerCurveTest, BadKeyFilesStopTheStart) {
  std::ofstream(dir_.File("bad_keys")) << "superuser " << Public("admin") << "\n";
  ServerProcess other((dir_.path() / "other").string());
  std::filesystem::create_directories(dir_.path() / "other");
  auto started = other.Start({"--curve-secret-key", dir_.File("server.key"), "--curve-authorized-keys",
                              dir_.File("bad_keys")});
  EXPECT_FALSE(started);
  EXPECT_NE(ReadFile(other.log()).find("line 1"), std::string::npos) << ReadFile(other.log());
}

}  // namespace
}  // namespace traceflow::server
