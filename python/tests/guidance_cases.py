"""Random guidance cases shared by the agreement test and the benchmark.

Each case is a dict: config (GuidanceConfig), H, d, robot_dim, success windows (K+ × H × d),
similarities (K+), failure windows (K− × H × d), a_t, t, v. The generator covers, by
construction: caps active and inactive (‖v‖ scaled from tiny to huge), direct mode, padded
columns (d_robot < d), empty success and/or failure sets, t at and below t_cut, and
responsibilities that are mixed (windows close together, A_t among them) as well as
dominated by one window.
"""

import numpy as np

from traceflow.guidance import GuidanceConfig


def random_case(rng: np.random.Generator, index: int) -> dict:
    h = int(rng.choice([1, 4, 10, 50]))
    d = int(rng.choice([3, 8, 32]))
    robot_dim = d if index % 3 == 0 else int(rng.integers(1, d + 1))
    k_pos = 0 if index % 7 == 1 else int(rng.integers(1, 17))
    k_neg = 0 if index % 5 == 2 else int(rng.integers(1, 9))
    mode = "direct" if index % 4 == 3 else "bounded"
    sigma_pos = float(rng.uniform(0.1, 1.0))
    sigma_neg = float(rng.uniform(0.1, 1.0))
    config = GuidanceConfig(sigma_pos=sigma_pos, sigma_neg=sigma_neg, mode=mode,
                            lambda_max=float(rng.uniform(0.05, 1.0)), beta_neg=float(rng.uniform(0.0, 0.5)),
                            t_cut=float(rng.choice([0.0, 0.3, 0.5])), temperature=float(rng.uniform(0.0, 20.0)))
    # Windows around a common base: the spread sets how mixed the responsibilities are
    # relative to the kernel width over H·d_robot dimensions.
    base = rng.normal(size=(h, d)).astype(np.float32)
    spread = float(rng.choice([0.3, 1.0, 3.0])) * min(sigma_pos, sigma_neg) / np.sqrt(h * robot_dim)
    success = (base + spread * rng.normal(size=(k_pos, h, d))).astype(np.float32)
    failure = (base + spread * rng.normal(size=(k_neg, h, d))).astype(np.float32)
    similarities = rng.uniform(0.2, 1.0, size=k_pos).astype(np.float32)
    a_t = (base + spread * rng.normal(size=(h, d))).astype(np.float32)
    v_scale = float(10.0 ** rng.uniform(-3, 2))   # small ‖v‖: caps bite; large: they do not
    v = (v_scale * rng.normal(size=(h, d))).astype(np.float32)
    t = float(rng.choice([1.0, 0.9, 0.7, 0.5, config.t_cut, 0.2, 0.1])) if index % 6 else float(rng.uniform(0, 1))
    return dict(config=config, H=h, d=d, robot_dim=robot_dim, success=success, similarities=similarities,
                failure=failure, a_t=a_t, t=np.float32(t).item(), v=v)


def cases(count: int, seed: int = 20261217) -> list:
    rng = np.random.default_rng(seed)
    return [random_case(rng, i) for i in range(count)]
