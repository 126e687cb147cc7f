#include "common/console/progress_line.h"

#include <unistd.h>

#include <cmath>
#include <cstdio>
#include <iostream>
#include <utility>

namespace traceflow::console {
namespace {

double Seconds(ProgressClock::duration d) { return std::chrono::duration<double>(d).count(); }

// "3.1" below 100, "250" from there: a rate's digits that still mean something.
std::string FormatRate(double per_second) {
  char text[32];
  std::snprintf(text, sizeof text, per_second < 100.0 ? "%.1f" : "%.0f", per_second);
  return text;
}

}  // namespace

Result<ProgressMode> ParseProgressMode(std::string_view text, int fd) {
  if (text == "auto") return isatty(fd) != 0 ? ProgressMode::kTty : ProgressMode::kPlain;
  if (text == "tty") return ProgressMode::kTty;
  if (text == "plain") return ProgressMode::kPlain;
  if (text == "off") return ProgressMode::kOff;
  return Status::InvalidArgument("progress must be auto, tty, plain or off, not '" + std::string(text) + "'");
}

std::string FormatDuration(double seconds) {
  if (!std::isfinite(seconds) || seconds < 0.0) return "?";
  const long long s = std::llround(seconds);
  char text[48];
  if (s < 60) {
    std::snprintf(text, sizeof text, "%lld s", s);
  } else if (s < 3600) {
    std::snprintf(text, sizeof text, "%lld min %lld s", s / 60, s % 60);
  } else {
    std::snprintf(text, sizeof text, "%lld h %02lld min", s / 3600, (s % 3600) / 60);
  }
  return text;
}

ProgressLine::ProgressLine(std::string label, std::size_t total, ProgressOptions options)
    : label_(std::move(label)),
      options_(std::move(options)),
      out_(options_.out != nullptr ? options_.out : &std::cerr),
      start_(Now()),
      total_(total) {
  // A terminal shows what runs at once, before the first unit is done.
  if (options_.mode == ProgressMode::kTty && options_.delay.count() <= 0) {
    std::lock_guard<std::mutex> lock(mu_);
    last_draw_ = start_;
    WriteLocked(TextLocked(start_, false), false);
  }
}

ProgressLine::~ProgressLine() { Finish(); }

ProgressClock::time_point ProgressLine::Now() const {
  return options_.clock ? options_.clock() : ProgressClock::now();
}

void ProgressLine::Add(std::size_t n, std::size_t second) {
  std::lock_guard<std::mutex> lock(mu_);
  done_ += n;
  second_ += second;
  MaybeDrawLocked();
}

void ProgressLine::Set(std::size_t done, std::size_t second) {
  std::lock_guard<std::mutex> lock(mu_);
  done_ = done;
  second_ = second;
  MaybeDrawLocked();
}

void ProgressLine::SetTotal(std::size_t total) {
  std::lock_guard<std::mutex> lock(mu_);
  total_ = total;
  MaybeDrawLocked();
}

void ProgressLine::Tick() {
  std::lock_guard<std::mutex> lock(mu_);
  MaybeDrawLocked();
}

void ProgressLine::Finish() {
  std::lock_guard<std::mutex> lock(mu_);
  if (finished_) return;
  finished_ = true;
  if (options_.mode == ProgressMode::kOff) return;
  const ProgressClock::time_point now = Now();
  if (!drawn_ && now - start_ < options_.delay) return;  // short work stays silent
  WriteLocked(TextLocked(now, true), true);
}

std::string ProgressLine::Text() const {
  std::lock_guard<std::mutex> lock(mu_);
  return TextLocked(Now(), false);
}

void ProgressLine::MaybeDrawLocked() {
  if (options_.mode == ProgressMode::kOff || finished_) return;
  const ProgressClock::time_point now = Now();
  if (now - start_ < options_.delay) return;
  const bool tty = options_.mode == ProgressMode::kTty;
  const std::chrono::milliseconds interval = tty ? options_.tty_interval : options_.plain_interval;
  // A terminal draws at once, then at most once per interval; plain lines come one interval
  // after the start and after each other.
  if (drawn_ ? now - last_draw_ < interval : !tty && now - start_ < interval) return;
  if (!tty && total_ > 0 && done_ >= total_) return;  // the final line follows: no line before it says the same
  last_draw_ = now;
  WriteLocked(TextLocked(now, false), false);
}

std::string ProgressLine::TextLocked(ProgressClock::time_point now, bool final) const {
  const double elapsed = Seconds(now - start_);
  std::string text = label_ + ": ";
  const bool counted = total_ > 0 || done_ > 0;
  if (total_ > 0) {
    text += std::to_string(done_) + "/" + std::to_string(total_) + " " + options_.unit;
  } else if (done_ > 0) {
    text += std::to_string(done_) + " " + options_.unit;
  } else {
    text += final ? "done" : "running";
  }
  if (!options_.second_unit.empty() && counted) {
    text += " (" + std::to_string(second_) + " " + options_.second_unit + ")";
  }
  const double rate = elapsed > 0.0 ? static_cast<double>(done_) / elapsed : 0.0;
  if (final) {
    char in[32];
    std::snprintf(in, sizeof in, " in %.1f s", elapsed);
    text += in;
    if (done_ > 0 && rate > 0.0) text += ", " + FormatRate(rate) + " " + options_.rate_unit;
    return text;
  }
  if (done_ > 0 && rate > 0.0) text += ", " + FormatRate(rate) + " " + options_.rate_unit;
  if (total_ > 0 && done_ > 0 && done_ < total_ && rate > 0.0) {
    text += ", ETA " + FormatDuration(static_cast<double>(total_ - done_) / rate);
  } else if (total_ == 0) {
    text += ", " + FormatDuration(elapsed) + " elapsed";
  }
  return text;
}

void ProgressLine::WriteLocked(const std::string& text, bool final) {
  std::string line;
  if (options_.mode == ProgressMode::kTty) {
    line = "\r" + text + "\x1b[K";
    if (final) line += "\n";
  } else {
    line = text + "\n";
  }
  out_->write(line.data(), static_cast<std::streamsize>(line.size()));
  out_->flush();
  drawn_ = true;
}

ProgressTicker::ProgressTicker(ProgressLine& line, std::chrono::milliseconds period) : line_(line) {
  thread_ = std::thread([this, period] {
    std::unique_lock<std::mutex> lock(mu_);
    while (!wake_.wait_for(lock, period, [this] { return stop_; })) line_.Tick();
  });
}

ProgressTicker::~ProgressTicker() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    stop_ = true;
  }
  wake_.notify_one();
  thread_.join();
  line_.Finish();
}

}  // namespace traceflow::console
