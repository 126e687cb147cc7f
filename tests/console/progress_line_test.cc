// ProgressLine on an injected clock and stream: a terminal's line rewritten in place at
// most every tty_interval and ended with a newline, plain lines at most every
// plain_interval and a final line without a carriage return, the delay that keeps short
// work silent, the rate and ETA text, unknown totals, and several threads counting at once.
#include "common/console/progress_line.h"

#include <gtest/gtest.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <limits>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

namespace traceflow::console {
namespace {

using namespace std::chrono_literals;

// A clock the test moves by hand; safe to read from several threads.
class FakeClock {
 public:
  ProgressClock::time_point Now() const { return ProgressClock::time_point(ProgressClock::duration(ticks_.load())); }
  void Advance(std::chrono::milliseconds d) {
    ticks_ += std::chrono::duration_cast<ProgressClock::duration>(d).count();
  }

 private:
  std::atomic<ProgressClock::rep> ticks_{std::chrono::duration_cast<ProgressClock::duration>(1000s).count()};
};

ProgressOptions Options(ProgressMode mode, FakeClock& clock, std::ostream& out) {
  ProgressOptions o;
  o.mode = mode;
  o.out = &out;
  o.clock = [&clock] { return clock.Now(); };
  return o;
}

std::size_t Count(const std::string& s, const std::string& what) {
  std::size_t n = 0;
  for (std::size_t at = s.find(what); at != std::string::npos; at = s.find(what, at + what.size())) ++n;
  return n;
}

TEST(FormatDurationTest, SecondsMinutesHours) {
  EXPECT_EQ(FormatDuration(0.0), "0 s");
  EXPECT_EQ(FormatDuration(26.4), "26 s");
  EXPECT_EQ(FormatDuration(250.0), "4 min 10 s");
  EXPECT_EQ(FormatDuration(7500.0), "2 h 05 min");
  EXPECT_EQ(FormatDuration(-1.0), "?");
  EXPECT_EQ(FormatDuration(std::numeric_limits<double>::infinity()), "?");
}

TEST(ParseProgressModeTest, WordsAndAuto) {
  EXPECT_EQ(*ParseProgressMode("tty"), ProgressMode::kTty);
  EXPECT_EQ(*ParseProgressMode("plain"), ProgressMode::kPlain);
  EXPECT_EQ(*ParseProgressMode("off"), ProgressMode::kOff);
  EXPECT_FALSE(ParseProgressMode("bar").ok());
  // A descriptor that is no terminal (-1 is none at all) makes auto plain.
  EXPECT_EQ(*ParseProgressMode("auto", -1), ProgressMode::kPlain);
}

TEST(ProgressLineTest, TtyLineRateAndEta) {
  FakeClock clock;
  std::ostringstream out;
  ProgressLine line("arm TraceFlow (bounded)", 200, Options(ProgressMode::kTty, clock, out));
  // Drawn at once, before the first episode.
  EXPECT_EQ(out.str(), "\rarm TraceFlow (bounded): 0/200 episodes\x1b[K");
  clock.Advance(40s);
  line.Add(120);
  EXPECT_EQ(line.Text(), "arm TraceFlow (bounded): 120/200 episodes, 3.0 ep/s, ETA 27 s");
  EXPECT_NE(out.str().find("\rarm TraceFlow (bounded): 120/200 episodes, 3.0 ep/s, ETA 27 s\x1b[K"),
            std::string::npos);
  EXPECT_EQ(out.str().find('\n'), std::string::npos);  // one line until the end
}

TEST(ProgressLineTest, TtyRedrawsAtMostEveryInterval) {
  FakeClock clock;
  std::ostringstream out;
  ProgressLine line("arm Base", 100, Options(ProgressMode::kTty, clock, out));
  for (int i = 0; i < 100; ++i) {
    clock.Advance(10ms);  // 100 episodes in 1 s: at most 4 redraws after the first
    line.Add();
  }
  const std::size_t draws = Count(out.str(), "\r");
  EXPECT_GE(draws, 4u);
  EXPECT_LE(draws, 5u);
  line.Finish();
  EXPECT_EQ(Count(out.str(), "\r"), draws + 1);
  // The final line replaces the last one and ends with a newline.
  const std::string s = out.str();
  EXPECT_EQ(s.substr(s.rfind('\r')), "\rarm Base: 100/100 episodes in 1.0 s, 100 ep/s\x1b[K\n");
  line.Finish();  // once only
  EXPECT_EQ(out.str(), s);
}

TEST(ProgressLineTest, PlainLinesPeriodicThenFinal) {
  FakeClock clock;
  std::ostringstream out;
  ProgressOptions o = Options(ProgressMode::kPlain, clock, out);
  o.plain_interval = 10s;
  {
    ProgressLine line("arm Base", 30, o);
    EXPECT_EQ(out.str(), "");  // no line at the start
    for (int i = 0; i < 30; ++i) {
      clock.Advance(1s);
      line.Add();
    }
  }  // the destructor finishes the line
  EXPECT_EQ(out.str(),
            "arm Base: 10/30 episodes, 1.0 ep/s, ETA 20 s\n"
            "arm Base: 20/30 episodes, 1.0 ep/s, ETA 10 s\n"
            "arm Base: 30/30 episodes in 30.0 s, 1.0 ep/s\n");
  EXPECT_EQ(out.str().find('\r'), std::string::npos);
  EXPECT_EQ(out.str().find('\x1b'), std::string::npos);
}

TEST(ProgressLineTest, ShortWorkPlainPrintsOnlyTheFinalLine) {
  FakeClock clock;
  std::ostringstream out;
  ProgressLine line("arm Base", 4, Options(ProgressMode::kPlain, clock, out));
  for (int i = 0; i < 4; ++i) {
    clock.Advance(500ms);
    line.Add();
  }
  line.Finish();
  EXPECT_EQ(out.str(), "arm Base: 4/4 episodes in 2.0 s, 2.0 ep/s\n");
}

TEST(ProgressLineTest, OffPrintsNothing) {
  FakeClock clock;
  std::ostringstream out;
  {
    ProgressLine line("arm Base", 4, Options(ProgressMode::kOff, clock, out));
    clock.Advance(20s);
    line.Add(4);
  }
  EXPECT_EQ(out.str(), "");
}

TEST(ProgressLineTest, DelayKeepsShortWorkSilent) {
  for (const ProgressMode mode : {ProgressMode::kTty, ProgressMode::kPlain}) {
    FakeClock clock;
    std::ostringstream out;
    ProgressOptions o = Options(mode, clock, out);
    o.delay = 1s;
    o.unit = "traces";
    o.rate_unit = "traces/s";
    {
      ProgressLine quick("reading a.h5", 3, o);
      clock.Advance(300ms);
      quick.Add(3);
    }
    EXPECT_EQ(out.str(), "");
    {
      ProgressLine slow("reading b.h5", 3, o);
      clock.Advance(1500ms);
      slow.Add(3);
    }
    EXPECT_NE(out.str().find("reading b.h5: 3/3 traces in 1.5 s, 2.0 traces/s"), std::string::npos) << out.str();
  }
}

TEST(ProgressLineTest, SecondCountAndUnknownTotal) {
  FakeClock clock;
  std::ostringstream out;
  ProgressOptions o = Options(ProgressMode::kPlain, clock, out);
  o.unit = "traces";
  o.rate_unit = "traces/s";
  o.second_unit = "steps";
  ProgressLine known("importing into b", 10, o);
  clock.Advance(2s);
  known.Add(4, 400);
  EXPECT_EQ(known.Text(), "importing into b: 4/10 traces (400 steps), 2.0 traces/s, ETA 3 s");

  o.second_unit.clear();
  ProgressLine unknown("verify", 0, o);
  clock.Advance(12s);
  EXPECT_EQ(unknown.Text(), "verify: running, 12 s elapsed");
  unknown.Tick();  // one plain interval passed: a line
  unknown.Finish();
  EXPECT_NE(out.str().find("verify: running, 12 s elapsed\nverify: done in 12.0 s\n"), std::string::npos)
      << out.str();
}

TEST(ProgressLineTest, TotalKnownLater) {
  FakeClock clock;
  std::ostringstream out;
  ProgressOptions o = Options(ProgressMode::kPlain, clock, out);
  o.unit = "traces";
  o.rate_unit = "traces/s";
  ProgressLine line("reading a.h5", 0, o);
  clock.Advance(1s);
  line.SetTotal(8);
  line.Set(2);
  EXPECT_EQ(line.Text(), "reading a.h5: 2/8 traces, 2.0 traces/s, ETA 3 s");
}

TEST(ProgressTickerTest, KeepsTheElapsedTimeFreshAndFinishes) {
  std::ostringstream out;
  ProgressOptions o;
  o.mode = ProgressMode::kTty;
  o.out = &out;
  o.tty_interval = 0ms;
  ProgressLine line("verify", 0, o);
  const auto start = std::chrono::steady_clock::now();
  {
    ProgressTicker ticker(line, 10ms);
    std::this_thread::sleep_for(100ms);
  }
  // Destroying the ticker stops its thread at once, not after another period.
  EXPECT_LT(std::chrono::steady_clock::now() - start, 1s);
  const std::string s = out.str();
  EXPECT_GE(Count(s, "\rverify: running, "), 2u) << s;  // the first draw and at least one tick
  EXPECT_NE(s.find("\rverify: done in "), std::string::npos) << s;
  EXPECT_EQ(s.back(), '\n');
}

TEST(ProgressLineTest, SeveralThreadsCountEveryUnit) {
  FakeClock clock;
  std::ostringstream out;
  ProgressOptions o = Options(ProgressMode::kTty, clock, out);
  o.tty_interval = 0ms;  // draw on every update, to mix the threads' writes as much as possible
  constexpr int kThreads = 8, kEach = 250;
  ProgressLine line("arm Base", kThreads * kEach, o);
  std::vector<std::thread> pool;
  for (int t = 0; t < kThreads; ++t) {
    pool.emplace_back([&] {
      for (int i = 0; i < kEach; ++i) {
        clock.Advance(1ms);
        line.Add();
      }
    });
  }
  for (std::thread& t : pool) t.join();
  line.Finish();
  const std::string s = out.str();
  // Every draw is whole: each '\r' starts one "arm Base: " line ending in ESC [K.
  EXPECT_EQ(Count(s, "\r"), Count(s, "\rarm Base: "));
  EXPECT_EQ(Count(s, "\r"), Count(s, "\x1b[K"));
  EXPECT_NE(s.find("\rarm Base: 2000/2000 episodes in 2.0 s"), std::string::npos);
  EXPECT_EQ(Count(s, "\n"), 1u);
  EXPECT_EQ(s.back(), '\n');
}

}  // namespace
}  // namespace traceflow::console
