"""A policy of a user's own, outside the ``policies`` package: deterministic behaviour cloning.

Named ``"tests.external.my_policy:BCPolicy"`` for ``policies.make_policy``; its checkpoints
record that name, so ``policies.load_policy`` imports this module again.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

import policies


@dataclasses.dataclass
class BCConfig(policies.PolicyConfig):
    """Behaviour-cloning settings (the shared fields size the chunk and the history)."""

    hidden: int = 64
    """Hidden width of the MLP."""
    layers: int = 2
    """Hidden layers of the MLP."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.hidden < 1 or self.layers < 1:
            raise policies.ConfigError(
                f"hidden and layers must be >= 1, got {self.hidden}, {self.layers}"
            )


class BCPolicy(policies.Policy):
    """An MLP from the observation history to the action chunk, trained by MSE."""

    config_class = BCConfig

    def __init__(self, config: BCConfig, stats: Mapping[str, Any] | None = None) -> None:
        super().__init__(config, stats)
        layers: list[nn.Module] = []
        width = self.cond_dim
        for _ in range(config.layers):
            layers += [nn.Linear(width, config.hidden), nn.ReLU()]
            width = config.hidden
        layers.append(nn.Linear(width, config.horizon * config.action_dim))
        self.net = nn.Sequential(*layers)

    @property
    def nfe(self) -> int:
        return 1

    def _chunk(self, s: Tensor) -> Tensor:
        return self.net(s).view(len(s), self.config.horizon, self.config.action_dim)

    def _loss(self, s: Tensor, a1: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        return F.mse_loss(self._chunk(s), a1), {}

    def _sample(
        self, s: Tensor, generator: torch.Generator | None
    ) -> tuple[Tensor, dict[str, Tensor]]:
        return self._chunk(s), {}
