"""The retrieval head of SPEC §8 (torch side of bank/retrieval_head.h, docs/retrieval-head.md):
Linear(in, hidden) -> GELU -> Linear(hidden, hidden) -> GELU -> Linear(hidden, out) -> L2 norm.
Tensor names fc1..fc3 (PyTorch nn.Linear layout), metadata traceflow.arch = mlp3."""
import json

import torch
from torch import nn

import flow_model
import safetensors_io


class Head(nn.Module):
    def __init__(self, in_dim, hidden_dim=256, out_dim=64):
        super().__init__()
        self.fc1 = nn.Linear(in_dim, hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, hidden_dim)
        self.fc3 = nn.Linear(hidden_dim, out_dim)
        self.act = nn.GELU()

    def forward(self, x, fast=False):
        """fast: the Linear layers run as 1x1 convolutions (training; same math)."""
        lin = lambda h, layer: flow_model.linear(h, layer, fast)  # noqa: E731
        y = lin(self.act(lin(self.act(lin(x, self.fc1)), self.fc2)), self.fc3)
        return y / y.norm(dim=-1, keepdim=True).clamp_min(1e-12)

    @classmethod
    def random(cls, in_dim, hidden_dim, out_dim, seed, gain=1.0):
        """The random-head ablation: weights N(0, gain²/fan_in), zero biases (as mock::WriteRandomHead)."""
        head = cls(in_dim, hidden_dim, out_dim)
        g = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            for layer in (head.fc1, head.fc2, head.fc3):
                layer.weight.copy_(torch.randn(layer.weight.shape, generator=g) * gain / layer.in_features ** 0.5)
                layer.bias.zero_()
        return head


def metadata(input_kind, state_dim, frame_offsets=None):
    meta = {"traceflow.arch": "mlp3", "traceflow.input": input_kind, "traceflow.gelu": "erf",
            "traceflow.state_dim": str(state_dim)}
    if input_kind == "T":
        meta["traceflow.frame_offsets"] = json.dumps(list(frame_offsets), separators=(",", ":"))
    return meta


def save(path, head, input_kind, state_dim, frame_offsets=None, extra_metadata=None):
    tensors = {k: v.detach().cpu().numpy() for k, v in head.state_dict().items()}
    meta = metadata(input_kind, state_dim, frame_offsets)
    meta.update(extra_metadata or {})
    return safetensors_io.write(path, tensors, meta)


def load(path):
    """Returns (head, metadata)."""
    tensors, meta, _ = safetensors_io.read(path)
    if meta.get("traceflow.arch") != "mlp3":
        raise ValueError(f"{path}: not an mlp3 head")
    w1, w3 = tensors["fc1.weight"], tensors["fc3.weight"]
    head = Head(w1.shape[1], w1.shape[0], w3.shape[0])
    head.load_state_dict({k: torch.from_numpy(v.copy()) for k, v in tensors.items()})
    head.eval()
    return head, meta
