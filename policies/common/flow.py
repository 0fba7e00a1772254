"""Small pieces shared by the flow-matching policies (FM, FP, VFP)."""

from __future__ import annotations

import torch
from torch import Tensor

from policies.common.nets import ExpertBackbone

__all__ = ["TIME_SCALE", "euler_sample"]

TIME_SCALE = 100.0
"""Flow time ``t in [0, 1]`` is fed to the sinusoidal embedding as ``100 t``, the same range as
DP's integer diffusion steps (FlowPolicy uses ``99 t``), so one embedding size suits all."""


def euler_sample(
    model: ExpertBackbone, a: Tensor, s: Tensor, times: list[float], dt: float
) -> Tensor:
    """Integrate ``da/dt = v(a, t, s)`` with explicit Euler steps at ``times``."""
    t = torch.empty(len(a), device=a.device)
    for ti in times:
        a = a + dt * model(a, t.fill_(ti * TIME_SCALE), s)
    return a
