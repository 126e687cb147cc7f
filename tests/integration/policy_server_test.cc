// traceflow-policy-server end to end (SPEC §11): a real tracebank-server with a bank of the
// packing task's expert demonstrations, the policy server as a child process on a free
// loopback port, and an openpi-format client written in Python from the wire format alone
// (tests/integration/openpi_client.py). The client gets the metadata first, guided action
// chunks with the traceflow reply fields, a text frame and a close for a bad request, and
// 200 from /healthz; its episode is recorded in the bank with exactly the executed actions
// it sent (read back from the bank's SQLite file), and can be labeled by episode id.
#include <signal.h>

#include <chrono>
#include <cstdio>
#include <cstring>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>
#include <sqlite3.h>

#include "client/trace_bank_client.h"
#include "proto/tensor_codec.h"
#include "sim/packing_mock/packing_policy.h"
#include "sim/packing_mock/random.h"
#include "sim/packing_mock/vlm_features.h"
#include "tests/server/server_process.h"
#include "tests/support/temp_dir.h"

#if defined(TRACEFLOW_POLICY_SERVER_BINARY) && defined(TRACEFLOW_PYTHON3)

namespace traceflow {
namespace {

using namespace std::chrono_literals;
using json = nlohmann::json;
using server::testing::ReadFile;
using server::testing::ServerProcess;
using server::testing::StartChild;

constexpr char kBank[] = "pack";
constexpr char kTask[] = "packing";

// Creates the bank (the mock's random head) and imports `demos` expert demonstrations.
void MakeBank(const std::string& endpoint, const std::string& head_path, int demos) {
  ASSERT_TRUE(mock::WriteRandomHead(head_path, mock::RandomHeadConfig{}).ok());
  client::ClientOptions options;
  options.endpoint = endpoint;
  options.deadline = 10s;
  Result<client::TraceBankClient> admin = client::TraceBankClient::Create(options);
  ASSERT_TRUE(admin.ok()) << admin.status().ToString();
  v1::CreateBankRequest create;
  create.set_name(kBank);
  create.set_key_dim(0);
  create.set_action_dim(mock::kPackingActionDim);
  create.set_anchor_stride(5);
  create.set_head_path(head_path);
  Result<v1::CreateBankReply> created = admin->CreateBank(create);
  ASSERT_TRUE(created.ok()) << created.status().ToString();
  Result<mock::VlmStateEncoder> encoder = mock::VlmStateEncoder::Create(mock::VlmFeatureConfig{});
  ASSERT_TRUE(encoder.ok());
  const mock::PackingTaskConfig task;
  v1::ImportTracesRequest request;
  request.set_bank(kBank);
  for (int i = 0; i < demos; ++i) {
    const auto d = static_cast<std::uint64_t>(i);
    const mock::Layout layout = mock::MakeLayout(task, mock::DeriveSeed({7, d, 0}));
    Result<mock::Demonstration> demo =
        mock::RunExpert(task, mock::ExpertConfig{}, layout, *encoder, mock::DeriveSeed({7, d, 1}));
    ASSERT_TRUE(demo.ok()) << demo.status().ToString();
    v1::Trace* t = request.add_traces();
    t->set_task(kTask);
    t->set_success(demo->outcome.success);
    const std::int64_t length = demo->length();
    proto::EncodeTensor(demo->actions, {length, mock::kPackingActionDim}, t->mutable_actions());
    proto::EncodeTensor(demo->gripper, {length}, t->mutable_gripper());
    proto::EncodeTensor(demo->states, {length, encoder->state_dim()}, t->mutable_head_inputs());
  }
  Result<v1::ImportTracesReply> imported = admin->ImportTraces(request);
  ASSERT_TRUE(imported.ok()) << imported.status().ToString();
  ASSERT_EQ(imported->trace_ids_size(), demos);
}

// The executed actions stored for `episode_id`, one row per step, from the bank's SQLite file.
std::vector<std::vector<float>> StoredActions(const std::string& db_path, std::int64_t episode_id) {
  std::vector<std::vector<float>> rows;
  sqlite3* db = nullptr;
  if (sqlite3_open_v2(db_path.c_str(), &db, SQLITE_OPEN_READONLY, nullptr) != SQLITE_OK) {
    ADD_FAILURE() << "cannot open " << db_path;
    sqlite3_close(db);
    return rows;
  }
  sqlite3_stmt* st = nullptr;
  EXPECT_EQ(sqlite3_prepare_v2(db, "SELECT action FROM episode_steps WHERE episode_id = ?1 ORDER BY step", -1, &st,
                               nullptr),
            SQLITE_OK);
  sqlite3_bind_int64(st, 1, episode_id);
  while (sqlite3_step(st) == SQLITE_ROW) {
    const auto n = static_cast<std::size_t>(sqlite3_column_bytes(st, 0)) / sizeof(float);
    std::vector<float> v(n);
    if (n > 0) std::memcpy(v.data(), sqlite3_column_blob(st, 0), n * sizeof(float));
    rows.push_back(std::move(v));
  }
  sqlite3_finalize(st);
  sqlite3_close(db);
  return rows;
}

TEST(PolicyServerIntegration, OpenpiClientGetsGuidedChunksAndItsEpisodeIsRecorded) {
  testing::TempDir dir("policy-server");
  ServerProcess bank(dir.path().string());
  ASSERT_TRUE(bank.Start({}));
  MakeBank(bank.endpoint(), dir.File("head.safetensors"), 8);
  if (HasFatalFailure()) return;

  // A generous retrieval deadline: this test is about the protocol, not the 20 ms budget.
  const std::string config = dir.Write("policy-server.json",
                                       "{\"_comment\": \"test\", \"bank\": \"pack\", \"deadline_ms\": 1000, "
                                       "\"session_deadline_ms\": 2000, \"seed\": 3}");
  const std::string port_file = dir.File("port");
  process::ChildProcess server;
  ASSERT_TRUE(StartChild(server,
                         {TRACEFLOW_POLICY_SERVER_BINARY, "--config", config, "--bank-endpoint", bank.endpoint(),
                          "--port", "0", "--port-file", port_file},
                         dir.File("policy-server.log")));
  Result<std::string> announced = process::WaitForLine(server, port_file, 20s);
  ASSERT_TRUE(announced.ok()) << announced.status().ToString();
  const std::string port = *announced;
  EXPECT_NE(ReadFile(dir.File("policy-server.log")).find("listening on ws://127.0.0.1:" + port), std::string::npos);

  const std::string out = dir.File("client.json");
  const int rc = server::testing::RunToExit(
      {TRACEFLOW_PYTHON3, std::string(TRACEFLOW_SOURCE_DIR) + "/tests/integration/openpi_client.py", "--port", port,
       "--out", out},
      dir.File("client.log"), 60s);
  ASSERT_EQ(rc, 0) << ReadFile(dir.File("client.log")) << "\n--- server log:\n" << ReadFile(dir.File("policy-server.log"));
  const json r = json::parse(ReadFile(out));

  // Metadata first, with the traceflow map.
  EXPECT_TRUE(r["metadata_is_binary"].get<bool>());
  const json& tf = r["metadata"]["traceflow"];
  EXPECT_EQ(tf["version"], 1);
  EXPECT_EQ(tf["bank"], kBank);
  EXPECT_EQ(tf["action_horizon"], 10);
  EXPECT_EQ(tf["action_dim"], 3);
  EXPECT_EQ(tf["guidance"]["k_pos"], 16);
  // Chunks: H × d_robot float32, openpi's timing maps, the traceflow fields.
  EXPECT_EQ(r["actions_dtype"], "<f4");
  EXPECT_EQ(r["actions_shape"], json::array({10, 3}));
  EXPECT_EQ(r["timing_keys_first"], json::array({"infer_ms", "infer_ms"}));
  EXPECT_EQ(r["timing_keys_last"], json::array({"infer_ms", "infer_ms", "prev_total_ms"}));
  const json& replies = r["replies"];
  ASSERT_EQ(replies.size(), 4u);
  const std::int64_t episode_id = replies[0]["episode_id"].get<std::int64_t>();
  EXPECT_GT(episode_id, 0);
  int guided = 0;
  for (std::size_t q = 0; q < replies.size(); ++q) {
    EXPECT_EQ(replies[q]["episode_id"].get<std::int64_t>(), episode_id);
    EXPECT_EQ(replies[q]["n_exec"].get<int>(), q == 0 ? 0 : 5);
    for (const char* key : {"guided", "reason", "retrieval_ms", "success_windows", "failure_windows", "progress"}) {
      EXPECT_TRUE(replies[q].contains(key)) << key;
    }
    if (replies[q]["guided"].get<bool>()) {
      ++guided;
      EXPECT_EQ(replies[q]["reason"], "none");
      EXPECT_GT(replies[q]["success_windows"].get<int>(), 0);
    }
  }
  EXPECT_GE(guided, 3) << replies.dump();  // 8 demonstrations of the same task, a 1 s deadline
  // end_episode: no actions, the episode's id and its recorded steps.
  EXPECT_FALSE(r["end_has_actions"].get<bool>());
  EXPECT_TRUE(r["end"]["ended"].get<bool>());
  EXPECT_EQ(r["end"]["episode_id"].get<std::int64_t>(), episode_id);
  const json& executed = r["executed"];
  ASSERT_EQ(executed.size(), 20u);  // 3 queries × 5 rows + the last chunk's 5
  EXPECT_EQ(r["end"]["recorded_steps"].get<std::int64_t>(), 20);
  // The plain client: one episode, n_exec = the replan interval after the first query.
  EXPECT_EQ(r["plain_shape"], json::array({10, 3}));
  EXPECT_EQ(r["plain_n_exec"], json::array({0, 5}));
  // A bad request: a text frame naming the key, then the close (1011).
  EXPECT_TRUE(r["error_is_text"].get<bool>());
  EXPECT_NE(r["error_text"].get<std::string>().find("observation/ee"), std::string::npos);
  EXPECT_TRUE(r["closed_after_error"].get<bool>());
  EXPECT_EQ(r["close_code"], 1011);
  EXPECT_EQ(r["healthz"], 200);

  // The bank holds the episode with exactly the executed rows the client sent.
  const auto stored = StoredActions(bank.db(), episode_id);
  ASSERT_EQ(stored.size(), executed.size());
  for (std::size_t i = 0; i < stored.size(); ++i) {
    ASSERT_EQ(stored[i].size(), 3u);
    for (std::size_t c = 0; c < 3; ++c) {
      EXPECT_EQ(stored[i][c], executed[i][c].get<float>()) << "step " << i << " column " << c;
    }
  }
  // Labels go to the bank directly, by episode id (SPEC §11).
  client::ClientOptions options;
  options.endpoint = bank.endpoint();
  Result<client::TraceBankClient> labeler = client::TraceBankClient::Create(options);
  ASSERT_TRUE(labeler.ok());
  v1::FinishEpisodeRequest finish;
  finish.set_episode_id(episode_id);
  finish.set_success(true);
  EXPECT_TRUE(labeler->FinishEpisode(finish).ok());

  const Result<int> exit_code = server.Stop(10s);
  EXPECT_TRUE(exit_code.ok() && *exit_code == 0)
      << exit_code.status().ToString() << "\n" << ReadFile(dir.File("policy-server.log"));
  EXPECT_EQ(bank.Stop(), 0);
}

}  // namespace
}  // namespace traceflow

#endif
