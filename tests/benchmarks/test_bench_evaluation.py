"""Evaluation throughput: a vector env with batched inference vs one env, same policy.

Ratio printed at the end: episodes per second of the vector env over the single env.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import policies
from evaluation.evaluate import evaluate
from tests.benchmarks.conftest import ratio, record

EPISODES = 16


def _fp_policy() -> policies.Policy:
    torch.manual_seed(0)
    lo, hi = np.array([0.2, -0.35] * 2, np.float32), np.array([0.85, 0.45] * 2, np.float32)
    stats = {
        "obs": {"min": lo, "max": hi},
        "action": {"min": np.full(2, -0.01, np.float32), "max": np.full(2, 0.01, np.float32)},
    }
    return policies.make_policy("fp", obs_dim=4, action_dim=2, stats=stats).eval()


@pytest.mark.parametrize(
    "num_envs,mode", [(1, "sync"), (8, "sync"), (8, "async")], ids=["single", "sync8", "async8"]
)
def test_evaluation_episodes(benchmark, num_envs, mode):
    """``EPISODES`` Avoiding episodes of an (untrained) FlowPolicy; each call also times 110
    batch-1 predictions for the latency figure (~50 ms, the same in every variant)."""
    policy = _fp_policy()

    def run():
        evaluate(
            policy, "vfp/Avoiding-v0", n_episodes=EPISODES, seed=0, num_envs=num_envs,
            vectorization_mode=mode, progress=False,
        )  # fmt: skip

    benchmark.extra_info["episodes_per_call"] = EPISODES
    benchmark.pedantic(run, rounds=3, iterations=1, warmup_rounds=1)
    record(benchmark, f"eval:{num_envs}:{mode}")
    if num_envs == 8 and mode == "async":
        ratio("eval episodes/s: 8 sync envs / 1 env", "eval:1:sync", "eval:8:sync")
        ratio("eval episodes/s: 8 async envs / 1 env", "eval:1:sync", "eval:8:async")
