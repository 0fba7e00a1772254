"""Scripted expert of ``vfp/MetaWorld-v0``: Meta-World's own hand-written policy for the task
(``metaworld.policies``), with small Gaussian action noise."""

from __future__ import annotations

import warnings

import numpy as np

from demos.experts.base import ScriptedExpert
from vfp_envs.metaworld import ENV_ID, canonical_task

#: Standard deviation of the Gaussian noise added to every expert action (action units; the
#: action range is [-1, 1]). 0.1 kept the expert at 100% success on the Hard group's tasks.
ACTION_NOISE = 0.1


def expert_policy_class(env_name: str) -> type:
    """Meta-World's scripted policy class for a task, looked up in
    ``metaworld.policies.ENV_POLICY_MAP`` (``ValueError`` if the task has none)."""
    from metaworld.policies import ENV_POLICY_MAP

    task = canonical_task(env_name)
    try:
        return ENV_POLICY_MAP[f"{task}-v3"]
    except KeyError:
        have = sorted(k.removesuffix("-v3") for k in ENV_POLICY_MAP)
        raise ValueError(
            f"Meta-World task {task!r} has no scripted expert in metaworld.policies; tasks "
            f"with one: {', '.join(have)}"
        ) from None


class MetaWorldExpert(ScriptedExpert):
    """Meta-World's scripted policy for ``env_name`` (e.g. ``SawyerHammerV3Policy``), plus
    Gaussian action noise of std ``action_noise`` drawn from the episode's generator, clipped
    to [-1, 1]. It reads only the 39-D observation (which carries the goal).

    One behaviour, so one expert mode (``0``); the env reports no modes (``info["mode"]`` is
    always -1, see ``vfp_envs.metaworld.MetaWorldEnv``).
    """

    env_id = ENV_ID
    num_modes = 1

    def __init__(self, env_name: str | None = None, action_noise: float = ACTION_NOISE) -> None:
        super().__init__()
        if env_name is None:
            raise ValueError(f"{ENV_ID}'s expert needs env_name=<task> (the env's argument)")
        if not action_noise >= 0:
            raise ValueError(f"action_noise must be >= 0, got {action_noise!r}")
        self.env_name = canonical_task(env_name)
        self.policy = expert_policy_class(self.env_name)()
        self.action_noise = float(action_noise)
        self.rng = np.random.default_rng(0)

    @property
    def mode_names(self) -> tuple[str, ...]:
        return (f"{self.env_name} scripted",)

    def _plan(self, obs: np.ndarray, rng: np.random.Generator) -> None:
        self.rng = rng

    def act(self, obs: np.ndarray) -> np.ndarray:
        with warnings.catch_warnings():  # "Constant(s) may be too high": it clips, as we do
            warnings.simplefilter("ignore", UserWarning)
            action = self.policy.get_action(np.asarray(obs, dtype=np.float64))
        if self.action_noise:
            action = action + self.rng.normal(0.0, self.action_noise, size=action.shape)
        return np.clip(action, -1.0, 1.0).astype(np.float32)
