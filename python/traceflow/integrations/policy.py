"""TraceFlowPolicy: TraceFlow around any openpi-style policy (`infer(obs) -> dict`, `metadata`).

Per `infer` (SPEC §10, §11):
1. the request's `traceflow/*` keys are taken out of the observation: `traceflow/episode`
   (a new value begins an episode), `traceflow/task` (default: the prompt),
   `traceflow/n_exec`, `traceflow/executed_actions` (n_exec × d_robot, robot units),
   `traceflow/guidance` ("on"/"off", per episode), `traceflow/control` ("end_episode");
2. ONE retrieval (Sidecar.retrieve, on the CPU, never past its deadline), which also
   records the executed steps of the previous chunk into the episode. With the VLM-state
   capture (the default for models with a known prefix pass, traceflow.integrations.
   vlm_state) it runs at the loop's first step, keyed with this query's state
   (vlm_timing="first_step"), or before the call with the previous query's state
   (vlm_timing="lag"; an episode's first query in the loop);
3. the policy's own `infer`, with the guidance of that retrieval installed in the model's
   velocity (guide_openpi_model: denoise_step returns v_t + g) for this call only; the
   guidance runs on the model's device;
4. the loop's final normalized chunk goes back to the sidecar (commit_chunk); when the
   client does not report its executed rows (plain openpi clients), the next query passes
   the first n_exec rows of the actions this call returned as the executed actions, so the
   bank records exactly what the client was sent;
5. the reply is the policy's (actions in robot units, policy_timing) plus
   `"traceflow": {"episode_id", "guided", "reason", "retrieval_ms", "success_windows",
   "failure_windows", "progress"}`.

Without any `traceflow/*` key the whole use of the object is one episode and `n_exec`
defaults to `replan_interval` (0 at the first query), until `reset()` (openpi's
BasePolicy.reset, which openpi's runtime calls before every episode) ends it: the next
`infer` begins a new one. Labels never pass through here: the bridge sends FinishEpisode
to the bank.

`infer(obs, noise=...)` passes the flow's initial noise to the policy's own
`infer(obs, noise=...)` (openpi's Policy: H × d or 1 × H × d, handed to
`sample_actions(device, observation, noise=...)`).

A non-finite chunk raises ValueError and is never returned. A policy whose model never
called the wrapped denoise_step (e.g. compiled before wrapping) raises RuntimeError.

Thread safety: one TraceFlowPolicy per episode stream (one per connection in
traceflow.serve); several may share one policy, whose calls then take turns on the hook.
"""

from __future__ import annotations

import math
import time
from typing import Any, Callable, Mapping, Optional

import numpy as np

from traceflow.guidance import GuidanceConfig, config_dict, guidance_config_from

__all__ = ["TraceFlowPolicy", "TRACEFLOW_KEYS"]

TRACEFLOW_KEYS = ("traceflow/episode", "traceflow/task", "traceflow/n_exec", "traceflow/executed_actions",
                  "traceflow/guidance", "traceflow/control")


class TraceFlowPolicy:
    """openpi's Policy interface with TraceFlow inside.

    policy: has infer(obs) -> dict with "actions" (H × d_robot robot units) and metadata.
    sidecar: a traceflow.Sidecar (or None: the policy runs unguided and nothing is recorded).
    model: the module whose denoise_step openpi's loop calls (default: policy._model, where
    openpi's Policy keeps it). head_input_fn(obs) / token_fn(obs): the retrieval key of an
    observation (default: policy.head_input if the policy has one). vlm_state: "auto" (the
    VLM state captured from the model's prefix pass when no key function is given and the
    model has a known prefix norm), True (required), False (never), or a VlmStateCapture.
    vlm_timing: "first_step" (retrieve at the first Euler step with this query's state, one
    device-to-host copy) or "lag" (retrieve before the call with the previous query's
    state). state_fn(obs): the robot's state for the sidecar's action transforms (a delta
    config, docs/python.md "openpi configs in a delta action space"); default: read as the
    policy's own Inputs transform reads it (openpi_state_fn), passed only when the sidecar's
    action_transforms need it. When the policy keeps readable openpi transforms
    (`_input_transform`), the sidecar's action_transforms must be the ones they imply
    (openpi_action_transforms), else ValueError: a window in the wrong space is silent.
    device: where guidance
    runs (default: the model's parameters' device, else the policy's `_pytorch_device`
    (openpi's Policy), else its `_device`, else CPU).
    """

    def __init__(self, policy, sidecar, *, model=None, head_input_fn: Optional[Callable] = None,
                 token_fn: Optional[Callable] = None, device=None, replan_interval: int = 5,
                 guidance_config: Optional[GuidanceConfig] = None, bank: Optional[str] = None,
                 vlm_state="auto", vlm_timing: str = "first_step", state_fn: Optional[Callable] = None):
        from traceflow.integrations.openpi import guide_openpi_model, openpi_action_transforms, openpi_state_fn
        from traceflow.integrations.vlm_state import VlmStateCapture, capture_vlm_state, find_prefix_norm

        self._policy = policy
        self._sidecar = sidecar
        self._model = model if model is not None else getattr(policy, "_model", None)
        if self._model is None:
            raise ValueError("TraceFlowPolicy: pass model= (the module with denoise_step); the policy has no _model")
        self._hook = guide_openpi_model(self._model)
        explicit_key = head_input_fn is not None or token_fn is not None
        if head_input_fn is None and token_fn is None:
            head_input_fn = getattr(policy, "head_input", None)
        if vlm_timing not in ("first_step", "lag"):
            raise ValueError(f"vlm_timing must be 'first_step' or 'lag', got {vlm_timing!r}")
        self._capture: Optional[VlmStateCapture] = None
        if explicit_key and (vlm_state is True or isinstance(vlm_state, VlmStateCapture)):
            raise ValueError("TraceFlowPolicy: the VLM state capture is the query key; pass no head_input_fn/token_fn")
        if isinstance(vlm_state, VlmStateCapture):
            self._capture = vlm_state
        elif vlm_state is True:
            self._capture = capture_vlm_state(self._model)
        elif isinstance(vlm_state, str) and vlm_state == "auto":
            if head_input_fn is None and token_fn is None:
                try:
                    find_prefix_norm(self._model)
                except ValueError:
                    pass  # no known prefix pass: no key (every retrieve refuses, as before)
                else:
                    self._capture = capture_vlm_state(self._model)
        elif vlm_state not in (False, None):
            raise ValueError(f"vlm_state must be 'auto', True, False or a VlmStateCapture, got {vlm_state!r}")
        if self._capture is not None:
            head_input_fn = None
        self._vlm_timing = vlm_timing
        self._lag_state: Optional[np.ndarray] = None  # the previous query's VLM state (vlm_timing="lag")
        self.last_vlm_state: Optional[np.ndarray] = None  # the state the last query was keyed with
        self._head_input_fn = head_input_fn
        self._token_fn = token_fn
        self._device = device if device is not None else _device_of(self._model, policy)
        self._replan_interval = int(replan_interval)
        if guidance_config is None and sidecar is not None:
            guidance_config = getattr(sidecar, "guidance_config", None)
        self._config = guidance_config_from(guidance_config) if guidance_config is not None else GuidanceConfig()
        shape = getattr(sidecar, "shape", None) if sidecar is not None else None
        model_config = getattr(self._model, "config", None)
        self._horizon = getattr(shape, "horizon", getattr(model_config, "action_horizon", None))
        self._dim = getattr(shape, "dim", getattr(model_config, "action_dim", None))
        self._robot_dim = getattr(shape, "robot_dim", getattr(policy, "robot_dim", self._dim))
        self._bank = bank if bank is not None else str(getattr(sidecar, "bank", "") or "")
        # The action space (openpi's data transforms before Normalize, mirrored by the sidecar).
        chain = getattr(sidecar, "action_transforms", None) if sidecar is not None else None
        self._needs_state = bool(chain and chain.get("needs_state"))
        own = openpi_action_transforms(policy)
        if chain is not None and own is not None:
            mine = _chain_of(chain)
            theirs = _chain_of(own)
            if mine != theirs:
                raise ValueError(f"TraceFlowPolicy: the sidecar's action_transforms {mine} are not the policy's own "
                                 f"{theirs} (read from its input transforms); put "
                                 f"openpi_sidecar_sections(policy, ...) in the sidecar config")
        self._explicit_state = state_fn is not None
        self._state_fn = state_fn if state_fn is not None else openpi_state_fn(policy)
        self._in_episode = False
        self._episode_key: Optional[str] = None
        self._guidance_on = True
        self._queries_in_episode = 0
        self._last_actions = None  # the actions the last infer returned (robot units)
        self.last_episode_error = ""  # the last begin/end_episode failure, "" when none

    # --- openpi's Policy interface ---------------------------------------------------

    @property
    def metadata(self) -> dict:
        """The policy's metadata plus SPEC §11's "traceflow" map."""
        meta = dict(getattr(self._policy, "metadata", {}) or {})
        meta["traceflow"] = {"version": 1, "bank": self._bank, "action_horizon": self._horizon,
                             "action_dim": self._robot_dim, "guidance": config_dict(self._config)}
        return meta

    @property
    def device(self):
        """Where the guidance runs (the `device` argument, or the one found at construction)."""
        return self._device

    def infer(self, obs: Mapping, *, noise=None) -> dict:
        """One query (module docstring). `noise`: the flow's initial noise, passed on as
        the policy's `infer(obs, noise=noise)` (openpi's signature); None: the policy draws it."""
        obs = dict(obs)
        tf = {k: obs.pop(k) for k in list(obs) if k.startswith("traceflow/")}
        unknown = sorted(set(tf) - set(TRACEFLOW_KEYS))
        if unknown:
            raise ValueError(f"unknown traceflow request keys {unknown}; known: {list(TRACEFLOW_KEYS)}")
        if "traceflow/control" in tf:
            return self._control(tf, obs)
        # Validate, then act: the whole request is checked before it ends or begins an episode.
        implicit = not tf
        key = tf.get("traceflow/episode")
        key = None if key is None else str(key)
        begins = not self._in_episode or (key is not None and key != self._episode_key)
        guidance_mode = tf.get("traceflow/guidance", "on" if begins else ("on" if self._guidance_on else "off"))
        if guidance_mode not in ("on", "off"):
            raise ValueError(f"traceflow/guidance must be 'on' or 'off', got {guidance_mode!r}")
        n_exec = self._n_exec(tf, implicit, 0 if begins else self._queries_in_episode)
        executed = self._executed_actions(tf, n_exec)
        token = self._key(self._token_fn, obs)
        head_input = self._key(self._head_input_fn, obs)
        robot_state = self._robot_state(obs)
        if self._needs_state and (robot_state is None or not np.all(np.isfinite(robot_state))):
            raise ValueError("the sidecar's action transforms have a delta step (openpi's DeltaActions) and need the "
                             "robot's state: " + ("the observation has none the state_fn reads" if robot_state is None
                                                  else "it holds NaN/Inf"))
        capture = self._capture
        if self._sidecar is not None and (capture is None or capture.state_dim):
            # With the VLM capture the key exists only inside the policy's own pass; its size
            # (the model's prefix width) is checked here, before anything is acted on.
            checked = head_input if capture is None else np.ones(capture.state_dim, np.float32)
            self._sidecar.check_input(token=token, head_input=checked, n_exec=n_exec, executed_actions=executed,
                                      state=robot_state)

        if begins:
            self._begin(key, tf, obs, guidance_mode)
        if executed is None and not begins:
            executed = self._returned_rows(n_exec)

        box = {"retrieval": None, "ms": 0.0}
        pending, guidance = None, None
        if capture is not None:
            capture.reset()
            lagged = self._vlm_timing == "lag" and self._lag_state is not None
            if lagged:
                head_input = self._lag_state  # the previous query's state (one-query lag)
            elif self._sidecar is not None:
                def pending():
                    # The loop's first step: the prefix pass has run; one device-to-host copy.
                    state = capture.state()
                    if state.shape[0] != 1:
                        raise ValueError(f"TraceFlowPolicy serves one observation per query; the VLM state is "
                                         f"{tuple(state.shape)}")
                    current = np.ascontiguousarray(state[0].detach().cpu().numpy(), dtype=np.float32)
                    self.last_vlm_state = current
                    retrieval, step_guidance, box["ms"] = self._retrieve(None, current, n_exec, executed, robot_state)
                    box["retrieval"] = retrieval
                    return step_guidance
        if pending is None and self._sidecar is not None:
            box["retrieval"], guidance, box["ms"] = self._retrieve(token, head_input, n_exec, executed, robot_state)
            if capture is not None:
                self.last_vlm_state = head_input

        with self._hook.installed(guidance, pending=pending) as hook:
            out = dict(self._policy.infer(obs) if noise is None else self._policy.infer(obs, noise=noise))
            if hook.steps == 0:
                raise RuntimeError("the model never called its wrapped denoise_step: guidance was not applied "
                                   "(a compiled graph that runs the loop without calling model.denoise_step? "
                                   "construct the model with pytorch_compile_mode=None)")
            chunk = hook.final_chunk()
        retrieval, retrieval_ms = box["retrieval"], box["ms"]
        if capture is not None and self._vlm_timing == "lag":
            state = capture.state()  # this query's state keys the next query
            self._lag_state = np.ascontiguousarray(state[0].detach().cpu().numpy(), dtype=np.float32)
        actions = np.asarray(out.get("actions"))
        if actions.dtype == object or not np.all(np.isfinite(actions)):
            raise ValueError("the policy produced a non-finite action chunk; it is not sent")
        if self._sidecar is not None:
            self._sidecar.commit_chunk(np.ascontiguousarray(chunk[0].detach().cpu().numpy(), dtype=np.float32))
        self._queries_in_episode += 1
        self._last_actions = np.array(actions, dtype=np.float32, copy=True)
        out["traceflow"] = self._reply(retrieval, retrieval_ms)
        return out

    def _retrieve(self, token, head_input, n_exec: int, executed, state=None):
        """One Sidecar.retrieve: (result, the TorchGuidance or None, milliseconds)."""
        start = time.monotonic()
        retrieval = self._sidecar.retrieve(token=token, head_input=head_input, n_exec=n_exec,
                                           executed_actions=executed, state=state)
        if retrieval.reason == "invalid_input":
            # Only the very first session can say this (it told the bank's sizes, which
            # check_input could not know before): the key does not fit the bank. The
            # request is refused like any other bad key; its session's episode has no
            # step, and the bank discards it when the session closes.
            self._sidecar.check_input(token=token, head_input=head_input, n_exec=n_exec, executed_actions=executed,
                                      state=state)
            raise ValueError("the query key does not fit the bank (the sidecar's key check)")
        guidance = self._guidance_from(retrieval) if retrieval.guided and self._guidance_on else None
        return retrieval, guidance, (time.monotonic() - start) * 1000.0

    def close(self) -> None:
        """Ends an open episode (flushes its recording); call when the stream ends."""
        if self._in_episode:
            self._end(0, None)

    def reset(self) -> None:
        """openpi's BasePolicy.reset (called before every episode): ends the open episode as
        `close()` does (flushed within the session deadline, no further executed rows: send
        `end_episode` with `traceflow/n_exec` first to record the last chunk's rows), clears
        the per-episode state (so the next `infer` begins a new episode at n_exec 0, guidance
        on), and resets the wrapped policy if it has `reset()`."""
        if self._in_episode:
            self._end(0, None)
        self._in_episode, self._episode_key = False, None
        self._guidance_on = True
        self._queries_in_episode = 0
        self._last_actions = None
        self._lag_state = None
        inner = getattr(self._policy, "reset", None)
        if callable(inner):
            inner()

    # --- internals -------------------------------------------------------------------

    def _control(self, tf: dict, obs: dict) -> dict:
        control = tf["traceflow/control"]
        if control != "end_episode":
            raise ValueError(f"unknown traceflow/control {control!r}; known: 'end_episode'")
        if obs:
            raise ValueError(f"a control message carries no observation, got keys {sorted(obs)}")
        episode = tf.get("traceflow/episode")
        if episode is not None and self._episode_key is not None and str(episode) != self._episode_key:
            raise ValueError(f"end_episode names episode {episode!r}, the open one is {self._episode_key!r}")
        n_exec = int(tf.get("traceflow/n_exec", 0))
        if n_exec < 0:
            raise ValueError(f"traceflow/n_exec must be >= 0, got {n_exec}")
        executed = self._executed_actions(tf, n_exec)  # checked before the episode is touched
        reply = {"episode_id": 0, "ended": True}
        if self._in_episode:
            if executed is None:
                executed = self._returned_rows(n_exec)
            reply["episode_id"], error = self._end(n_exec, executed)
            if error:
                reply["error"] = error
        return {"traceflow": reply}

    def _begin(self, key: Optional[str], tf: dict, obs: dict, guidance: str) -> None:
        if self._in_episode:
            # Inside this query: the previous episode ends within the query's deadline.
            self._end(0, None, deadline_ms=self._sidecar.deadline_ms if self._sidecar is not None else None)
        task = tf.get("traceflow/task", obs.get("prompt", ""))
        if self._sidecar is not None:
            try:
                # Nothing waits on the bank here: the first retrieve opens the session inside
                # its own deadline (unguided if the bank is unreachable), docs/python.md.
                self._sidecar.begin_episode(str(task or ""), open_session=False)
            except Exception as e:  # noqa: BLE001 - the bank being away never stops the policy
                self.last_episode_error = f"begin_episode: {e}"
        self._in_episode, self._episode_key = True, key
        self._lag_state = None  # another episode's state never keys this one
        self._guidance_on = guidance == "on"
        self._queries_in_episode = 0

    def _end(self, n_exec: int, executed, deadline_ms=None) -> tuple:
        """Ends the episode; returns (episode id, "" or the sidecar's error). The episode is
        over either way (a failed flush means steps are missing: the error says so)."""
        episode_id, error = 0, ""
        try:
            if self._sidecar is not None:
                episode_id = int(self._sidecar.episode_id)
                try:
                    self._sidecar.end_episode(n_exec, executed, deadline_ms=deadline_ms)
                except Exception as e:  # noqa: BLE001 - reported in the reply, not a dead connection
                    error = f"end_episode: {e}"
                episode_id = int(self._sidecar.episode_id) or episode_id
        finally:
            self._in_episode, self._episode_key = False, None
            self._last_actions = None
        if error:
            self.last_episode_error = error
        return episode_id, error

    def _n_exec(self, tf: dict, implicit: bool, queries_in_episode: int) -> int:
        if "traceflow/n_exec" in tf:
            n_exec = int(tf["traceflow/n_exec"])
        else:
            n_exec = self._replan_interval if implicit and queries_in_episode > 0 else 0
        if n_exec < 0:
            raise ValueError(f"traceflow/n_exec must be >= 0, got {n_exec}")
        return n_exec

    def _executed_actions(self, tf: dict, n_exec: int):
        if "traceflow/executed_actions" not in tf:
            return None
        executed = np.asarray(tf["traceflow/executed_actions"])
        if executed.dtype == object or executed.dtype.kind not in "fiu":
            raise ValueError("traceflow/executed_actions must be a numeric array")
        executed = np.ascontiguousarray(executed, dtype=np.float32)
        if self._robot_dim is not None and executed.shape != (n_exec, self._robot_dim):
            raise ValueError(f"traceflow/executed_actions must be n_exec × d_robot = {n_exec} × {self._robot_dim}, "
                             f"got {executed.shape}")
        if not np.all(np.isfinite(executed)):
            raise ValueError("traceflow/executed_actions holds NaN/Inf")
        return executed

    def _returned_rows(self, n_exec: int):
        """The first n_exec rows of the actions the last infer returned, when the client does
        not report its executed rows: the bank then records what the client was sent, not the
        loop's final chunk unnormalized again (float32 round-off: up to ~2e-7 apart)."""
        last = self._last_actions
        if self._sidecar is None or last is None or n_exec <= 0 or last.ndim != 2 or n_exec > last.shape[0]:
            return None
        cols = self._robot_dim if self._robot_dim is not None else last.shape[1]
        if last.shape[1] < cols:
            return None
        return np.ascontiguousarray(last[:n_exec, :cols], dtype=np.float32)

    def _robot_state(self, obs: dict):
        """The robot's state for the sidecar (state_fn), or None when the sidecar needs none."""
        if self._sidecar is None or not (self._needs_state or self._explicit_state) or self._state_fn is None:
            return None
        state = self._state_fn(obs)
        return None if state is None else np.ascontiguousarray(np.asarray(state, np.float32).reshape(-1))

    def _key(self, fn: Optional[Callable], obs: dict):
        if fn is None:
            return None
        key = fn(obs)
        return None if key is None else np.ascontiguousarray(np.asarray(key, np.float32).reshape(-1))

    def _guidance_from(self, retrieval):
        from traceflow.torch import TorchGuidance

        return TorchGuidance(self._config, success_windows=retrieval.success_windows,
                             success_log_prior=retrieval.success_log_weights,
                             failure_windows=retrieval.failure_windows, horizon=self._horizon, dim=self._dim,
                             robot_dim=self._robot_dim, device=self._device)

    def _reply(self, retrieval, retrieval_ms: float) -> dict:
        episode_id = int(getattr(self._sidecar, "episode_id", 0)) if self._sidecar is not None else 0
        if retrieval is None:
            return {"episode_id": episode_id, "guided": False, "reason": "no_sidecar", "retrieval_ms": retrieval_ms,
                    "success_windows": 0, "failure_windows": 0, "progress": None}
        guided = bool(retrieval.guided) and self._guidance_on
        if retrieval.guided and not self._guidance_on:
            reason = "guidance_off"  # the episode asked for the base policy (paired A/B runs)
        else:
            reason = str(retrieval.reason)
        progress = retrieval.progress_estimate
        return {"episode_id": episode_id, "guided": guided, "reason": reason,
                "retrieval_ms": float(getattr(retrieval, "retrieval_latency_us", retrieval_ms * 1000.0)) / 1000.0,
                "success_windows": int(retrieval.success_count), "failure_windows": int(retrieval.failure_count),
                "progress": None if progress is None or not math.isfinite(progress) else float(progress)}


def _chain_of(section: Mapping) -> dict:
    """An action_transforms section in one comparable form (an all-false mask is no delta)."""
    mask = [bool(m) for m in section.get("delta_mask", []) or []]
    return {"sign_flip": [float(x) for x in section.get("sign_flip", []) or []],
            "aloha_gripper": sorted(int(c) for c in section.get("aloha_gripper", []) or []),
            "delta_mask": mask if any(mask) else []}


def _device_of(model, policy) -> Any:
    """The model's parameters' device; else openpi's `Policy._pytorch_device` (a string such
    as "cuda:0"), else a `_device`, else CPU."""
    try:
        return next(model.parameters()).device
    except (AttributeError, StopIteration, TypeError):
        pass
    for name in ("_pytorch_device", "_device"):
        device = getattr(policy, name, None)
        if device is not None:
            return device
    return "cpu"
