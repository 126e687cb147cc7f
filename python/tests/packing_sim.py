"""The ordered-packing mock in Python, for the paired evaluation through the Python path
(test_packing_eval.py): a transcription of sim/packing_mock/{random.h, packing_task.cc,
vlm_features.cc} and of the expert in packing_policy.cc, with the same random streams
(SplitMix64, Box-Muller) and the same double/float32 roundings, so that a seed gives the
layouts, expert demonstrations, VLM states, head weights and flow noise of the C++
evaluator (client/eval/evaluation.cc). The base policy's mixture is traceflow.mock's
packing_mixture. Test support only: the C++ files stay the reference (docs/mock-policy.md).
"""

import math

import numpy as np

from traceflow.mock import PackingConfig, plan_carry

_M = (1 << 64) - 1
_GOLDEN = 0x9E3779B97F4A7C15
F32 = np.float32

LAYOUT_STREAM, NOISE_STREAM, OBS_STREAM, DEMO_STREAM = 1, 2, 3, 4


def mix64(x):
    x = (x + _GOLDEN) & _M
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _M
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _M
    return x ^ (x >> 31)


def derive_seed(*parts):
    h = 0x6A09E667F3BCC909
    for p in parts:
        h = mix64(h ^ mix64(p & _M))
    return h


class Rng:
    def __init__(self, seed):
        self.state = mix64(seed & _M)
        self.spare = None

    def next(self):
        self.state = (self.state + _GOLDEN) & _M
        z = self.state
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _M
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _M
        return z ^ (z >> 31)

    def uniform(self, lo=None, hi=None):
        u = (self.next() >> 11) * 2.0 ** -53
        return u if lo is None else lo + (hi - lo) * u

    def uniform_int(self, n):
        return int(self.uniform() * n)

    def normal(self):
        if self.spare is not None:
            s, self.spare = self.spare, None
            return s
        u1 = self.uniform()
        while u1 <= 0.0:
            u1 = self.uniform()
        u2 = self.uniform()
        r = math.sqrt(-2.0 * math.log(u1))
        self.spare = r * math.sin(2.0 * math.pi * u2)
        return r * math.cos(2.0 * math.pi * u2)


class Task:
    """PackingTaskConfig's defaults."""
    horizon, n_exec, max_steps, max_speed = 10, 5, 120, 0.05
    slot_radius, slot_angles_deg = 0.5, (50.0, 90.0, 130.0)
    slot_jitter, box_jitter, start_jitter = 0.03, 0.03, 0.02
    grasp_radius, box_radius = 0.04, 0.08


def make_layout(seed):
    rng = Rng(derive_seed(seed, 0x1A7))
    t = Task
    nominal = (0.0, -0.25)
    box = (nominal[0] + rng.uniform(-t.box_jitter, t.box_jitter), nominal[1] + rng.uniform(-t.box_jitter, t.box_jitter))
    slot = [0, 1, 2]
    for i in (2, 1):
        j = rng.uniform_int(i + 1)
        slot[i], slot[j] = slot[j], slot[i]
    fruit = []
    for f in range(3):
        angle = t.slot_angles_deg[2 - slot[f]] * math.pi / 180.0
        x = nominal[0] + t.slot_radius * math.cos(angle) + rng.uniform(-t.slot_jitter, t.slot_jitter)
        y = nominal[1] + t.slot_radius * math.sin(angle) + rng.uniform(-t.slot_jitter, t.slot_jitter)
        fruit.append((x, y))
    start = (box[0] + rng.uniform(-t.start_jitter, t.start_jitter), box[1] + rng.uniform(-t.start_jitter, t.start_jitter))
    return {"box": box, "fruit": fruit, "start": start}


class Env:
    def __init__(self, layout):
        self.box = layout["box"]
        self.ee = layout["start"]
        self.fruit = list(layout["fruit"])
        self.gripper, self.held, self.in_box, self.packed = 0.0, -1, [False] * 3, []
        self.last_move, self.steps = (0.0, 0.0), 0

    def observe(self):
        return {"ee": self.ee, "gripper": self.gripper, "held": self.held, "fruit": list(self.fruit),
                "in_box": list(self.in_box), "box": self.box, "last_move": self.last_move, "step": self.steps}

    def done(self):
        return self.steps >= Task.max_steps or all(self.in_box)

    def step(self, action):
        v = Task.max_speed
        move = (min(max(float(action[0]), -v), v), min(max(float(action[1]), -v), v))
        self.ee = (min(max(self.ee[0] + move[0], -1.0), 1.0), min(max(self.ee[1] + move[1], -1.0), 1.0))
        self.last_move = move
        self.gripper = min(max(float(action[2]), 0.0), 1.0)
        closed = self.gripper > 0.5
        if self.held >= 0:
            self.fruit[self.held] = self.ee
            if not closed:
                if math.hypot(self.ee[0] - self.box[0], self.ee[1] - self.box[1]) <= Task.box_radius:
                    self.in_box[self.held] = True
                    self.fruit[self.held] = self.box
                    self.packed.append(self.held)
                self.held = -1
        elif closed:
            best, best_d = -1, Task.grasp_radius
            for f in range(3):
                d = math.hypot(self.ee[0] - self.fruit[f][0], self.ee[1] - self.fruit[f][1])
                if not self.in_box[f] and d <= best_d:
                    best, best_d = f, d
            if best >= 0:
                self.held = best
                self.fruit[best] = self.ee
        self.steps += 1

    def outcome(self):
        in_order = all(p == i for i, p in enumerate(self.packed))
        return {"success": in_order and len(self.packed) == 3, "wrong_sequence": not in_order,
                "stages": len(self.packed)}


class Encoder:
    """VlmStateEncoder with VlmFeatureConfig's defaults."""
    state_dim, obs_noise = 256, 0.05

    def __init__(self, projection_seed=17):
        rng = Rng(derive_seed(projection_seed, 0x9E0))
        scale = 1.0 / math.sqrt(self.state_dim)
        self.projection = [[float(F32(scale * rng.normal())) for _ in range(30)] for _ in range(self.state_dim)]

    @staticmethod
    def features(obs):
        out = []

        def angle(theta, w):
            out.extend([float(F32(w * math.cos(theta))), float(F32(w * math.sin(theta)))])

        def flag(on, w):
            angle(math.pi / 2.0 if on else 0.0, w)

        s2 = math.sqrt(2.0)
        angle(3.0 * obs["ee"][0], 1.0 / s2)
        angle(3.0 * obs["ee"][1], 1.0 / s2)
        flag(obs["gripper"] > 0.5, 0.5)
        for i in range(3):
            angle(2.0 * obs["fruit"][i][0], 1.5 / s2)
            angle(2.0 * obs["fruit"][i][1], 1.5 / s2)
            flag(obs["in_box"][i], 1.0)
            flag(obs["held"] == i, 1.0)
        return out

    def encode(self, obs, noise_seed):
        f = self.features(obs)
        rng = Rng(noise_seed)
        noise = self.obs_noise / math.sqrt(self.state_dim)
        state = np.empty(self.state_dim, np.float32)
        for r, row in enumerate(self.projection):
            acc = 0.0
            for a, b in zip(row, f):
                acc += a * b
            state[r] = F32(acc + noise * rng.normal())
        return state


def run_expert(layout, encoder, seed, action_noise=0.1):
    """RunExpert: (states L × 256, actions L × 3, gripper L, success)."""
    env = Env(layout)
    rng = Rng(derive_seed(seed, 0xE7))
    cfg = PackingConfig()
    states, actions = [], []
    v = Task.max_speed
    while not env.done():
        obs = env.observe()
        state = encoder.encode(obs, derive_seed(seed, 0x0B5, obs["step"]))
        if obs["held"] >= 0:
            plan = plan_carry(cfg, obs["ee"], obs["box"], 1.0, 0.0)
        else:
            nxt = next(f for f in range(3) if not obs["in_box"][f])
            plan = plan_carry(cfg, obs["ee"], obs["fruit"][nxt], 0.0, 1.0)
        dx = float(F32(min(max(float(plan[0, 0]) + action_noise * v * rng.normal(), -v), v)))
        dy = float(F32(min(max(float(plan[0, 1]) + action_noise * v * rng.normal(), -v), v)))
        action = np.array([dx, dy, plan[0, 2]], np.float32)
        env.step(action)
        states.append(state)
        actions.append(action)
    return np.stack(states), np.stack(actions), np.stack(actions)[:, 2].copy(), env.outcome()["success"]


def random_head_tensors(in_dim=256, hidden=256, out=128, seed=29, gain=1.0):
    """WriteRandomHead's weights: {name: float32 array}."""
    rng = Rng(derive_seed(seed, 0x4EAD))
    tensors = {}
    for name, o, i in (("fc1", hidden, in_dim), ("fc2", hidden, hidden), ("fc3", out, hidden)):
        scale = gain / math.sqrt(i)
        tensors[name + ".weight"] = np.array([scale * rng.normal() for _ in range(o * i)], np.float32).reshape(o, i)
        tensors[name + ".bias"] = np.zeros(o, np.float32)
    return tensors


def flow_noise(seed, episode, query, size=30):
    rng = Rng(derive_seed(seed, NOISE_STREAM, episode, query))
    return np.array([rng.normal() for _ in range(size)], np.float32)
