"""traceflow.packing: the packing task's mock policy over the observation keys the robot
bridge sends (docs/python.md, docs/bridge.md), for ``python3 -m traceflow.serve --policy packing``.

The bridge's simulated packing scene (client/bridge/packing_scene.h) sends the keys the C++
``traceflow-policy-server``'s packing mock reads (docs/policy-server.md, "The packing mock's
observation"):

    observation/ee [2], observation/gripper [1], observation/held int (-1 none),
    observation/fruit [3, 2], observation/in_box [3], observation/box [2],
    observation/last_move [2], observation/step int, prompt str

PackingPolicy turns them into the packing base policy's mixture (traceflow.mock.packing_mixture,
the Python mirror of sim/packing_mock/packing_policy.cc) and samples it with the torch
mixture mock (MockPolicy, z-score normalization mean [0, 0, 0.5], std [max_speed, max_speed,
0.5]). When every fruit is packed it holds still with the gripper open, as the C++ mock does.
Images (keys containing "image", as openpi's clients send them) are checked: uint8
[H, W, 3]; ``last_images`` keeps what the last request carried (key -> (shape, dtype)).

The retrieval key (``head_input``): ``observation/state`` when the client sends one;
otherwise the packing mock's VLM state of the observation, made by the C++ encoder
(traceflow._core.PackingVlmEncoder: sim/packing_mock/vlm_features.h, 256 floats, projection
seed 17) — the head input the C++ policy server's packing mock and the bridge's local trace
files use, so the bridge's episodes run guided behind ``traceflow.serve --policy packing``.
The state is noise-free by default (``state_noise=0``, as the bridge's trace files; the C++
server adds N(0, 0.05) per query); with ``state_noise > 0`` each call draws fresh noise from
a per-policy counter. Non-finite values are a ValueError naming the key.
"""

from __future__ import annotations

import math
from typing import Mapping, Optional

import numpy as np

from traceflow import _core
from traceflow.mock import MixtureFlowModel, MockPolicy, PackingConfig, packing_mixture

__all__ = ["OBSERVATION_SHAPES", "PackingPolicy", "packing_observation", "make_policy"]

# key -> shape (None: an integer scalar)
OBSERVATION_SHAPES = {
    "observation/ee": (2,),
    "observation/gripper": (1,),
    "observation/held": None,
    "observation/fruit": (3, 2),
    "observation/in_box": (3,),
    "observation/box": (2,),
    "observation/last_move": (2,),
    "observation/step": None,
}


def _array(obs: Mapping, key: str, shape) -> np.ndarray:
    if key not in obs:
        raise ValueError(f"observation key {key!r} is missing (the packing policy reads {sorted(OBSERVATION_SHAPES)})")
    value = np.asarray(obs[key], dtype=np.float64)
    if value.size != math.prod(shape):
        raise ValueError(f"observation key {key!r} has shape {value.shape}, expected {shape}")
    if not np.all(np.isfinite(value)):
        raise ValueError(f"observation key {key!r} holds NaN or Inf")
    return value.reshape(shape)


def _int(obs: Mapping, key: str) -> int:
    if key not in obs:
        raise ValueError(f"observation key {key!r} is missing")
    value = np.asarray(obs[key]).reshape(-1)
    if value.size != 1 or not np.all(np.isfinite(value.astype(np.float64))):
        raise ValueError(f"observation key {key!r} must be one finite integer")
    return int(value[0])


def packing_observation(obs: Mapping) -> dict:
    """The bridge's observation map -> packing_mixture's fields (ee, held, fruit, in_box, box,
    last_move, gripper, step)."""
    out = {}
    for key, shape in OBSERVATION_SHAPES.items():
        name = key.split("/", 1)[1]
        out[name] = _int(obs, key) if shape is None else _array(obs, key, shape)
    out["in_box"] = [bool(v > 0.5) for v in out["in_box"]]
    if out["held"] < -1 or out["held"] > 2:
        raise ValueError(f"observation/held must be -1, 0, 1 or 2, got {out['held']}")
    return out


def _check_images(obs: Mapping) -> dict:
    images = {}
    for key, value in obs.items():
        if "image" not in key:
            continue
        array = np.asarray(value)
        if array.dtype != np.uint8 or array.ndim != 3 or array.shape[2] != 3:
            raise ValueError(f"image {key!r} must be uint8 [H, W, 3] (openpi's clients), got {array.dtype} "
                             f"{list(array.shape)}")
        images[key] = (tuple(int(s) for s in array.shape), array.dtype.str)
    return images


class PackingPolicy:
    """openpi's Policy interface: infer(obs) -> {"actions": H x 3 robot units (dx, dy, gripper),
    "policy_timing"}; metadata; head_input(obs); ``_model`` (the torch module whose
    denoise_step TraceFlow guides)."""

    def __init__(self, config: PackingConfig = PackingConfig(), seed: int = 0, device: str = "cpu",
                 state_noise: float = 0.0):
        self.config = config
        self._inner = MockPolicy(MixtureFlowModel(config.horizon, 3), robot_dim=3, norm_mean=config.norm_mean,
                                 norm_std=config.norm_std, seed=seed, device=device)
        self._model = self._inner._model
        self.robot_dim = 3
        self.last_images: dict = {}
        # The mock VLM state's encoder (the C++ one: same projection, same features).
        self._encoder = _core.PackingVlmEncoder(obs_noise=float(state_noise))
        self._noise_seed = (int(seed) & 0xFFFFFFFF) << 32
        self._encodes = 0

    @property
    def metadata(self) -> dict:
        return {"policy": "packing-mock-py", "action_horizon": self.config.horizon, "action_dim": 3}

    @property
    def head_input_dim(self) -> int:
        return self._encoder.state_dim

    def head_input(self, obs: Mapping) -> Optional[np.ndarray]:
        """The query's head input: ``observation/state`` if sent, else the mock VLM state of the
        packing observation (float32 [256]). A malformed observation is a ValueError."""
        if isinstance(obs, Mapping) and "observation/state" in obs:
            return self._inner.head_input(obs)
        packing = packing_observation(obs)
        self._encodes += 1
        return self._encoder.encode(packing["ee"], float(packing["gripper"][0]), packing["held"], packing["fruit"],
                                    np.asarray(packing["in_box"], np.float32), packing["box"],
                                    packing["last_move"], max(0, packing["step"]),
                                    noise_seed=self._noise_seed + self._encodes)

    def infer(self, obs: Mapping) -> dict:
        self.last_images = _check_images(obs)
        packing = packing_observation(obs)
        if all(packing["in_box"]):
            # Done: hold still, gripper open (the C++ mock's answer). The sampler still runs
            # (TraceFlowPolicy checks that the model's loop was used) on a one-mode mixture.
            still = dict(packing, held=0, box=packing["ee"])
        else:
            still = None
        mixture = packing_mixture(self.config, still if still is not None else packing)
        request = dict(obs)
        request["mock/mixture"] = mixture
        out = self._inner.infer(request)
        if still is not None:
            out["actions"] = np.zeros_like(out["actions"])
        return out


def make_policy() -> PackingPolicy:
    """For ``traceflow.serve --policy traceflow.packing:make_policy`` (or ``--policy packing``)."""
    return PackingPolicy()
