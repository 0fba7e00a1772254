"""The Policy interface, its config base, the min-max normaliser and checkpoint I/O.

Every method (DP, FP, FM, VFP) subclasses :class:`Policy` and :class:`PolicyConfig`; all
training-loss math works in normalised units ([-1, 1] per dimension) on the flattened observation
history ``s = vec(obs[B, n_obs_steps, obs_dim])`` and the action chunk ``a [B, horizon, A]``.

A policy is named by a built-in name (``"dp"``, ``"fp"``, ``"fm"``, ``"vfp"``) or, for a class of
your own, by its import path ``"module:Class"`` (as ``gym.make("module:Id-v0")`` names an env);
:func:`policy_class` resolves either. A checkpoint is a directory with ``config.json``
(``"type"``: that name, ``"config_version"``, and every config field) and ``model.safetensors``
(all weights and the normaliser buffers, no pickle). Loading runs no code from the checkpoint;
a ``"module:Class"`` type is imported like any module, so it must be installed or on sys.path.
"""

from __future__ import annotations

import abc
import dataclasses
import importlib
import inspect
import json
import math
import os
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from safetensors.torch import save_file
from torch import Tensor, nn

from demos.dataset import min_max_scale
from policies.common.io import atomic_write_dir, cpu_state_dict, read_safetensors
from policies.common.nets import build_backbone

__all__ = [
    "CONFIG_NAME",
    "POLICY_NAMES",
    "WEIGHTS_NAME",
    "ConfigError",
    "Normalizer",
    "Policy",
    "PolicyConfig",
    "SingleNetworkPolicy",
    "load_policy",
    "policy_class",
    "policy_classes",
]

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
FORMAT_VERSION = 1
_RESERVED_KEYS = ("type", "format_version", "config_version")


class ConfigError(ValueError, TypeError):
    """A config field name or value is invalid (both a ValueError and a TypeError, so callers
    that treat unknown keyword arguments either way catch it)."""


def _alternatives(choices: tuple[Any, ...]) -> str:
    quoted = [repr(c) for c in choices]
    return quoted[0] if len(quoted) == 1 else f"{', '.join(quoted[:-1])} or {quoted[-1]}"


@dataclasses.dataclass
class PolicyConfig:
    """Fields every policy shares: problem sizes, chunking, and backbone sizes.

    Subclasses add their method's fields. Every field is plain JSON data, so a config round-trips
    through ``config.json`` exactly.
    """

    #: Version of the fields, written to ``config.json`` as ``"config_version"``; a class that
    #: renames or removes fields raises it and brings older checkpoints up to date in
    #: :meth:`upgrade` (and :meth:`Policy.upgrade_state` for their weights).
    VERSION: ClassVar[int] = 1
    #: Fields that shape only how actions are drawn from the trained weights (not the weights
    #: or the training): ``load_policy(path, **fields)`` may set them, e.g. more DDIM steps.
    INFERENCE_FIELDS: ClassVar[tuple[str, ...]] = ("n_action_steps",)
    #: ``INFERENCE_FIELDS`` of a method that integrates in ``num_inference_steps`` steps.
    STEPPED_INFERENCE_FIELDS: ClassVar[tuple[str, ...]] = ("n_action_steps", "num_inference_steps")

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
    range_eps: float = 1e-6
    """Smallest data range the normaliser stretches to [-1, 1]: a dimension whose range in the
    demos is narrower (observation noise on a joint that hardly moves) is scaled as if its range
    were ``range_eps``, centred on its midpoint, so its noise stays small (Diffusion Policy's
    ``range_eps``, there 1e-4). Ranges below 1e-6 count as constant (scale 1)."""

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
        if not (math.isfinite(self.range_eps) and self.range_eps > 0):
            raise ConfigError(f"range_eps must be a positive number, got {self.range_eps!r}")
        self._check_choice("backbone", ("mlp", "unet"))
        if self.backbone == "unet" and self.horizon % 2 ** (len(self.unet_down_dims) - 1):
            raise ConfigError(
                f"horizon={self.horizon} must be divisible by 2**(len(unet_down_dims)-1) = "
                f"{2 ** (len(self.unet_down_dims) - 1)} for the UNet backbone"
            )

    def _check_choice(self, name: str, choices: tuple[Any, ...]) -> None:
        """Raise a ConfigError naming the field's value and ``choices`` unless it is one."""
        value = getattr(self, name)
        if value not in choices:
            raise ConfigError(f"{name}={value!r}; expected {_alternatives(choices)}")

    @classmethod
    def field_names(cls) -> list[str]:
        return [f.name for f in dataclasses.fields(cls)]

    @classmethod
    def upgrade(cls, fields: dict[str, Any], version: int) -> dict[str, Any]:
        """The fields of a checkpoint written at config ``version`` (< ``VERSION``) in today's
        form; raise a ConfigError saying how to retrain where they cannot be carried over."""
        return fields

    @classmethod
    def from_dict(cls, values: Mapping[str, Any], source: str | None = None) -> PolicyConfig:
        """Build a config from plain data, naming any unknown or missing field (``source``:
        where the values come from, for the message)."""
        valid = cls.field_names()
        unknown = sorted(set(values) - set(valid))
        if unknown:
            where = f" for {source}" if source else ""
            raise ConfigError(
                f"unknown {cls.__name__} field(s) {unknown}{where}; "
                f"valid fields: {', '.join(valid)}"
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
    a constant input neither divides by zero nor dominates; one whose range is below
    ``range_eps`` is scaled by ``2 / range_eps`` about its midpoint (it fills less than
    [-1, 1]). All values are buffers, so they are saved in ``model.safetensors``. Without
    ``stats`` the normaliser is the identity and ``fitted`` is False (the trainer then fits
    it from the dataset).
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        stats: Mapping[str, Any] | None = None,
        range_eps: float = 1e-6,
    ) -> None:
        super().__init__()
        if not (np.isfinite(range_eps) and range_eps > 0):
            raise ValueError(f"range_eps must be a positive number, got {range_eps!r}")
        self.range_eps = float(range_eps)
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
            lo = np.asarray(stats[key]["min"], dtype=np.float32)
            hi = np.asarray(stats[key]["max"], dtype=np.float32)
            dim = tuple(getattr(self, f"{key}_min").shape)
            if lo.shape != dim or hi.shape != dim:
                raise ValueError(
                    f"stats[{key!r}] min/max have shapes {lo.shape}/{hi.shape}; "
                    f"expected {dim} (the config's {key}_dim)"
                )
            if not (np.isfinite(lo).all() and np.isfinite(hi).all()) or (lo > hi).any():
                raise ValueError(f"stats[{key!r}] must be finite with min <= max")
            scale, offset = min_max_scale(lo, hi, self.range_eps)
            for name, value in (("min", lo), ("max", hi), ("scale", scale), ("offset", offset)):
                getattr(self, f"{key}_{name}").copy_(torch.tensor(value))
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


#: The built-in policies' names, in the order the docs and tables list them.
POLICY_NAMES = ("dp", "fp", "fm", "vfp")
_REGISTRY: dict[str, type[Policy]] = {}
_PACKAGE = __name__.partition(".")[0]


def policy_classes() -> dict[str, type[Policy]]:
    """The built-in policy classes by name (``"dp"``, ``"fp"``, ``"fm"``, ``"vfp"``)."""
    return dict(_REGISTRY)


def policy_class(name: str | type[Policy]) -> type[Policy]:
    """The policy class a name stands for: a built-in name (``"vfp"``) or ``"module:Class"``,
    a :class:`Policy` subclass of your own that this imports (``"mypkg.policy:MyPolicy"``).

    Raises:
        ValueError: naming ``name``, the built-in names and the ``"module:Class"`` form.
    """
    if isinstance(name, type) and issubclass(name, Policy):
        cls = name
    elif not isinstance(name, str):
        raise ValueError(f"a policy name must be a string, got {name!r}; {_valid_names()}")
    elif name in _REGISTRY:
        return _REGISTRY[name]
    elif ":" not in name:
        raise ValueError(f"unknown policy {name!r}; {_valid_names()}")
    else:
        cls = _import_policy(name)
    if inspect.isabstract(cls):
        missing = ", ".join(sorted(cls.__abstractmethods__))
        raise ValueError(f"policy {name!r} is abstract: it must implement {missing}")
    config_class = getattr(cls, "config_class", None)
    if not (isinstance(config_class, type) and issubclass(config_class, PolicyConfig)):
        raise ValueError(
            f"policy {name!r} needs a config_class attribute: a policies.PolicyConfig subclass "
            f"(a dataclass of its fields), got {config_class!r}"
        )
    return cls


def _valid_names() -> str:
    return (
        f"valid names: {', '.join(POLICY_NAMES)}, or 'module:Class' for a policies.Policy subclass "
        "of your own (e.g. 'mypkg.policy:MyPolicy')"
    )


def _import_policy(name: str) -> type[Policy]:
    module_name, _, qualname = name.partition(":")
    if not module_name or not qualname:
        raise ValueError(f"policy {name!r} is not of the form 'module:Class'; {_valid_names()}")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name is None or not (module_name + ".").startswith(exc.name + "."):
            raise  # the module exists; one of its own imports failed
        raise ValueError(
            f"policy {name!r}: no module named {module_name!r} (is its package installed, or "
            f"its folder on sys.path?); {_valid_names()}"
        ) from None
    obj: Any = module
    for part in qualname.split("."):
        if not hasattr(obj, part):
            raise ValueError(f"policy {name!r}: module {module_name!r} has no {qualname!r}")
        obj = getattr(obj, part)
    if not (isinstance(obj, type) and issubclass(obj, Policy)):
        raise ValueError(f"policy {name!r} is {obj!r}, not a policies.Policy subclass")
    return obj


class Policy(nn.Module, abc.ABC):
    """A chunked visuomotor-style policy over flat observations (LeRobot-like surface).

    Subclasses set ``config_class`` and implement :meth:`_loss` (training loss in normalised
    units), :meth:`_sample` (a normalised ``[B, horizon, A]`` chunk) and :attr:`nfe`. ``name`` is
    what ``make_policy`` and ``config.json`` call the class: the built-ins set it; any other
    class is named ``"module:Class"`` (set here, so that ``load_policy`` can import it).

    Public API::

        loss, info = policy.compute_loss({"obs": [B, n_obs_steps, obs_dim], "action": [B, H, A]})
        actions = policy.predict_action_chunk(obs)      # [B, n_action_steps, A], env units
        policy.save_pretrained(path); Policy.from_pretrained(path)
    """

    name: ClassVar[str]
    config_class: ClassVar[type[PolicyConfig]]
    #: What the policy was trained on, kept in ``config.json`` as ``"trained_on"`` (set by
    #: ``train_policy``: ``dataset_id``, ``env_id``, ``env_kwargs``, ``action_low`` /
    #: ``action_high`` of the dataset's action space); None when unknown.
    trained_on: dict[str, Any] | None = None

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        own_name = cls.__dict__.get("name")
        if cls.__module__.partition(".")[0] == _PACKAGE and own_name is not None:
            _REGISTRY[own_name] = cls
        elif own_name is None or ":" not in own_name:
            if own_name is not None:
                raise TypeError(
                    f"{cls.__qualname__}.name = {own_name!r}: the built-in names are reserved; "
                    f"a policy of your own is named by its import path "
                    f"{cls.__module__}:{cls.__qualname__} (set automatically: drop the name)"
                )
            cls.name = f"{cls.__module__}:{cls.__qualname__}"

    def __init__(self, config: PolicyConfig, stats: Mapping[str, Any] | None = None) -> None:
        super().__init__()
        if not isinstance(config, self.config_class):
            raise TypeError(
                f"{type(self).__name__} needs a {self.config_class.__name__}, "
                f"got {type(config).__name__}"
            )
        self.config = config
        # Fraction of training done, set by the trainer before each step (methods whose loss
        # follows a schedule read it; 0 outside training).
        self.train_progress = 0.0
        self.cond_dim = config.n_obs_steps * config.obs_dim
        self.normalizer = Normalizer(config.obs_dim, config.action_dim, stats, config.range_eps)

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
        loss, info = self._batch_loss(s, a1, batch)
        return loss, {k: v.detach() for k, v in info.items()}

    def _batch_loss(
        self, s: Tensor, a1: Tensor, batch: Mapping[str, Tensor]
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """:meth:`_loss`; a method that needs more of the batch than its windows' observations
        and chunks (e.g. their ``"episode"`` indices) overrides this."""
        return self._loss(s, a1)

    def check_training_data(self, dataset: Any) -> None:
        """Raise ``ValueError`` if ``dataset`` lacks something this policy's training needs
        beyond windows of the right shapes (the trainer checks those); nothing by default."""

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
        config = {
            "type": self.name,
            "format_version": FORMAT_VERSION,
            "config_version": self.config.VERSION,
            **self.config.to_dict(),
        }
        if self.trained_on is not None:
            config["trained_on"] = self.trained_on
        (directory / CONFIG_NAME).write_text(json.dumps(config, indent=2) + "\n")
        save_file(cpu_state_dict(self), directory / WEIGHTS_NAME, metadata={"type": self.name})

    def save_pretrained(self, path: str | os.PathLike) -> Path:
        """Save as a checkpoint directory; the write is atomic (see ``atomic_write_dir``)."""
        return atomic_write_dir(path, self.write_pretrained)

    @classmethod
    def upgrade_state(cls, state: dict[str, Tensor], version: int) -> dict[str, Tensor]:
        """The weights of a checkpoint written at config ``version`` (< ``VERSION``) under
        today's state-dict keys (see :meth:`PolicyConfig.upgrade`)."""
        return state

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, **inference: Any) -> Policy:
        """Load a checkpoint directory; on ``Policy`` itself, whatever kind it holds.

        ``inference`` sets fields of the config's ``INFERENCE_FIELDS`` (how actions are drawn,
        e.g. ``num_inference_steps=100`` for DP); the weights are the checkpoint's."""
        path = Path(path)
        policy_cls, fields, version = _read_config(path)
        trained_on = fields.pop("trained_on", None)
        kind = policy_cls.name
        if cls is not Policy and not issubclass(policy_cls, cls):
            raise ValueError(
                f"{path / CONFIG_NAME} holds a {kind!r} policy, not {cls.__name__}; "
                "use policies.load_policy(path) to load any kind"
            )
        config_class = policy_cls.config_class
        allowed = config_class.INFERENCE_FIELDS
        for name in inference:
            if name not in allowed:
                raise ConfigError(
                    f"{name!r} cannot be changed on a trained {kind} policy (it shapes the "
                    f"weights or the training); fields a loaded {kind} policy may change: "
                    f"{', '.join(allowed)}"
                )
        try:
            if version < config_class.VERSION:
                fields = config_class.upgrade(dict(fields), version)
            config = config_class.from_dict({**fields, **inference})
        except ConfigError as exc:
            raise ConfigError(f"{path / CONFIG_NAME}: {exc}") from exc
        policy = policy_cls(config)
        state = read_safetensors(path / WEIGHTS_NAME, f"{kind} checkpoint weights")
        if version < config_class.VERSION:
            state = policy_cls.upgrade_state(dict(state), version)
        _check_state(policy.state_dict(), state, path)
        policy.load_state_dict(state)
        policy.trained_on = trained_on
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


def load_policy(path: str | os.PathLike, **inference: Any) -> Policy:
    """Load any saved policy (``config.json`` names its type); ``inference`` sets fields of its
    config's ``INFERENCE_FIELDS`` (e.g. ``num_inference_steps=100``, ``prior_temperature=0.25``)."""
    return Policy.from_pretrained(path, **inference)


def _read_config(path: Path) -> tuple[type[Policy], dict[str, Any], int]:
    """The checkpoint's policy class, its config fields and their config version."""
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
    try:
        policy_cls = policy_class(kind)
    except ValueError as exc:
        raise ValueError(f"{config_path} has type={kind!r}: {exc}") from exc
    version = data.get("format_version", FORMAT_VERSION)
    if version != FORMAT_VERSION:
        raise ValueError(
            f"{config_path} has format_version={version!r}; this code reads {FORMAT_VERSION}"
        )
    # Checkpoints written before config versions existed are version 1.
    config_version = data.get("config_version", 1)
    newest = policy_cls.config_class.VERSION
    if type(config_version) is not int or not 1 <= config_version <= newest:
        valid = ", ".join(str(v) for v in range(1, newest + 1))
        raise ConfigError(
            f"{config_path} has config_version={config_version!r}; this code reads "
            f"{policy_cls.config_class.__name__} version(s) {valid} (a newer checkpoint needs "
            "the newer code that wrote it)"
        )
    fields = {k: v for k, v in data.items() if k not in _RESERVED_KEYS}
    return policy_cls, fields, config_version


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
