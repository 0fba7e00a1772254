"""The Policy interface, its config base, the min-max normaliser and checkpoint I/O.

Every method (DP, FP, FM, VFP) subclasses :class:`Policy` and :class:`PolicyConfig`; all
training-loss math works in normalised units ([-1, 1] per dimension) on the flattened observation
history ``s = vec(obs[B, n_obs_steps, obs_dim])`` and the action chunk ``a [B, horizon, A]``.
A checkpoint is a directory with ``config.json`` (``"type"`` plus every config field) and
``model.safetensors`` (all weights and the normaliser buffers); loading never runs code.
"""

from __future__ import annotations

import abc
import dataclasses
import json
import os
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from safetensors.torch import save_file
from torch import Tensor, nn

from policies.common.io import atomic_write_dir, cpu_state_dict, read_safetensors
from policies.common.nets import build_backbone

__all__ = [
    "CONFIG_NAME",
    "WEIGHTS_NAME",
    "ConfigError",
    "Normalizer",
    "Policy",
    "PolicyConfig",
    "SingleNetworkPolicy",
    "load_policy",
    "policy_classes",
]

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
FORMAT_VERSION = 1
_RESERVED_KEYS = ("type", "format_version")


class ConfigError(ValueError, TypeError):
    """A config field name or value is invalid (both a ValueError and a TypeError, so callers
    that treat unknown keyword arguments either way catch it)."""


@dataclasses.dataclass
class PolicyConfig:
    """Fields every policy shares: problem sizes, chunking, and backbone sizes.

    Subclasses add their method's fields. Every field is plain JSON data, so a config round-trips
    through ``config.json`` exactly.
    """

    #: Values for fields that a checkpoint written before the field existed lacks: the
    #: behaviour of that time, where the field's default has since changed it (loading only).
    LEGACY_DEFAULTS: ClassVar[dict[str, Any]] = {}

    obs_dim: int
    """Size of one flat observation vector."""
    action_dim: int
    """Size of one flat action vector."""
    n_obs_steps: int = 2
    """Observations of history the policy conditions on (DP's ``n_obs_steps``)."""
    horizon: int = 16
    """Length of the predicted action chunk."""
    n_action_steps: int = 8
    """Actions executed per replan: ``chunk[n_obs_steps - 1 :][:n_action_steps]``."""
    backbone: str = "mlp"
    """``"mlp"``: FiLM residual MLP over the flattened chunk; ``"unet"``: DP's ConditionalUnet1D."""
    mlp_width: int = 256
    """Hidden width of the residual MLP (per expert for VFP)."""
    mlp_depth: int = 4
    """Residual blocks of the MLP (per expert for VFP)."""
    cond_embed_dim: int = 64
    """MLP only: size of the shared (time, observation) vector that drives every FiLM layer."""
    time_embed_dim: int = 64
    """Sinusoidal time-embedding size (the UNet's ``diffusion_step_embed_dim``)."""
    unet_down_dims: tuple[int, ...] = (24, 48, 96)
    """UNet channels per level (per expert for VFP); DP's reference uses (256, 512, 1024)."""
    unet_kernel_size: int = 5
    """UNet conv kernel size."""
    unet_n_groups: int = 8
    """UNet GroupNorm groups."""

    def __post_init__(self) -> None:
        _coerce_and_check_types(self)
        for name in ("obs_dim", "action_dim", "n_obs_steps", "horizon", "n_action_steps"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.n_obs_steps - 1 + self.n_action_steps > self.horizon:
            raise ConfigError(
                f"n_obs_steps - 1 + n_action_steps = {self.n_obs_steps - 1 + self.n_action_steps}"
                f" exceeds horizon={self.horizon}: the executed actions must lie inside the chunk"
            )
        if self.backbone not in ("mlp", "unet"):
            raise ConfigError(f"backbone={self.backbone!r}; expected 'mlp' or 'unet'")
        if self.backbone == "unet" and self.horizon % 2 ** (len(self.unet_down_dims) - 1):
            raise ConfigError(
                f"horizon={self.horizon} must be divisible by 2**(len(unet_down_dims)-1) = "
                f"{2 ** (len(self.unet_down_dims) - 1)} for the UNet backbone"
            )

    @classmethod
    def field_names(cls) -> list[str]:
        return [f.name for f in dataclasses.fields(cls)]

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> PolicyConfig:
        """Build a config from plain data, naming any unknown or missing field."""
        valid = cls.field_names()
        unknown = sorted(set(values) - set(valid))
        if unknown:
            raise ConfigError(
                f"unknown {cls.__name__} field(s) {unknown}; valid fields: {', '.join(valid)}"
            )
        required = [
            f.name
            for f in dataclasses.fields(cls)
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        ]
        missing = [name for name in required if name not in values]
        if missing:
            raise ConfigError(f"{cls.__name__} needs field(s) {missing}")
        return cls(**values)

    def to_dict(self) -> dict[str, Any]:
        return {f.name: _to_json(getattr(self, f.name)) for f in dataclasses.fields(self)}


def _to_json(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def _coerce_and_check_types(config: PolicyConfig) -> None:
    """Check each field against its annotation (lists become tuples, ints become floats)."""
    hints = typing.get_type_hints(type(config))
    for f in dataclasses.fields(config):
        value, hint = getattr(config, f.name), hints[f.name]
        args = typing.get_args(hint)
        if type(None) in args:
            if value is None:
                continue
            hint = next(a for a in args if a is not type(None))
        origin = typing.get_origin(hint)
        ok = True
        if hint is bool:
            ok = isinstance(value, bool)
        elif hint is int:
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif hint is float:
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            if ok:
                value = float(value)
        elif hint is str:
            ok = isinstance(value, str)
        elif origin is tuple:
            inner = typing.get_args(hint)[0]
            ok = isinstance(value, (list, tuple)) and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in value
            )
            if ok:
                value = tuple(inner(v) for v in value)
        if not ok:
            raise ConfigError(
                f"{type(config).__name__}.{f.name}={value!r} has type {type(value).__name__}; "
                f"expected {hint}"
            )
        object.__setattr__(config, f.name, value)


class Normalizer(nn.Module):
    """Per-dimension min-max normalisation of observations and actions to [-1, 1].

    ``x_n = scale * x + offset`` with ``scale = 2 / (max - min)``, ``offset = -1 - scale * min``.
    A dimension with (near) zero range is constant in the data: it maps to 0 (``scale = 1``), so
    a constant input neither divides by zero nor dominates. All values are buffers, so they are
    saved in ``model.safetensors``. Without ``stats`` the normaliser is the identity and
    ``fitted`` is False (the trainer then fits it from the dataset).
    """

    def __init__(
        self, obs_dim: int, action_dim: int, stats: Mapping[str, Any] | None = None
    ) -> None:
        super().__init__()
        for key, dim in (("obs", obs_dim), ("action", action_dim)):
            self.register_buffer(f"{key}_min", -torch.ones(dim))
            self.register_buffer(f"{key}_max", torch.ones(dim))
            self.register_buffer(f"{key}_scale", torch.ones(dim))
            self.register_buffer(f"{key}_offset", torch.zeros(dim))
        self.register_buffer("fitted", torch.tensor(False))
        if stats is not None:
            self.fit(stats)

    def fit(self, stats: Mapping[str, Any]) -> None:
        """Set min/max from ``{"obs": {"min", "max"}, "action": {"min", "max"}}``."""
        for key in ("obs", "action"):
            if key not in stats or "min" not in stats[key] or "max" not in stats[key]:
                raise ValueError(
                    f"stats must be {{'obs': {{'min', 'max'}}, 'action': {{'min', 'max'}}}}; "
                    f"missing {key!r} min/max (got keys {sorted(stats)})"
                )
            lo = torch.as_tensor(np.asarray(stats[key]["min"], dtype=np.float32))
            hi = torch.as_tensor(np.asarray(stats[key]["max"], dtype=np.float32))
            dim = getattr(self, f"{key}_min").shape
            if lo.shape != dim or hi.shape != dim:
                raise ValueError(
                    f"stats[{key!r}] min/max have shapes {tuple(lo.shape)}/{tuple(hi.shape)}; "
                    f"expected {tuple(dim)} (the config's {key}_dim)"
                )
            if not (torch.isfinite(lo).all() and torch.isfinite(hi).all()) or (lo > hi).any():
                raise ValueError(f"stats[{key!r}] must be finite with min <= max")
            span = hi - lo
            constant = span < 1e-6
            scale = torch.where(constant, torch.ones_like(span), 2.0 / span.clamp_min(1e-6))
            offset = torch.where(constant, -lo, -1.0 - scale * lo)
            for name, value in (("min", lo), ("max", hi), ("scale", scale), ("offset", offset)):
                getattr(self, f"{key}_{name}").copy_(value)
        self.fitted.fill_(True)

    def stats(self) -> dict[str, dict[str, np.ndarray]]:
        return {
            key: {
                "min": getattr(self, f"{key}_min").cpu().numpy(),
                "max": getattr(self, f"{key}_max").cpu().numpy(),
            }
            for key in ("obs", "action")
        }

    def normalize_obs(self, obs: Tensor) -> Tensor:
        return obs * self.obs_scale + self.obs_offset

    def normalize_action(self, action: Tensor) -> Tensor:
        return action * self.action_scale + self.action_offset

    def unnormalize_action(self, action: Tensor) -> Tensor:
        return (action - self.action_offset) / self.action_scale


_REGISTRY: dict[str, type[Policy]] = {}


def policy_classes() -> dict[str, type[Policy]]:
    """Registered policy classes by name (``"dp"``, ``"fp"``, ``"fm"``, ``"vfp"``)."""
    return dict(_REGISTRY)


class Policy(nn.Module, abc.ABC):
    """A chunked visuomotor-style policy over flat observations (LeRobot-like surface).

    Subclasses set ``name`` and ``config_class`` and implement :meth:`_loss` (training loss in
    normalised units), :meth:`_sample` (a normalised ``[B, horizon, A]`` chunk) and :attr:`nfe`.

    Public API::

        loss, info = policy.compute_loss({"obs": [B, n_obs_steps, obs_dim], "action": [B, H, A]})
        actions = policy.predict_action_chunk(obs)      # [B, n_action_steps, A], env units
        policy.save_pretrained(path); Policy.from_pretrained(path)
    """

    name: ClassVar[str]
    config_class: ClassVar[type[PolicyConfig]]

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "name" in cls.__dict__:
            _REGISTRY[cls.name] = cls

    def __init__(self, config: PolicyConfig, stats: Mapping[str, Any] | None = None) -> None:
        super().__init__()
        if not isinstance(config, self.config_class):
            raise TypeError(
                f"{type(self).__name__} needs a {self.config_class.__name__}, "
                f"got {type(config).__name__}"
            )
        self.config = config
        self.cond_dim = config.n_obs_steps * config.obs_dim
        self.normalizer = Normalizer(config.obs_dim, config.action_dim, stats)

    # ---- what a method implements ---------------------------------------------------------

    @abc.abstractmethod
    def _loss(self, s: Tensor, a1: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        """Training loss from normalised obs history ``s [B, cond_dim]`` and chunk ``a1``."""

    @abc.abstractmethod
    def _sample(
        self, s: Tensor, generator: torch.Generator | None
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """A normalised chunk ``[B, horizon, A]`` for ``s`` and per-sample info tensors."""

    @property
    @abc.abstractmethod
    def nfe(self) -> int:
        """Network evaluations per ``predict_action_chunk`` (VFP's prior counted separately)."""

    # ---- shared behaviour -----------------------------------------------------------------

    @property
    def device(self) -> torch.device:
        return self.normalizer.obs_scale.device

    def reset(self) -> None:
        """Clear per-episode state. Policies here are stateless; the controller keeps history."""

    def active_parameters(self) -> int:
        """Parameters touched by one ``predict_action_chunk`` (all of them, unless overridden)."""
        return sum(p.numel() for p in self.parameters())

    def noise(self, batch: int, generator: torch.Generator | None = None) -> Tensor:
        """Standard normal ``[batch, horizon, action_dim]`` on the policy's device."""
        shape = (batch, self.config.horizon, self.config.action_dim)
        return torch.randn(shape, generator=generator, device=self.device)

    def forward(self, batch: Mapping[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        """Training loss with detached tensor diagnostics (no host sync; the trainer's path)."""
        cfg = self.config
        obs, action = batch["obs"], batch["action"]
        want_obs = (cfg.n_obs_steps, cfg.obs_dim)
        want_act = (cfg.horizon, cfg.action_dim)
        if obs.dim() != 3 or tuple(obs.shape[1:]) != want_obs:
            raise ValueError(
                f"batch['obs'] has shape {tuple(obs.shape)}; expected "
                f"[B, n_obs_steps={cfg.n_obs_steps}, obs_dim={cfg.obs_dim}]"
            )
        if action.dim() != 3 or tuple(action.shape[1:]) != want_act or len(action) != len(obs):
            raise ValueError(
                f"batch['action'] has shape {tuple(action.shape)}; expected "
                f"[B={len(obs)}, horizon={cfg.horizon}, action_dim={cfg.action_dim}]"
            )
        s = self.normalizer.normalize_obs(obs.to(self.device, torch.float32)).flatten(1)
        a1 = self.normalizer.normalize_action(action.to(self.device, torch.float32))
        loss, info = self._loss(s, a1)
        return loss, {k: v.detach() for k, v in info.items()}

    def compute_loss(self, batch: Mapping[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        """``(loss, info)`` for a batch in env units; ``info`` holds floats for logging."""
        loss, info = self(batch)
        return loss, {"loss": float(loss.detach()), **{k: float(v) for k, v in info.items()}}

    def _obs_tensor(self, obs: Tensor | np.ndarray) -> Tensor:
        cfg = self.config
        obs = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        if obs.dim() != 3 or tuple(obs.shape[1:]) != (cfg.n_obs_steps, cfg.obs_dim):
            raise ValueError(
                f"obs has shape {tuple(obs.shape)}; expected [B, n_obs_steps, obs_dim] = "
                f"[B, {cfg.n_obs_steps}, {cfg.obs_dim}] (stack the last {cfg.n_obs_steps} "
                "observations; ActionChunkController does this for you)"
            )
        if not torch.isfinite(obs).all():
            raise ValueError("obs contains NaN or inf")
        return obs

    def normalized_obs(self, obs: Tensor | np.ndarray) -> Tensor:
        """Validated observation history in normalised units, flattened to ``[B, cond_dim]``."""
        return self.normalizer.normalize_obs(self._obs_tensor(obs)).flatten(1)

    @torch.inference_mode()
    def predict_action_chunk(
        self,
        obs: Tensor | np.ndarray,
        generator: torch.Generator | None = None,
        return_info: bool = False,
    ) -> Tensor | tuple[Tensor, dict[str, Tensor]]:
        """Actions to execute, ``[B, n_action_steps, action_dim]`` in env units.

        Args:
            obs: ``[B, n_obs_steps, obs_dim]`` raw observations (tensor or ndarray).
            generator: optional ``torch.Generator`` for the sampling noise (reproducible draws).
            return_info: also return per-sample info, e.g. VFP's chosen ``"expert"`` index.
        """
        s = self.normalized_obs(obs)
        chunk, info = self._sample(s, generator)
        start = self.config.n_obs_steps - 1
        actions = self.normalizer.unnormalize_action(
            chunk[:, start : start + self.config.n_action_steps]
        )
        return (actions, info) if return_info else actions

    # ---- checkpoints ----------------------------------------------------------------------

    def write_pretrained(self, directory: Path) -> None:
        """Write ``config.json`` and ``model.safetensors`` into an existing directory."""
        config = {"type": self.name, "format_version": FORMAT_VERSION, **self.config.to_dict()}
        (directory / CONFIG_NAME).write_text(json.dumps(config, indent=2) + "\n")
        save_file(cpu_state_dict(self), directory / WEIGHTS_NAME, metadata={"type": self.name})

    def save_pretrained(self, path: str | os.PathLike) -> Path:
        """Save as a checkpoint directory; the write is atomic (see ``atomic_write_dir``)."""
        return atomic_write_dir(path, self.write_pretrained)

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike) -> Policy:
        """Load a checkpoint directory; on ``Policy`` itself, whatever kind it holds."""
        path = Path(path)
        kind, fields = _read_config(path)
        policy_cls = _REGISTRY[kind]
        if cls is not Policy and not issubclass(policy_cls, cls):
            raise ValueError(
                f"{path / CONFIG_NAME} holds a {kind!r} policy, not {cls.__name__}; "
                "use policies.load_policy(path) to load any kind"
            )
        try:
            config_class = policy_cls.config_class
            config = config_class.from_dict({**config_class.LEGACY_DEFAULTS, **fields})
        except ConfigError as exc:
            raise ConfigError(f"{path / CONFIG_NAME}: {exc}") from exc
        policy = policy_cls(config)
        state = read_safetensors(path / WEIGHTS_NAME, f"{kind} checkpoint weights")
        _check_state(policy.state_dict(), state, path)
        policy.load_state_dict(state)
        return policy.eval()


class SingleNetworkPolicy(Policy):
    """A method with one backbone ``self.model`` evaluated ``num_inference_steps`` times per
    chunk (DP, FP, FM); its config must have a ``num_inference_steps`` field."""

    def __init__(self, config: PolicyConfig, stats: Mapping[str, Any] | None = None) -> None:
        super().__init__(config, stats)
        self.model = build_backbone(config, self.cond_dim)

    @property
    def nfe(self) -> int:
        return self.config.num_inference_steps


def load_policy(path: str | os.PathLike) -> Policy:
    """Load any saved policy (``config.json`` names its type)."""
    return Policy.from_pretrained(path)


def _read_config(path: Path) -> tuple[str, dict[str, Any]]:
    if not path.is_dir():
        hint = ""
        backups = sorted(path.parent.glob(f".{path.name}.old-*")) if path.parent.is_dir() else []
        if backups:
            hint = f"; an interrupted save left the previous checkpoint at {backups[-1]}"
        raise FileNotFoundError(f"checkpoint directory {path} does not exist{hint}")
    config_path = path / CONFIG_NAME
    if not config_path.is_file():
        raise FileNotFoundError(
            f"{config_path} is missing: a checkpoint directory holds {CONFIG_NAME} and "
            f"{WEIGHTS_NAME} (written by save_pretrained)"
        )
    try:
        data = json.loads(config_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{config_path} is not valid JSON ({exc}); the file is corrupted") from exc
    if not isinstance(data, dict):
        raise ValueError(f"{config_path} must hold a JSON object, got {type(data).__name__}")
    kind = data.get("type")
    if kind not in _REGISTRY:
        raise ValueError(f"{config_path} has type={kind!r}; expected one of {sorted(_REGISTRY)}")
    version = data.get("format_version", FORMAT_VERSION)
    if version != FORMAT_VERSION:
        raise ValueError(
            f"{config_path} has format_version={version!r}; this code reads {FORMAT_VERSION}"
        )
    return kind, {k: v for k, v in data.items() if k not in _RESERVED_KEYS}


def _check_state(expected: Mapping[str, Tensor], found: Mapping[str, Tensor], path: Path) -> None:
    missing = sorted(set(expected) - set(found))
    unexpected = sorted(set(found) - set(expected))
    wrong = [
        f"{k}: config expects {tuple(expected[k].shape)}, file has {tuple(found[k].shape)}"
        for k in sorted(set(expected) & set(found))
        if expected[k].shape != found[k].shape
    ]
    if missing or unexpected or wrong:
        parts = []
        if missing:
            parts.append(f"missing tensors {missing[:5]}{' ...' if len(missing) > 5 else ''}")
        if unexpected:
            more = " ..." if len(unexpected) > 5 else ""
            parts.append(f"unexpected tensors {unexpected[:5]}{more}")
        if wrong:
            parts.append(f"shape mismatches {wrong[:5]}{' ...' if len(wrong) > 5 else ''}")
        raise ValueError(
            f"{path / WEIGHTS_NAME} does not match {path / CONFIG_NAME}: " + "; ".join(parts)
        )
