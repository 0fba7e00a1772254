"""Diffusion Policy (Chi et al. 2023): DDPM training, DDIM sampling, epsilon prediction."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler
from torch import Tensor

from policies.base import ConfigError, PolicyConfig, SingleNetworkPolicy

__all__ = ["DiffusionPolicy", "DPConfig"]


@dataclasses.dataclass
class DPConfig(PolicyConfig):
    """Diffusion Policy settings (defaults are the reference implementation's)."""

    INFERENCE_FIELDS: ClassVar[tuple[str, ...]] = PolicyConfig.STEPPED_INFERENCE_FIELDS

    num_train_timesteps: int = 100
    """DDPM noise levels used in training."""
    num_inference_steps: int = 10
    """DDIM steps at inference; equals ``nfe``."""
    beta_schedule: str = "squaredcos_cap_v2"
    """diffusers beta schedule name."""
    clip_sample: bool = True
    """Clip the predicted clean chunk to [-1, 1] in each scheduler step."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 1 <= self.num_inference_steps <= self.num_train_timesteps:
            raise ConfigError(
                f"num_inference_steps={self.num_inference_steps} must be in "
                f"[1, num_train_timesteps={self.num_train_timesteps}]"
            )


class DiffusionPolicy(SingleNetworkPolicy):
    """DP: a denoiser ``eps_theta(a_k, k, s)`` trained with the DDPM epsilon loss.

    Training: ``a_k = sqrt(abar_k) a + sqrt(1 - abar_k) eps`` with ``k ~ U{0..T-1}``, loss
    ``||eps_theta(a_k, k, s) - eps||^2`` (DDPMScheduler's ``add_noise``). Inference: DDIM
    (eta 0) with ``num_inference_steps`` network calls from ``a_K ~ N(0, I)``; the DDIM scheduler
    is built and its timesteps set once, so a call costs only the network and one step each.
    """

    name = "dp"
    config_class = DPConfig

    def __init__(self, config: DPConfig, stats: Mapping[str, Any] | None = None) -> None:
        super().__init__(config, stats)
        schedule = dict(
            num_train_timesteps=config.num_train_timesteps,
            beta_schedule=config.beta_schedule,
            clip_sample=config.clip_sample,
            prediction_type="epsilon",
        )
        self.train_scheduler = DDPMScheduler(**schedule)
        self.inference_scheduler = DDIMScheduler(**schedule, set_alpha_to_one=True, steps_offset=0)
        self.inference_scheduler.set_timesteps(config.num_inference_steps)
        # Python ints: indexing the scheduler with them avoids a tensor op per step.
        self._timesteps = [int(t) for t in self.inference_scheduler.timesteps]

    def _loss(self, s: Tensor, a1: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        eps = torch.randn_like(a1)
        k = torch.randint(0, self.config.num_train_timesteps, (len(a1),), device=a1.device)
        a_k = self.train_scheduler.add_noise(a1, eps, k)
        loss = F.mse_loss(self.model(a_k, k.float(), s), eps)
        return loss, {}

    def _sample(
        self, s: Tensor, generator: torch.Generator | None
    ) -> tuple[Tensor, dict[str, Tensor]]:
        a = self.noise(len(s), generator)
        k_batch = torch.empty(len(s), device=s.device)
        for k in self._timesteps:
            eps = self.model(a, k_batch.fill_(k), s)
            a = self.inference_scheduler.step(eps, k, a).prev_sample
        return a, {}
