"""traceflow.progress: how far a long piece of work is, on stderr, in the form of the C++
tools' progress lines (common/console/progress_line.h, docs/evaluation.md "Progress").

On a terminal ("tty") one line is rewritten in place ('\\r', the text, ESC [K) at most every
0.25 s and ended with a newline by finish(); elsewhere ("plain": a pipe, a log file) a plain
line at most every 10 s and a final line, never a carriage return; "off" prints nothing.
Nothing is printed before `delay` seconds have passed, so short work stays silent:

    build_bank demos.hdf5: 120/400 demos (18000 frames), 3.1 demos/s, ETA 1 min 30 s

Console output only; not the paper's progress p (bank/ProgressTracker). One thread.
"""

from __future__ import annotations

import math
import os
import sys
import time

__all__ = ["MODES", "parse_mode", "format_duration", "ProgressLine"]

MODES = ("auto", "tty", "plain", "off")


def parse_mode(text: str, stream=None) -> str:
    """"tty", "plain" or "off"; "auto" is "tty" when `stream` (default stderr) is a terminal,
    else "plain". ValueError for another word."""
    if text == "auto":
        stream = sys.stderr if stream is None else stream
        try:
            return "tty" if os.isatty(stream.fileno()) else "plain"
        except (AttributeError, OSError, ValueError):
            return "plain"
    if text in ("tty", "plain", "off"):
        return text
    raise ValueError(f"progress mode must be one of {', '.join(MODES)}, got {text!r}")


def format_duration(seconds: float) -> str:
    """"26 s", "4 min 10 s", "2 h 05 min"; "?" for a negative or non-finite value."""
    if not math.isfinite(seconds) or seconds < 0:
        return "?"
    s = int(round(seconds))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60} s"
    return f"{s // 3600} h {(s % 3600) // 60:02d} min"


def _rate(per_second: float) -> str:
    return f"{per_second:.1f}" if per_second < 100.0 else f"{per_second:.0f}"


class ProgressLine:
    """`label: done/total unit (second second_unit), rate rate_unit, ETA ...` on `out`."""

    def __init__(self, label: str, total: int = 0, *, mode: str = "off", unit: str = "traces",
                 rate_unit: str = "", second_unit: str = "", delay: float = 1.0, tty_interval: float = 0.25,
                 plain_interval: float = 10.0, out=None, clock=time.monotonic):
        self.label, self.total, self.mode = label, int(total), mode
        self.unit, self.rate_unit, self.second_unit = unit, rate_unit or unit + "/s", second_unit
        self.delay, self.tty_interval, self.plain_interval = delay, tty_interval, plain_interval
        self.out = sys.stderr if out is None else out
        self.clock = clock
        self.start = clock()
        self.done = 0
        self.second = 0
        self._drawn = False
        self._finished = False
        self._last_draw = self.start

    def add(self, n: int = 1, second: int = 0) -> None:
        """Counts `n` more units done (and `second` more of the second count); redraws if due."""
        self.done += int(n)
        self.second += int(second)
        self._maybe_draw()

    def set_total(self, total: int) -> None:
        self.total = int(total)
        self._maybe_draw()

    def tick(self) -> None:
        """Redraws if due (keeps a slow unit's elapsed time fresh)."""
        self._maybe_draw()

    def finish(self) -> None:
        """The final line ("done/total unit in 12.3 s, rate"), unless still within `delay`."""
        if self._finished:
            return
        self._finished = True
        if self.mode == "off":
            return
        now = self.clock()
        if not self._drawn and now - self.start < self.delay:
            return
        self._write(self.text(now, final=True), final=True)

    def text(self, now=None, final=False) -> str:
        now = self.clock() if now is None else now
        elapsed = now - self.start
        text = self.label + ": "
        if self.total > 0:
            text += f"{self.done}/{self.total} {self.unit}"
        elif self.done > 0:
            text += f"{self.done} {self.unit}"
        else:
            text += "done" if final else "running"
        if self.second_unit and (self.total > 0 or self.done > 0):
            text += f" ({self.second} {self.second_unit})"
        rate = self.done / elapsed if elapsed > 0 else 0.0
        if final:
            text += f" in {elapsed:.1f} s"
            if self.done > 0 and rate > 0:
                text += f", {_rate(rate)} {self.rate_unit}"
            return text
        if self.done > 0 and rate > 0:
            text += f", {_rate(rate)} {self.rate_unit}"
        if self.total > 0 and 0 < self.done < self.total and rate > 0:
            text += ", ETA " + format_duration((self.total - self.done) / rate)
        elif self.total == 0:
            text += ", " + format_duration(elapsed) + " elapsed"
        return text

    def _maybe_draw(self) -> None:
        if self.mode == "off" or self._finished:
            return
        now = self.clock()
        if now - self.start < self.delay:
            return
        tty = self.mode == "tty"
        interval = self.tty_interval if tty else self.plain_interval
        if (now - self._last_draw < interval) if self._drawn else (not tty and now - self.start < interval):
            return
        if not tty and self.total > 0 and self.done >= self.total:
            return  # the final line follows: no line before it says the same
        self._last_draw = now
        self._write(self.text(now), final=False)

    def _write(self, text: str, final: bool) -> None:
        if self.mode == "tty":
            line = "\r" + text + "\x1b[K" + ("\n" if final else "")
        else:
            line = text + "\n"
        self.out.write(line)
        self.out.flush()
        self._drawn = True
