"""traceflow.build_bank: round 0 of a bank from demonstration files, keyed by the policy's
own VLM state (docs/python.md "Round 0 from demonstration files").

    /usr/bin/python3 -m traceflow.build_bank --bank B --vlm-state my_policy:vlm_state demos/*.hdf5

For every demo of every file: the VLM-state function runs over all its frames (in batches of
--batch-size), and the demo becomes one trace of round 0 (actions, per-step head inputs =
the VLM states, gripper and progress when named), imported with the bank's own ImportTraces;
the bank's retrieval head turns the head inputs into keys (the bank must have a head). For a
T-input head the head input of a step is the states at the head's frame offsets, clipped to
the demo's first step, concatenated (head_inputs()).

Layouts (docs/trace-files.md):
- robomimic / LIBERO: `data/demo_N/{actions, obs/...}`, every subgroup of --group one demo,
  in natural order; task, success and metadata_json attributes as `tracebank-admin import`
  reads them (the same option names and defaults).
- ALOHA (ACT's recorder): one episode per file, `action` (T x 14), `observations/qpos`,
  `observations/images/<camera>`; the demo is named after the file's stem; the task comes
  from the file's `task` attribute or --task.

The VLM-state function: `fn(frames, task) -> (B, D)` array (numpy, or a torch tensor on any
device). `frames` maps dataset paths relative to the demo group ("obs/agentview_rgb",
"observations/images/cam_high") to B consecutive rows of each; only the datasets listed in
`fn.datasets` are read when the function has that attribute, else every dataset under the
frames group (robomimic `obs`, ALOHA `observations`). `--vlm-state dataset:PATH` is the
built-in function that returns the rows of PATH itself: a file that already holds the VLM
state (the MuJoCo demos' `obs/head_inputs`), read as `tracebank-admin import --head-inputs`
reads it.

Resuming: every trace's metadata holds "build_bank": {"file_sha256", "demo", ...}. On start
the bank's round 0 is read back (one ExportTraces) and the demos whose (file SHA-256, demo)
are already there are skipped, so a run killed at any point (even between an ImportTraces
commit and its reply) is rerun with the same command and imports each demo exactly once.
Nothing is kept outside the bank. Two runs into one bank at the same time are not
coordinated: run one at a time (and rerun a killed run after its --deadline-ms, by when the
server has run or dropped the call it was in).

One thread; torch is imported only by captured_vlm_state / openpi_vlm_state.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import importlib
import json
import os
import re
import sys
import time
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

__all__ = ["BuildOptions", "BuildSummary", "BuildBankError", "dataset_state", "load_vlm_state", "captured_vlm_state",
           "openpi_vlm_state", "head_inputs", "file_sha256",
           "read_demos", "bank_keys", "build_bank", "main"]

METADATA_KEY = "build_bank"  # trace metadata entry naming where the trace was built from
FORMAT = 1                   # its "format"


class BuildBankError(Exception):
    """A bad input (file, dataset, demo, VLM output) or a refusal of the bank: one line."""


@dataclasses.dataclass(frozen=True)
class BuildOptions:
    """Where a demo's datasets live and what to assume when a file does not say; the HDF5
    options have the names and defaults of `tracebank-admin import` (Hdf5ImportOptions)."""
    layout: str = "auto"         # "auto", "robomimic" (LIBERO too) or "aloha"
    group: str = "data"          # robomimic: the group holding one subgroup per demo
    actions: str = ""            # "" = the layout's: robomimic "actions", ALOHA "action"
    frames: str = ""             # group of the VLM function's inputs; "" = robomimic "obs", ALOHA "observations"
    gripper: str = ""            # L or L x c gripper values; "" = none
    gripper_column: int = 0      # column of an L x c gripper
    progress: str = ""           # L progress values; "" = step/(L-1) (round-0 rule)
    task: str = ""               # task name when the file names none
    success: bool = True         # outcome unless the demo's `success` attribute says
    rollout: bool = False        # source: False = train
    demos: Tuple[str, ...] = ()  # robomimic: these demos, in this order; () = all
    max_demos: int = 0           # at most this many per file; 0 = all
    batch_size: int = 32         # frames per call of the VLM function
    import_batch: int = 16       # traces per ImportTraces call (also cut at import_bytes)
    import_bytes: int = 16 << 20
    deadline_ms: int = 60000     # per ImportTraces / ExportTraces call
    dry_run: bool = False        # read, compute and check everything, import nothing
    # A T-input head (SPEC §8) reads the states at these frame offsets, concatenated; () = the
    # head format's default (-20, -10, 0) when the bank's head_input_dim is 3 states.
    frame_offsets: Tuple[int, ...] = ()


@dataclasses.dataclass
class BuildSummary:
    imported: int = 0                             # traces imported (dry run: that would be)
    steps: int = 0
    skipped: int = 0                              # demos already in the bank
    trace_ids: List[int] = dataclasses.field(default_factory=list)
    per_task: Dict[str, int] = dataclasses.field(default_factory=dict)
    files: int = 0


# ---- the VLM-state function ----------------------------------------------------------------

def dataset_state(path: str) -> Callable:
    """The built-in VLM-state function: the rows of dataset `path` (relative to the demo)."""
    def state(frames, task):
        return frames[path]
    state.datasets = (path,)
    state.spec = "dataset:" + path
    return state


def load_vlm_state(spec: str) -> Callable:
    """`dataset:PATH` (dataset_state) or `module:function` (imported; the function itself)."""
    kind, _, rest = spec.partition(":")
    if not rest:
        raise BuildBankError(f"--vlm-state must be 'dataset:PATH' or 'module:function', got {spec!r}")
    if kind == "dataset":
        return dataset_state(rest)
    try:
        module = importlib.import_module(kind)
    except ImportError as e:
        raise BuildBankError(f"--vlm-state {spec}: cannot import module {kind!r}: {e}") from e
    fn = module
    for name in rest.split("."):
        fn = getattr(fn, name, None)
        if fn is None:
            raise BuildBankError(f"--vlm-state {spec}: module {kind!r} has no {rest!r}")
    if not callable(fn):
        raise BuildBankError(f"--vlm-state {spec}: {rest!r} is not callable")
    return fn


def captured_vlm_state(model, forward: Callable, *, datasets: Optional[Sequence[str]] = None,
                       state_dim: Optional[int] = None) -> Callable:
    """A VLM-state function from the policy's own forward pass: `forward(frames, task)` runs
    the model on the batch (building its batched observation from the frames) and the state
    is what `capture_vlm_state(model)` saw in that pass's prefix (B x width float32, read to
    the host by build_bank). `datasets`: the frames `forward` needs (None = every dataset of
    the frames group). torch and traceflow.integrations are imported here, not before."""
    import torch

    from traceflow.integrations.vlm_state import capture_vlm_state

    capture = capture_vlm_state(model, state_dim=state_dim)

    def vlm_state(frames, task):
        capture.reset()
        with torch.no_grad():
            forward(frames, task)
        return capture.state()

    if datasets is not None:
        vlm_state.datasets = tuple(datasets)
    vlm_state.capture = capture
    return vlm_state


def openpi_vlm_state(model, make_observation: Callable, *, device=None, datasets: Optional[Sequence[str]] = None,
                     state_dim: Optional[int] = None) -> Callable:
    """captured_vlm_state for openpi's PI0Pytorch (or a policy holding it as `_model`):
    `make_observation(frames, task)` returns the model's batched Observation (openpi's input
    transforms applied: resized images, tokenized prompt, normalized state) on its device,
    and `model.sample_actions(device, observation, num_steps=1)` runs: the prefix pass, which
    gives the state, and one Euler step (its actions are dropped; the prefix does not depend
    on the steps)."""
    flow = getattr(model, "_model", model)
    if device is None:
        device = next(flow.parameters()).device

    def forward(frames, task):
        flow.sample_actions(device, make_observation(frames, task), num_steps=1)

    return captured_vlm_state(flow, forward, datasets=datasets, state_dim=state_dim)


def _as_numpy(x) -> np.ndarray:
    if hasattr(x, "detach"):  # a torch tensor (any device, any float dtype); torch is not imported here
        x = x.detach().float().cpu().numpy()
    return np.asarray(x)


# ---- files ----------------------------------------------------------------------------------

def file_sha256(path: str, chunk: int = 8 << 20) -> str:
    """SHA-256 (hex) of the file's bytes: with the demo's name, the trace's idempotency key."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            block = f.read(chunk)
            if not block:
                return h.hexdigest()
            h.update(block)


def _natural_key(name: str):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def _attr_str(attrs, name) -> Optional[str]:
    if name not in attrs:
        return None
    v = attrs[name]
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    if (isinstance(v, np.ndarray) and v.shape == ()) or isinstance(v, np.generic):
        v = v.item()
        if isinstance(v, bytes):
            return v.decode("utf-8", "replace")
    return v if isinstance(v, str) else None


@dataclasses.dataclass
class Demo:
    """One demo of a file: its group and what the file says about it."""
    file: str
    name: str
    group: object  # h5py.Group
    task: str
    success: bool
    metadata: dict


def _layout_of(f, options: BuildOptions, path: str) -> str:
    if options.layout != "auto":
        return options.layout
    if options.group in f and hasattr(f[options.group], "keys"):
        return "robomimic"
    if "action" in f and "observations" in f:
        return "aloha"
    raise BuildBankError(f"{path}: neither the robomimic/LIBERO layout (no group '{options.group}') nor ALOHA's "
                         "('action' and 'observations'); name --layout and --group")


def _metadata(attrs, where: str) -> dict:
    text = _attr_str(attrs, "metadata_json")
    if text is None:
        return {}
    try:
        meta = json.loads(text)
    except ValueError as e:
        raise BuildBankError(f"{where}: metadata_json is not JSON: {e}") from e
    if not isinstance(meta, dict):
        raise BuildBankError(f"{where}: metadata_json is not a JSON object")
    return meta


def _success(attrs, default: bool) -> bool:
    if "success" not in attrs:
        return default
    return bool(np.asarray(attrs["success"]).item())


def read_demos(f, path: str, options: BuildOptions) -> Tuple[str, List[Demo]]:
    """(layout, demos) of an open h5py file, in the order they are imported."""
    layout = _layout_of(f, options, path)
    base = os.path.basename(path)
    demos: List[Demo] = []
    if layout == "robomimic":
        if options.group not in f:
            raise BuildBankError(f"{path}: no group '{options.group}'")
        top = f[options.group]
        names = list(options.demos) if options.demos else sorted(
            (n for n in top.keys() if hasattr(top[n], "keys")), key=_natural_key)
        if options.max_demos:
            names = names[:options.max_demos]
        for name in names:
            if name not in top:
                raise BuildBankError(f"{path}: no demo '{options.group}/{name}'")
            g = top[name]
            where = f"{path}: demo {name}"
            task = _attr_str(g.attrs, "task") or _attr_str(top.attrs, "task")
            if not task:
                info = _attr_str(top.attrs, "problem_info")
                if info:
                    try:
                        task = json.loads(info).get("language_instruction") or None
                    except (ValueError, AttributeError):
                        task = None
            task = task or options.task
            if not task:
                raise BuildBankError(f"{where}: no task name (no 'task' attribute, no LIBERO problem_info); "
                                     "pass --task")
            demos.append(Demo(path, name, g, task, _success(g.attrs, options.success), _metadata(g.attrs, where)))
    elif layout == "aloha":
        name = os.path.splitext(base)[0]
        task = _attr_str(f.attrs, "task") or options.task
        if not task:
            raise BuildBankError(f"{path}: no task name (ALOHA files carry none): pass --task")
        demos.append(Demo(path, name, f, task, _success(f.attrs, options.success),
                          _metadata(f.attrs, f"{path}: demo {name}")))
    else:
        raise BuildBankError(f"--layout must be auto, robomimic or aloha, got {layout!r}")
    return layout, demos


def _dataset(demo: Demo, rel: str, what: str):
    if rel not in demo.group or not hasattr(demo.group[rel], "dtype"):
        raise BuildBankError(f"{demo.file}: demo {demo.name}: no dataset '{rel}' ({what})")
    return demo.group[rel]


def _float_rows(demo: Demo, ds, rel: str, rows: Optional[int], rank2: bool) -> np.ndarray:
    if ds.dtype.kind != "f" or ds.dtype.itemsize not in (4, 8):
        raise BuildBankError(f"{demo.file}: demo {demo.name}: dataset '{rel}' is {ds.dtype}, not float32/float64")
    a = ds[()]
    if rank2 and a.ndim != 2:
        raise BuildBankError(f"{demo.file}: demo {demo.name}: dataset '{rel}' has shape {a.shape}, not L x n")
    if rows is not None and a.shape[0] != rows:
        raise BuildBankError(f"{demo.file}: demo {demo.name}: dataset '{rel}' has {a.shape[0]} rows, "
                             f"the actions {rows}")
    return a.astype(np.float32)


def _check_finite(demo: Demo, a: np.ndarray, what: str, first_step: int = 0) -> None:
    if a.size and not np.isfinite(a).all():
        bad = np.argwhere(~np.isfinite(a.reshape(a.shape[0], -1)))[0]
        value = a.reshape(a.shape[0], -1)[bad[0], bad[1]]
        raise BuildBankError(f"{demo.file}: demo {demo.name}: {what} is not finite ({value}) at step "
                             f"{first_step + int(bad[0])}, column {int(bad[1])}")


def _frame_datasets(demo: Demo, fn, frames_group: str) -> List[str]:
    wanted = getattr(fn, "datasets", None)
    if wanted is not None:
        names = [str(w) for w in wanted]
        for n in names:
            _dataset(demo, n, "an input of the VLM-state function")
        return names
    if frames_group not in demo.group:
        raise BuildBankError(f"{demo.file}: demo {demo.name}: no group '{frames_group}' (the VLM-state function's "
                             "frames; --frames names another)")
    names: List[str] = []
    demo.group[frames_group].visititems(
        lambda n, obj: names.append(f"{frames_group}/{n}") if hasattr(obj, "dtype") else None)
    if not names:
        raise BuildBankError(f"{demo.file}: demo {demo.name}: group '{frames_group}' holds no dataset")
    return sorted(names)


def vlm_states(demo: Demo, fn, spec: str, frame_names: Sequence[str], length: int, batch_size: int,
               on_batch: Optional[Callable[[int], None]] = None) -> np.ndarray:
    """L x D float32: `fn` over the demo's frames, batch_size rows per call; `on_batch(rows)`
    after each call."""
    datasets = [(n, demo.group[n]) for n in frame_names]
    for n, ds in datasets:
        if ds.shape[:1] != (length,):
            raise BuildBankError(f"{demo.file}: demo {demo.name}: dataset '{n}' has shape {ds.shape}, "
                                 f"not {length} rows (the actions')")
    out: Optional[np.ndarray] = None
    for at in range(0, length, batch_size):
        end = min(length, at + batch_size)
        frames = {n: ds[at:end] for n, ds in datasets}
        try:
            states = _as_numpy(fn(frames, demo.task))
        except BuildBankError:
            raise
        except Exception as e:  # the user's function: name where it failed, keep its message
            raise BuildBankError(f"{demo.file}: demo {demo.name}: the VLM-state function {spec} failed on steps "
                                 f"{at}..{end - 1}: {type(e).__name__}: {e}") from e
        if states.ndim != 2 or states.shape[0] != end - at or states.dtype.kind not in "fiu":
            raise BuildBankError(f"{demo.file}: demo {demo.name}: the VLM-state function {spec} returned shape "
                                 f"{states.shape} ({states.dtype}) for {end - at} frames: want {end - at} x D floats")
        states = states.astype(np.float32)
        _check_finite(demo, states, f"the VLM state ({spec})", at)
        if out is None:
            out = np.empty((length, states.shape[1]), np.float32)
        elif states.shape[1] != out.shape[1]:
            raise BuildBankError(f"{demo.file}: demo {demo.name}: the VLM-state function {spec} returned "
                                 f"{states.shape[1]} columns at step {at}, {out.shape[1]} before")
        out[at:end] = states
        if on_batch is not None:
            on_batch(end - at)
    return out


DEFAULT_FRAME_OFFSETS = (-20, -10, 0)  # docs/retrieval-head.md, "Input"


def head_inputs(demo: Demo, states: np.ndarray, head_input_dim: int, frame_offsets: Sequence[int]):
    """(L x head_input_dim head inputs, offsets or None) from the demo's L x D states: the
    states themselves for an S-input head (D = head_input_dim); for a T-input head (head_input_dim
    = k x D) the states at step j + offset for each offset, clipped to the demo's first step
    (missing frames repeat the first, SPEC §8), concatenated oldest first."""
    L, D = states.shape
    if D == head_input_dim:
        return states, None
    k = head_input_dim // D if D and head_input_dim % D == 0 else 0
    offsets = tuple(int(o) for o in frame_offsets) or (DEFAULT_FRAME_OFFSETS if k == len(DEFAULT_FRAME_OFFSETS) else ())
    if k < 2 or len(offsets) != k:
        raise BuildBankError(f"{demo.file}: demo {demo.name}: the VLM state has {D} floats, the bank's head takes "
                             f"{head_input_dim}" + (f" (if it is a T-input head of {k} states: name its "
                                                    f"{k} --frame-offsets)" if k >= 2 else ""))
    if any(o > 0 for o in offsets) or list(offsets) != sorted(set(offsets)):
        raise BuildBankError(f"--frame-offsets must be strictly increasing and <= 0, got {list(offsets)}")
    rows = np.clip(np.arange(L)[:, None] + np.asarray(offsets)[None, :], 0, L - 1)  # L x k
    return np.ascontiguousarray(states[rows].reshape(L, k * D)), offsets


def demo_trace(demo: Demo, layout: str, fn, spec: str, digest: str, options: BuildOptions,
               on_batch: Optional[Callable[[int], None]] = None, head_input_dim: int = 0) -> dict:
    """The ImportTraces Trace (as client keyword fields) of one demo; `head_input_dim`: the
    bank's (0 = the states as they are)."""
    actions_name = options.actions or ("action" if layout == "aloha" else "actions")
    actions = _float_rows(demo, _dataset(demo, actions_name, "the actions"), actions_name, None, True)
    L = actions.shape[0]
    if L < 1:
        raise BuildBankError(f"{demo.file}: demo {demo.name}: dataset '{actions_name}' has no rows")
    _check_finite(demo, actions, f"dataset '{actions_name}'")
    trace = {"task": demo.task, "success": bool(demo.success), "rollout": bool(options.rollout), "actions": actions}
    if options.gripper and options.gripper in demo.group:  # a demo without it has no gripper values
        g = _float_rows(demo, demo.group[options.gripper], options.gripper, L, False)
        if g.ndim == 2:
            if not 0 <= options.gripper_column < g.shape[1]:
                raise BuildBankError(f"{demo.file}: demo {demo.name}: --gripper-column {options.gripper_column} "
                                     f"is outside '{options.gripper}' ({g.shape[1]} columns)")
            g = g[:, options.gripper_column]
        elif g.ndim != 1:
            raise BuildBankError(f"{demo.file}: demo {demo.name}: dataset '{options.gripper}' has shape {g.shape}")
        _check_finite(demo, g.reshape(L, 1), f"dataset '{options.gripper}'")
        trace["gripper"] = np.ascontiguousarray(g)
    if options.progress:
        p = _float_rows(demo, _dataset(demo, options.progress, "progress"), options.progress, L, False).reshape(-1)
        if p.shape != (L,):
            raise BuildBankError(f"{demo.file}: demo {demo.name}: dataset '{options.progress}' is not L or L x 1")
        _check_finite(demo, p.reshape(L, 1), f"dataset '{options.progress}'")
        trace["progress"] = p
    frames_group = options.frames or ("observations" if layout == "aloha" else "obs")
    names = _frame_datasets(demo, fn, frames_group)
    states = vlm_states(demo, fn, spec, names, L, options.batch_size, on_batch)
    trace["head_inputs"], offsets = head_inputs(demo, states, head_input_dim or states.shape[1],
                                                options.frame_offsets)
    meta = dict(demo.metadata)
    meta["source_file"] = os.path.basename(demo.file)
    meta["demo"] = demo.name
    meta[METADATA_KEY] = {"format": FORMAT, "file_sha256": digest, "demo": demo.name, "vlm_state": spec}
    if offsets is not None:
        meta[METADATA_KEY]["frame_offsets"] = list(offsets)
    trace["metadata_json"] = json.dumps(meta)
    return trace


# ---- the bank -------------------------------------------------------------------------------

def _describe(error) -> str:
    code = error.code() if hasattr(error, "code") else ""
    details = error.details() if hasattr(error, "details") else str(error)
    return f"{code}: {details}" if code else details


def bank_info(client, bank: str):
    from traceflow.errors import TraceFlowError

    try:
        reply = client.get_info(bank=bank)
    except TraceFlowError as e:
        if e.code() == "NOT_FOUND":
            raise BuildBankError(f"no bank '{bank}' on {client.endpoint} (create it first: tracebank-admin create "
                                 "--head HEAD ...)") from e
        if e.code() in ("UNAVAILABLE", "DEADLINE_EXCEEDED"):
            raise BuildBankError(f"no answer from {client.endpoint} ({_describe(e)}): is tracebank-server "
                                 "running there?") from e
        raise BuildBankError(f"GetInfo of bank '{bank}' failed: {_describe(e)}") from e
    if not reply.banks:
        raise BuildBankError(f"no bank '{bank}' on {client.endpoint}")
    return reply.banks[0]


def bank_keys(client, bank: str, info, deadline_ms: int = 60000) -> Dict[Tuple[str, str], int]:
    """(file SHA-256, demo) -> trace id of the build_bank traces already in round 0."""
    from traceflow.errors import TraceFlowError

    n = sum(r.traces.success + r.traces.failure for r in info.rounds if r.round == 0)
    if n == 0:
        return {}
    try:
        reply = client.export_traces(bank=bank, round=0, max_traces=n + 1000, metadata_only=True,
                                     deadline_ms=deadline_ms)
    except TraceFlowError as e:
        raise BuildBankError(f"reading back round 0 of '{bank}' (to skip what is there) failed: {_describe(e)}") from e
    keys = {}
    for st in reply.traces:
        try:
            entry = json.loads(st.trace.metadata_json or "{}").get(METADATA_KEY)
        except (ValueError, AttributeError):
            entry = None
        if isinstance(entry, dict) and "file_sha256" in entry and "demo" in entry:
            keys[(str(entry["file_sha256"]), str(entry["demo"]))] = int(st.trace_id)
    return keys


class _Importer:
    """Pending traces, sent in ImportTraces calls of at most import_batch traces / import_bytes."""

    def __init__(self, client, bank: str, options: BuildOptions, summary: BuildSummary):
        self.client, self.bank, self.options, self.summary = client, bank, options, summary
        self.pending: List[Tuple[dict, str]] = []
        self.bytes = 0

    def add(self, trace: dict, where: str) -> None:
        self.pending.append((trace, where))
        self.bytes += sum(v.nbytes for v in trace.values() if isinstance(v, np.ndarray))
        if len(self.pending) >= self.options.import_batch or self.bytes >= self.options.import_bytes:
            self.flush()

    def flush(self) -> None:
        from traceflow.errors import TraceFlowError

        if not self.pending:
            return
        batch, self.pending, self.bytes = self.pending, [], 0
        if self.options.dry_run:
            self._count(batch, [])
            return
        try:
            # retries=0: ImportTraces is not idempotent; a rerun skips what landed.
            reply = self.client.import_traces(bank=self.bank, traces=[t for t, _ in batch],
                                              deadline_ms=self.options.deadline_ms, retries=0)
        except TraceFlowError as e:
            names = ", ".join(w for _, w in batch)
            hint = " (the traces may have landed: rerun the same command, it skips them)" \
                if e.code() in ("UNAVAILABLE", "DEADLINE_EXCEEDED") else ""
            raise BuildBankError(f"ImportTraces into '{self.bank}' failed for {names}: {_describe(e)}{hint}") from e
        self._count(batch, reply.trace_ids)

    def _count(self, batch, trace_ids) -> None:
        for trace, _ in batch:
            self.summary.imported += 1
            self.summary.steps += int(trace["actions"].shape[0])
            self.summary.per_task[trace["task"]] = self.summary.per_task.get(trace["task"], 0) + 1
        self.summary.trace_ids.extend(int(t) for t in trace_ids)


def build_bank(client, bank: str, files: Sequence[str], vlm_state: Callable, *, spec: str = "",
               options: BuildOptions = BuildOptions(), progress_mode: str = "off", out=None) -> BuildSummary:
    """Imports every demo of `files` not already in `bank` (see the module's doc); returns what
    was done. BuildBankError (one line) on a bad input or a refusal; the traces imported before
    it stay (a rerun skips them)."""
    import h5py

    from traceflow.progress import ProgressLine

    spec = spec or getattr(vlm_state, "spec", "") or getattr(vlm_state, "__qualname__", repr(vlm_state))
    if options.batch_size < 1 or options.import_batch < 1:
        raise BuildBankError("--batch-size and --import-batch must be >= 1")
    for path in files:
        if not os.path.exists(path):
            raise BuildBankError(f"{path}: no such file")
        if not os.path.isfile(path):
            raise BuildBankError(f"{path}: not a file (build_bank reads HDF5 files)")
    info = bank_info(client, bank)
    if info.latest_round > 0:
        raise BuildBankError(f"bank '{bank}' is at round {info.latest_round}: round 0 is closed to imports")
    if info.head_input_dim == 0:
        raise BuildBankError(f"bank '{bank}' has no retrieval head: build_bank imports head inputs (the VLM "
                             "state), which the bank's head turns into keys; create it with --head")
    existing = bank_keys(client, bank, info, options.deadline_ms)
    summary = BuildSummary()
    for path in files:
        try:
            digest = file_sha256(path)
        except OSError as e:
            raise BuildBankError(f"{path}: cannot read: {e}") from e
        try:
            f = h5py.File(path, "r")
        except OSError as e:
            raise BuildBankError(f"{path}: not an HDF5 file ({e})") from e
        with f:
            layout, demos = read_demos(f, path, options)
            if options.gripper and not any(options.gripper in d.group for d in demos):
                raise BuildBankError(f"{path}: no demo has the gripper dataset '{options.gripper}'")
            line = ProgressLine("build_bank " + os.path.basename(path), len(demos), mode=progress_mode,
                                unit="demos", second_unit="frames", out=out)
            importer = _Importer(client, bank, options, summary)
            try:
                for demo in demos:
                    key = (digest, demo.name)
                    if key in existing:
                        summary.skipped += 1
                        line.add(1)
                        continue
                    trace = demo_trace(demo, layout, vlm_state, spec, digest, options,
                                       on_batch=lambda rows: line.add(0, rows),  # frames, batch by batch
                                       head_input_dim=info.head_input_dim)
                    if trace["actions"].shape[1] != info.action_dim:
                        raise BuildBankError(f"{path}: demo {demo.name}: actions have {trace['actions'].shape[1]} "
                                             f"columns, bank '{bank}' takes {info.action_dim}")
                    existing[key] = -1  # the same file named twice: once
                    importer.add(trace, f"demo {demo.name} of {os.path.basename(path)}")
                    line.add(1)
                importer.flush()
            finally:
                line.finish()
        summary.files += 1
    return summary


# ---- command line ---------------------------------------------------------------------------

def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python3 -m traceflow.build_bank",
        description="Round 0 of a bank from demonstration files (HDF5: robomimic/LIBERO, ALOHA): the policy's VLM "
                    "state over every frame, imported with per-step actions, gripper and progress through "
                    "ImportTraces. Resumable: a rerun skips the demos already in the bank (docs/python.md).")
    p.add_argument("files", nargs="+", help="HDF5 demo files")
    p.add_argument("--server", default="tcp://127.0.0.1:5555", help="tracebank-server endpoint (default %(default)s)")
    p.add_argument("--bank", required=True, help="bank to import into (it must exist, with a retrieval head)")
    p.add_argument("--vlm-state", required=True, metavar="SPEC",
                   help="'module:function' called as fn(frames, task) -> B x D VLM states (frames: dataset path -> "
                        "B rows), or 'dataset:PATH' to take the state from that dataset of each demo "
                        "(e.g. dataset:obs/head_inputs)")
    p.add_argument("--layout", default="auto", choices=("auto", "robomimic", "aloha"),
                   help="file layout (default auto: a 'data' group is robomimic/LIBERO, 'action' + 'observations' "
                        "ALOHA)")
    p.add_argument("--group", default="data", help="robomimic: group with one subgroup per demo (default data)")
    p.add_argument("--actions", default="", help="dataset of executed actions (default: actions; ALOHA: action)")
    p.add_argument("--frames", default="",
                   help="group whose datasets the VLM-state function gets when it names none (default: obs; "
                        "ALOHA: observations)")
    p.add_argument("--gripper", default="", help="dataset of gripper values (L or L x c), e.g. obs/robot0_gripper_qpos")
    p.add_argument("--gripper-column", type=int, default=0, help="column of an L x c gripper dataset (default 0)")
    p.add_argument("--progress", default="", help="dataset of progress values (default step/(L-1))")
    p.add_argument("--task", default="", help="task name for demos whose file names none")
    p.add_argument("--outcome", default="success", choices=("success", "failure"),
                   help="terminal bit of demos without a 'success' attribute (default success)")
    p.add_argument("--demo", action="append", default=[], dest="demos", metavar="NAME",
                   help="robomimic: only this demo (repeatable; in the order given)")
    p.add_argument("--max-demos", type=int, default=0, help="at most this many demos per file (0 = all)")
    p.add_argument("--batch-size", type=int, default=32, help="frames per call of the VLM-state function (default 32)")
    p.add_argument("--import-batch", type=int, default=16, help="traces per ImportTraces call (default 16)")
    p.add_argument("--deadline-ms", type=int, default=60000, help="deadline of each ImportTraces / ExportTraces call")
    p.add_argument("--connect-deadline-ms", type=int, default=5000,
                   help="deadline of the first call (GetInfo): how long to wait for the server (default 5000)")
    p.add_argument("--frame-offsets", default="",
                   help="a T-input head's frame offsets, e.g. -20,-10,0 (default: that, when the bank's head takes "
                        "3 states); the head input of step j is the states at j + offset, clipped to step 0")
    p.add_argument("--dry-run", action="store_true",
                   help="read the files, run the VLM-state function and check everything; import nothing")
    p.add_argument("--progress-mode", default=os.environ.get("TRACEFLOW_PROGRESS", "auto"),
                   help="auto (tty on a terminal, else plain), tty, plain or off (env TRACEFLOW_PROGRESS)")
    return p


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    from traceflow.progress import parse_mode

    try:
        mode = parse_mode(args.progress_mode)
    except ValueError as e:
        print(f"build_bank: --progress-mode: {e}", file=sys.stderr)
        return 2
    try:
        offsets = tuple(int(o) for o in args.frame_offsets.split(",")) if args.frame_offsets else ()
    except ValueError:
        print(f"build_bank: --frame-offsets must be integers separated by commas, got {args.frame_offsets!r}",
              file=sys.stderr)
        return 2
    options = BuildOptions(layout=args.layout, group=args.group, actions=args.actions, frames=args.frames,
                           gripper=args.gripper, gripper_column=args.gripper_column, progress=args.progress,
                           task=args.task, success=args.outcome == "success", demos=tuple(args.demos),
                           max_demos=args.max_demos, batch_size=args.batch_size, import_batch=args.import_batch,
                           deadline_ms=args.deadline_ms, dry_run=args.dry_run, frame_offsets=offsets)
    start = time.monotonic()
    summary = None
    try:
        fn = load_vlm_state(args.vlm_state)
        import traceflow

        client = traceflow.Client(args.server, deadline_ms=args.connect_deadline_ms, retries=1)
        summary = build_bank(client, args.bank, args.files, fn, spec=args.vlm_state, options=options,
                             progress_mode=mode)
    except BuildBankError as e:
        print(f"build_bank: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("build_bank: interrupted; rerun the same command to resume (it skips the demos already in the bank)",
              file=sys.stderr)
        return 130
    secs = time.monotonic() - start
    print(f"{'checked' if args.dry_run else 'imported'} {summary.imported} traces ({summary.steps} steps) from "
          f"{summary.files} file(s) {'for' if args.dry_run else 'into'} '{args.bank}' in {secs:.1f} s; "
          f"{summary.skipped} demos already in the bank skipped")
    for task, n in sorted(summary.per_task.items()):
        print(f"  {task:<40} {n} traces")
    if summary.trace_ids:
        print(f"  trace ids {summary.trace_ids[0]}..{summary.trace_ids[-1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
