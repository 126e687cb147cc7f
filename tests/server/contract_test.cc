// The contract as docs/protocol.md states it, pinned item by item (issue 15): where a
// client written from the document alone would otherwise differ from the server. Each
// test computes what the document says from the reply's own fields and compares, or
// checks the documented code for a bad request.
#include <algorithm>
#include <cmath>
#include <cstring>
#include <cstdint>
#include <limits>
#include <map>
#include <random>
#include <string>
#include <vector>

#include <gtest/gtest.h>

#include "server/service.h"
#include "tests/server/server_test_util.h"

namespace traceflow::server {
namespace {

using namespace traceflow::server::testing;  // NOLINT

// docs/protocol.md "Progress estimate": weights max(similarity, 0); every weight 0 → all
// weights 1; values sorted ascending (stable); the first value whose cumulative weight
// reaches half the total, or, when it lands exactly on half, the midpoint of it and the
// next value with positive weight. Written from the document, not from the engine.
float DocWeightedMedian(std::vector<std::pair<float, double>> vw) {
  double total = 0;
  for (auto& p : vw) {
    p.second = std::max(p.second, 0.0);
    total += p.second;
  }
  if (total == 0) {
    for (auto& p : vw) p.second = 1;
    total = static_cast<double>(vw.size());
  }
  std::stable_sort(vw.begin(), vw.end(), [](const auto& a, const auto& b) { return a.first < b.first; });
  double cum = 0;
  for (std::size_t i = 0; i < vw.size(); ++i) {
    cum += vw[i].second;
    if (cum < total / 2) continue;
    if (cum == total / 2) {
      for (std::size_t j = i + 1; j < vw.size(); ++j) {
        if (vw[j].second > 0) return 0.5f * (vw[i].first + vw[j].first);
      }
    }
    return vw[i].first;
  }
  return vw.back().first;
}

class ContractTest : public ::testing::Test {
 protected:
  void SetUp() override {
    auto bank = bank::TraceBank::Open(dir_.File("contract.db"));
    ASSERT_TRUE(bank.ok()) << bank.status().ToString();
    bank_ = std::move(bank).value();
    service_ = std::make_unique<Service>(bank_.get());
  }

  v1::ReplyEnvelope Call(const std::string& method, const google::protobuf::MessageLite& payload) {
    return service_->Handle(Envelope(method, payload, ++next_id_), Role::kAdmin);
  }
  template <typename Reply>
  Reply Ok(const std::string& method, const google::protobuf::MessageLite& payload) {
    const v1::ReplyEnvelope r = Call(method, payload);
    EXPECT_EQ(r.code(), v1::OK) << method << ": " << r.message();
    Reply reply;
    EXPECT_TRUE(reply.ParseFromString(r.payload()));
    return reply;
  }
  // The code and message of a refused call.
  void ExpectCode(const std::string& method, const google::protobuf::MessageLite& payload, v1::StatusCode code,
                  const std::string& message_part) {
    const v1::ReplyEnvelope r = Call(method, payload);
    EXPECT_EQ(r.code(), code) << method << ": " << r.message();
    EXPECT_NE(r.message().find(message_part), std::string::npos) << method << ": " << r.message();
  }

  // 6 success and 10 failure traces of one task, progress step/(L-1).
  void Populate() {
    Ok<v1::CreateBankReply>("CreateBank", CreateBankRequest());
    std::mt19937 rng(15);
    std::vector<bank::TraceData> traces;
    for (int i = 0; i < 16; ++i) traces.push_back(RandomTrace(rng, "pick", i < 6, 40));
    Ok<v1::ImportTracesReply>("ImportTraces", ImportRequest(traces));
  }

  TempDir dir_;
  std::unique_ptr<bank::TraceBank> bank_;
  std::unique_ptr<Service> service_;
  std::uint64_t next_id_ = 0;
};

// Items 1 and 2: a stateless query has a progress estimate of its own (the weighted median
// of its success windows) and its failure anchors are kept within ±0.15 of it.
TEST_F(ContractTest, StatelessRetrieveBandsFailuresAroundItsOwnEstimate) {
  Populate();
  std::mt19937 rng(3);
  int filtered_queries = 0;
  for (int q = 0; q < 20; ++q) {
    v1::RetrieveRequest req = RetrieveRequest(UnitVector(rng, kKeyDim));
    req.set_k_neg(6);
    const auto reply = Ok<v1::RetrieveReply>("Retrieve", req);
    ASSERT_GT(reply.success().trace_id_size(), 0);
    ASSERT_TRUE(reply.has_progress_estimate());
    std::vector<std::pair<float, double>> vw;
    for (int i = 0; i < reply.success().trace_id_size(); ++i) {
      vw.emplace_back(reply.success().progress(i), reply.success().similarity(i));
    }
    const float estimate = DocWeightedMedian(vw);
    EXPECT_EQ(reply.progress_estimate(), estimate) << "query " << q;
    for (int j = 0; j < reply.failure().trace_id_size(); ++j) {
      EXPECT_LE(std::fabs(reply.failure().progress(j) - estimate), 0.15f + 1e-6f) << "query " << q;
    }
    // The same query without a band (k_pos = 0: no estimate) must reach outside it, or the
    // check above could not have failed.
    req.set_k_pos(0);
    const auto unbanded = Ok<v1::RetrieveReply>("Retrieve", req);
    EXPECT_FALSE(unbanded.has_progress_estimate());
    for (int j = 0; j < unbanded.failure().trace_id_size(); ++j) {
      if (std::fabs(unbanded.failure().progress(j) - estimate) > 0.15f) {
        ++filtered_queries;
        break;
      }
    }
  }
  EXPECT_GE(filtered_queries, 10);
}

// Item 2: the median's edge rules, as the engine computes them.
TEST(WeightedMedianContract, NegativeWeightsTiesAndAllZero) {
  using bank::WeightedMedian;
  // Negative similarities weigh 0: {0.5, 0.9} with equal weight → exactly half at 0.5 → midpoint.
  std::vector<float> v{0.1f, 0.5f, 0.9f};
  std::vector<float> w{-1.0f, 0.2f, 0.2f};
  EXPECT_FLOAT_EQ(*WeightedMedian(v, w), 0.7f);
  // All weights ≤ 0: the ordinary median (midpoint for an even count).
  std::vector<float> v4{0.1f, 0.5f, 0.9f, 0.3f};
  std::vector<float> zero{0.0f, -0.5f, 0.0f, 0.0f};
  EXPECT_FLOAT_EQ(*WeightedMedian(v4, zero), 0.4f);
  // The midpoint skips values of weight 0.
  std::vector<float> v3{0.2f, 0.4f, 0.8f};
  std::vector<float> w3{1.0f, 0.0f, 1.0f};
  EXPECT_FLOAT_EQ(*WeightedMedian(v3, w3), 0.5f);
  // A heavy value wins outright.
  std::vector<float> w3b{1.0f, 0.0f, 3.0f};
  EXPECT_FLOAT_EQ(*WeightedMedian(v3, w3b), 0.8f);
  EXPECT_FALSE(WeightedMedian({}, {}).has_value());
  // The document's rule gives the same on random inputs.
  std::mt19937 rng(8);
  std::uniform_real_distribution<float> u(-0.3f, 1.0f);
  for (int k = 0; k < 200; ++k) {
    const int n = 1 + k % 7;
    std::vector<float> vals(static_cast<std::size_t>(n)), ws(static_cast<std::size_t>(n));
    std::vector<std::pair<float, double>> vw;
    for (int i = 0; i < n; ++i) {
      vals[static_cast<std::size_t>(i)] = std::round(std::fabs(u(rng)) * 4) / 4;  // ties
      ws[static_cast<std::size_t>(i)] = std::round(u(rng) * 4) / 4;               // zeros, negatives
      vw.emplace_back(vals[static_cast<std::size_t>(i)], ws[static_cast<std::size_t>(i)]);
    }
    EXPECT_EQ(*WeightedMedian(vals, ws), DocWeightedMedian(vw)) << "case " << k;
  }
}

// Item 3: a success trace seen for the first time starts its cursor at its matched anchor,
// and that query does not advance it; later queries move it forward by at most
// n_exec + radius (2·D = 10).
TEST_F(ContractTest, NewCursorsStartAtTheAnchorAndAreNotAdvancedByTheirFirstQuery) {
  Populate();
  v1::OpenSessionRequest open;
  open.set_bank("b");
  open.set_task("pick");
  const auto session = Ok<v1::OpenSessionReply>("OpenSession", open);
  std::mt19937 rng(4);
  std::map<std::int64_t, std::int64_t> cursor;
  int new_with_n_exec = 0;
  for (int q = 0; q < 8; ++q) {
    const std::uint32_t n_exec = q == 0 ? 0 : 4;
    const auto reply =
        Ok<v1::RetrieveReply>("Retrieve", RetrieveRequest(UnitVector(rng, kKeyDim), session.session_id(), n_exec));
    for (int i = 0; i < reply.success().trace_id_size(); ++i) {
      const std::int64_t id = reply.success().trace_id(i);
      const std::int64_t start = reply.success().start_step(i);
      auto it = cursor.find(id);
      if (it == cursor.end()) {
        EXPECT_EQ(start, reply.success().anchor_step(i)) << "query " << q << " trace " << id;
        if (n_exec > 0) ++new_with_n_exec;
      } else {
        EXPECT_GE(start, it->second) << "query " << q << " trace " << id;
      }
      cursor[id] = start;
    }
  }
  EXPECT_GT(new_with_n_exec, 0);  // some trace was first seen in a query with n_exec > 0
}

// Item 4: codes that had differed from the document.
TEST_F(ContractTest, DocumentedCodesForOutOfRangeValues) {
  Populate();
  std::mt19937 rng(5);
  for (const std::uint64_t n : {std::uint64_t{1} << 31, (std::uint64_t{1} << 32) - 1}) {
    v1::RetrieveRequest req = RetrieveRequest(UnitVector(rng, kKeyDim));
    req.set_n_exec(static_cast<std::uint32_t>(n));
    ExpectCode("Retrieve", req, v1::INVALID_ARGUMENT, "n_exec");
  }
  v1::RetrieveRequest ok = RetrieveRequest(UnitVector(rng, kKeyDim));
  ok.set_n_exec(static_cast<std::uint32_t>(INT32_MAX));
  EXPECT_EQ(Call("Retrieve", ok).code(), v1::OK);

  // Head inputs on a bank without a head: FAILED_PRECONDITION.
  std::vector<bank::TraceData> one{RandomTrace(rng, "pick", true, 5)};
  one[0].head_inputs.assign(5 * 4, 0.5f);
  ExpectCode("ImportTraces", ImportRequest(one), v1::FAILED_PRECONDITION, "no retrieval head");

  // Backup into a missing directory: NOT_FOUND.
  v1::BackupRequest backup;
  backup.set_path(dir_.File("missing/dir/backup.db"));
  EXPECT_EQ(Call("Backup", backup).code(), v1::NOT_FOUND);

  // Rounds: negative → INVALID_ARGUMENT, past the latest → NOT_FOUND, in every method.
  v1::OpenSessionRequest open;
  open.set_bank("b");
  open.set_task("pick");
  open.set_as_of_round(-1);
  ExpectCode("OpenSession", open, v1::INVALID_ARGUMENT, "as_of_round");
  open.set_as_of_round(7);
  EXPECT_EQ(Call("OpenSession", open).code(), v1::NOT_FOUND);
  v1::RetrieveRequest r = RetrieveRequest(UnitVector(rng, kKeyDim));
  r.set_as_of_round(-1);
  EXPECT_EQ(Call("Retrieve", r).code(), v1::INVALID_ARGUMENT);
  r.set_as_of_round(7);
  EXPECT_EQ(Call("Retrieve", r).code(), v1::NOT_FOUND);
  v1::PinRoundRequest pin;
  pin.set_bank("b");
  pin.set_round(-1);
  EXPECT_EQ(Call("PinRound", pin).code(), v1::INVALID_ARGUMENT);
  pin.set_round(7);
  EXPECT_EQ(Call("PinRound", pin).code(), v1::NOT_FOUND);
  v1::ForkBankRequest fork;
  fork.set_bank("b");
  fork.set_new_name("f");
  fork.set_round(-1);
  EXPECT_EQ(Call("ForkBank", fork).code(), v1::INVALID_ARGUMENT);
}

// Item 5: ranges that were unspecified.
TEST_F(ContractTest, LimitsOnAlignmentIdsNamesAndMetadata) {
  Populate();
  v1::StackRoundRequest stack;
  stack.set_bank("b");
  stack.set_rule(v1::ADMISSION_RULE_JOINT);
  stack.set_dry_run(true);
  for (const std::uint32_t m : {1025u, 0xffffffffu}) {
    stack.mutable_alignment()->set_vote_neighbors(m);
    ExpectCode("StackRound", stack, v1::INVALID_ARGUMENT, "vote_neighbors");
  }
  stack.mutable_alignment()->set_vote_neighbors(0);
  ExpectCode("StackRound", stack, v1::INVALID_ARGUMENT, "vote_neighbors");

  v1::ExportTracesRequest exp;
  exp.set_bank("b");
  exp.add_trace_ids(1);
  exp.add_trace_ids(2);
  EXPECT_EQ(Ok<v1::ExportTracesReply>("ExportTraces", exp).traces_size(), 2);
  exp.add_trace_ids(1);
  ExpectCode("ExportTraces", exp, v1::INVALID_ARGUMENT, "twice");

  std::mt19937 rng(6);
  std::vector<bank::TraceData> t{RandomTrace(rng, std::string(256, 'a'), true, 5)};
  EXPECT_EQ(Call("ImportTraces", ImportRequest(t)).code(), v1::OK);
  t[0].task = std::string(257, 'a');
  ExpectCode("ImportTraces", ImportRequest(t), v1::INVALID_ARGUMENT, "task name");
  t[0].task = "bad\nname";
  ExpectCode("ImportTraces", ImportRequest(t), v1::INVALID_ARGUMENT, "control character");
  v1::OpenSessionRequest open;
  open.set_bank("b");
  open.set_task(std::string(257, 'b'));
  ExpectCode("OpenSession", open, v1::INVALID_ARGUMENT, "task name");

  t[0].task = "pick";
  v1::ImportTracesRequest big = ImportRequest(t);
  big.mutable_traces(0)->set_metadata_json("{\"x\":\"" + std::string(64 * 1024, 'm') + "\"}");
  ExpectCode("ImportTraces", big, v1::INVALID_ARGUMENT, "metadata_json");
}

// Item 5: a frame that cannot be parsed is answered with request_id 0.
TEST_F(ContractTest, UnparseableFramesAreAnsweredWithRequestIdZero) {
  CallContext ctx;
  const std::string garbage("\x0a\xff\xff\xff\xff\xff\x01garbage", 14);
  const v1::ReplyEnvelope r = service_->HandleBytes(garbage.data(), garbage.size(), ctx);
  EXPECT_EQ(r.code(), v1::INVALID_ARGUMENT);
  EXPECT_EQ(r.request_id(), 0u);
  EXPECT_TRUE(r.payload().empty());
}

}  // namespace
}  // namespace traceflow::server
