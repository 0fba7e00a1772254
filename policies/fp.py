"""FlowPolicy (Zhang et al. 2025): consistency flow matching, one Euler step at inference."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import torch
from torch import Tensor

from policies.base import ConfigError, PolicyConfig, SingleNetworkPolicy
from policies.common.flow import TIME_SCALE, euler_sample

__all__ = ["FlowPolicy", "FPConfig"]


@dataclasses.dataclass
class FPConfig(PolicyConfig):
    """Consistency-FM settings (defaults are FlowPolicy's)."""

    INFERENCE_FIELDS: ClassVar[tuple[str, ...]] = PolicyConfig.STEPPED_INFERENCE_FIELDS

    eps: float = 1e-2
    """Smallest training/inference time: ``t ~ U[eps, 1]``, sampling starts at ``t = eps``."""
    num_segments: int = 2
    """Multi-segment consistency: [0, 1] is split into this many segments."""
    boundary: float = 1.0
    """Times ``r >= boundary`` use the exact segment end point as the consistency target."""
    delta: float = 1e-2
    """Gap between the two times compared by the consistency loss."""
    alpha: float = 1e-5
    """Weight of the velocity-consistency term relative to the point-consistency term."""
    num_inference_steps: int = 1
    """Euler steps at inference; equals ``nfe`` (FlowPolicy uses 1)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.num_segments < 1 or self.num_inference_steps < 1:
            raise ConfigError("num_segments and num_inference_steps must be >= 1")
        if not 0.0 <= self.eps < 1.0 or self.delta <= 0.0:
            raise ConfigError(f"need 0 <= eps < 1 and delta > 0, got {self.eps}, {self.delta}")


class FlowPolicy(SingleNetworkPolicy):
    """FP: consistency flow matching (Yang et al. 2024) as FlowPolicy trains it.

    With ``x_t = t a_1 + (1 - t) a_0`` and ``r = min(t + delta, 1)``, the segment containing ``t``
    ends at ``T_s``; each velocity predicts the segment end ``f_u = x_u + (T_s - u) v(x_u, u)``.
    The loss asks the two predictions to agree (``f_r`` is the exact end point ``x_{T_s}`` when
    ``r >= boundary``) and, away from segment ends, the velocities themselves to agree::

        L = E[ ||f_t - f_r||^2 + alpha * 1[T_s - t > 1.01 delta] ||v_t - v_r||^2 ]

    Both velocities carry gradients, as in the FlowPolicy reference (no EMA target). ``v_t`` and
    ``v_r`` are one batched backbone call. Inference: Euler from ``t = eps`` with step ``1 / N``.
    """

    name = "fp"
    config_class = FPConfig

    def _loss(self, s: Tensor, a1: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        cfg = self.config
        batch = len(a1)
        a0 = torch.randn_like(a1)
        t = torch.rand(batch, device=a1.device) * (1 - cfg.eps) + cfg.eps
        r = (t + cfg.delta).clamp(max=1.0)
        edges = torch.linspace(0, 1, cfg.num_segments + 1, device=a1.device)
        seg_end = edges[torch.searchsorted(edges, t, side="left").clamp(min=1)]
        t3, r3, end3 = t[:, None, None], r[:, None, None], seg_end[:, None, None]
        x_t = t3 * a1 + (1 - t3) * a0
        x_r = r3 * a1 + (1 - r3) * a0
        x_end = end3 * a1 + (1 - end3) * a0

        v = self.model(torch.cat([x_t, x_r]), torch.cat([t, r]) * TIME_SCALE, s.repeat(2, 1))
        v_t, v_r = v[:batch], torch.nan_to_num(v[batch:])
        f_t = x_t + (end3 - t3) * v_t
        f_r = torch.where(r3 < cfg.boundary, x_r + (end3 - r3) * v_r, x_end)

        loss_f = (f_t - f_r).square().flatten(1).mean(1)
        far = ((seg_end - t) > 1.01 * cfg.delta) & (t < cfg.boundary)
        loss_v = far * (v_t - v_r).square().flatten(1).mean(1)
        loss = (loss_f + cfg.alpha * loss_v).mean()
        return loss, {"loss_f": loss_f.mean(), "loss_v": loss_v.mean()}

    def _sample(
        self, s: Tensor, generator: torch.Generator | None
    ) -> tuple[Tensor, dict[str, Tensor]]:
        cfg = self.config
        n = cfg.num_inference_steps
        times = [i / n * (1 - cfg.eps) + cfg.eps for i in range(n)]
        return euler_sample(self.model, self.noise(len(s), generator), s, times, 1 / n), {}
