"""openpi's own action transforms, transcribed for the tests of TraceFlow's action map
(guidance/action_transform.h), and the generator of the fixture the C++ test reads.

    /usr/bin/python3 python/tests/openpi_transforms_reference.py   # rewrites the fixture

Transcribed verbatim (numpy) from Physical-Intelligence/openpi at commit
15a9616a00943ada6c20a0f158e3adb39df2ccac:
  src/openpi/transforms.py           Normalize._normalize(_quantile), Unnormalize._unnormalize(_quantile),
                                     DeltaActions, AbsoluteActions, PadStatesAndActions, pad_to_dim,
                                     make_bool_mask
  src/openpi/policies/aloha_policy.py _joint_flip_mask, _normalize, _unnormalize, _gripper_to_angular,
                                     _gripper_from_angular, _gripper_from_angular_inv, _decode_state,
                                     _encode_actions, _encode_actions_inv, and the state / action parts
                                     of AlohaInputs / AlohaOutputs (images left out)
  src/openpi/policies/droid_policy.py the state / action parts of DroidInputs / DroidOutputs
  src/openpi/policies/libero_policy.py the state / action parts of LiberoInputs / LiberoOutputs
  src/openpi/training/config.py      each family's data_transforms (LeRobotAlohaDataConfig,
                                     RLDSDroidDataConfig with JOINT_POSITION, LeRobotLiberoDataConfig
                                     with extra_delta_transform=True), Group.push's order
  src/openpi/policies/policy_config.py the pipeline's order: data_transforms.inputs → Normalize →
                                     model_transforms.inputs; model_transforms.outputs → Unnormalize →
                                     data_transforms.outputs
  src/openpi/policies/policy.py      Policy.infer: outputs = {"state": inputs["state"], "actions": ...}

The transcribed functions are Copyright 2024 Physical Intelligence, licensed under the Apache
License, Version 2.0 (http://www.apache.org/licenses/LICENSE-2.0); they are reproduced here,
unmodified except for what is noted at each, for testing. Distributed on an "AS IS" BASIS,
WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND.
"""

import dataclasses
import json
import os
from typing import Sequence

import numpy as np

OPENPI_COMMIT = "15a9616a00943ada6c20a0f158e3adb39df2ccac"
FIXTURE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "tests", "guidance", "data",
                       "openpi_action_transforms.json")


# ---- src/openpi/transforms.py --------------------------------------------------------------

@dataclasses.dataclass
class NormStats:  # openpi.shared.normalize.NormStats (a pydantic-free stand-in: the same four fields)
    mean: np.ndarray
    std: np.ndarray
    q01: np.ndarray = None
    q99: np.ndarray = None


def pad_to_dim(x: np.ndarray, target_dim: int, axis: int = -1, value: float = 0.0) -> np.ndarray:
    """Pad an array to the target dimension with zeros along the specified axis."""
    current_dim = x.shape[axis]
    if current_dim < target_dim:
        pad_width = [(0, 0)] * len(x.shape)
        pad_width[axis] = (0, target_dim - current_dim)
        return np.pad(x, pad_width, constant_values=value)
    return x


def make_bool_mask(*dims: int) -> tuple:
    result = []
    for dim in dims:
        if dim > 0:
            result.extend([True] * (dim))
        else:
            result.extend([False] * (-dim))
    return tuple(result)


class Normalize:
    def __init__(self, norm_stats, use_quantiles=False):
        self.norm_stats, self.use_quantiles = norm_stats, use_quantiles

    def __call__(self, data):
        # apply_tree(data, norm_stats, fn, strict=False): each key of norm_stats present in data.
        fn = self._normalize_quantile if self.use_quantiles else self._normalize
        return {k: (fn(v, self.norm_stats[k]) if k in self.norm_stats else v) for k, v in data.items()}

    def _normalize(self, x, stats: NormStats):
        mean, std = stats.mean[..., : x.shape[-1]], stats.std[..., : x.shape[-1]]
        return (x - mean) / (std + 1e-6)

    def _normalize_quantile(self, x, stats: NormStats):
        assert stats.q01 is not None
        assert stats.q99 is not None
        q01, q99 = stats.q01[..., : x.shape[-1]], stats.q99[..., : x.shape[-1]]
        return (x - q01) / (q99 - q01 + 1e-6) * 2.0 - 1.0


class Unnormalize:
    def __init__(self, norm_stats, use_quantiles=False):
        self.norm_stats, self.use_quantiles = norm_stats, use_quantiles

    def __call__(self, data):
        # apply_tree(..., strict=True): every key of norm_stats must be in data.
        assert set(self.norm_stats) <= set(data)
        fn = self._unnormalize_quantile if self.use_quantiles else self._unnormalize
        return {k: (fn(v, self.norm_stats[k]) if k in self.norm_stats else v) for k, v in data.items()}

    def _unnormalize(self, x, stats: NormStats):
        mean = pad_to_dim(stats.mean, x.shape[-1], axis=-1, value=0.0)
        std = pad_to_dim(stats.std, x.shape[-1], axis=-1, value=1.0)
        return x * (std + 1e-6) + mean

    def _unnormalize_quantile(self, x, stats: NormStats):
        assert stats.q01 is not None
        assert stats.q99 is not None
        q01, q99 = stats.q01, stats.q99
        if (dim := q01.shape[-1]) < x.shape[-1]:
            return np.concatenate([(x[..., :dim] + 1.0) / 2.0 * (q99 - q01 + 1e-6) + q01, x[..., dim:]], axis=-1)
        return (x + 1.0) / 2.0 * (q99 - q01 + 1e-6) + q01


class DeltaActions:
    def __init__(self, mask: Sequence[bool]):
        self.mask = mask

    def __call__(self, data):
        if "actions" not in data or self.mask is None:
            return data

        state, actions = data["state"], data["actions"]
        mask = np.asarray(self.mask)
        dims = mask.shape[-1]
        actions[..., :dims] -= np.expand_dims(np.where(mask, state[..., :dims], 0), axis=-2)
        data["actions"] = actions

        return data


class AbsoluteActions:
    def __init__(self, mask: Sequence[bool]):
        self.mask = mask

    def __call__(self, data):
        if "actions" not in data or self.mask is None:
            return data

        state, actions = data["state"], data["actions"]
        mask = np.asarray(self.mask)
        dims = mask.shape[-1]
        actions[..., :dims] += np.expand_dims(np.where(mask, state[..., :dims], 0), axis=-2)
        data["actions"] = actions

        return data


class PadStatesAndActions:
    def __init__(self, model_action_dim):
        self.model_action_dim = model_action_dim

    def __call__(self, data):
        data["state"] = pad_to_dim(data["state"], self.model_action_dim, axis=-1)
        if "actions" in data:
            data["actions"] = pad_to_dim(data["actions"], self.model_action_dim, axis=-1)
        return data


# ---- src/openpi/policies/aloha_policy.py ---------------------------------------------------

def _joint_flip_mask() -> np.ndarray:
    """Used to convert between aloha and pi joint angles."""
    return np.array([1, -1, -1, 1, 1, 1, 1, 1, -1, -1, 1, 1, 1, 1])


def _normalize(x, min_val, max_val):
    return (x - min_val) / (max_val - min_val)


def _unnormalize(x, min_val, max_val):
    return x * (max_val - min_val) + min_val


def _gripper_to_angular(value):
    value = _unnormalize(value, min_val=0.01844, max_val=0.05800)

    def linear_to_radian(linear_position, arm_length, horn_radius):
        value = (horn_radius**2 + linear_position**2 - arm_length**2) / (2 * horn_radius * linear_position)
        return np.arcsin(np.clip(value, -1.0, 1.0))

    value = linear_to_radian(value, arm_length=0.036, horn_radius=0.022)
    return _normalize(value, min_val=0.5476, max_val=1.6296)


def _gripper_from_angular(value):
    value = value + 0.5476
    return _normalize(value, min_val=-0.6213, max_val=1.4910)


def _gripper_from_angular_inv(value):
    value = _unnormalize(value, min_val=-0.6213, max_val=1.4910)
    return value - 0.5476


def _decode_state(state: np.ndarray, *, adapt_to_pi: bool = False) -> np.ndarray:
    if adapt_to_pi:
        state = _joint_flip_mask() * state
        state[[6, 13]] = _gripper_to_angular(state[[6, 13]])
    return state


def _encode_actions(actions: np.ndarray, *, adapt_to_pi: bool = False) -> np.ndarray:
    if adapt_to_pi:
        actions = _joint_flip_mask() * actions
        actions[:, [6, 13]] = _gripper_from_angular(actions[:, [6, 13]])
    return actions


def _encode_actions_inv(actions: np.ndarray, *, adapt_to_pi: bool = False) -> np.ndarray:
    if adapt_to_pi:
        actions = _joint_flip_mask() * actions
        actions[:, [6, 13]] = _gripper_from_angular_inv(actions[:, [6, 13]])
    return actions


class AlohaInputs:  # the state and action parts of AlohaInputs.__call__ (images left out)
    def __init__(self, adapt_to_pi=True):
        self.adapt_to_pi = adapt_to_pi

    def __call__(self, data):
        state = _decode_state(np.asarray(data["state"]), adapt_to_pi=self.adapt_to_pi)  # _decode_aloha
        inputs = {"state": state}
        if "actions" in data:
            actions = np.asarray(data["actions"])
            actions = _encode_actions_inv(actions, adapt_to_pi=self.adapt_to_pi)
            inputs["actions"] = actions
        return inputs


class AlohaOutputs:
    def __init__(self, adapt_to_pi=True):
        self.adapt_to_pi = adapt_to_pi

    def __call__(self, data):
        actions = np.asarray(data["actions"][:, :14])
        return {"actions": _encode_actions(actions, adapt_to_pi=self.adapt_to_pi)}


# ---- src/openpi/policies/droid_policy.py, libero_policy.py ---------------------------------

class DroidInputs:  # the state and action parts (images, model_type left out)
    def __call__(self, data):
        gripper_pos = np.asarray(data["observation/gripper_position"])
        if gripper_pos.ndim == 0:
            gripper_pos = gripper_pos[np.newaxis]
        state = np.concatenate([data["observation/joint_position"], gripper_pos])
        inputs = {"state": state}
        if "actions" in data:
            inputs["actions"] = np.asarray(data["actions"])
        return inputs


class DroidOutputs:
    def __call__(self, data):
        return {"actions": np.asarray(data["actions"][..., :8])}


class LiberoInputs:  # the state and action parts
    def __call__(self, data):
        inputs = {"state": data["observation/state"]}
        if "actions" in data:
            inputs["actions"] = data["actions"]
        return inputs


class LiberoOutputs:
    def __call__(self, data):
        return {"actions": np.asarray(data["actions"][..., :7])}


# ---- src/openpi/training/config.py: each family's data transforms (inputs, outputs) ---------

def data_transforms(family):
    """(inputs, outputs) as the family's DataConfigFactory.create builds them (Group.push:
    inputs appended at the end, outputs prepended)."""
    if family == "aloha":  # LeRobotAlohaDataConfig(use_delta_joint_actions=True, adapt_to_pi=True)
        inputs, outputs = [AlohaInputs(adapt_to_pi=True)], [AlohaOutputs(adapt_to_pi=True)]
        mask = make_bool_mask(6, -1, 6, -1)
    elif family == "droid_joint":  # RLDSDroidDataConfig(action_space=JOINT_POSITION)
        inputs, outputs = [DroidInputs()], [DroidOutputs()]
        mask = make_bool_mask(7, -1)
    elif family == "libero":  # LeRobotLiberoDataConfig(extra_delta_transform=True)
        inputs, outputs = [LiberoInputs()], [LiberoOutputs()]
        mask = make_bool_mask(6, -1)
    else:
        raise ValueError(family)
    return [*inputs, DeltaActions(mask)], [AbsoluteActions(mask), *outputs]


def compose(transforms, data):
    for t in transforms:
        data = t(data)
    return data


def input_pipeline(family, obs, norm_stats, use_quantiles, model_action_dim):
    """policy_config.create_trained_policy's input transforms (prompt, image and tokenizer
    transforms left out): data_transforms.inputs → Normalize → PadStatesAndActions."""
    inputs, _ = data_transforms(family)
    return compose([*inputs, Normalize(norm_stats, use_quantiles), PadStatesAndActions(model_action_dim)], dict(obs))


def output_pipeline(family, obs, model_actions, norm_stats, use_quantiles, model_action_dim):
    """Policy.infer: the observation through the input transforms, then
    {"state": inputs["state"], "actions": model output} through Unnormalize → data_transforms.outputs."""
    inputs = input_pipeline(family, obs, norm_stats, use_quantiles, model_action_dim)
    _, outputs = data_transforms(family)
    out = {"state": inputs["state"], "actions": np.array(model_actions)}
    return compose([Unnormalize(norm_stats, use_quantiles), *outputs], out)["actions"]


# ---- the fixture ----------------------------------------------------------------------------

# The families: the stock config each stands for, its normalization (create_base_config:
# quantile unless the model is pi0), d_robot, the state's observation keys.
FAMILIES = {
    "aloha": {"openpi_config": "pi0_aloha", "normalization": "zscore", "robot_dim": 14, "state_dim": 14},
    "droid_joint": {"openpi_config": "pi05_full_droid_finetune", "normalization": "quantile", "robot_dim": 8,
                    "state_dim": 8},
    "libero": {"openpi_config": "pi0_libero", "normalization": "zscore", "robot_dim": 7, "state_dim": 8},
}
MODEL_DIM = 32  # openpi's model action_dim
ROWS = 4        # rows per case (a chunk's first rows; the map is per row)


def obs_of(family, state):
    """The observation keys the family's Inputs read the state from."""
    if family == "aloha":
        return {"state": state}
    if family == "droid_joint":
        return {"observation/joint_position": state[:7], "observation/gripper_position": state[7:8]}
    return {"observation/state": state}


def f32(x):
    return np.asarray(x, np.float32).astype(np.float64)


def make_case(family, seed):
    spec = FAMILIES[family]
    rng = np.random.default_rng(seed)
    dr, ds = spec["robot_dim"], spec["state_dim"]
    state = f32(rng.uniform(-1.0, 1.0, ds))
    robot = f32(state[:dr] + 0.2 * rng.standard_normal((ROWS, dr)))  # absolute, near the state
    if family == "aloha":  # grippers in ALOHA's normalized [0, 1] convention
        state[[6, 13]] = f32(rng.uniform(0.2, 0.9, 2))
        robot[:, [6, 13]] = f32(rng.uniform(0.0, 1.0, (ROWS, 2)))
    def stats(n):
        mean = f32(0.3 * rng.standard_normal(n))
        std = f32(rng.uniform(0.2, 1.0, n))
        return NormStats(mean=mean, std=std, q01=f32(mean - 2 * std), q99=f32(mean + 2 * std))
    norm_stats = {"state": stats(ds), "actions": stats(dr)}
    quantile = spec["normalization"] == "quantile"
    obs = obs_of(family, state.copy())
    model = input_pipeline(family, {**obs, "actions": robot.copy()}, norm_stats, quantile, MODEL_DIM)["actions"]
    chunk = f32(rng.standard_normal((ROWS, MODEL_DIM)))  # a chunk the flow sampled (float32)
    back = output_pipeline(family, obs_of(family, state.copy()), chunk.astype(np.float32), norm_stats, quantile,
                           MODEL_DIM)
    as_json = lambda s: {"mean": s.mean.tolist(), "std": s.std.tolist(), "q01": s.q01.tolist(), "q99": s.q99.tolist()}
    return {"family": family, "openpi_config": spec["openpi_config"], "normalization": spec["normalization"],
            "dim": MODEL_DIM, "robot_dim": dr,
            "norm_stats": {"norm_stats": {k: as_json(v) for k, v in norm_stats.items()}},
            "state": state.tolist(), "robot_actions": robot.tolist(), "model_actions": np.asarray(model).tolist(),
            "model_chunk": chunk.tolist(), "robot_from_chunk": np.asarray(back).tolist()}


def generate():
    return {"_comment": "Generated by python/tests/openpi_transforms_reference.py from openpi's own transform "
                        "definitions (openpi " + OPENPI_COMMIT + "); do not edit by hand.",
            "openpi_commit": OPENPI_COMMIT,
            "cases": [make_case(f, 100 + i) for i, f in enumerate(FAMILIES)],
            "aloha_gripper": gripper_maps()}


def gripper_maps():
    """ALOHA's three gripper formulas at a few points (float64), for the C++ test."""
    x = np.array([0.0, 0.1, 0.25, 0.5, 0.75, 0.9, 1.0, 1.3])
    return {"x": x.tolist(), "to_angular": _gripper_to_angular(x.copy()).tolist(),
            "from_angular": _gripper_from_angular(x.copy()).tolist(),
            "from_angular_inv": _gripper_from_angular_inv(x.copy()).tolist()}


if __name__ == "__main__":
    with open(FIXTURE, "w") as f:
        json.dump(generate(), f, indent=1)
        f.write("\n")
    print(f"wrote {os.path.normpath(FIXTURE)}")
