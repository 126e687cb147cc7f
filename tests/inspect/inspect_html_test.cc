// The inspector's pure helpers (escaping, the Wilson interval, pagination, validation, the
// SVG charts) and its status codes for bad input, over a fake BankReader: no server.
#include <gtest/gtest.h>

#include <map>
#include <string>
#include <tuple>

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
  // The three episodes, each with 4 recorded steps of 2 action dimensions (keys of 3).
  std::vector<v1::Episode> All() const {
    std::vector<v1::Episode> all;
    auto add = [&](std::int64_t id, v1::EpisodeState state, bool success, std::int64_t round, std::int64_t trace) {
      v1::Episode e;
      e.set_episode_id(id);
      e.set_bank("b");
      e.set_task("pick");
      e.set_state(state);
      e.set_success(success);
      e.set_collected_round(round);
      e.set_trace_id(trace);
      e.set_length(4);
      e.set_metadata_json("{\"note\": \"<script>\"}");
      all.push_back(e);
    };
    add(1, v1::EPISODE_STATE_LABELED, true, 0, 0);
    add(2, v1::EPISODE_STATE_REJECTED, false, 0, 0);
    add(3, v1::EPISODE_STATE_ADMITTED, true, 1, 7);
    return all;
  }
  // As the server pages and counts (offset, limit, total, counts by round, state and label).
  Result<v1::ListEpisodesReply> ListEpisodes(const v1::ListEpisodesRequest& request) override {
    if (down) return Status::Unavailable("no server");
    if (request.bank() != "b") return Status::NotFound("no bank " + request.bank());
    last_list = request;
    v1::ListEpisodesReply reply;
    std::int64_t matched = 0;
    std::map<std::tuple<std::int64_t, int, bool>, std::int64_t> counts;
    for (const v1::Episode& e : All()) {
      if (request.states_size() > 0 && request.states(0) != e.state()) continue;
      if (request.has_collected_round() && request.collected_round() != e.collected_round()) continue;
      ++counts[{e.collected_round(), static_cast<int>(e.state()), e.success()}];
      const bool on_page = matched >= static_cast<std::int64_t>(request.offset()) &&
                           (!request.has_limit() || reply.episodes_size() < static_cast<int>(request.limit()));
      if (on_page) *reply.add_episodes() = e;
      ++matched;
    }
    reply.set_total(matched);
    if (request.counts()) {
      for (const auto& [key, n] : counts) {
        v1::EpisodeCount* c = reply.add_counts();
        c->set_collected_round(std::get<0>(key));
        c->set_state(static_cast<v1::EpisodeState>(std::get<1>(key)));
        c->set_success(std::get<2>(key));
        c->set_count(n);
      }
    }
    return reply;
  }
  Result<v1::GetEpisodeReply> GetEpisode(const v1::GetEpisodeRequest& request) override {
    if (down) return Status::Unavailable("no server");
    for (const v1::Episode& e : All()) {
      if (e.episode_id() != request.episode_id() || (!request.bank().empty() && request.bank() != e.bank())) continue;
      v1::GetEpisodeReply reply;
      *reply.mutable_episode() = e;
      if (request.steps()) {
        proto::EncodeTensor(std::vector<float>{1, 0, 0, 0, 1, 0, 0, 0, 1, 1, 0, 0}, {4, 3}, reply.mutable_keys());
        proto::EncodeTensor(std::vector<float>{0, 1, 2, 3, 4, 5, 6, 7}, {4, 2}, reply.mutable_actions());
      }
      return reply;
    }
    return Status::NotFound("no episode " + std::to_string(request.episode_id()));
  }
  // Two success windows and one failure window of H = 2 rows.
  Result<v1::RetrieveReply> Retrieve(const v1::RetrieveRequest& request) override {
    if (down) return Status::Unavailable("no server");
    last_retrieve = request;
    v1::RetrieveReply reply;
    reply.set_round(request.as_of_round());
    proto::EncodeTensor(std::vector<float>{2, 3, 4, 5, 0, 0, 0, 0}, {2, 2, 2}, reply.mutable_success()->mutable_windows());
    for (int i = 0; i < 2; ++i) {
      v1::WindowSet* w = reply.mutable_success();
      w->add_trace_id(7 + i);
      w->add_anchor_step(0);
      w->add_start_step(1);
      w->add_similarity(i == 0 ? 0.9f : 0.8f);
      w->add_progress(0.25f);
    }
    proto::EncodeTensor(std::vector<float>{9, 9, 9, 9}, {1, 2, 2}, reply.mutable_failure()->mutable_windows());
    v1::WindowSet* f = reply.mutable_failure();
    f->add_trace_id(11);
    f->add_anchor_step(2);
    f->add_start_step(2);
    f->add_similarity(0.5f);
    f->add_progress(0.5f);
    reply.set_progress_estimate(0.25f);
    return reply;
  }
  v1::ListEpisodesRequest last_list;
  v1::RetrieveRequest last_retrieve;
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
  // A labeled episode shows its recorded steps and links that explain them.
  const std::string labeled = Get("/banks/b/episodes/1").html;
  EXPECT_NE(labeled.find("id=\"steps-chart\""), std::string::npos);
  EXPECT_NE(labeled.find("href=\"/banks/b/episodes/1/explain?step=3\""), std::string::npos);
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

TEST_F(InspectPages, RoundsPageAsksForCountsOnly) {
  ASSERT_EQ(Get("/banks/b").status, 200);
  EXPECT_TRUE(reader.last_list.counts());
  ASSERT_TRUE(reader.last_list.has_limit());
  EXPECT_EQ(reader.last_list.limit(), 0u);
}

TEST_F(InspectPages, ExplainShowsTheWindowsOfAStatelessRetrieval) {
  Response r = Get("/banks/b/episodes/2/explain", {{"step", "1"}, {"k_pos", "4"}});
  ASSERT_EQ(r.status, 200) << r.html;
  // The request: the step's recorded key, the episode's task and collected round, no session.
  EXPECT_EQ(reader.last_retrieve.session_id(), 0u);
  EXPECT_EQ(reader.last_retrieve.as_of_round(), 0);
  EXPECT_EQ(reader.last_retrieve.k_pos(), 4u);
  ASSERT_EQ(reader.last_retrieve.tasks_size(), 1);
  EXPECT_EQ(reader.last_retrieve.tasks(0), "pick");
  auto token = proto::DecodeTensor(reader.last_retrieve.token(), "token");
  ASSERT_TRUE(token.ok());
  EXPECT_EQ(token->values, (std::vector<float>{0, 1, 0}));
  // Prior weights softmax(10 a): 0.9 and 0.8 -> 0.7311 and 0.2689.
  EXPECT_NE(r.html.find("<td class=\"weight\">0.7311</td>"), std::string::npos) << r.html;
  EXPECT_NE(r.html.find("<td class=\"weight\">0.2689</td>"), std::string::npos);
  // Executed rows 1..2 are (2, 3), (4, 5): window 0 equals them, window 1 (zeros) is RMS sqrt(54/4).
  EXPECT_NE(r.html.find("<td>0.0000</td></tr>"), std::string::npos);
  EXPECT_NE(r.html.find("<td>3.6742</td></tr>"), std::string::npos);
  EXPECT_NE(r.html.find("<td class=\"abar\">0.8731</td>"), std::string::npos);
  EXPECT_EQ(r.html.find("<script"), std::string::npos);
  EXPECT_NE(r.html.find("class=\"dim-chart\""), std::string::npos);
  // Bad steps and parameters.
  EXPECT_EQ(Get("/banks/b/episodes/2/explain").status, 400);
  EXPECT_EQ(Get("/banks/b/episodes/2/explain", {{"step", "4"}}).status, 404);
  EXPECT_EQ(Get("/banks/b/episodes/2/explain", {{"step", "-1"}}).status, 400);
  EXPECT_EQ(Get("/banks/b/episodes/2/explain", {{"step", "0"}, {"k_pos", "0"}}).status, 400);
  EXPECT_EQ(Get("/banks/b/episodes/2/explain", {{"step", "0"}, {"x", "1"}}).status, 400);
  EXPECT_EQ(Get("/banks/b/episodes/2/explain", {{"step", "0"}, {"step", "1"}}).status, 400);
  EXPECT_EQ(Get("/banks/b/episodes/9/explain", {{"step", "0"}}).status, 404);
  EXPECT_EQ(Get("/banks/b/episodes/2/steps", {{"step", "0"}}).status, 404);
  reader.down = true;
  EXPECT_EQ(Get("/banks/b/episodes/2/explain", {{"step", "0"}}).status, 503);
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
  // The page is asked of the server: offset and limit, not the whole list.
  ASSERT_EQ(Get("/banks/b/episodes", {{"page", "2"}}).status, 200);
  EXPECT_EQ(reader.last_list.offset(), 2u);
  EXPECT_EQ(reader.last_list.limit(), 2u);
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
