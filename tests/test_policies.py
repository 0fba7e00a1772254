"""The policy zoo: one interface, one trainer, one checkpoint format for DP, FP, FM and VFP."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

import policies
from policies.common.nets import CLOSED_FORM_MISH_MIN, ConditionalUnet1D, FiLMResidualMLP, mish

NAMES = policies.POLICY_NAMES
BC = "tests.external.my_policy:BCPolicy"
#: A VFP checkpoint of config version 1: written by the code before ``e_step`` and prior modules.
VFP_V1 = Path(__file__).parent / "data" / "vfp_config_v1"
TINY = dict(n_obs_steps=2, horizon=8, n_action_steps=4, mlp_width=32, mlp_depth=1)
TINY_VFP = dict(encoder_width=32, prior_width=32, ot_subsample=16, num_codes=4)


class ToyDataset:
    """Bimodal toy: for every state s in [-1, 1] the action chunk is +c or -c, equally likely."""

    def __init__(self, n: int = 2048, horizon: int = 8, n_obs: int = 2, c: float = 0.8, seed=0):
        rng = np.random.default_rng(seed)
        s = rng.uniform(-1, 1, (n, 1, 1)).astype(np.float32)
        self.obs = np.repeat(s, n_obs, axis=1)
        self.sign = np.where(rng.random(n) < 0.5, 1.0, -1.0).astype(np.float32)
        self.action = (self.sign[:, None, None] * c * np.ones((n, horizon, 1))).astype(np.float32)
        self.stats = {
            "obs": {"min": np.array([-1.0], np.float32), "max": np.array([1.0], np.float32)},
            "action": {"min": np.array([-1.0], np.float32), "max": np.array([1.0], np.float32)},
        }

    def __len__(self) -> int:
        return len(self.obs)

    def get_batch(self, indices):
        return {"obs": self.obs[indices], "action": self.action[indices]}


class StateToy(ToyDataset):
    """Unimodal toy: the chunk is ``0.8 * s`` (what a regression can learn)."""

    def __init__(self) -> None:
        super().__init__()
        self.action = np.repeat(0.8 * self.obs[:, :1], self.action.shape[1], axis=1)


class FailingAfter(ToyDataset):
    """A dataset whose reads fail after ``n`` batches: a crash in the middle of training."""

    def __init__(self, n: int) -> None:
        super().__init__()
        self.left = n

    def get_batch(self, indices):
        if self.left == 0:
            raise RuntimeError("simulated crash")
        self.left -= 1
        return super().get_batch(indices)


def tiny(name: str, seed: int = 0, **kw) -> policies.Policy:
    torch.manual_seed(seed)
    extra = TINY_VFP if name == "vfp" else {}
    return policies.make_policy(
        name, obs_dim=1, action_dim=1, stats=ToyDataset().stats, preset=None,
        **{**TINY, **extra, **kw},
    )  # fmt: skip


def quick(steps: int, **kw) -> policies.TrainConfig:
    """A short run on the CPU (where training is bitwise reproducible) unless ``device`` says
    otherwise: these tests hold on a GPU machine too; ``tests/test_cuda.py`` trains on CUDA."""
    kw = {"device": "cpu", **kw}
    return policies.TrainConfig(
        steps=steps, batch_size=32, lr=1e-3, warmup_steps=0, progress=False, **kw
    )


def state(policy: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in policy.state_dict().items()}


@pytest.mark.parametrize("name", NAMES)
def test_one_training_step_and_interface(name):
    policy = tiny(name)
    ds = ToyDataset()
    batch = {k: torch.from_numpy(v) for k, v in ds.get_batch(np.arange(16)).items()}
    loss, info = policy.compute_loss(batch)
    assert torch.isfinite(loss) and loss.requires_grad
    assert isinstance(info["loss"], float)
    loss.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.parameters())
    actions = policy.eval().predict_action_chunk(batch["obs"][:3])
    assert actions.shape == (3, TINY["n_action_steps"], 1)
    assert 0 < policy.active_parameters() <= sum(p.numel() for p in policy.parameters())
    policy.reset()


@pytest.mark.parametrize("name", NAMES)
def test_save_load_round_trip_gives_identical_actions(name, tmp_path):
    policy = policies.train(tiny(name), ToyDataset(), quick(3))
    path = policy.save_pretrained(tmp_path / name)
    assert sorted(p.name for p in path.iterdir()) == ["config.json", "model.safetensors"]
    loaded = policies.load_policy(path)
    assert type(loaded) is type(policy) and loaded.config == policy.config
    obs = torch.linspace(-1, 1, 5).reshape(5, 1, 1).repeat(1, 2, 1)
    a = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(7))
    b = loaded.predict_action_chunk(obs, generator=torch.Generator().manual_seed(7))
    assert torch.equal(a, b)
    # the normaliser travels with the weights
    assert np.allclose(loaded.normalizer.stats()["action"]["max"], 1.0)


def test_a_loaded_policy_changes_only_its_inference_fields(tmp_path):
    """``load_policy(path, num_inference_steps=...)``: more DDIM steps on the same weights
    (what ``vfp eval --set`` does); a field that shapes the weights is refused by name."""
    policy = policies.train(tiny("dp"), ToyDataset(), quick(3))
    path = policy.save_pretrained(tmp_path / "dp")
    more = policies.load_policy(path, num_inference_steps=3)
    assert more.nfe == 3 and policy.nfe != 3
    pairs = zip(policy.parameters(), more.parameters(), strict=True)
    assert all(torch.equal(a, b) for a, b in pairs)
    obs = torch.zeros(2, 2, 1)
    a = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(0))
    b = more.predict_action_chunk(obs, generator=torch.Generator().manual_seed(0))
    assert not torch.equal(a, b)
    with pytest.raises(policies.ConfigError, match="mlp_width.*num_inference_steps"):
        policies.load_policy(path, mlp_width=64)
    with pytest.raises(policies.ConfigError, match="num_inference_steps=500"):
        policies.load_policy(path, num_inference_steps=500)


def test_checkpoint_from_before_a_field_keeps_its_old_behaviour(tmp_path):
    """A VFP checkpoint written before ``prediction`` and the E step's fields existed loads as
    the velocity experts and random-t E step it was trained with, not as today's defaults."""
    path = shutil.copytree(VFP_V1, tmp_path / "old")
    fields = json.loads((path / "config.json").read_text())
    for name in ("prediction", "noise_scale", "assign_from_mean", "assign_at_zero", "assign_draws"):
        del fields[name]
    (path / "config.json").write_text(json.dumps(fields))
    cfg = policies.load_policy(path).config
    assert (cfg.prediction, cfg.e_step) == ("velocity", "random_t")
    assert tiny("vfp").config.prediction == "sample"  # new policies get today's defaults


def test_version_1_vfp_checkpoint_loads_and_acts_as_before():
    """A checkpoint of the code before config versions loads: renamed fields and weights, the
    same actions as that code gave (recorded with the fixture)."""
    assert "config_version" not in json.loads((VFP_V1 / "config.json").read_text())
    policy = policies.load_policy(VFP_V1)
    assert policy.config.e_step == "mean_at_zero" and policy.config.prediction == "sample"
    expected = json.loads((VFP_V1 / "expected_actions.json").read_text())
    obs = torch.tensor(expected["obs"]).reshape(-1, 1, 1)
    actions, info = policy.predict_action_chunk(
        obs, generator=torch.Generator().manual_seed(0), return_info=True
    )
    assert torch.equal(actions, torch.tensor(expected["actions"]))
    assert info["expert"].tolist() == expected["expert"]


@pytest.mark.parametrize(
    "variant", [dict(prior="diffusion"), dict(use_moe=False)], ids=["diffusion", "no-moe"]
)
def test_version_1_weight_names_are_carried_over(variant, tmp_path):
    """The prior's networks moved into ``policy.prior``: a version-1 checkpoint under the old
    weight names (written here by hand) loads to the same policy."""
    policy = policies.train(tiny("vfp", **variant), ToyDataset(), quick(3))
    path = policy.save_pretrained(tmp_path / "new")
    old = tmp_path / "old"
    old.mkdir()
    fields = json.loads((path / "config.json").read_text())
    del fields["config_version"], fields["e_step"]
    fields.update(assign_at_zero=True, assign_from_mean=True, assign_draws=1, noise_scale=1.0)
    fields.update(condition_experts_on_z=False, gate_temperature=1.0, posterior_std=None)
    (old / "config.json").write_text(json.dumps(fields))
    renames = {"prior.net.": "prior_net.", "prior.embed.": "code_embed."}
    renames["prior.gate."] = "code_gate." if variant.get("prior") != "diffusion" else "gate_net."
    state = {}
    for key, value in policy.state_dict().items():
        for new, was in renames.items():
            key = was + key[len(new) :] if key.startswith(new) else key
        state[key] = value.contiguous()
    assert not any(key.startswith("prior.") for key in state)
    save_file(state, old / "model.safetensors")
    loaded = policies.load_policy(old)
    assert loaded.config == policy.config
    obs = torch.linspace(-1, 1, 5).reshape(5, 1, 1).repeat(1, 2, 1)
    a = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(7))
    b = loaded.predict_action_chunk(obs, generator=torch.Generator().manual_seed(7))
    assert torch.equal(a, b)


def test_version_1_checkpoint_whose_actions_used_a_removed_option_is_refused(tmp_path):
    path = shutil.copytree(VFP_V1, tmp_path / "old")
    fields = json.loads((path / "config.json").read_text())
    (path / "config.json").write_text(json.dumps({**fields, "noise_scale": 0.7}))
    with pytest.raises(policies.ConfigError, match="noise_scale=0.7 .*vfp train --policy vfp"):
        policies.load_policy(path)


def test_checkpoints_record_their_config_version(tmp_path):
    for name, version in (("vfp", 2), ("fp", 1)):
        path = tiny(name).save_pretrained(tmp_path / name)
        assert json.loads((path / "config.json").read_text())["config_version"] == version


@pytest.mark.parametrize("name", NAMES)
def test_resume_equals_uninterrupted_run(name, tmp_path):
    check_resume_equals_uninterrupted_run(name, tmp_path, "cpu")


def check_resume_equals_uninterrupted_run(name: str, tmp_path: Path, device: str) -> None:
    full = policies.train(tiny(name), ToyDataset(), quick(6, device=device), out=tmp_path / "full")
    with pytest.raises(RuntimeError, match="simulated crash"):
        crashing = FailingAfter(4)
        config = quick(6, checkpoint_every=3, device=device)
        policies.train(tiny(name), crashing, config, out=tmp_path / "r")
    # the checkpoint of step 3 survived the crash and is loadable
    assert json.loads((tmp_path / "r" / "train_state" / "state.json").read_text())["step"] == 3
    config = quick(6, checkpoint_every=3, device=device)
    resumed = policies.train(tiny(name), ToyDataset(), config, out=tmp_path / "r", resume=True)
    for key, value in full.state_dict().items():
        assert torch.equal(value, resumed.state_dict()[key]), key
    assert [h["step"] for h in resumed.train_history] == [3, 6]


@pytest.mark.parametrize("name", NAMES)
def test_same_seed_same_weights_on_cpu(name):
    a = policies.train(tiny(name), ToyDataset(), quick(4, seed=5))
    b = policies.train(tiny(name), ToyDataset(), quick(4, seed=5))
    c = policies.train(tiny(name), ToyDataset(), quick(4, seed=6))
    sa, sb, sc = state(a), state(b), state(c)
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)


@pytest.mark.parametrize(
    "variant",
    [
        dict(assignment="gate"),
        dict(prior="diffusion", prior_steps=2),
        dict(use_moe=False),
        dict(num_experts=1),
        dict(use_ot=False, num_experts=3),
        dict(e_step="random_t"),
        dict(prediction="velocity"),
        dict(e_step="draw_at_zero"),
        dict(prediction="velocity", assignment="gate"),
        dict(e_step_temperature=0.2),
        dict(prior_from_e_step=True),
    ],
    ids=[
        "gate",
        "diffusion-prior",
        "no-moe",
        "k1",
        "no-ot-k3",
        "assign-random-t",
        "velocity",
        "assign-from-noise-draw",
        "velocity-gate",
        "annealed-e-step",
        "prior-from-e-step",
    ],  # fmt: skip
)
def test_vfp_variants_train_and_act(variant):
    """Every switch the ablations use builds, trains and acts (one expert, one step)."""
    policy = policies.train(tiny("vfp", **variant), ToyDataset(), quick(3))
    obs = torch.zeros(4, 2, 1)
    actions, info = policy.predict_action_chunk(obs, return_info=True)
    assert torch.isfinite(actions).all() and policy.nfe == 1
    assert info["expert"].shape == (4,)
    assert int(info["expert"].max()) < max(1, policy.num_experts)


def test_annealed_e_step_softens_early_and_is_hard_em_once_annealed():
    """``e_step_temperature`` changes only the first ``e_step_anneal`` of training."""
    batch = ToyDataset(n=64).get_batch(np.arange(64))
    batch = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in batch.items()}
    hard = tiny("vfp", use_ot=False)
    soft = tiny("vfp", use_ot=False, e_step_temperature=0.5, e_step_anneal=0.5)
    soft.load_state_dict(hard.state_dict())

    def loss(policy, progress):
        policy.train_progress = progress
        torch.manual_seed(0)
        return policy.compute_loss(batch)[1]

    assert loss(soft, 0.6) == loss(hard, 0.6)
    early_soft, early_hard = loss(soft, 0.0), loss(hard, 0.0)
    assert early_soft["posterior_ce"] != early_hard["posterior_ce"]
    with pytest.raises(policies.ConfigError, match="e_step_temperature must be >= 0, got -1"):
        tiny("vfp", e_step_temperature=-1.0)
    with pytest.raises(policies.ConfigError, match=r"e_step_anneal must be in \(0, 1\], got 0"):
        tiny("vfp", e_step_anneal=0.0)


class EpisodeToy(ToyDataset):
    """The bimodal toy in demonstrations: every window of one episode has its episode's sign."""

    def __init__(self, episodes: int = 16, per_episode: int = 64) -> None:
        super().__init__(n=episodes * per_episode)
        self.episode = np.repeat(np.arange(episodes), per_episode)
        self.episode_lengths = np.full(episodes, per_episode)
        self.sign = np.where(self.episode % 2 == 0, 1.0, -1.0).astype(np.float32)
        self.action = (self.sign[:, None, None] * 0.8 * np.ones_like(self.action)).astype(
            np.float32
        )

    def get_batch(self, indices):
        return {**super().get_batch(indices), "episode": self.episode[indices]}


def test_episode_e_step_gives_each_demonstration_one_expert_balanced_by_mode():
    """``e_step_episodes``: all windows of a demonstration go to one expert, each expert gets
    half of the 16 demonstrations, and the split follows the demonstrations' modes."""
    ds = EpisodeToy()
    policy = policies.train(tiny("vfp", num_experts=2, e_step_episodes=16), ds, quick(150, seed=0))
    batch = {k: torch.as_tensor(v) for k, v in ds.get_batch(np.arange(len(ds))).items()}
    s = policy.normalized_obs(batch["obs"])
    a1 = policy.normalizer.normalize_action(batch["action"])
    out = policy.decoder(torch.zeros_like(a1), torch.zeros(len(a1)), s)
    experts = policy._episode_experts(batch["episode"], policy._flow_error(out, 0.0, a1))
    per_episode = experts.view(16, 64)
    assert (per_episode == per_episode[:, :1]).all()
    first = per_episode[:, 0]
    assert torch.bincount(first, minlength=2).tolist() == [8, 8]
    assert len(set(first[0::2].tolist())) == 1 and len(set(first[1::2].tolist())) == 1
    # Drawn from the prior, the one-step chunks land on the two modes, not between them.
    chunks = policy.predict_action_chunk(torch.zeros(256, 2, 1), torch.Generator().manual_seed(0))
    assert (chunks.abs() > 0.5).float().mean() > 0.8
    assert 0.3 < (chunks > 0).float().mean() < 0.7


def test_episode_e_step_needs_matching_demonstration_indices(monkeypatch):
    with pytest.raises(ValueError, match="needs windows with 'episode' indices"):
        policies.train(tiny("vfp", e_step_episodes=16), ToyDataset(), quick(1))
    with pytest.raises(ValueError, match="e_step_episodes=8 but the dataset holds 16"):
        policies.train(tiny("vfp", e_step_episodes=8), EpisodeToy(), quick(1))
    policy = tiny("vfp", e_step_episodes=4)
    batch = {
        k: torch.as_tensor(v) for k, v in EpisodeToy().get_batch(np.arange(0, 1024, 64)).items()
    }
    with pytest.raises(ValueError, match="batch episode index 4 out of range; .* 0..3"):
        policy.compute_loss(batch)
    with pytest.raises(policies.ConfigError, match="does not combine with e_step_temperature"):
        tiny("vfp", e_step_episodes=4, e_step_temperature=0.5)
    monkeypatch.setenv("WORLD_SIZE", "2")
    with pytest.raises(ValueError, match="train it with one process"):
        policies.train(tiny("vfp", e_step_episodes=16), EpisodeToy(), quick(1))


def test_expert_split_copies_the_most_loaded_expert_onto_the_most_redundant():
    """``expert_splits``: at the scheduled point of training the expert with the largest
    residual error is copied (slightly perturbed) onto the expert whose windows lose least
    at their second-best expert; the posterior and prior give the copy the same logits."""
    policy = tiny("vfp", num_experts=3, use_ot=False, expert_splits=1, expert_split_every=0.5)
    policy.train()
    batch = {k: torch.as_tensor(v) for k, v in ToyDataset().get_batch(np.arange(64)).items()}
    before = {k: v.clone() for k, v in policy.state_dict().items()}

    def step(progress, stats=None):
        policy.train_progress = progress
        if stats is not None:
            policy.split_stats.copy_(torch.tensor(stats))
        policy.compute_loss(batch)

    step(0.4, [[0.1, 0.5, 0.2], [0.3, 0.9, 0.05]])
    assert int(policy.split_moves) == 0 and policy.split_stats.abs().sum() > 0
    step(0.5, [[0.1, 0.5, 0.2], [0.3, 0.9, 0.05]])  # residual: expert 1; redundant: expert 2
    assert int(policy.split_moves) == 1
    w = policy.decoder.inp.weight.detach()
    assert torch.equal(w[0], before["decoder.inp.weight"][0])
    assert torch.equal(w[1], before["decoder.inp.weight"][1])
    assert 0 < (w[2] - w[1]).norm() < 0.05 * w[1].norm()
    for head in (policy.encoder[-1], policy.prior.net[-1]):
        assert torch.equal(head.weight[2], head.weight[1]) and head.bias[2] == head.bias[1]
    step(0.9)  # one move asked for: none after it
    assert int(policy.split_moves) == 1


def test_expert_split_settings_are_checked():
    with pytest.raises(policies.ConfigError, match="expert_splits must be >= 0, got -1"):
        tiny("vfp", expert_splits=-1)
    outside = r"expert_splits=3 moves every 0.5 .* \(0, 0.333\)"
    with pytest.raises(policies.ConfigError, match=outside):
        tiny("vfp", expert_splits=3, expert_split_every=0.5)
    with pytest.raises(policies.ConfigError, match="does not combine with e_step_episodes"):
        tiny("vfp", expert_splits=1, e_step_episodes=16)


def test_expert_split_refuses_several_processes(monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "2")
    with pytest.raises(ValueError, match="expert_splits=1 .* train it with one process"):
        policies.train(tiny("vfp", expert_splits=1), ToyDataset(), quick(1))


def test_nfe_per_policy():
    assert tiny("dp").nfe == 10
    assert tiny("dp", num_inference_steps=4).nfe == 4
    assert tiny("fp").nfe == 1
    assert tiny("fm").nfe == 1 and tiny("fm", num_inference_steps=3).nfe == 3
    vfp = tiny("vfp")
    assert vfp.nfe == 1 and vfp.prior_nfe == 1
    assert tiny("vfp", prior="diffusion", prior_steps=3).prior_nfe == 3


@pytest.mark.parametrize("backbone", ["mlp", "unet"])
def test_stacked_experts_equal_separate_networks(backbone):
    torch.manual_seed(0)
    if backbone == "mlp":
        net = FiLMResidualMLP(8, 2, cond_dim=6, width=16, depth=2, num_experts=3)
    else:
        net = ConditionalUnet1D(8, 2, cond_dim=6, down_dims=(8, 16), n_groups=4, num_experts=3)
    x, t, c = torch.randn(5, 8, 2), torch.rand(5) * 100, torch.randn(5, 6)
    every = net(x, t, c)
    assert every.shape == (3, 5, 8, 2)
    for k in range(3):
        torch.testing.assert_close(every[k], net(x, t, c, expert=k), rtol=1e-5, atol=1e-5)
    route = torch.tensor([2, 0, 2, 1, 0])
    routed = net.forward_routed(x, t, c, route)
    torch.testing.assert_close(routed, every[route, torch.arange(5)], rtol=1e-5, atol=1e-5)
    # one expert's share: shared encoders + 1/3 of the stacked weights
    assert net.active_parameters() < sum(p.numel() for p in net.parameters())


def test_mish_is_torchs_mish_to_float32_rounding_with_its_gradient():
    """The networks' Mish (closed form on the CPU for large tensors) against ``F.mish`` in
    float64, values and gradients, over the whole range (incl. saturation and underflow)."""
    x = torch.linspace(-100.0, 100.0, 200_001)
    assert x.numel() >= CLOSED_FORM_MISH_MIN
    x64 = x.double().requires_grad_()
    torch.nn.functional.mish(x64).sum().backward()
    xg = x.clone().requires_grad_()
    y = mish(xg)
    y.sum().backward()
    torch.testing.assert_close(
        y.double(), torch.nn.functional.mish(x64).detach(), rtol=2e-6, atol=2e-6
    )
    torch.testing.assert_close(xg.grad.double(), x64.grad, rtol=2e-6, atol=2e-6)
    with torch.no_grad():
        assert torch.equal(mish(x), y)  # the same values without autograd
    small = x[:: x.numel() // 100]
    assert torch.equal(mish(small), torch.nn.functional.mish(small))


@pytest.mark.parametrize("name", NAMES)
def test_unet_backbone_trains_for_every_method(name):
    policy = tiny(name, backbone="unet", unet_down_dims=(8, 16), unet_n_groups=4)
    trained = policies.train(policy, ToyDataset(), quick(2))
    obs = torch.zeros(2, 2, 1)
    assert torch.isfinite(trained.predict_action_chunk(obs)).all()


def test_d3il_preset_sizes():
    sizes = {}
    for name in NAMES:
        p = policies.make_policy(name, obs_dim=4, action_dim=2)
        sizes[name] = (sum(x.numel() for x in p.parameters()), p.active_parameters())
    for name in ("dp", "fp", "fm"):
        assert 0.5e6 < sizes[name][0] < 0.8e6  # "about 0.6 M parameters"
    assert sizes["vfp"][1] <= sizes["fp"][1]  # one expert + prior + gate <= the FP network
    paper = policies.make_policy("dp", obs_dim=4, action_dim=2, preset="paper")
    assert paper.config.backbone == "unet" and paper.config.unet_down_dims == (256, 512, 1024)


def test_bimodal_toy_dp_and_vfp_commit_fm_averages():
    """The paper's averaging effect on a toy: one-step FM lands between the modes; DP and VFP
    sample both modes; VFP's argmax experts specialise on the modes."""
    check_bimodal_toy("cpu")


def check_bimodal_toy(device: str) -> None:
    """:func:`test_bimodal_toy_dp_and_vfp_commit_fm_averages`, training on ``device``."""
    ds = ToyDataset()
    obs = torch.from_numpy(np.linspace(-1, 1, 400, dtype=np.float32)).reshape(-1, 1, 1)
    obs = obs.repeat(1, 2, 1)
    kw = dict(mlp_width=64, mlp_depth=2)
    fractions, experts, spread = {}, {}, {}
    for name in ("dp", "fm", "vfp"):
        extra = dict(encoder_width=64, prior_width=64) if name == "vfp" else {}
        policy = policies.train(tiny(name, **kw, **extra), ds, quick(500, seed=1, device=device))
        gen = torch.Generator(device=policy.device).manual_seed(0)
        actions, info = policy.predict_action_chunk(obs, generator=gen, return_info=True)
        actions, info = actions.cpu(), {k: v.cpu() for k, v in info.items()}
        mean = actions.mean(dim=(1, 2))
        fractions[name] = [float((mean > 0.4).float().mean()), float((mean < -0.4).float().mean())]
        spread[name] = float(mean.abs().mean())
        if name == "vfp":
            experts = {"+": info["expert"][mean > 0.4], "-": info["expert"][mean < -0.4]}
    for name in ("dp", "vfp"):
        pos, neg = fractions[name]
        assert pos >= 0.3 and neg >= 0.3 and pos + neg >= 0.8, (name, fractions)
    # one Euler step of FM lands near the mean of the modes (0), far from both (|a| = 0.8)
    assert spread["fm"] < 0.35 and sum(fractions["fm"]) <= 0.5, (spread, fractions)
    assert min(spread["dp"], spread["vfp"]) > 0.6, spread
    # the experts specialise: the most used expert per mode differs
    top = {k: int(torch.mode(v).values) for k, v in experts.items()}
    assert top["+"] != top["-"], experts


# ---- bad input ------------------------------------------------------------------------------


def test_unknown_names_and_fields_are_named():
    with pytest.raises(ValueError, match="unknown policy 'nope'.*dp, fp, fm, vfp"):
        policies.make_policy("nope", obs_dim=4, action_dim=2)
    with pytest.raises(ValueError, match="unknown preset 'big'"):
        policies.make_policy("dp", obs_dim=4, action_dim=2, preset="big")
    with pytest.raises(policies.ConfigError, match=r"\['num_experts'\].*'dp'"):
        policies.make_policy("dp", obs_dim=4, action_dim=2, num_experts=3)
    with pytest.raises(policies.ConfigError, match="prediction='eps'; expected 'velocity'"):
        tiny("vfp", prediction="eps")
    with pytest.raises(
        policies.ConfigError, match=r"unknown VFPConfig field\(s\) \['noise_scale'\]"
    ):
        tiny("vfp", noise_scale=-1)  # an option that was not adopted
    with pytest.raises(
        policies.ConfigError, match="e_step='mean'; expected 'mean_at_zero', 'draw_at_zero' or"
    ):
        tiny("vfp", e_step="mean")
    with pytest.raises(policies.ConfigError, match="prior='gauss'"):
        policies.make_policy("vfp", obs_dim=4, action_dim=2, prior="gauss")
    with pytest.raises(policies.ConfigError, match="exceeds horizon"):
        policies.make_policy("fp", obs_dim=4, action_dim=2, horizon=4, n_action_steps=8)


def test_a_device_torch_cannot_train_on_is_named():
    with pytest.raises(ValueError, match="device 'gpu' is not a torch device; expected 'cpu'"):
        policies.train(tiny("dp"), ToyDataset(), quick(1, device="gpu"))
    with pytest.raises(ValueError, match=r"device 'cuda:99', but torch sees \d+ CUDA GPU"):
        policies.train(tiny("dp"), ToyDataset(), quick(1, device="cuda:99"))


def test_wrong_observation_shape_is_named():
    policy = tiny("fp")
    with pytest.raises(ValueError, match=r"expected \[B, n_obs_steps, obs_dim\] = \[B, 2, 1\]"):
        policy.predict_action_chunk(torch.zeros(3, 1))
    with pytest.raises(ValueError, match="NaN"):
        policy.predict_action_chunk(torch.full((1, 2, 1), float("nan")))


def test_dataset_dims_must_fit_the_config():
    policy = policies.make_policy("dp", obs_dim=4, action_dim=2, stats=None)
    with pytest.raises(ValueError, match=r"obs shape \(2, 1\).*\(2, 4\)"):
        policies.train(policy, ToyDataset(), quick(1))


def test_bad_checkpoints_give_clear_errors(tmp_path):
    path = tiny("vfp").save_pretrained(tmp_path / "ckpt")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        policies.load_policy(tmp_path / "missing")
    # config that does not match the weights
    cfg = json.loads((path / "config.json").read_text())
    bad = tmp_path / "mismatch"
    bad.mkdir()
    (bad / "model.safetensors").write_bytes((path / "model.safetensors").read_bytes())
    (bad / "config.json").write_text(json.dumps({**cfg, "mlp_width": 48}))
    with pytest.raises(ValueError, match="does not match.*shape mismatches"):
        policies.load_policy(bad)
    # unknown type and corrupted files
    (bad / "config.json").write_text(json.dumps({**cfg, "type": "pickle"}))
    with pytest.raises(ValueError, match="type='pickle'"):
        policies.load_policy(bad)
    (bad / "config.json").write_text(json.dumps({**cfg, "config_version": 99}))
    with pytest.raises(
        policies.ConfigError, match=r"config_version=99; .*VFPConfig version\(s\) 1, 2"
    ):
        policies.load_policy(bad)
    (bad / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        policies.load_policy(bad)
    (bad / "config.json").write_text(json.dumps(cfg))
    (bad / "model.safetensors").write_bytes(b"\x00" * 100)
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        policies.load_policy(bad)
    (bad / "model.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match="model.safetensors is missing"):
        policies.load_policy(bad)


def test_interrupted_save_keeps_previous_checkpoint(tmp_path, monkeypatch):
    first = tiny("fp", seed=1)
    path = first.save_pretrained(tmp_path / "ckpt")
    obs = torch.zeros(1, 2, 1)
    before = first.predict_action_chunk(obs, generator=torch.Generator().manual_seed(0))

    second = tiny("fp", seed=2)

    def crash(directory):
        (directory / "config.json").write_text("{}")
        raise KeyboardInterrupt  # Ctrl-C in the middle of writing

    monkeypatch.setattr(second, "write_pretrained", crash)
    with pytest.raises(KeyboardInterrupt):
        second.save_pretrained(path)
    again = policies.load_policy(path)
    after = again.predict_action_chunk(obs, generator=torch.Generator().manual_seed(0))
    assert torch.equal(before, after)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".ckpt.tmp")]


# ---- controller -----------------------------------------------------------------------------


def test_controller_replans_every_n_action_steps_per_env():
    policy = tiny("fm").eval()
    calls = []
    original = policy.predict_action_chunk

    def counting(obs, **kw):
        calls.append(len(obs))
        return original(obs, **kw)

    policy.predict_action_chunk = counting
    ctrl = policies.ActionChunkController(policy, num_envs=3, seed=0)
    for _ in range(4):  # n_action_steps = 4: one plan for all three envs
        assert ctrl.act(np.zeros((3, 1), np.float32)).shape == (3, 1)
    assert calls == [3]
    ctrl.reset(np.array([False, True, False]))  # env 1 starts a new episode
    ctrl.act(np.ones((3, 1), np.float32))
    assert calls == [3, 3]  # envs 0 and 2 finished their queue, env 1 was reset: all replan
    ctrl.act(np.ones((3, 1), np.float32))
    ctrl.reset(np.array([True, False, False]))
    ctrl.act(np.ones((3, 1), np.float32))
    assert calls == [3, 3, 1]  # only the reset env replans
    with pytest.raises(ValueError, match=r"expected \[num_envs, obs_dim\] = \[3, 1\]"):
        ctrl.act(np.zeros((2, 1)))


def test_diagnostics_on_the_bimodal_toy():
    """`vfp diagnose` on the toy: the posterior reconstructs each chunk's mode, the prior cannot
    know it (half its draws pick the other mode), and the experts carry ~1 bit about the mode."""
    import demos
    from evaluation.diagnose import diagnose

    toy = ToyDataset(n=256)
    episodes = [
        {
            "observations": np.repeat(toy.obs[i, :1], 12, 0),
            "actions": np.repeat(toy.action[i, :1], 12, 0),
            "mode": int(toy.sign[i] > 0),
        }
        for i in range(len(toy))
    ]
    ds = demos.SequenceDataset.from_episodes(episodes, n_obs_steps=2, horizon=8, n_action_steps=4)
    policy = tiny("vfp", mlp_width=64, mlp_depth=2, encoder_width=64, prior_width=64)
    policy = policies.train(policy, ToyDataset(), quick(500, seed=1))
    report = diagnose(policy, ds, n_windows=512)
    post = report["chunk_error_posterior_vs_own_chunk"]["mean"]
    prior = report["chunk_error_prior_vs_own_chunk"]["mean"]
    assert post < 0.5 * prior, (post, prior)
    assert report["alignment"]["mi_expert_mode_bits"] > 0.8, report["alignment"]
    per_mode = report["alignment"]["experts_per_mode"]  # each mode has an expert of its own
    assert sum(map(sum, per_mode.values())) == 512
    tops = {mode: int(np.argmax(counts)) for mode, counts in per_mode.items()}
    assert len(set(tops.values())) == 2, per_mode
    assert all(max(c) >= 0.9 * sum(c) for c in per_mode.values()), per_mode
    # committed experts: the noise draw moves a chunk far less than the modes' distance (1.6)
    assert report["decode_noise_spread_posterior"]["mean"] < 0.1, report
    assert report["decode_noise_spread_posterior"]["mean"] >= 0
    assert report["latent"]["kind"] == "categorical"
    assert sum(report["gate"]["argmax_hist_posterior"]) == pytest.approx(1.0, abs=1e-3)


# ---- a policy of your own -------------------------------------------------------------------


def test_own_policy_by_import_path_trains_saves_and_loads(tmp_path):
    """A Policy subclass from the user's own package, named "module:Class", goes through the
    same factory, trainer, checkpoints and controller as the built-ins."""
    from tests.external.my_policy import BCConfig, BCPolicy

    assert policies.policy_class(BC) is BCPolicy and BCPolicy.name == BC
    torch.manual_seed(0)
    policy = policies.make_policy(
        BC, obs_dim=1, action_dim=1, stats=ToyDataset().stats, preset="d3il",
        n_obs_steps=2, horizon=8, n_action_steps=4, hidden=32,
    )  # fmt: skip
    # the preset sizes only the built-ins: the rest are BCConfig's defaults and the overrides
    assert isinstance(policy, BCPolicy) and isinstance(policy.config, BCConfig)
    assert (policy.config.hidden, policy.config.layers) == (32, 2)
    ds = StateToy()
    batch = {k: torch.from_numpy(v) for k, v in ds.get_batch(np.arange(256)).items()}
    before = policy.compute_loss(batch)[1]["loss"]
    trained = policies.train(policy, ds, quick(200, seed=1), out=tmp_path / "bc")
    after = trained.compute_loss(batch)[1]["loss"]
    assert after < 0.5 * before, (before, after)
    assert json.loads((tmp_path / "bc" / "config.json").read_text())["type"] == BC
    loaded = policies.load_policy(tmp_path / "bc")
    assert type(loaded) is BCPolicy and loaded.config == trained.config
    obs = torch.linspace(-1, 1, 5).reshape(5, 1, 1).repeat(1, 2, 1)
    assert torch.equal(loaded.predict_action_chunk(obs), trained.predict_action_chunk(obs))
    ctrl = policies.ActionChunkController(loaded, num_envs=2, seed=0)
    assert ctrl.act(np.zeros((2, 1), np.float32)).shape == (2, 1)


def test_own_policy_names_that_do_not_resolve_are_named(tmp_path):
    valid = r"valid names: dp, fp, fm, vfp, or 'module:Class'"
    with pytest.raises(ValueError, match=rf"unknown policy 'bc'; {valid}"):
        policies.policy_class("bc")
    with pytest.raises(ValueError, match=rf"no module named 'mypkg.nope'.*{valid}"):
        policies.make_policy("mypkg.nope:MyPolicy", obs_dim=1, action_dim=1)
    with pytest.raises(ValueError, match="module 'tests.external.my_policy' has no 'Nope'"):
        policies.make_policy("tests.external.my_policy:Nope", obs_dim=1, action_dim=1)
    with pytest.raises(ValueError, match="BCConfig'>, not a policies.Policy subclass"):
        policies.make_policy("tests.external.my_policy:BCConfig", obs_dim=1, action_dim=1)
    with pytest.raises(policies.ConfigError, match=r"\['width'\] for policy 'tests.*valid fields"):
        policies.make_policy(BC, obs_dim=1, action_dim=1, width=8)
    # a checkpoint whose type no longer imports names it
    path = policies.make_policy(BC, obs_dim=1, action_dim=1).save_pretrained(tmp_path / "bc")
    cfg = json.loads((path / "config.json").read_text())
    (path / "config.json").write_text(json.dumps({**cfg, "type": "tests.external.gone:BCPolicy"}))
    with pytest.raises(ValueError, match="type='tests.external.gone:BCPolicy'.*no module named"):
        policies.load_policy(path)
    # a class of your own cannot take a built-in-style name
    with pytest.raises(TypeError, match="'bc': the built-in names are reserved"):

        class Named(policies.Policy):
            name = "bc"


def test_normaliser_keeps_noise_on_narrow_dimensions_small():
    lo, hi = np.array([0.0, 5.0, 2.0], np.float32), np.array([2.0, 5.0002, 2.0], np.float32)
    stats = {"obs": {"min": lo, "max": hi}, "action": {"min": lo[:1], "max": hi[:1]}}
    wide = policies.Normalizer(3, 1, stats)
    narrow = policies.Normalizer(3, 1, stats, range_eps=0.01)
    x = torch.tensor([[0.0, 5.0, 2.0], [2.0, 5.0002, 2.0]])
    # Default: a 2e-4 range of noise is stretched to [-1, 1]; with range_eps 0.01 it spans
    # only +-0.02 about its midpoint. Wide dims are normalised alike; constant ones map to 0.
    torch.testing.assert_close(wide.normalize_obs(x)[:, 1], torch.tensor([-1.0, 1.0]))
    got = narrow.normalize_obs(x)[:, 1]
    torch.testing.assert_close(got, torch.tensor([-0.02, 0.02]), atol=2e-4, rtol=0)
    for norm in (wide, narrow):
        torch.testing.assert_close(norm.normalize_obs(x)[:, 0], torch.tensor([-1.0, 1.0]))
        torch.testing.assert_close(norm.normalize_obs(x)[:, 2], torch.tensor([0.0, 0.0]))
    policy = policies.make_policy("dp", 3, 1, stats=stats, preset=None, range_eps=0.01, **TINY)
    torch.testing.assert_close(policy.normalizer.normalize_obs(x), narrow.normalize_obs(x))
    with pytest.raises(policies.ConfigError, match="range_eps must be a positive number, got 0"):
        policies.make_policy("dp", 3, 1, preset=None, range_eps=0, **TINY)
