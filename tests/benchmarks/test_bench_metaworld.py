"""Meta-World speed: scripted demo episodes per minute (against Meta-World's own env and expert
in a bare loop), and evaluation episodes per second in a vector env (against one env).

Printed at the end: episodes/min and /s, and the ratios (our wrapper's cost; the vector
env's speed-up).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import demos
import policies
from evaluation.evaluate import evaluate
from tests.benchmarks.conftest import rate, ratio, record

TASK = "reach"
DEMO_EPISODES = 10
EVAL_EPISODES = 16


def test_metaworld_raw_expert_episodes(benchmark):
    """Baseline: Meta-World's goal-observable env and scripted policy, no wrapper, no noise."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE
    from metaworld.policies import ENV_POLICY_MAP

    env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{TASK}-v3-goal-observable"]()
    env._freeze_rand_vec, env.seeded_rand_vec, env.max_path_length = False, True, 1 << 30
    policy = ENV_POLICY_MAP[f"{TASK}-v3"]()
    seeds = iter(range(10**9))

    def run():
        for _ in range(DEMO_EPISODES):
            env.seed(next(seeds))
            obs, _ = env.reset()
            for _ in range(200):
                obs, _, _, _, info = env.step(policy.get_action(obs))
                if info["success"]:
                    break

    benchmark.pedantic(run, rounds=3, iterations=1)
    record(benchmark, "mw:raw")


def test_metaworld_demo_episodes(benchmark):
    """Our demo path: ``run_expert_episode`` on ``vfp/MetaWorld-v0`` with the noisy expert."""
    env = gym.make("vfp/MetaWorld-v0", env_name=TASK)
    expert = demos.make_expert("vfp/MetaWorld-v0", {"env_name": TASK})
    seeds = iter(range(10**9))

    def run():
        for _ in range(DEMO_EPISODES):
            demos.run_expert_episode(env, expert, seed=next(seeds))

    benchmark.extra_info["episodes_per_call"] = DEMO_EPISODES
    benchmark.pedantic(run, rounds=3, iterations=1)
    record(benchmark, "mw:demos")
    rate(f"Meta-World {TASK} scripted demo episodes/min (one process)", "mw:demos", 600)
    ratio(f"Meta-World {TASK} demo time: ours / bare Meta-World loop", "mw:demos", "mw:raw")
    env.close()


def _fp_policy() -> policies.Policy:
    torch.manual_seed(0)
    stats = {
        "obs": {"min": np.full(39, -1.0, np.float32), "max": np.full(39, 1.0, np.float32)},
        "action": {"min": np.full(4, -1.0, np.float32), "max": np.full(4, 1.0, np.float32)},
    }
    return policies.make_policy("fp", obs_dim=39, action_dim=4, stats=stats).eval()


@pytest.mark.parametrize(
    ("num_envs", "mode"), [(1, "sync"), (2, "async"), (8, "async")], ids=["one", "async2", "async8"]
)
def test_metaworld_evaluation_episodes(benchmark, num_envs, mode):
    """``EVAL_EPISODES`` full-length (200-step: untrained, it never succeeds) FlowPolicy
    episodes on ``vfp/MetaWorld-v0`` reach, env construction included (each ``evaluate``
    builds its vector env: ~0.3 s per Meta-World env)."""
    policy = _fp_policy()

    def run():
        evaluate(
            policy, "Meta-World/MT1", n_episodes=EVAL_EPISODES, seed=0, num_envs=num_envs,
            vectorization_mode=mode, progress=False, env_kwargs={"env_name": TASK},
        )  # fmt: skip

    benchmark.extra_info["episodes_per_call"] = EVAL_EPISODES
    benchmark.pedantic(run, rounds=2, iterations=1, warmup_rounds=1)
    key = f"mw:eval:{num_envs}:{mode}"
    record(benchmark, key)
    rate(f"Meta-World eval episodes/s, {num_envs} {mode} env(s)", key, EVAL_EPISODES)
    if num_envs > 1:
        ratio(f"Meta-World eval episodes/s: {num_envs} async envs / 1 env", "mw:eval:1:sync", key)
