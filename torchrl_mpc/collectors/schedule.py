"""The MPC/policy schedule of the paper: which controller acts, chunk by chunk.

``p(k) = p0 + (1 - p0) * min(k / K, 1)`` is the probability that the learned policy (rather than the
MPC) runs the next chunk of ``L`` steps, where ``k`` counts online env steps. With the paper's
defaults (p0 = 0.5, K = 6000, L = 40) the MPC runs about half of the first minutes and is gone after
10 online minutes.
"""
from __future__ import annotations

import dataclasses

from torchrl_mpc.keys import MPC

__all__ = ["ChunkSchedule", "mpc_share"]


def mpc_share(controller_steps) -> float:
    """Measured MPC share from steps counted per controller (``[POLICY, MPC]``); 0 before any step."""
    total = int(controller_steps.sum())
    return int(controller_steps[MPC]) / total if total else 0.0


@dataclasses.dataclass(frozen=True)
class ChunkSchedule:
    """Policy probability ramp and chunk length.

    Keyword Args:
        p0: policy probability at step 0, in [0, 1].
        ramp_steps: K, online env steps until the policy probability reaches 1 (>= 0; 0 = policy only).
        chunk_length: L, steps a drawn controller keeps control (>= 1).

    Examples:
        >>> s = ChunkSchedule(p0=0.5, ramp_steps=6000, chunk_length=40)
        >>> s.policy_prob(0), s.policy_prob(3000), s.policy_prob(9000)
        (0.5, 0.75, 1.0)
    """

    p0: float = 0.5
    ramp_steps: int = 6000
    chunk_length: int = 40

    def __post_init__(self):
        if not 0.0 <= self.p0 <= 1.0:
            raise ValueError(f"ChunkSchedule.p0 must be in [0, 1], got {self.p0}")
        if self.ramp_steps < 0:
            raise ValueError(f"ChunkSchedule.ramp_steps (K) must be >= 0, got {self.ramp_steps}")
        if self.chunk_length < 1:
            raise ValueError(f"ChunkSchedule.chunk_length (L) must be >= 1, got {self.chunk_length}")

    def policy_prob(self, step: int) -> float:
        if self.ramp_steps == 0:
            return 1.0
        return self.p0 + (1.0 - self.p0) * min(step / self.ramp_steps, 1.0)

    def mpc_done(self, step: int) -> bool:
        """True once the MPC may never act again (k >= K)."""
        return step >= self.ramp_steps
