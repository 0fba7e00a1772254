"""The CUDA path, on a machine with a GPU (skipped elsewhere): training on the GPU learns what
training on the CPU learns and resumes exactly, its checkpoints load on the CPU with the same
weights, the same weights and noise give the same actions on both devices, and evaluation
runs on the GPU reproducibly."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import policies
from evaluation import evaluate
from tests.test_policies import (
    NAMES,
    ToyDataset,
    check_bimodal_toy,
    check_resume_equals_uninterrupted_run,
    quick,
    tiny,
)

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


def _obs(n: int = 5) -> torch.Tensor:
    return torch.linspace(-1, 1, n).reshape(n, 1, 1).repeat(1, 2, 1)


def _actions_with_noise(policy: policies.Policy, obs: torch.Tensor, noise: torch.Tensor):
    """Actions from ``noise`` with nothing drawn: DP's and FlowPolicy's sampler started from it,
    VFP's one step from it for the fixed latent code 0 (its prior's draw left out)."""
    if policy.name == "vfp":
        z = torch.zeros(len(obs), dtype=torch.long)  # the first expert's code
        return policy.decode(obs, z, noise=noise).cpu()
    policy.noise = lambda batch, generator=None: noise[:batch].to(policy.device)
    try:
        return policy.predict_action_chunk(obs).cpu()
    finally:
        del policy.noise


@pytest.mark.parametrize("name", NAMES)
def test_a_cuda_checkpoint_loads_on_the_cpu_and_acts_alike(name, tmp_path):
    trained = policies.train(tiny(name), ToyDataset(), quick(5, device="cuda"))
    assert trained.device.type == "cuda"
    loaded = policies.load_policy(trained.save_pretrained(tmp_path / name))
    assert loaded.device.type == "cpu"
    on_cpu = loaded.state_dict()
    for key, value in trained.state_dict().items():
        assert torch.equal(value.cpu(), on_cpu[key]), key
    # a seeded CUDA generator draws the same actions twice
    obs = _obs()
    a, b = (
        trained.predict_action_chunk(obs, generator=torch.Generator("cuda").manual_seed(3))
        for _ in range(2)
    )
    assert a.device.type == "cuda" and torch.equal(a, b)
    # the same weights and the same noise: the same actions, to float32 rounding
    cfg = trained.config
    noise = torch.randn(len(obs), cfg.horizon, cfg.action_dim, generator=torch.Generator())
    gpu, cpu = _actions_with_noise(trained, obs, noise), _actions_with_noise(loaded, obs, noise)
    torch.testing.assert_close(gpu, cpu, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("name", NAMES)
def test_resume_on_cuda_equals_the_uninterrupted_run(name, tmp_path):
    check_resume_equals_uninterrupted_run(name, tmp_path, "cuda")


@pytest.mark.slow
def test_training_on_cuda_learns_the_bimodal_toy_as_on_the_cpu():
    """The CPU test's assertions (DP and VFP commit to a mode, one-step FM averages), with
    every policy trained and sampled on the GPU."""
    check_bimodal_toy("cuda")


@pytest.mark.slow
def test_evaluation_of_a_cuda_policy_is_reproducible(avoiding_dataset, tmp_path):
    from policies import train_policy

    tiny_net = {"mlp_width": 32, "mlp_depth": 1}
    policy, _ = train_policy(
        "vfp", avoiding_dataset, tmp_path / "vfp", 20, overrides=tiny_net, device="cuda",
        progress=False,
    )  # fmt: skip
    assert policy.device.type == "cuda"
    runs = [
        evaluate(policy, "vfp/Avoiding-v0", n_episodes=4, seed=7, progress=False) for _ in range(2)
    ]
    assert runs[0].n_episodes == 4 and runs[0].episode_modes == runs[1].episode_modes
    for a, b in zip(runs[0].trajectories, runs[1].trajectories, strict=True):
        np.testing.assert_array_equal(a, b)
