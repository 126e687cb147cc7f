#!/usr/bin/env python3
"""Fails when deploy/Dockerfile's build stage leaves out a file the server's build reads.

The container's build copies only some folders (docs/operations.md, "Container"); when the
code starts to need another one, `docker build` breaks, and nothing fast would notice. This
test recreates the build stage's context in a temporary folder from the stage's COPY lines
alone, configures it (configure only) with the options of the stage's `cmake -S` line,
requires the target its `cmake --build --target` names, and follows every quoted #include
of that target's sources and of the targets it depends on (CMake's file API): a header that
is in the repository but not in the copied tree fails the test, naming the includer.

  dockerfile_context_test.py --source-dir REPO [--cmake CMAKE] [--dockerfile PATH] [--keep]
"""
import argparse
import glob
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import time

INCLUDE = re.compile(r'^\s*#\s*include\s*"([^"]+)"', re.M)


def instructions(dockerfile):
    """(keyword, argument text) of each instruction, continuation lines joined."""
    out, pending = [], ""
    with open(dockerfile, encoding="utf-8") as f:
        for raw in f:
            line = raw.rstrip("\n")
            if not pending and (not line.strip() or line.lstrip().startswith("#")):
                continue
            if pending and line.lstrip().startswith("#"):
                continue  # a comment inside a continued instruction
            if line.endswith("\\"):
                pending += line[:-1] + " "
                continue
            text = (pending + line).strip()
            pending = ""
            keyword, _, rest = text.partition(" ")
            out.append((keyword.upper(), rest.strip()))
    return out


def build_stage(dockerfile):
    """The COPY sources/destinations, WORKDIR and RUN lines of the stage named `build`."""
    copies, runs, workdir, in_build = [], [], "/", False
    for keyword, rest in instructions(dockerfile):
        if keyword == "FROM":
            in_build = re.search(r"\bAS\s+build\s*$", rest, re.I) is not None
            workdir = "/"
        elif not in_build:
            continue
        elif keyword == "WORKDIR":
            workdir = os.path.join(workdir, rest)
        elif keyword in ("COPY", "ADD"):
            words = shlex.split(rest)
            if any(w.startswith("--from") for w in words):
                continue
            words = [w for w in words if not w.startswith("--")]
            if len(words) < 2:
                sys.exit(f"cannot read the {keyword} line: {rest}")
            copies.append((words[:-1], words[-1], workdir))
        elif keyword == "RUN":
            runs.append(rest)
    if not copies:
        sys.exit(f"{dockerfile}: no build stage ('FROM ... AS build') with COPY lines")
    return copies, runs


def recreate_context(repo, copies, root):
    """Copies what the COPY lines copy into root (the stage's WORKDIR maps to root)."""
    for sources, dest, workdir in copies:
        target = os.path.normpath(os.path.join(workdir, dest))
        rel_dest = os.path.relpath(target, workdir)
        into_dir = dest.endswith("/") or len(sources) > 1
        for pattern in sources:
            matches = sorted(glob.glob(os.path.join(repo, pattern)))
            if not matches:
                sys.exit(f"COPY {pattern}: matches nothing in {repo} (docker build would fail)")
            for src in matches:
                out = os.path.join(root, rel_dest)
                if os.path.isdir(src):  # Docker copies a folder's contents, not the folder
                    shutil.copytree(src, out, dirs_exist_ok=True,
                                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
                else:
                    if into_dir:
                        out = os.path.join(out, os.path.basename(src))
                    os.makedirs(os.path.dirname(out), exist_ok=True)
                    shutil.copy2(src, out)


def cmake_line(runs):
    """The -D options of the stage's `cmake -S . -B DIR` and the target it builds."""
    for run in runs:
        m = re.search(r"cmake\s+-S\s+\.\s+-B\s+\S+((?:\s+-D\S+)*)", run)
        if m:
            t = re.search(r"cmake\s+--build\s+\S+.*?--target\s+(\S+)", run)
            if not t:
                sys.exit("the build stage's RUN line configures but names no --target")
            return m.group(1).split(), t.group(1)
    sys.exit("no 'cmake -S . -B DIR' in the build stage's RUN lines")


def codemodel(build):
    reply = os.path.join(build, ".cmake", "api", "v1", "reply")
    index = sorted(glob.glob(os.path.join(reply, "index-*.json")))[-1]
    with open(index, encoding="utf-8") as f:
        for obj in json.load(f)["objects"]:
            if obj["kind"] == "codemodel":
                with open(os.path.join(reply, obj["jsonFile"]), encoding="utf-8") as g:
                    return reply, json.load(g)
    sys.exit("CMake's file API wrote no codemodel")


def target_closure(reply, model, name):
    """The JSON of the target called name and of every target it depends on."""
    config = model["configurations"][0]
    by_id = {}
    for t in config["targets"]:
        with open(os.path.join(reply, t["jsonFile"]), encoding="utf-8") as f:
            by_id[t["id"]] = json.load(f)
    start = [i for i, t in by_id.items() if t["name"] == name]
    if not start:
        names = sorted(t["name"] for t in by_id.values())
        sys.exit(f"FAILED: the copied tree configures no target {name} (targets: {', '.join(names)})")
    seen, todo = set(), list(start)
    while todo:
        i = todo.pop()
        if i in seen:
            continue
        seen.add(i)
        todo.extend(d["id"] for d in by_id[i].get("dependencies", []))
    return [by_id[i] for i in seen]


def follow_includes(repo, root, sources):
    """Missing headers: (header, includer) pairs the repository has and the copy lacks."""
    missing, seen, todo = [], set(), list(sources)
    while todo:
        path = todo.pop()
        if path in seen:
            continue
        seen.add(path)
        with open(path, encoding="utf-8", errors="replace") as f:
            text = f.read()
        for header in INCLUDE.findall(text):
            here = os.path.dirname(path)
            found = next((c for c in (os.path.join(here, header), os.path.join(root, header))
                          if os.path.isfile(c)), None)
            if found:
                todo.append(os.path.normpath(found))
                continue
            rel_here = os.path.relpath(here, root)
            in_repo = [c for c in (os.path.join(repo, rel_here, header), os.path.join(repo, header))
                       if os.path.isfile(c)]
            if in_repo:
                missing.append((os.path.relpath(in_repo[0], repo), os.path.relpath(path, root)))
            # Otherwise a header from a package or one protoc generates (checked by configure:
            # the .proto files are sources of traceflow_proto).
    return missing, len(seen)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--source-dir", required=True)
    ap.add_argument("--cmake", default="cmake")
    ap.add_argument("--dockerfile", help="default: SOURCE_DIR/deploy/Dockerfile")
    ap.add_argument("--keep", action="store_true", help="keep the temporary tree")
    args = ap.parse_args()
    start = time.monotonic()
    repo = os.path.abspath(args.source_dir)
    dockerfile = args.dockerfile or os.path.join(repo, "deploy", "Dockerfile")
    copies, runs = build_stage(dockerfile)
    options, target = cmake_line(runs)

    tmp = tempfile.mkdtemp(prefix="dockerfile-context-")
    try:
        root, build = os.path.join(tmp, "src"), os.path.join(tmp, "build")
        recreate_context(repo, copies, root)
        folders = sorted(e for e in os.listdir(root))
        print(f"copied tree: {' '.join(folders)}")
        os.makedirs(os.path.join(build, ".cmake", "api", "v1", "query"))
        open(os.path.join(build, ".cmake", "api", "v1", "query", "codemodel-v2"), "w").close()
        cmd = [args.cmake, "-S", root, "-B", build] + options
        print("configure:", " ".join(cmd[1:]).replace(tmp, "TMP"))
        proc = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=120)
        skipped = [line for line in proc.stdout.splitlines() if "TraceFlow:" in line]
        print("\n".join(skipped))
        if proc.returncode != 0:
            print(proc.stdout[-4000:].replace(tmp, "TMP"))
            print(f"FAILED: the build stage's tree (COPY lines of {args.dockerfile or 'deploy/Dockerfile'}) "
                  f"does not configure (exit {proc.returncode}); a folder the build needs is not copied?")
            return 1
        reply, model = codemodel(build)
        targets = target_closure(reply, model, target)
        sources = []
        for t in targets:
            for s in t.get("sources", []):
                p = s["path"] if os.path.isabs(s["path"]) else os.path.join(root, s["path"])
                if p.startswith(root + os.sep) and os.path.isfile(p):
                    sources.append(os.path.normpath(p))
        missing, files = follow_includes(repo, root, sources)
        print(f"{target}: {len(targets)} targets ({', '.join(sorted(t['name'] for t in targets))}), "
              f"{len(sources)} sources, {files} files followed")
        if missing:
            for header, includer in missing:
                print(f"FAILED: {includer} includes {header}, which the Dockerfile does not copy")
            return 1
        if not sources:
            print(f"FAILED: {target} has no sources in the copied tree")
            return 1
        print(f"PASSED in {time.monotonic() - start:.1f} s")
        return 0
    finally:
        if args.keep:
            print(f"kept {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
