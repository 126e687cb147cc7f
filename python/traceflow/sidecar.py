"""traceflow.Sidecar: the C++ sidecar (docs/sidecar.md) inside a Python policy process.

Two ways to run a query:
- split, for frameworks with their own Euler loop (openpi, LeRobot):
    r = sidecar.retrieve(token=..., n_exec=...)   # windows, log-weights, why unguided
    ... integrate with the guidance term of r's windows ...
    sidecar.commit_chunk(chunk)                  # the normalized H×d chunk you produced
- whole, for numpy policies: ``chunk, info = sidecar.query(velocity_fn, noise, token=...)``
  runs the C++ Euler loop around ``velocity_fn(a_t, t) -> v`` (numpy (H, d) in and out).
"""

import json
import os

from traceflow import _core
from traceflow.config import ChunkShape, GuidanceConfig

RetrievalResult = _core.RetrievalResult


class Sidecar:
    """One sidecar serves one policy thread (calls from other threads wait their turn)."""

    def __init__(self, core):
        self._core = core

    @classmethod
    def from_config(cls, path):
        """Reads the sidecar config file (the C++ sidecar's JSON format, docs/sidecar.md);
        relative paths in it resolve against its folder."""
        return cls(_core.Sidecar.from_config(os.fspath(path)))

    @classmethod
    def from_json(cls, config, base_dir="."):
        """The same config from a JSON string or a dict."""
        text = config if isinstance(config, str) else json.dumps(config)
        return cls(_core.Sidecar.from_json(text, os.fspath(base_dir)))

    from_dict = from_json

    # ---- episodes ----------------------------------------------------------------------
    def begin_episode(self, task="", open_session=True):
        """Opens the episode's session (within session_deadline_ms). Raises TraceFlowError when
        the bank cannot open it; the sidecar stays usable (the next query retries). With
        open_session=False nothing waits on the bank: the first retrieve opens the session
        within its own deadline (unguided if it cannot)."""
        self._core.begin_episode(task, bool(open_session))

    def end_episode(self, final_n_exec=0, executed_actions=None, deadline_ms=None):
        """Records the last chunk's executed steps, flushes and closes the session, within
        session_deadline_ms, or within deadline_ms when that is shorter (a runtime ending an
        episode inside a query passes the query's deadline; steps not flushed in time make
        the call raise and the episode incomplete). Raises TraceFlowError(INVALID_ARGUMENT) for
        unusable input (NaN/Inf rows), changing nothing."""
        self._core.end_episode(int(final_n_exec), executed_actions, deadline_ms)

    def label_episode(self, success, metadata_json=""):
        """FinishEpisode for the last recorded episode."""
        if not isinstance(metadata_json, str):
            metadata_json = json.dumps(metadata_json)
        self._core.label_episode(bool(success), metadata_json)

    # ---- queries -----------------------------------------------------------------------
    def retrieve(self, token=None, head_input=None, n_exec=0, executed_actions=None, state=None):
        """The retrieval half of a query (never blocks past the config's deadline: the result is
        then unguided with reason "deadline"/"unavailable"/...). Returns a RetrievalResult with
        success_windows (K+, H, d), success_log_weights (K+,), failure_windows (K-, H, d),
        failure_log_weights (K-,), float32, normalized and padded. `state`: the robot's current
        state (1-D, the robot's own convention), required when the config's action_transforms
        have a delta step (openpi's DeltaActions): the windows are mapped relative to it, and the
        chunk committed next is recorded back to absolute robot units with it. Raises
        TraceFlowError(INVALID_ARGUMENT) for unusable input (a missing or NaN state included),
        recording nothing."""
        return self._core.retrieve(token, head_input, int(n_exec), executed_actions, state)

    def check_input(self, token=None, head_input=None, n_exec=0, executed_actions=None, state=None):
        """The check retrieve makes before anything is sent or recorded (docs/sidecar.md, "Key
        checks"), alone: raises TraceFlowError(INVALID_ARGUMENT) where retrieve would. Reads
        no socket."""
        self._core.check_input(token, head_input, int(n_exec), executed_actions, state)

    def commit_chunk(self, chunk):
        """Hands back the normalized (H, d) chunk produced for the last retrieve; its first
        n_exec rows are recorded at the next query."""
        self._core.commit_chunk(chunk)

    def query(self, velocity_fn, noise, token=None, head_input=None, n_exec=0, executed_actions=None, state=None):
        """The whole C++ query around a Python velocity: returns (chunk (H, d) float32, info dict)."""
        return self._core.query(velocity_fn, noise, token, head_input, int(n_exec), executed_actions, state)

    # ---- coordinates -------------------------------------------------------------------
    def normalize(self, actions, state=None):
        """Robot units (n, d_robot) -> the action transforms (relative to `state`, when they
        have a delta step) -> the policy's normalized coordinates, padded (n, d)."""
        return self._core.normalize(actions, state)

    def unnormalize(self, chunk, state=None):
        """Normalized (n, d) -> robot units (n, d_robot), absolute (the inverse transforms with `state`)."""
        return self._core.unnormalize(chunk, state)

    @property
    def action_transforms(self):
        """The config's action transforms: {"sign_flip", "aloha_gripper", "delta_mask",
        "needs_state", "state_size"} (all empty / False / 0 without the section)."""
        return self._core.action_transforms

    # ---- state -------------------------------------------------------------------------
    def counters(self):
        return self._core.counters()

    @property
    def episode_id(self):
        return self._core.episode_id

    @property
    def recorded_steps(self):
        return self._core.recorded_steps

    @property
    def buffered_steps(self):
        return self._core.buffered_steps

    @property
    def session_id(self):
        return self._core.session_id

    @property
    def shape(self):
        return ChunkShape(*self._core.shape)

    @property
    def guidance_config(self):
        return GuidanceConfig(**self._core.guidance_config)

    @property
    def deadline_ms(self):
        return self._core.deadline_ms

    @property
    def bank(self):
        return self._core.bank

    @property
    def task(self):
        return self._core.task

    @property
    def normalization(self):
        return self._core.normalization
