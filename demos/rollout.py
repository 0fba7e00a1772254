"""Run a scripted expert in its env and record the episode (Minari's buffer layout)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from demos.experts import ScriptedExpert


@dataclass
class Episode:
    """One recorded episode: ``observations`` has one entry more than ``actions``."""

    seed: int
    demo_mode: int
    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray
    infos: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def success(self) -> bool:
        return bool(self.infos["is_success"][-1])

    @property
    def final_mode(self) -> int:
        return int(self.infos["mode"][-1])

    def __len__(self) -> int:
        return len(self.actions)


def run_expert_episode(
    env: gym.Env, expert: ScriptedExpert, seed: int, mode: int | None = None
) -> Episode:
    """Roll out ``expert`` once; the env is reset with ``seed`` and the expert's noise is drawn
    from a generator seeded by the same ``seed``, so an episode is a pure function of it."""
    rng = np.random.default_rng(seed)
    obs, info = env.reset(seed=seed)
    chosen = expert.reset(obs, rng, mode)
    observations, actions, rewards, terms, truncs = [obs], [], [], [], []
    infos: dict[str, list[Any]] = {"mode": [info["mode"]], "is_success": [info["is_success"]]}
    while True:
        action = expert.act(obs)
        obs, reward, terminated, truncated, info = env.step(action)
        observations.append(obs)
        actions.append(action)
        rewards.append(reward)
        terms.append(terminated)
        truncs.append(truncated)
        infos["mode"].append(info["mode"])
        infos["is_success"].append(info["is_success"])
        if terminated or truncated:
            break
    n = len(observations)
    return Episode(
        seed=seed,
        demo_mode=chosen,
        observations=np.asarray(observations, dtype=np.float32),
        actions=np.asarray(actions, dtype=np.float32),
        rewards=np.asarray(rewards, dtype=np.float64),
        terminations=np.asarray(terms, dtype=bool),
        truncations=np.asarray(truncs, dtype=bool),
        infos={
            "mode": np.asarray(infos["mode"], dtype=np.int64),
            "demo_mode": np.full(n, chosen, dtype=np.int64),
            "is_success": np.asarray(infos["is_success"], dtype=bool),
        },
    )
