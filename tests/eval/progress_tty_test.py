#!/usr/bin/env python3
"""The evaluator's progress (--progress, docs/evaluation.md) on a terminal and in a pipe.

Runs the real traceflow-eval (and traceflow-demo) on the packing mock, a few episodes of the
arms base and bounded, against the real tracebank-server:
  - stderr on a pseudo-terminal (os.openpty), stdout in a pipe, --progress auto: stderr
    holds the updating line ('\\r' + "arm Base: i/N episodes" + ESC [K) up to N/N;
  - stdout and stderr in pipes, --progress auto (hence plain): stderr has no '\\r' and no
    escape, and a final "N/N episodes in" line per arm;
  - --progress off: no progress line at all.
stdout must be the same in every run. The table's timings (ms/query, "total ... s") differ
between any two runs, so those numbers are masked before the byte-for-byte comparison.

  progress_tty_test.py --eval TRACEFLOW_EVAL --demo TRACEFLOW_DEMO --server TRACEBANK_SERVER
"""
import argparse
import os
import re
import subprocess
import sys

EPISODES = 12
ARMS = ("Base", "TraceFlow (bounded)")


def command(program, server, progress):
    return [program, "--task", "mock", "--episodes", str(EPISODES), "--demos", "10", "--arms", "base,bounded",
            "--threads", "2", "--seed", "3", "--server-binary", server, "--progress", progress]


def run_piped(argv):
    r = subprocess.run(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, timeout=120, check=False)
    if r.returncode != 0:
        sys.exit(f"FAIL: {argv} exited {r.returncode}\n{r.stderr.decode(errors='replace')}")
    return r.stdout, r.stderr


def run_stderr_on_tty(argv):
    """stdout in a pipe, stderr on a pseudo-terminal; returns (stdout, what the terminal got)."""
    master, slave = os.openpty()
    child = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=slave, stdin=subprocess.DEVNULL)
    os.close(slave)
    terminal = bytearray()
    while True:
        try:
            chunk = os.read(master, 65536)
        except OSError:  # EIO: the child closed its end
            break
        if not chunk:
            break
        terminal += chunk
    stdout = child.stdout.read()
    rc = child.wait(timeout=120)
    os.close(master)
    if rc != 0:
        sys.exit(f"FAIL: {argv} exited {rc}\n{terminal.decode(errors='replace')}")
    return stdout, bytes(terminal)


def masked(stdout):
    """stdout with the run's timings replaced: each table row's ms/query and the total."""
    text = stdout.decode()
    text = re.sub(r"(?m)^total [0-9.e+-]+ s$", "total <t> s", text)
    return re.sub(r"(?m) [0-9]+\.[0-9]{2}$", " <ms>", text)


def check(condition, message, output=b""):
    if not condition:
        sys.exit("FAIL: " + message + "\n" + output.decode(errors="replace"))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--eval", required=True)
    parser.add_argument("--demo", required=True)
    parser.add_argument("--server", required=True)
    a = parser.parse_args()

    off_out, off_err = run_piped(command(a.eval, a.server, "off"))
    check(b"episodes" not in off_err, "--progress off printed progress", off_err)
    check("TraceFlow (bounded)" in off_out.decode(), "no table on stdout", off_out)

    for program in (a.eval, a.demo):
        name = os.path.basename(program)
        tty_out, terminal = run_stderr_on_tty(command(program, a.server, "auto"))
        for arm in ARMS:
            label = re.escape(f"arm {arm}: ".encode())
            # The line is drawn in place: a carriage return, the text, erase to end of line.
            check(re.search(rb"\r" + label + rb"0/%d episodes\x1b\[K" % EPISODES, terminal) is not None,
                  f"{name}: no updating line for arm {arm} on the terminal", terminal)
            check(re.search(rb"\r" + label + rb"%d/%d episodes in [0-9.]+ s" % (EPISODES, EPISODES), terminal)
                  is not None, f"{name}: arm {arm}'s line does not reach {EPISODES}/{EPISODES}", terminal)
        check(b"\r" not in tty_out and b"\x1b" not in tty_out, f"{name}: progress leaked into stdout", tty_out)
        check(masked(tty_out) == masked(off_out), f"{name}: stdout with a terminal's progress differs from "
              f"--progress off:\n{masked(tty_out)}\n---\n{masked(off_out)}")

    pipe_out, pipe_err = run_piped(command(a.eval, a.server, "auto"))
    check(b"\r" not in pipe_err and b"\x1b" not in pipe_err, "a carriage return or escape in piped stderr", pipe_err)
    for arm in ARMS:
        check(f"arm {arm}: {EPISODES}/{EPISODES} episodes in ".encode() in pipe_err,
              f"no final plain line for arm {arm}", pipe_err)
    check(pipe_out == off_out or masked(pipe_out) == masked(off_out),
          f"piped stdout differs from --progress off:\n{masked(pipe_out)}\n---\n{masked(off_out)}")
    print("ok: progress on a terminal and in pipes; stdout the same in every mode")


if __name__ == "__main__":
    main()
