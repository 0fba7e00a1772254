"""Policy speed side by side (``d3il`` preset, CPU): inference latency and training-step time.

Absolute times come from one benchmark per policy (default threads). The ratios (targets from
the speed issue: VFP latency <= 1.0x FlowPolicy's, DP latency >= 10x VFP's; VFP's training step
<= 1.5x FlowPolicy's) come from :func:`interleave`: the policies timed in alternation, at one
torch thread and at the default thread count, each printed as a ratio of medians and of minima.
VFP's prior draw is timed on its own too.
"""

from __future__ import annotations

from contextlib import contextmanager

import numpy as np
import pytest
import torch

import policies
from policies.trainer import TrainConfig, make_optimizer
from tests.benchmarks.conftest import interleave, ratio, record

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


#: Thread counts the ratios are measured at: one, and torch's default on this machine.
THREADS = {"t1": 1, "tdefault": torch.get_num_threads()}
#: Predictions per timed block (batch 1 and 64): a block lasts a few milliseconds or more.
BLOCK = {1: 50, 64: 5}


@pytest.mark.parametrize("threads", list(THREADS))
@pytest.mark.parametrize("batch", [1, 64])
def test_latency_ratios(batch, threads):
    """Every policy's ``predict_action_chunk`` (and VFP's prior draw) in alternation, 40 rounds
    of a block of predictions each, at ``threads`` torch threads."""
    with _torch_threads(THREADS[threads]):
        calls = {}
        for name in policies.POLICY_NAMES:
            policy = _policy(name).eval()
            obs = torch.rand(batch, policy.config.n_obs_steps, OBS_DIM) * 2 - 1
            calls[f"lat:{name}"] = _block(policy.predict_action_chunk, obs, BLOCK[batch])
            if name == "vfp":
                calls["lat:prior"] = _block(policy.sample_latent, obs, BLOCK[batch])
        interleave({f"{k}:b{batch}:{threads}": f for k, f in calls.items()}, rounds=40)
    b, lat = f"batch {batch}, {THREADS[threads]} thread(s)", f"lat:{{}}:b{batch}:{threads}".format
    ratio(f"{b}: DP latency / VFP latency", lat("dp"), lat("vfp"), 10.0)
    ratio(f"{b}: VFP latency / FP latency", lat("vfp"), lat("fp"), 1.0)
    ratio(f"{b}: VFP latency / FM latency", lat("vfp"), lat("fm"))
    ratio(f"{b}: VFP prior share of latency", lat("prior"), lat("vfp"))


@contextmanager
def _torch_threads(n: int):
    """torch at ``n`` threads inside the block, the previous count restored after it."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _block(fn, obs: torch.Tensor, n: int):
    def run() -> None:
        for _ in range(n):
            fn(obs)

    return run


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
    step = _training_step(name)
    for _ in range(3):
        step()
    benchmark.extra_info["batch_size"] = BATCH
    benchmark.pedantic(step, rounds=15, iterations=1)
    record(benchmark, f"train:{name}")


def _training_step(name: str):
    policy = _policy(name).train()
    cfg = policy.config
    gen = torch.Generator().manual_seed(0)
    batch = {
        "obs": torch.rand(BATCH, cfg.n_obs_steps, OBS_DIM, generator=gen) * 2 - 1,
        "action": torch.rand(BATCH, cfg.horizon, ACTION_DIM, generator=gen) * 2 - 1,
    }
    optimizer = make_optimizer(list(policy.parameters()), TrainConfig(lr=1e-4))

    def step() -> None:
        loss, _ = policy(batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    return step


@pytest.mark.parametrize("threads", list(THREADS))
def test_training_step_ratios(threads):
    """Every policy's training step in alternation, 40 rounds, at ``threads`` torch threads."""
    with _torch_threads(THREADS[threads]):
        steps = {f"train:{name}:{threads}": _training_step(name) for name in policies.POLICY_NAMES}
        interleave(steps, rounds=40, warmup=3)
    t = f"training step, {THREADS[threads]} thread(s)"
    ratio(f"{t}: VFP / FP", f"train:vfp:{threads}", f"train:fp:{threads}", 1.5)
    ratio(f"{t}: DP / FP", f"train:dp:{threads}", f"train:fp:{threads}")
