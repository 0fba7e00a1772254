"""Env stepping speed vs a raw MuJoCo loop of the same model, and demo generation speed."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import demos
import vfp_envs
from tests.benchmarks.conftest import rate, ratio, record

STEPS = 2000
#: Env steps/s targets per core (issues): the box tasks must stay fast enough for evaluation.
STEP_TARGETS = {"vfp/Pushing-v0": 2000, "vfp/Sorting-v0": 2000}


def _actions(space: gym.spaces.Box) -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.uniform(space.low, space.high, size=(STEPS, *space.shape)).astype(np.float32)


@pytest.mark.parametrize("env_id", vfp_envs.ENV_IDS)
def test_raw_mujoco_loop(benchmark, env_id):
    """Baseline: ``mj_step`` with the env's substeps and nothing around it."""
    env = gym.make(env_id).unwrapped
    env.reset(seed=0)
    model, data, n = env.model, env.data, env.frame_skip
    ctrl = _actions(env.action_space)[:, : model.nu] * 0 + data.ctrl

    def run():
        for c in ctrl:
            data.ctrl[:] = c
            mujoco.mj_step(model, data, nstep=n)

    benchmark.extra_info["steps_per_call"] = STEPS
    benchmark(run)
    record(benchmark, f"raw:{env_id}")
    env.close()


@pytest.mark.parametrize("env_id", vfp_envs.ENV_IDS)
def test_env_step_random_actions(benchmark, env_id):
    """The env's own step (unwrapped) with random actions, resetting on episode end."""
    env = gym.make(env_id).unwrapped
    actions = _actions(env.action_space)
    env.reset(seed=0)

    def run():
        for a in actions:
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()

    benchmark.extra_info["steps_per_call"] = STEPS
    benchmark(run)
    record(benchmark, f"env:{env_id}")
    rate(f"{env_id} env steps/s (one core)", f"env:{env_id}", STEPS, STEP_TARGETS.get(env_id))
    # env speed as a fraction of the raw loop = raw time / env time (target >= 0.5)
    ratio(
        f"{env_id} env steps/s as a fraction of the raw loop", f"raw:{env_id}", f"env:{env_id}", 0.5
    )
    env.close()


@pytest.mark.parametrize("env_id", sorted(demos.EXPERTS))
def test_scripted_demo_episodes(benchmark, env_id):
    """Scripted expert episodes (one process), including env resets."""
    env = gym.make(env_id)
    expert = demos.make_expert(env_id)
    seeds = iter(range(10**9))

    def run():
        for _ in range(20):
            demos.run_expert_episode(env, expert, seed=next(seeds))

    benchmark.extra_info["episodes_per_call"] = 20
    benchmark.pedantic(run, rounds=3, iterations=1)
    record(benchmark, f"demos:{env_id}")
    rate(f"{env_id} scripted demo episodes/min (one process)", f"demos:{env_id}", 20 * 60)
    env.close()
