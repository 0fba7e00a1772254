"""Plain flow matching (rectified flow): linear path, independent coupling, Euler sampling."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import Tensor

from policies.base import ConfigError, PolicyConfig, SingleNetworkPolicy
from policies.common.flow import TIME_SCALE, euler_sample

__all__ = ["FlowMatchingPolicy", "FMConfig"]


@dataclasses.dataclass
class FMConfig(PolicyConfig):
    """Rectified-flow settings."""

    INFERENCE_FIELDS: ClassVar[tuple[str, ...]] = PolicyConfig.STEPPED_INFERENCE_FIELDS

    num_inference_steps: int = 1
    """Euler steps from ``a_0 ~ N(0, I)`` to ``a_1``; equals ``nfe``."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.num_inference_steps < 1:
            raise ConfigError(f"num_inference_steps must be >= 1, got {self.num_inference_steps}")


class FlowMatchingPolicy(SingleNetworkPolicy):
    """FM: ``v_theta(a_t, t, s)`` regressed on ``a_1 - a_0`` along ``a_t = (1 - t) a_0 + t a_1``.

    This is the paper's L_FM (section 3) with ``a_0 ~ N(0, I)`` independent of the data. With one
    Euler step its sample is ``a_0 + v(a_0, 0, s) ~= E[a_1 | s]``: the mode average that the paper's
    "velocity ambiguity" paragraph describes, kept as the baseline that shows it.
    """

    name = "fm"
    config_class = FMConfig

    def _loss(self, s: Tensor, a1: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        a0 = torch.randn_like(a1)
        t = torch.rand(len(a1), device=a1.device)
        a_t = a0 + t[:, None, None] * (a1 - a0)
        loss = F.mse_loss(self.model(a_t, t * TIME_SCALE, s), a1 - a0)  # L_FM
        return loss, {}

    def _sample(
        self, s: Tensor, generator: torch.Generator | None
    ) -> tuple[Tensor, dict[str, Tensor]]:
        n = self.config.num_inference_steps
        a = euler_sample(
            self.model, self.noise(len(s), generator), s, [i / n for i in range(n)], 1 / n
        )
        return a, {}
