"""Policy factory and presets: ``make_policy(name, obs_dim, action_dim, stats, preset, **kw)``.

``name`` is a built-in (``"dp"``, ``"fp"``, ``"fm"``, ``"vfp"``) or ``"module:Class"``, a
:class:`policies.Policy` subclass of your own (see :func:`policies.policy_class`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from policies.base import POLICY_NAMES, Policy, policy_class, policy_classes
from policies.dp import DiffusionPolicy
from policies.fm import FlowMatchingPolicy
from policies.fp import FlowPolicy
from policies.vfp import VariationalFlowPolicy

__all__ = ["POLICY_NAMES", "PRESETS", "make_policy", "policy_class"]

assert set(POLICY_NAMES) == set(policy_classes()), "every method must register itself"
_ = (DiffusionPolicy, FlowMatchingPolicy, FlowPolicy, VariationalFlowPolicy)  # registered on import

# Config overrides per preset and built-in policy (a class of your own gets its config class's
# defaults). A preset sizes both backbones, so switching ``backbone`` keeps the preset's scale;
# VFP's sizes are per expert.
_D3IL_SINGLE = {"backbone": "mlp", "mlp_width": 256, "mlp_depth": 4, "unet_down_dims": (24, 48, 96)}
_PAPER_SINGLE = {
    "backbone": "unet",
    "unet_down_dims": (256, 512, 1024),
    "time_embed_dim": 128,
    "mlp_width": 1024,
    "mlp_depth": 6,
}
PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    # ~0.6 M parameters, the residual MLP (it trains far faster on a CPU than a UNet of that
    # size). VFP: 4 experts of 3 x 128 blocks ~ one 4 x 256 network.
    "d3il": {
        "dp": dict(_D3IL_SINGLE),
        "fp": dict(_D3IL_SINGLE),
        "fm": dict(_D3IL_SINGLE),
        "vfp": {
            "backbone": "mlp",
            "mlp_width": 128,
            "mlp_depth": 3,
            "unet_down_dims": (16, 24, 48),
            "num_experts": 4,
        },
    },
    # Diffusion-Policy scale UNet (down_dims 256/512/1024); VFP experts at half the channels.
    "paper": {
        "dp": dict(_PAPER_SINGLE),
        "fp": dict(_PAPER_SINGLE),
        "fm": dict(_PAPER_SINGLE),
        "vfp": {
            **_PAPER_SINGLE,
            "unet_down_dims": (128, 256, 512),
            "mlp_width": 512,
            "mlp_depth": 4,
            "num_experts": 4,
        },
    },
}


def make_policy(
    name: str | type[Policy],
    obs_dim: int,
    action_dim: int,
    stats: Mapping[str, Any] | None = None,
    preset: str | None = "d3il",
    **overrides: Any,
) -> Policy:
    """Build a policy by name with a preset's sizes and any config field overridden.

    Args:
        name: ``"dp"``, ``"fp"``, ``"fm"``, ``"vfp"``, or ``"module:Class"`` naming a
            :class:`policies.Policy` subclass of your own (or that class itself).
        obs_dim, action_dim: flat observation / action sizes.
        stats: dataset min/max (``SequenceDataset.stats``) for normalisation; None leaves the
            normaliser unfitted (the trainer fits it from its dataset).
        preset: ``"d3il"`` (~0.6 M parameters, CPU-friendly) or ``"paper"`` (DP-scale UNet), or
            None for the config class defaults; it sizes the built-ins only.
        **overrides: any field of the policy's config class (e.g. ``horizon=8, num_experts=2``).
    """
    cls = policy_class(name)
    if preset is not None and preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; valid presets: {', '.join(PRESETS)}")
    fields = dict(PRESETS[preset].get(cls.name, {})) if preset is not None else {}
    fields.update(overrides)
    config = cls.config_class.from_dict(
        {"obs_dim": obs_dim, "action_dim": action_dim, **fields}, source=f"policy {cls.name!r}"
    )
    return cls(config, stats)
