"""The guided torch mock, through the wrapped denoise_step (openpi's loop), gives the same
chunk as the C++ sidecar's Query (the C++ EulerSampler and GuidanceField around the same
mixture velocity) for the same noise and the same retrieved windows: within 1e-4.

A stateless sidecar (no session, whole bank, nothing recorded) makes retrieval a pure
function of the head input, so `retrieve` (for the torch path) and `query` (the C++ path)
see the same windows; the test also checks that they did (counts, guided on both).
"""

import numpy as np
import pytest
import torch

import traceflow
from traceflow.integrations import guide_openpi_model
from traceflow.mock import Mixture, MixtureFlowModel, mixture_velocity
from traceflow.torch import TorchGuidance

from serving_support import HORIZON, ROBOT_DIM, make_bank, trace_actions, trace_states, write_head


@pytest.fixture
def sidecar(server, client, tmp_path):
    head = str(tmp_path / "head.safetensors")
    write_head(head)
    make_bank(client, "equiv", head)
    config = {"endpoint": server.endpoint, "bank": "equiv", "task": "pack", "deadline_ms": 2000,
              "use_session": False, "record": False, "scope": "whole_bank",
              "chunk": {"horizon": HORIZON, "dim": ROBOT_DIM, "robot_dim": ROBOT_DIM},
              "guidance": {"lambda_max": 0.6, "sigma_pos": 0.5, "sigma_neg": 0.5, "c_pos": 0.5, "c_total": 0.5},
              "normalizer": {"kind": "identity"}}
    return traceflow.Sidecar.from_json(config)


@pytest.mark.parametrize("query_step", [0, 6, 14])
def test_torch_mock_through_denoise_step_equals_cpp_query(sidecar, query_step):
    rng = np.random.default_rng(query_step)
    # Three modes: two near round-0 traces' actions, one elsewhere; the windows pull toward them.
    means = np.stack([trace_actions(0)[:HORIZON] + 0.2, trace_actions(2)[:HORIZON] - 0.2,
                      rng.normal(size=(HORIZON, ROBOT_DIM))]).astype(np.float32)
    mixture = Mixture(means, [1.0, 1.0, 1.0], 0.05)
    prefix = mixture.as_prefix(1, "cpu")
    head_input = trace_states(0, [query_step])[0]
    noise = rng.normal(size=(HORIZON, ROBOT_DIM)).astype(np.float32)

    def velocity(a_t, t):
        return mixture_velocity(torch.from_numpy(np.asarray(a_t, np.float32))[None], torch.tensor([t]),
                                prefix)[0].numpy()

    chunk_cpp, diag = sidecar.query(velocity, noise, head_input=head_input)
    result = sidecar.retrieve(head_input=head_input)
    assert diag["guided"] and result.guided, (diag, result.reason)
    assert diag["success_count"] == result.success_count == 3

    model = MixtureFlowModel(HORIZON, ROBOT_DIM, mixture)
    hook = guide_openpi_model(model)
    guidance = TorchGuidance(sidecar.guidance_config, success_windows=result.success_windows,
                             success_log_prior=result.success_log_weights, failure_windows=result.failure_windows,
                             robot_dim=ROBOT_DIM)
    with hook.installed(guidance):
        chunk_torch = model.sample_actions("cpu", {}, noise=torch.from_numpy(noise)[None])[0].numpy()
    with hook.installed(None):
        unguided = model.sample_actions("cpu", {}, noise=torch.from_numpy(noise)[None])[0].numpy()

    print(f"max |torch - C++| = {np.abs(chunk_torch - chunk_cpp).max():.2e}, guidance moved the chunk by {np.abs(chunk_cpp - unguided).max():.3f}")
    assert np.abs(chunk_torch - chunk_cpp).max() <= 1e-4 * max(1.0, np.abs(chunk_cpp).max())
    assert np.abs(chunk_cpp - unguided).max() > 1e-2, "guidance must matter for the comparison to mean anything"
