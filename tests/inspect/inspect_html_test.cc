// The inspector's pure helpers (escaping, the Wilson interval, pagination, validation, the
// SVG charts) and its status codes for bad input, over a fake BankReader: no server.
#include <gtest/gtest.h>

#include <string>

#include "client/inspect/bind_address.h"
#include "client/inspect/html.h"
#include "client/inspect/inspector.h"
#include "client/inspect/page_parts.h"
#include "proto/tensor_codec.h"

namespace traceflow::inspect {
namespace {

TEST(InspectHtml, EscapesEveryMarkupCharacter) {
  EXPECT_EQ(Escape("<a href=\"x\">&'</a>"), "&lt;a href=&quot;x&quot;&gt;&amp;&#39;&lt;/a&gt;");
  EXPECT_EQ(Escape("plain"), "plain");
  EXPECT_EQ(Num(std::int64_t{-42}), "-42");
  EXPECT_EQ(Num(0.12345, 3), "0.123");
  EXPECT_EQ(Num(std::numeric_limits<double>::quiet_NaN(), 3), "\u2014");
}

TEST(InspectHtml, WilsonIntervalMatchesTheFormula) {
  // 8 of 10: p = 0.8, Wilson 95 % [0.4902, 0.9433] (standard tables).
  auto w = WilsonInterval(8, 10);
  ASSERT_TRUE(w.has_value());
  EXPECT_DOUBLE_EQ(w->rate, 0.8);
  EXPECT_NEAR(w->low, 0.4902, 1e-4);
  EXPECT_NEAR(w->high, 0.9433, 1e-4);
  auto none = WilsonInterval(0, 5);
  ASSERT_TRUE(none.has_value());
  EXPECT_EQ(none->low, 0.0);
  EXPECT_NEAR(none->high, 0.4345, 1e-4);
  auto all = WilsonInterval(5, 5);
  ASSERT_TRUE(all.has_value());
  EXPECT_NEAR(all->low, 0.5655, 1e-4);
  EXPECT_EQ(all->high, 1.0);
  EXPECT_FALSE(WilsonInterval(0, 0).has_value());
  EXPECT_FALSE(WilsonInterval(6, 5).has_value());
  EXPECT_FALSE(WilsonInterval(-1, 5).has_value());
}

TEST(InspectHtml, PaginationArithmetic) {
  auto p = Paginate(101, 50, 3);
  ASSERT_TRUE(p.has_value());
  EXPECT_EQ(p->pages, 3);
  EXPECT_EQ(p->begin, 100);
  EXPECT_EQ(p->end, 101);
  p = Paginate(100, 50, 2);
  ASSERT_TRUE(p.has_value());
  EXPECT_EQ(p->pages, 2);
  EXPECT_EQ(p->begin, 50);
  EXPECT_EQ(p->end, 100);
  p = Paginate(0, 50, 1);  // an empty list has one, empty, page
  ASSERT_TRUE(p.has_value());
  EXPECT_EQ(p->pages, 1);
  EXPECT_EQ(p->begin, 0);
  EXPECT_EQ(p->end, 0);
  EXPECT_FALSE(Paginate(100, 50, 3).has_value());
  EXPECT_FALSE(Paginate(100, 50, 0).has_value());
  EXPECT_FALSE(Paginate(100, 0, 1).has_value());
  EXPECT_FALSE(Paginate(-1, 50, 1).has_value());
}

TEST(InspectHtml, ValidatesNamesAndNumbers) {
  EXPECT_TRUE(ValidBankName("bank_1.v-2"));
  EXPECT_FALSE(ValidBankName(""));
  EXPECT_FALSE(ValidBankName("-bank"));
  EXPECT_FALSE(ValidBankName("a b"));
  EXPECT_FALSE(ValidBankName("a<b"));
  EXPECT_FALSE(ValidBankName(std::string(129, 'a')));
  EXPECT_TRUE(ValidBankName(std::string(128, 'a')));
  EXPECT_EQ(ParseInt("42", 0, 100), 42);
  EXPECT_FALSE(ParseInt("+42", 0, 100).has_value());
  EXPECT_FALSE(ParseInt(" 42", 0, 100).has_value());
  EXPECT_FALSE(ParseInt("42x", 0, 100).has_value());
  EXPECT_FALSE(ParseInt("101", 0, 100).has_value());
  EXPECT_FALSE(ParseInt("-1", 0, 100).has_value());
  EXPECT_FALSE(ParseInt("99999999999999999999", 0, INT64_MAX).has_value());
  EXPECT_FALSE(ParseInt("", 0, 100).has_value());
  EXPECT_EQ(ParseStateName("admitted"), v1::EPISODE_STATE_ADMITTED);
  EXPECT_FALSE(ParseStateName("ADMITTED").has_value());
  EXPECT_FALSE(ParseStateName("").has_value());
}

TEST(InspectHtml, BindAddressRefusesNothingButSaysWhatIsLoopback) {
  auto a = ParseBindAddress("127.0.0.1:8321");
  ASSERT_TRUE(a.ok());
  EXPECT_TRUE(a->loopback);
  EXPECT_EQ(a->port, 8321);
  a = ParseBindAddress("[::1]:0");
  ASSERT_TRUE(a.ok());
  EXPECT_TRUE(a->loopback);
  EXPECT_EQ(a->host, "::1");
  EXPECT_EQ(a->url_host, "[::1]");
  a = ParseBindAddress("0.0.0.0:80");
  ASSERT_TRUE(a.ok());
  EXPECT_FALSE(a->loopback);
  a = ParseBindAddress("localhost:1");
  ASSERT_TRUE(a.ok());
  EXPECT_TRUE(a->loopback);
  EXPECT_FALSE(ParseBindAddress("example.org:1")->loopback);
  EXPECT_FALSE(ParseBindAddress("127.0.0.1").ok());
  EXPECT_FALSE(ParseBindAddress("127.0.0.1:65536").ok());
  EXPECT_FALSE(ParseBindAddress(":80").ok());
  EXPECT_FALSE(ParseBindAddress("::1:80").ok());
}

TEST(InspectHtml, ChartsAreSelfContainedSvg) {
  ChartOptions o;
  o.title = "a <title>";
  const std::string line = LineChart({{"s", {0, 1, 2}, {0.0, 0.5, std::numeric_limits<double>::infinity()}}}, o);
  EXPECT_EQ(line.rfind("<svg", 0), 0u);
  EXPECT_NE(line.find("<title>a &lt;title&gt;</title>"), std::string::npos);
  EXPECT_NE(line.find("<polyline"), std::string::npos);
  EXPECT_EQ(line.find("http"), std::string::npos);  // no xmlns, no external reference
  EXPECT_EQ(line.find("inf"), std::string::npos);
  const std::string bars = IntervalChart({{0, 0.5, 0.2, 0.8, "round 0"}, {1, 0.7, 0.4, 0.9, "round 1"}}, o);
  EXPECT_EQ(bars.find("http"), std::string::npos);
  std::size_t circles = 0;
  for (auto at = bars.find("<circle"); at != std::string::npos; at = bars.find("<circle", at + 1)) ++circles;
  EXPECT_EQ(circles, 2u);
  // Rounds are whole numbers: with integer_x no x tick reads 0.5 (the span is -0.5 .. 1.5),
  // and none reads "-0".
  EXPECT_NE(bars.find("middle\">0.5<"), std::string::npos);
  o.integer_x = true;
  const std::string rounds = IntervalChart({{0, 0.5, 0.2, 0.8, "round 0"}, {1, 0.7, 0.4, 0.9, "round 1"}}, o);
  EXPECT_EQ(rounds.find("middle\">0.5<"), std::string::npos);
  EXPECT_EQ(rounds.find("middle\">-0<"), std::string::npos);
  EXPECT_NE(rounds.find("middle\">0<"), std::string::npos);
  EXPECT_NE(rounds.find("middle\">1<"), std::string::npos);
}

// A bank "b" with three episodes (two labeled in round 0, one admitted in round 1), or a
// server that is down.
class FakeReader final : public BankReader {
 public:
  bool down = false;
  int export_calls = 0;
  Result<v1::HealthReply> Health() override {
    if (down) return Status::Unavailable("no server");
    return v1::HealthReply();
  }
  Result<v1::GetInfoReply> GetInfo(const v1::GetInfoRequest& request) override {
    if (down) return Status::Unavailable("no server");
    if (!request.bank().empty() && request.bank() != "b") return Status::NotFound("no bank " + request.bank());
    v1::GetInfoReply reply;
    v1::BankInfo* b = reply.add_banks();
    b->set_name("b");
    b->set_latest_round(1);
    b->set_fork_round(-1);
    for (int r = 0; r < 2; ++r) {
      v1::RoundInfo* ri = b->add_rounds();
      ri->set_round(r);
      ri->mutable_traces()->set_success(r + 1);
    }
    return reply;
  }
  Result<v1::GetStatsReply> GetStats() override {
    if (down) return Status::Unavailable("no server");
    v1::GetStatsReply reply;
    v1::MethodStats* m = reply.add_methods();
    m->set_method("traceflow.v1.TraceBank/<GetInfo>");
    m->set_requests(3);
    return reply;
  }
  Result<v1::ListEpisodesReply> ListEpisodes(const v1::ListEpisodesRequest& request) override {
    if (down) return Status::Unavailable("no server");
    if (request.bank() != "b") return Status::NotFound("no bank " + request.bank());
    v1::ListEpisodesReply reply;
    auto add = [&](std::int64_t id, v1::EpisodeState state, bool success, std::int64_t round, std::int64_t trace) {
      if (request.states_size() > 0 && request.states(0) != state) return;
      if (request.has_collected_round() && request.collected_round() != round) return;
      v1::Episode* e = reply.add_episodes();
      e->set_episode_id(id);
      e->set_state(state);
      e->set_success(success);
      e->set_collected_round(round);
      e->set_trace_id(trace);
      e->set_metadata_json("{\"note\": \"<script>\"}");
    };
    add(1, v1::EPISODE_STATE_LABELED, true, 0, 0);
    add(2, v1::EPISODE_STATE_REJECTED, false, 0, 0);
    add(3, v1::EPISODE_STATE_ADMITTED, true, 1, 7);
    return reply;
  }
  Result<v1::ExportTracesReply> ExportTraces(const v1::ExportTracesRequest&) override {
    ++export_calls;
    v1::ExportTracesReply reply;
    v1::StoredTrace* t = reply.add_traces();
    t->set_trace_id(7);
    t->set_round(2);
    proto::EncodeTensor(std::vector<float>{0.f, 0.5f, 1.f}, {3}, t->mutable_trace()->mutable_progress());
    proto::EncodeTensor(std::vector<float>{1, 2, 3, 4, 5, 6}, {3, 2}, t->mutable_trace()->mutable_actions());
    return reply;
  }
};

class InspectPages : public ::testing::Test {
 protected:
  FakeReader reader;
  Inspector inspector{&reader, {2, "tcp://fake"}};
  Response Get(const std::string& path, const Params& params = {}) { return inspector.Handle("GET", path, params); }
};

TEST_F(InspectPages, ServesEveryPage) {
  for (const char* path : {"/", "/live", "/banks/b", "/banks/b/episodes", "/banks/b/episodes/1", "/banks/b/episodes/3"}) {
    Response r = Get(path);
    EXPECT_EQ(r.status, 200) << path << ": " << r.html;
    EXPECT_NE(r.html.find("<html lang=\"en\">"), std::string::npos) << path;
    EXPECT_NE(r.html.find("<h1>"), std::string::npos) << path;
    EXPECT_NE(r.html.find("<a href=\"/live\">"), std::string::npos) << path;
    EXPECT_EQ(r.html.find("<script"), std::string::npos) << path;  // the metadata's is escaped
    EXPECT_EQ(r.html.find("http://"), std::string::npos) << path;
  }
  EXPECT_EQ(reader.export_calls, 1);  // only the admitted episode reads its trace
  EXPECT_NE(Get("/banks/b/episodes/1").html.find("not served by the contract"), std::string::npos);
  EXPECT_NE(Get("/live").html.find("traceflow.v1.TraceBank/&lt;GetInfo&gt;"), std::string::npos);
  EXPECT_NE(Get("/live").html.find("http-equiv=\"refresh\""), std::string::npos);
}

TEST_F(InspectPages, RoundsPageCountsTheLabeledEpisodesOfEachRound) {
  const std::string html = Get("/banks/b").html;
  // Round 0: one success of two labeled (labeled + rejected); round 1: one of one.
  EXPECT_NE(html.find("<tr data-round=\"0\"><td>0</td><td class=\"labeled\">2</td><td class=\"successes\">1</td>"
                      "<td class=\"tsr\">0.500</td>"),
            std::string::npos)
      << html;
  EXPECT_NE(html.find("<td class=\"labeled\">1</td><td class=\"successes\">1</td><td class=\"tsr\">1.000</td>"),
            std::string::npos);
}

TEST_F(InspectPages, EpisodesArePaginatedAndFiltered) {
  Response first = Get("/banks/b/episodes");
  EXPECT_NE(first.html.find("page <span id=\"page\">1</span> of <span id=\"pages\">2</span>"), std::string::npos);
  EXPECT_NE(first.html.find("data-episode=\"2\""), std::string::npos);
  EXPECT_EQ(first.html.find("data-episode=\"3\""), std::string::npos);
  EXPECT_NE(first.html.find("rel=\"next\" href=\"/banks/b/episodes?page=2\""), std::string::npos);
  Response second = Get("/banks/b/episodes", {{"page", "2"}});
  EXPECT_EQ(second.status, 200);
  EXPECT_NE(second.html.find("data-episode=\"3\""), std::string::npos);
  Response admitted = Get("/banks/b/episodes", {{"state", "admitted"}, {"round", "1"}});
  EXPECT_NE(admitted.html.find("<span id=\"count\">1</span>"), std::string::npos);
  EXPECT_EQ(Get("/banks/b/episodes", {{"page", "3"}}).status, 404);
}

TEST_F(InspectPages, BadInputIs400UnknownIs404OtherMethodsAre405) {
  EXPECT_EQ(Get("/banks/b/episodes/abc").status, 400);
  EXPECT_EQ(Get("/banks/b/episodes/0").status, 400);
  EXPECT_EQ(Get("/banks/b/episodes/-3").status, 400);
  EXPECT_EQ(Get("/banks/b/episodes/99999999999999999999999").status, 400);
  EXPECT_EQ(Get("/banks/b/episodes/9").status, 404);
  EXPECT_EQ(Get("/banks/-x").status, 400);
  EXPECT_EQ(Get("/banks/a<b").status, 400);
  EXPECT_EQ(Get("/banks/nope").status, 404);
  EXPECT_EQ(Get("/banks/nope/episodes").status, 404);
  EXPECT_EQ(Get("/nowhere").status, 404);
  EXPECT_EQ(Get("/banks").status, 404);
  EXPECT_EQ(Get("/banks/b/episodes/1/steps").status, 404);
  EXPECT_EQ(Get("/banks/b/").status, 404);
  EXPECT_EQ(Get("/banks/b/episodes", {{"state", "bogus"}}).status, 400);
  EXPECT_EQ(Get("/banks/b/episodes", {{"round", "x"}}).status, 400);
  EXPECT_EQ(Get("/banks/b/episodes", {{"page", "0"}}).status, 400);
  EXPECT_EQ(Get("/banks/b/episodes", {{"page", "1"}, {"page", "2"}}).status, 400);
  EXPECT_EQ(Get("/banks/b/episodes", {{"color", "red"}}).status, 400);
  EXPECT_EQ(Get("/", {{"x", "1"}}).status, 400);
  Response bad = Get("/banks/b/episodes", {{"state", "<i>"}});
  EXPECT_EQ(bad.html.find("<i>"), std::string::npos);
  EXPECT_EQ(inspector.Handle("POST", "/", {}).status, 405);
  EXPECT_EQ(inspector.Handle("DELETE", "/banks/b", {}).status, 405);
  EXPECT_EQ(inspector.Handle("HEAD", "/", {}).status, 200);
}

TEST_F(InspectPages, ServerDownIs503) {
  reader.down = true;
  for (const char* path : {"/", "/live", "/banks/b", "/banks/b/episodes", "/banks/b/episodes/1"}) {
    Response r = Get(path);
    EXPECT_EQ(r.status, 503) << path;
    EXPECT_NE(r.html.find("down or not answering"), std::string::npos) << path;
  }
  EXPECT_EQ(Get("/banks/b/episodes/x").status, 400);  // bad input is still 400
}

}  // namespace
}  // namespace traceflow::inspect
