// ProgressLine: how far a long piece of work is (episodes of an evaluation arm, traces of
// a file), for the person watching stderr. Not the paper's progress (bank/ProgressTracker):
// this is console output only.
//
// On a terminal (ProgressMode::kTty) one line is rewritten in place ('\r', then the text,
// then ESC [K to clear what a longer earlier text left) at most every `tty_interval`, and
// finished with a newline by Finish():
//   arm TraceFlow (bounded): 120/200 episodes, 3.1 ep/s, ETA 26 s
// Elsewhere (kPlain: a pipe, a log file) a plain line at most every `plain_interval` and a
// final line, never a carriage return. kOff prints nothing. Nothing is printed before
// `delay` has passed, so short work stays silent when a caller asks for it.
//
// Thread safety: every method may be called from several threads at once (one mutex
// guards the counts and the writes, so each draw reaches the stream whole); the
// ProgressLine must outlive those calls. Other writers to the same stream are not
// coordinated: on a terminal their text lands after the current line's.
#pragma once

#include <chrono>
#include <cstddef>
#include <functional>
#include <iosfwd>
#include <condition_variable>
#include <mutex>
#include <string>
#include <string_view>
#include <thread>

#include "common/status.h"

namespace traceflow::console {

enum class ProgressMode {
  kOff,    // nothing
  kTty,    // one line rewritten in place
  kPlain,  // periodic lines
};

// Parses "auto", "tty", "plain" or "off"; "auto" is kTty when `fd` is a terminal, else
// kPlain. INVALID_ARGUMENT for another word.
Result<ProgressMode> ParseProgressMode(std::string_view text, int fd = 2);

// The words ParseProgressMode accepts, for a command line's check.
inline constexpr const char* kProgressModeWords[] = {"auto", "tty", "plain", "off"};

using ProgressClock = std::chrono::steady_clock;

struct ProgressOptions {
  ProgressMode mode = ProgressMode::kOff;
  std::chrono::milliseconds tty_interval{250};     // kTty: at most 4 redraws a second
  std::chrono::milliseconds plain_interval{10000}; // kPlain: at most one line per 10 s
  std::chrono::milliseconds delay{0};  // silent until this long after the start (final line too)
  std::string unit = "episodes";       // what is counted, after "done/total"
  std::string rate_unit = "ep/s";      // the rate's unit
  std::string second_unit;             // a second count shown in parentheses ("steps"); "" = none
  std::ostream* out = nullptr;         // nullptr = std::cerr
  std::function<ProgressClock::time_point()> clock;  // empty = ProgressClock::now (tests inject one)
};

// "26 s", "4 min 10 s", "2 h 05 min". Negative or non-finite seconds give "?".
std::string FormatDuration(double seconds);

class ProgressLine {
 public:
  // `label` opens every line ("arm Base"); `total` = 0 when the amount is unknown (the line
  // then shows the count, or only the elapsed time). Prints nothing yet.
  ProgressLine(std::string label, std::size_t total, ProgressOptions options);
  ~ProgressLine();  // Finish()
  ProgressLine(const ProgressLine&) = delete;
  ProgressLine& operator=(const ProgressLine&) = delete;

  // Counts `n` more units done (and `second` more of the second count); redraws if due.
  void Add(std::size_t n = 1, std::size_t second = 0);
  // Sets the counts; redraws if due.
  void Set(std::size_t done, std::size_t second = 0);
  // Sets the total once it is known (0 = unknown); redraws if due.
  void SetTotal(std::size_t total);
  // Redraws if due without a change of count (keeps the elapsed time of unknown work fresh).
  void Tick();
  // Prints the final line ("done/total unit in 12.3 s, 4.1 ep/s") unless still within
  // `delay`; ends a terminal's line with a newline. Later calls do nothing.
  void Finish();

  // The text of the line as it would be drawn now (no '\r', no newline).
  std::string Text() const;

 private:
  ProgressClock::time_point Now() const;
  void MaybeDrawLocked();
  std::string TextLocked(ProgressClock::time_point now, bool final) const;
  void WriteLocked(const std::string& text, bool final);

  const std::string label_;
  const ProgressOptions options_;
  std::ostream* const out_;
  const ProgressClock::time_point start_;
  mutable std::mutex mu_;
  std::size_t total_;
  std::size_t done_ = 0;
  std::size_t second_ = 0;
  bool drawn_ = false;     // something was printed
  bool finished_ = false;
  ProgressClock::time_point last_draw_;
};

// Keeps a line's elapsed time fresh while one long call runs whose progress nobody can
// count (a single request to the server): a thread calls line.Tick() every `period` until
// the ticker is destroyed, which also Finish()es the line. Not copyable; one owner.
class ProgressTicker {
 public:
  ProgressTicker(ProgressLine& line, std::chrono::milliseconds period = std::chrono::milliseconds(250));
  ~ProgressTicker();  // stops the thread (at once, not after a period), then line.Finish()
  ProgressTicker(const ProgressTicker&) = delete;
  ProgressTicker& operator=(const ProgressTicker&) = delete;

 private:
  ProgressLine& line_;
  std::mutex mu_;
  std::condition_variable wake_;
  bool stop_ = false;
  std::thread thread_;
};

}  // namespace traceflow::console
