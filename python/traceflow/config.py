"""Plain values mirroring the C++ structs guidance::GuidanceConfig and guidance::ChunkShape
(guidance/guidance_config.h); converted to C++ at the binding boundary."""

import dataclasses


@dataclasses.dataclass(frozen=True)
class GuidanceConfig:
    """SPEC §2's guidance parameters; defaults are the paper's bounded configuration and the
    C++ defaults (tests/python check they agree)."""

    steps: int = 10
    k_pos: int = 16
    k_neg: int = 8
    sigma_pos: float = 0.30
    sigma_neg: float = 0.30
    lambda_max: float = 0.20
    beta_neg: float = 0.10
    t_cut: float = 0.30
    c_pos: float = 0.20
    c_neg: float = 0.10
    c_total: float = 0.20
    temperature: float = 10.0
    mode: str = "bounded"  # "bounded" | "direct"

    def validate(self):
        """Raises TraceFlowError(INVALID_ARGUMENT) naming the first field out of range."""
        from traceflow import _core
        _core._validate_guidance_config(self)

    def lam(self, t):
        """λ(t) = λ_max (t − t_cut)/(1 − t_cut) for t > t_cut, else exactly 0 (computed in C++)."""
        from traceflow import _core
        return _core._lambda(self, float(t))

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)


@dataclasses.dataclass(frozen=True)
class ChunkShape:
    """An action chunk is horizon × dim, row-major; guidance acts on the first robot_dim columns."""

    horizon: int
    dim: int
    robot_dim: int
