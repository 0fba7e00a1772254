"""Policy speed side by side (``d3il`` preset): inference latency and training-step time.

Absolute times come from one benchmark per policy (CPU, default threads). The ratios (targets:
VFP latency <= 1.0x FlowPolicy's, DP latency >= 10x VFP's; VFP's training step <= 1.5x
FlowPolicy's) come from :func:`interleave`: the policies timed in alternation, on the CPU at one
torch thread and at the default thread count, and on a CUDA GPU where there is one, each
printed as a ratio of medians and of minima. VFP's prior draw is timed on its own too.
"""

from __future__ import annotations

from contextlib import contextmanager

import numpy as np
import pytest
import torch

import policies
from policies.trainer import TrainConfig, make_optimizer
from tests.benchmarks.conftest import interleave, rate, ratio, record

OBS_DIM, ACTION_DIM, BATCH = 4, 2, 256
STATS = {
    "obs": {"min": -np.ones(OBS_DIM, np.float32), "max": np.ones(OBS_DIM, np.float32)},
    "action": {"min": -np.ones(ACTION_DIM, np.float32), "max": np.ones(ACTION_DIM, np.float32)},
}


def _policy(name: str, device: str = "cpu") -> policies.Policy:
    torch.manual_seed(0)
    return policies.make_policy(name, OBS_DIM, ACTION_DIM, stats=STATS, preset="d3il").to(device)


#: The CUDA benchmarks run only where torch sees a GPU.
needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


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
        _latency_ratios(batch, threads, f"batch {batch}, {THREADS[threads]} thread(s)")


@needs_cuda
@pytest.mark.parametrize("batch", [1, 64])
def test_latency_ratios_cuda(batch):
    """:func:`test_latency_ratios` on the GPU: 40 alternated rounds, each call synchronised;
    also predictions/s."""
    _latency_ratios(batch, "cuda", f"batch {batch}, CUDA", device="cuda", warmup=5)


def _latency_ratios(batch: int, tag: str, label: str, device: str = "cpu", warmup: int = 2):
    """Time every policy's prediction (and VFP's prior draw) in alternation on ``device`` and
    report the latency ratios under ``label`` (on CUDA also each policy's predictions/s)."""
    cuda = device == "cuda"
    calls = {}
    for name in policies.POLICY_NAMES:
        policy = _policy(name, device).eval()
        obs = (torch.rand(batch, policy.config.n_obs_steps, OBS_DIM) * 2 - 1).to(device)
        calls[f"lat:{name}"] = _block(policy.predict_action_chunk, obs, BLOCK[batch], cuda)
        if name == "vfp":
            calls["lat:prior"] = _block(policy.sample_latent, obs, BLOCK[batch], cuda)
    interleave({f"{k}:b{batch}:{tag}": f for k, f in calls.items()}, rounds=40, warmup=warmup)
    lat = f"lat:{{}}:b{batch}:{tag}".format
    ratio(f"{label}: DP latency / VFP latency", lat("dp"), lat("vfp"), 10.0)
    ratio(f"{label}: VFP latency / FP latency", lat("vfp"), lat("fp"), 1.0)
    ratio(f"{label}: VFP latency / FM latency", lat("vfp"), lat("fm"))
    ratio(f"{label}: VFP prior share of latency", lat("prior"), lat("vfp"))
    if cuda:
        for name in policies.POLICY_NAMES:
            rate(f"{label}: {name} predictions/s", lat(name), BLOCK[batch])


@contextmanager
def _torch_threads(n: int):
    """torch at ``n`` threads inside the block, the previous count restored after it."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _block(fn, obs: torch.Tensor, n: int, to_host: bool = False):
    """``n`` calls of ``fn(obs)``; with ``to_host`` each result is copied to the host, as a
    control loop does before the env can step (which waits for the GPU's work of that call)."""

    def run() -> None:
        for _ in range(n):
            out = fn(obs)
            if to_host:
                out.cpu()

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


def _training_step(name: str, device: str = "cpu"):
    policy = _policy(name, device).train()
    cfg = policy.config
    gen = torch.Generator().manual_seed(0)
    batch = {
        "obs": torch.rand(BATCH, cfg.n_obs_steps, OBS_DIM, generator=gen) * 2 - 1,
        "action": torch.rand(BATCH, cfg.horizon, ACTION_DIM, generator=gen) * 2 - 1,
    }
    batch = {k: v.to(device) for k, v in batch.items()}
    optimizer = make_optimizer(list(policy.parameters()), TrainConfig(lr=1e-4))
    cuda = device == "cuda"

    def step() -> None:
        loss, _ = policy(batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if cuda:  # the step's kernels, not only their launch
            torch.cuda.synchronize()

    return step


@pytest.mark.parametrize("threads", list(THREADS))
def test_training_step_ratios(threads):
    """Every policy's training step in alternation, 40 rounds, at ``threads`` torch threads."""
    with _torch_threads(THREADS[threads]):
        _training_step_ratios(threads, f"training step, {THREADS[threads]} thread(s)", "cpu", 3)


@needs_cuda
def test_training_step_ratios_cuda():
    """:func:`test_training_step_ratios` on the GPU, each step synchronised; also steps/s."""
    _training_step_ratios("cuda", "training step, CUDA", "cuda", 5)


def _training_step_ratios(tag: str, label: str, device: str, warmup: int) -> None:
    steps = {f"train:{n}:{tag}": _training_step(n, device) for n in policies.POLICY_NAMES}
    interleave(steps, rounds=40, warmup=warmup)
    ratio(f"{label}: VFP / FP", f"train:vfp:{tag}", f"train:fp:{tag}", 1.5)
    ratio(f"{label}: DP / FP", f"train:dp:{tag}", f"train:fp:{tag}")
    if device == "cuda":
        for name in policies.POLICY_NAMES:
            rate(f"{label}: {name} steps/s (batch {BATCH})", f"train:{name}:{tag}", 1)
