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


def _cuda_block(fn, obs: torch.Tensor, n: int):
    """``n`` calls, each ending with its result copied to the host, as a control loop does
    before the env can step (which waits for the GPU's work of that call)."""

    def run() -> None:
        for _ in range(n):
            fn(obs).cpu()

    return run


@needs_cuda
@pytest.mark.parametrize("batch", [1, 64])
def test_latency_ratios_cuda(batch):
    """:func:`test_latency_ratios` on the GPU: 40 alternated rounds, each call synchronised."""
    calls = {}
    for name in policies.POLICY_NAMES:
        policy = _policy(name, "cuda").eval()
        obs = (torch.rand(batch, policy.config.n_obs_steps, OBS_DIM) * 2 - 1).cuda()
        calls[f"lat:{name}"] = _cuda_block(policy.predict_action_chunk, obs, BLOCK[batch])
        if name == "vfp":
            calls["lat:prior"] = _cuda_block(policy.sample_latent, obs, BLOCK[batch])
    interleave({f"{k}:b{batch}:cuda": f for k, f in calls.items()}, rounds=40, warmup=5)
    b, lat = f"batch {batch}, CUDA", f"lat:{{}}:b{batch}:cuda".format
    ratio(f"{b}: DP latency / VFP latency", lat("dp"), lat("vfp"), 10.0)
    ratio(f"{b}: VFP latency / FP latency", lat("vfp"), lat("fp"), 1.0)
    ratio(f"{b}: VFP latency / FM latency", lat("vfp"), lat("fm"))
    ratio(f"{b}: VFP prior share of latency", lat("prior"), lat("vfp"))
    for name in policies.POLICY_NAMES:
        rate(f"{b}: {name} predictions/s", lat(name), BLOCK[batch])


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
        steps = {f"train:{name}:{threads}": _training_step(name) for name in policies.POLICY_NAMES}
        interleave(steps, rounds=40, warmup=3)
    t = f"training step, {THREADS[threads]} thread(s)"
    ratio(f"{t}: VFP / FP", f"train:vfp:{threads}", f"train:fp:{threads}", 1.5)
    ratio(f"{t}: DP / FP", f"train:dp:{threads}", f"train:fp:{threads}")


@needs_cuda
def test_training_step_ratios_cuda():
    """:func:`test_training_step_ratios` on the GPU, each step synchronised; also steps/s."""
    steps = {f"train:{name}:cuda": _training_step(name, "cuda") for name in policies.POLICY_NAMES}
    interleave(steps, rounds=40, warmup=5)
    ratio("training step, CUDA: VFP / FP", "train:vfp:cuda", "train:fp:cuda", 1.5)
    ratio("training step, CUDA: DP / FP", "train:dp:cuda", "train:fp:cuda")
    for name in policies.POLICY_NAMES:
        rate(f"training step, CUDA: {name} steps/s (batch {BATCH})", f"train:{name}:cuda", 1)
