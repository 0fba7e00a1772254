"""Policy speed side by side (``d3il`` preset, CPU): inference latency and training-step time.

Ratios printed at the end (targets from the policy-zoo issue): DP latency >= 4x VFP's, VFP
latency <= 1.25x FP's, VFP training step <= 1.5x FP's. VFP's prior is timed on its own too.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import policies
from tests.benchmarks.conftest import ratio, record

OBS_DIM, ACTION_DIM, BATCH = 4, 2, 256
STATS = {
    "obs": {"min": -np.ones(OBS_DIM, np.float32), "max": np.ones(OBS_DIM, np.float32)},
    "action": {"min": -np.ones(ACTION_DIM, np.float32), "max": np.ones(ACTION_DIM, np.float32)},
}


def _policy(name: str) -> policies.Policy:
    torch.manual_seed(0)
    return policies.make_policy(name, OBS_DIM, ACTION_DIM, stats=STATS, preset="d3il")


@pytest.mark.parametrize("batch", [1, 64])
@pytest.mark.parametrize("name", policies.POLICY_NAMES)
def test_predict_action_chunk_latency(benchmark, name, batch):
    policy = _policy(name).eval()
    obs = torch.rand(batch, policy.config.n_obs_steps, OBS_DIM) * 2 - 1
    for _ in range(10):  # warm-up
        policy.predict_action_chunk(obs)
    benchmark.extra_info.update(nfe=policy.nfe, active_parameters=policy.active_parameters())
    benchmark(policy.predict_action_chunk, obs)
    record(benchmark, f"latency:{name}:b{batch}")
    if name == "vfp":
        b, lat = f"batch {batch}", f"latency:{{}}:b{batch}".format
        ratio(f"{b}: DP latency / VFP latency", lat("dp"), lat("vfp"), 4.0)
        ratio(f"{b}: VFP latency / FP latency", lat("vfp"), lat("fp"), 1.25)
        ratio(f"{b}: VFP latency / FM latency", lat("vfp"), lat("fm"))
        ratio(f"{b}: VFP prior share of latency", f"prior:b{batch}", lat("vfp"))


@pytest.mark.parametrize("batch", [1, 64])
def test_vfp_prior_sampling(benchmark, batch):
    """The prior's share of VFP's latency: ``sample_latent`` alone."""
    policy = _policy("vfp").eval()
    obs = torch.rand(batch, policy.config.n_obs_steps, OBS_DIM) * 2 - 1
    for _ in range(10):
        policy.sample_latent(obs)
    benchmark(policy.sample_latent, obs)
    record(benchmark, f"prior:b{batch}")


@pytest.mark.parametrize("name", policies.POLICY_NAMES)
def test_training_step(benchmark, name):
    policy = _policy(name).train()
    cfg = policy.config
    gen = torch.Generator().manual_seed(0)
    batch = {
        "obs": torch.rand(BATCH, cfg.n_obs_steps, OBS_DIM, generator=gen) * 2 - 1,
        "action": torch.rand(BATCH, cfg.horizon, ACTION_DIM, generator=gen) * 2 - 1,
    }
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-4)

    def step():
        loss, _ = policy(batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    for _ in range(3):
        step()
    benchmark.extra_info["batch_size"] = BATCH
    benchmark.pedantic(step, rounds=15, iterations=1)
    record(benchmark, f"train:{name}")
    if name == "vfp":
        ratio("training step: VFP / FP", "train:vfp", "train:fp", 1.5)
        ratio("training step: DP / FP", "train:dp", "train:fp")
