"""Training budgets (protocols) and ``train_policy``: one policy, one dataset, the task's defaults.

A :class:`Protocol` is the budget a comparison trains and evaluates with: demos, steps per
policy, training seeds, evaluation rollouts, learning rate. ``vfp compare`` takes one by name
(``--protocol``), or the task's own (``TaskSpec.protocol``). :func:`train_policy` builds a
policy with the task's settings for every method (``TaskSpec.n_action_steps``), reads the
dataset's training windows and runs :func:`policies.train`; ``vfp train`` calls it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from policies.registry import make_policy
from policies.trainer import TrainConfig, train

__all__ = [
    "DEFAULT_PROTOCOL",
    "PROTOCOLS",
    "Protocol",
    "dataset_env_id",
    "get_protocol",
    "train_policy",
]


@dataclass(frozen=True)
class Protocol:
    """A comparison budget: demos, training steps, seeds and evaluation rollouts."""

    name: str
    """Name ``--protocol`` selects it by."""
    n_demos: int
    """Demonstrations generated for it (its default dataset holds exactly these)."""
    train_steps: int
    """Optimiser steps per policy (unless ``policy_steps`` names the policy)."""
    train_seeds: int
    """Training seeds per policy (0 .. n - 1); results report their mean and spread."""
    n_eval_episodes: int
    """Evaluation rollouts per policy, from ``eval_seed`` on, shared by every policy."""
    batch_size: int = TrainConfig.batch_size
    """Windows per optimiser step."""
    lr: float = TrainConfig.lr
    """Peak AdamW learning rate."""
    demo_seed: int = 0
    """Seed of the demo generator."""
    eval_seed: int = 10_000
    """First evaluation seed (held out from the demos' seeds)."""
    policy_steps: dict[str, int] = field(default_factory=dict)
    """Per-policy step counts: a method whose step costs more gets fewer, for equal CPU time."""

    def steps_for(self, policy: str) -> int:
        """Training steps of ``policy`` under this protocol."""
        return self.policy_steps.get(policy, self.train_steps)

    def scaled(self, factor: float) -> Protocol:
        """This budget with every policy's steps times ``factor`` (rounded, at least 1): the
        split between the policies, and so their equal CPU time, is kept."""
        check_budget_scale(factor)

        def scale(steps: int) -> int:
            return max(1, round(steps * factor))

        return replace(
            self,
            train_steps=scale(self.train_steps),
            policy_steps={name: scale(steps) for name, steps in self.policy_steps.items()},
        )


def check_budget_scale(factor: Any) -> None:
    """``ValueError`` unless ``factor`` is a finite number > 0 (a budget's scale)."""
    number = isinstance(factor, (int, float)) and not isinstance(factor, bool)
    if not (number and math.isfinite(factor) and factor > 0):
        raise ValueError(f"budget_scale={factor!r}; expected a number > 0")


DEFAULT_PROTOCOL = "standard"
"""The budget a task runs at unless its ``TaskSpec.protocol`` names another."""

PROTOCOLS = {
    # Every task's default budget (TaskSpec.protocol, `vfp train`): 200 demos, DP 12,000 /
    # FlowPolicy 8,000 / VFP 7,000 steps, a split of equal CPU time per policy when it was set;
    # today's FlowPolicy and VFP steps cost more than that (docs/results/speed.md).
    "standard": Protocol("standard", n_demos=200, train_steps=12000, train_seeds=1,
                         n_eval_episodes=100, policy_steps={"fp": 8000, "vfp": 7000}),
    # `vfp quickstart`: the standard budget with FlowPolicy's and VFP's steps cut to DP's CPU
    # time at one thread (training-step ratios DP / FP 0.555, VFP / FP 1.18; docs/scaling.md).
    "quickstart": Protocol("quickstart", n_demos=200, train_steps=12000, train_seeds=1,
                           n_eval_episodes=100, policy_steps={"fp": 6700, "vfp": 5600}),
    # D3IL-like: more data, 3 training seeds, 480 evaluation rollouts.
    "paper": Protocol("paper", n_demos=480, train_steps=16000, train_seeds=3,
                      n_eval_episodes=480, policy_steps={"fp": 10000, "vfp": 9000}),
    # Meta-World (DP3 / FlowPolicy: 10 expert demos per task, 20 evaluation episodes), half the
    # standard budget's steps per policy (the same 12 : 8 : 7 split) so a group fits a CPU.
    "metaworld": Protocol("metaworld", n_demos=10, train_steps=6000, train_seeds=1,
                          n_eval_episodes=20, policy_steps={"fp": 4000, "vfp": 3500}),
    # Kitchen (vfp/Kitchen-v1): four tasks in a row need longer training than the
    # standard budget; the same 12 : 8 : 7 split, DP ~25 min at one thread on a 2-core machine
    # (docs/results/kitchen.md).
    "kitchen": Protocol("kitchen", n_demos=200, train_steps=40000, train_seeds=2,
                        n_eval_episodes=100, policy_steps={"fp": 27000, "vfp": 23000}),
    # vfp/Kitchen-v2's: twice "kitchen"'s steps, where Diffusion Policy first completes all
    # four tasks in half of the episodes (docs/results/kitchen.md).
    "kitchen-long": Protocol("kitchen-long", n_demos=200, train_steps=80000, train_seeds=2,
                             n_eval_episodes=100, policy_steps={"fp": 54000, "vfp": 46000}),
    # vfp/Sorting-v0 with its default 4 boxes: kitchen-long's steps on 500 demos, where Diffusion
    # Policy sorts all four boxes in 41 of 100 episodes (12,000 or 24,000 steps: about none;
    # docs/results/sorting.md).
    "sorting-4": Protocol("sorting-4", n_demos=500, train_steps=80000, train_seeds=2,
                          n_eval_episodes=100, policy_steps={"fp": 54000, "vfp": 46000}),
}  # fmt: skip


def get_protocol(protocol: str | Protocol | None) -> Protocol:
    """``protocol`` itself, the registered protocol of that name, or for None the default
    (:data:`DEFAULT_PROTOCOL`); ``ValueError`` listing the names otherwise."""
    if isinstance(protocol, Protocol):
        return protocol
    if protocol is None:
        protocol = DEFAULT_PROTOCOL
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; expected one of {sorted(PROTOCOLS)}")
    return PROTOCOLS[protocol]


def dataset_env_id(dataset_id: str) -> str | None:
    """The env id a Minari dataset was recorded on (None if it names none). An id that no module
    has registered in this process (a task of a user's package) is registered from the
    dataset's spec, whose entry point imports that package when the env is built."""
    import minari

    return _registered_env_id(minari.load_dataset(dataset_id).env_spec)


def _registered_env_id(spec: Any) -> str | None:
    """``spec.id``, registered from the spec's entry point if this process has not yet."""
    import gymnasium as gym

    if spec is None:
        return None
    if spec.id not in gym.registry and isinstance(spec.entry_point, str):
        gym.register(
            id=spec.id, entry_point=spec.entry_point, max_episode_steps=spec.max_episode_steps
        )
    return spec.id


def _trained_on(dataset_id: str, data: Any) -> dict[str, Any]:
    """What a policy trained on ``dataset_id`` (the loaded Minari dataset ``data``) records: the
    dataset, its env and action space."""
    from gymnasium import spaces

    spec, space = data.env_spec, data.action_space
    record: dict[str, Any] = {
        "dataset_id": dataset_id,
        "env_id": None if spec is None else spec.id,
        "env_kwargs": {} if spec is None else dict(spec.kwargs),
    }
    if isinstance(space, spaces.Box):
        record["action_low"], record["action_high"] = space.low.tolist(), space.high.tolist()
    return record


def train_policy(
    name: str,
    dataset_id: str,
    out: str | Path,
    steps: int | None = None,
    seed: int = 0,
    preset: str = "d3il",
    protocol: str | Protocol | None = DEFAULT_PROTOCOL,
    batch_size: int | None = None,
    lr: float | None = None,
    resume: bool = False,
    device: str | None = None,
    overrides: dict[str, Any] | None = None,
    progress: bool = True,
    dataset: Any = None,
    env_id: str | None = None,
):
    """Train policy ``name`` (a built-in name or ``"module:Class"``) on a Minari dataset; the EMA
    policy ends up in ``out``. Returns ``(policy, dataset)``.

    ``steps``, ``batch_size`` and ``lr`` default to ``protocol``'s for this policy. ``env_id``
    (default: the dataset's own env) selects the task's settings for every method
    (``TaskSpec.n_action_steps``), which ``overrides`` take precedence over. ``dataset`` is a
    ``SequenceDataset`` to reuse when its windows match the policy's.
    """
    import minari
    import torch

    import demos
    import vfp_envs

    proto = get_protocol(protocol)
    data = minari.load_dataset(dataset_id)  # metadata only: env spec, spaces
    if env_id is None:
        env_id = _registered_env_id(data.env_spec)
    task = vfp_envs.task_spec(env_id) if env_id is not None else vfp_envs.TaskSpec()
    overrides = {**task.policy_overrides(name), **(overrides or {})}
    cfg = make_policy(name, obs_dim=1, action_dim=1, preset=preset, **overrides).config
    windows = (cfg.n_obs_steps, cfg.horizon, cfg.n_action_steps)
    if dataset is None or (dataset.n_obs_steps, dataset.horizon, dataset.n_action_steps) != windows:
        dataset = demos.SequenceDataset(
            dataset_id, n_obs_steps=cfg.n_obs_steps, horizon=cfg.horizon,
            n_action_steps=cfg.n_action_steps,
        )  # fmt: skip
    torch.manual_seed(seed)  # identical initial weights for the same seed
    policy = make_policy(
        name, obs_dim=dataset.obs_dim, action_dim=dataset.action_dim, stats=dataset.stats,
        preset=preset, **overrides,
    )  # fmt: skip
    policy.trained_on = _trained_on(dataset_id, data)  # the EMA copy, saved, inherits it
    train_cfg = TrainConfig(
        steps=steps if steps is not None else proto.steps_for(name),
        batch_size=batch_size if batch_size is not None else proto.batch_size,
        lr=lr if lr is not None else proto.lr, seed=seed, device=device, progress=progress,
    )  # fmt: skip
    return train(policy, dataset, train_cfg, out=out, resume=resume), dataset
