"""End-to-end: `vfp compare`, `vfp quickstart`, `vfp ablate`, `vfp diagnose` with tiny budgets."""

from __future__ import annotations

import json

import pytest

from evaluation.cli import main

FIELDS = (
    "success_rate", "success_ci", "reward_mean", "entropy", "mode_counts", "episode_length_mean",
    "latency_ms_median", "latency_ms_p95", "nfe", "active_parameters", "n_episodes", "seed",
)  # fmt: skip


@pytest.mark.slow
def test_vfp_compare_end_to_end(tmp_path, capsys):
    import policies

    out = tmp_path / "cmp"
    rc = main([
        "compare", "--env", "vfp/Avoiding-v0", "--policies", "dp,fp,vfp", "--train-steps", "20",
        "--episodes", "4", "--out", str(out), "--dataset", "test/avoiding/compare-v0", "--video",
    ])  # fmt: skip
    assert rc == 0
    printed = capsys.readouterr().out
    assert "| policy | NFE | success" in printed and "| VFP |" in printed
    record = json.loads((out / "results.json").read_text())
    assert record["env_id"] == "vfp/Avoiding-v0"
    assert set(record["policies"]) == {"dp", "fp", "vfp"}
    for result in record["policies"].values():
        assert all(key in result for key in FIELDS)
        assert result["n_episodes"] == 4
    assert record["policies"]["dp"]["nfe"] == 10 and record["policies"]["vfp"]["nfe"] == 1
    for name in ("dp", "fp", "vfp"):
        policy = policies.load_policy(out / "checkpoints" / name)
        assert policy.name == name
        assert any((out / f"video_{name}{ext}").exists() for ext in (".mp4", ".gif"))
    assert (out / "trajectories.png").stat().st_size > 10_000
    assert (out / "modes.png").exists()

    # the trained VFP can be diagnosed on its dataset
    rc = main([
        "diagnose", str(out / "checkpoints" / "vfp"), "--dataset", "test/avoiding/compare-v0",
        "--windows", "128",
    ])  # fmt: skip
    assert rc == 0
    report = json.loads((out / "checkpoints" / "vfp" / "diagnose.json").read_text())
    assert {"chunk_error_prior_decode", "chunk_error_posterior_decode", "gate", "latent"} <= set(
        report
    )
    assert "per_decision_point" in report["alignment"]


@pytest.mark.slow
def test_vfp_quickstart_end_to_end(tmp_path, capsys):
    out = tmp_path / "qs"
    assert main(["quickstart", "--out", str(out), "--train-steps", "10", "--episodes", "2"]) == 0
    record = json.loads((out / "results.json").read_text())
    assert set(record["policies"]) == {"dp", "fp", "vfp"}
    assert (out / "demos.png").exists() and (out / "trajectories.png").exists()
    assert "trajectories" in capsys.readouterr().out


@pytest.mark.slow
def test_vfp_ablate_end_to_end(tmp_path):
    out = tmp_path / "abl"
    assert main(["ablate", "--out", str(out), "--train-steps", "5", "--episodes", "2"]) == 0
    record = json.loads((out / "ablation.json").read_text())
    labels = set(record["variants"])
    assert {"VFP", "w/o OT", "w/o MoE", "K=1", "K=2", "K=8", "8 actions per plan"} <= labels
    assert (out / "ablation.png").exists()
    import policies  # the task's action horizon (4 on Avoiding) and the variant's 8

    assert policies.load_policy(out / "checkpoints" / "vfp").config.n_action_steps == 4
    variant = policies.load_policy(out / "checkpoints" / "8-actions-per-plan")
    assert variant.config.n_action_steps == 8


def test_compare_bad_input(tmp_path, capsys):
    assert main(["compare", "--policies", "dp,nope", "--train-steps", "1"]) == 2
    assert main(["compare", "--env", "vfp/Nope-v0", "--checkpoints", "dp=/nonexistent"]) == 2
    # a device this machine cannot train on fails before demos are generated or cells run
    capsys.readouterr()
    out = tmp_path / "device"
    assert main(["compare", "--device", "gpu", "--train-steps", "1", "--out", str(out)]) == 2
    assert "device 'gpu' is not a torch device" in capsys.readouterr().err
    assert main(["compare", "--device", "cuda:99", "--train-steps", "1", "--out", str(out)]) == 2
    assert "device 'cuda:99', but torch sees" in capsys.readouterr().err
    assert not out.exists()
    # a Ray cluster's workers may have the GPUs the driver lacks: there only the name is checked
    from evaluation.compare import CompareConfig

    assert CompareConfig(device="cuda:99", executor="ray").device == "cuda:99"


def test_compare_sets_one_policys_config(avoiding_dataset, tmp_path, capsys):
    """``vfp compare --set vfp.FIELD=VALUE`` reaches VFP's cells only; a malformed pair, a
    policy not compared or an unknown field fail before any training."""
    import policies

    base = ["compare", "--dataset", avoiding_dataset, "--train-steps", "2", "--episodes", "1"]
    out = tmp_path / "set"
    argv = [*base, "--policies", "fp,vfp", "--out", str(out), "--set", "vfp.mlp_width=16"]
    assert main(argv) == 0
    assert policies.load_policy(out / "checkpoints" / "vfp").config.mlp_width == 16
    assert policies.load_policy(out / "checkpoints" / "fp").config.mlp_width != 16
    capsys.readouterr()
    for bad, message in (
        ("mlp_width=16", "expects POLICY.FIELD=VALUE"),
        ("dp.mlp_width=16", "names policy 'dp', not one of --policies"),
        ("vfp.no_such_field=1", "no_such_field"),
    ):
        argv = [*base, "--policies", "fp,vfp", "--out", str(tmp_path / "bad"), "--set", bad]
        assert main(argv) == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "bad" / "checkpoints").exists()  # nothing trained


def test_protocol_dataset_has_the_protocols_size(tmp_path, monkeypatch):
    """A protocol never trains on a default dataset of another size (e.g. paper after
    quickstart): it gets its own, and reuses it when asked again."""
    import demos
    from demos import ensure_dataset

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    first = ensure_dataset("vfp/Avoiding-v0", 3)
    second = ensure_dataset("vfp/Avoiding-v0", 5)
    assert first != second
    assert demos.load_minari(first).total_episodes == 3
    assert demos.load_minari(second).total_episodes == 5
    stamp = demos.dataset_path(second).stat().st_mtime_ns
    assert ensure_dataset("vfp/Avoiding-v0", 5) == second
    assert demos.dataset_path(second).stat().st_mtime_ns == stamp  # reused, not regenerated


def test_a_single_mode_default_dataset_is_not_taken_for_a_protocols(tmp_path, monkeypatch):
    """A default-id dataset recorded in one mode (or with other env arguments) is never
    reused as a protocol's all-mode dataset."""
    import demos
    from demos import ensure_dataset

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    demos.generate_dataset("vfp/Avoiding-v0", 3, mode=5, progress=False)
    chosen = ensure_dataset("vfp/Avoiding-v0", 3, progress=False)
    assert chosen == "vfp/avoiding/scripted-3-v0"
    episodes = demos.load_minari(chosen).iterate_episodes()
    assert len({int(ep.infos["demo_mode"][0]) for ep in episodes}) == 3  # not the one-mode set


@pytest.mark.slow
def test_kitchen_compare_reports_tasks_per_episode(tmp_path, capsys):
    """Kitchen runs through `vfp compare` (demos, training, evaluation) and its table carries the
    paper's Kitchen column, tasks completed per episode, next to success and first-task entropy."""
    dataset = "test/kitchen/compare-v0"
    assert main(["demos", "generate", "vfp/Kitchen-v0", "--episodes", "2", "--dataset-id",
                 dataset, "--workers", "1"]) == 0  # fmt: skip
    out = tmp_path / "kitchen"
    rc = main([
        "compare", "--env", "vfp/Kitchen-v0", "--policies", "vfp", "--train-steps", "5",
        "--episodes", "1", "--out", str(out), "--dataset", dataset,
    ])  # fmt: skip
    assert rc == 0
    table = capsys.readouterr().out
    assert "| policy | NFE | success | tasks / episode | p1 / p2 / p3 / p4 | entropy |" in table
    result = json.loads((out / "results.json").read_text())["policies"]["vfp"]
    assert result["n_episodes"] == 1 and len(result["mode_counts"]) == 7
    assert result["reward_mean"] >= 0


def test_task_defaults_apply_to_every_policy_and_yield_to_overrides(avoiding_dataset, tmp_path):
    import policies
    import vfp_envs
    from policies import dataset_env_id, train_policy

    assert dataset_env_id(avoiding_dataset) == "vfp/Avoiding-v0"
    assert vfp_envs.task_spec("vfp/Avoiding-v0").policy_overrides() == {"n_action_steps": 4}
    tiny = {"mlp_width": 16, "mlp_depth": 1}
    for name in ("dp", "fp", "vfp"):  # the task's action horizon, for every method alike
        policy, dataset = train_policy(
            name, avoiding_dataset, tmp_path / name, 1, overrides=tiny, progress=False
        )
        assert policy.config.n_action_steps == 4 and dataset.n_action_steps == 4
        assert policies.load_policy(tmp_path / name).config.n_action_steps == 4
    policy, dataset = train_policy(
        "dp", avoiding_dataset, tmp_path / "explicit", 1,
        overrides={**tiny, "n_action_steps": 8}, progress=False, dataset=dataset,
    )  # fmt: skip
    assert policy.config.n_action_steps == 8 and dataset.n_action_steps == 8  # not reused


def test_a_tasks_setting_for_one_method_reaches_only_that_method(
    avoiding_dataset, tmp_path, monkeypatch
):
    """``TaskSpec.policy_config`` sets fields of one policy's config (Meta-World's VFP
    experts predict velocities); the other methods, explicit overrides and the cells of a grid
    see it as a user relies on."""
    import dataclasses

    import vfp_envs
    from evaluation.compare import CompareConfig, compare_cells
    from policies import get_protocol, train_policy
    from vfp_envs.avoiding import AvoidingEnv

    assert vfp_envs.task_spec("vfp/MetaWorld-v0").policy_overrides("vfp") == {
        "prediction": "velocity",
        "e_step": "draw_at_zero",
    }
    assert vfp_envs.task_spec("vfp/MetaWorld-v0").policy_overrides("fp") == {}
    spec = dataclasses.replace(AvoidingEnv.task_spec, policy_config={"vfp": {"e_step": "random_t"}})
    monkeypatch.setattr(AvoidingEnv, "task_spec", spec)
    tiny = {"mlp_width": 16, "mlp_depth": 1}
    vfp, _ = train_policy(
        "vfp", avoiding_dataset, tmp_path / "vfp", 1, overrides=tiny, progress=False
    )
    assert vfp.config.e_step == "random_t" and vfp.config.n_action_steps == 4
    fp, _ = train_policy("fp", avoiding_dataset, tmp_path / "fp", 1, overrides=tiny, progress=False)
    assert not hasattr(fp.config, "e_step")  # FlowPolicy has no such field: not passed to it
    explicit, _ = train_policy(
        "vfp", avoiding_dataset, tmp_path / "x", 1, overrides={**tiny, "e_step": "draw_at_zero"}
    )
    assert explicit.config.e_step == "draw_at_zero"
    cfg = CompareConfig(env_id="vfp/Avoiding-v0", policies=["fp", "vfp"])
    cells = compare_cells(cfg, "vfp/Avoiding-v0", {}, get_protocol("quickstart"), "d", 1, tmp_path)
    train = {cell.policy: cell.train_kwargs for cell in cells}
    assert train["vfp"]["overrides"] == {"e_step": "random_t"}  # a change of it retrains the cell
    assert train["fp"]["overrides"] is None  # the other cells keep their specs


@pytest.mark.slow
def test_a_users_own_task_and_policy_run_like_the_built_in_ones(tmp_path, capsys):
    """A task and a policy of a package outside vfp-suite, named 'module:...' on the command
    line as gym.make names envs, record demos, train and evaluate like the built-in ones, and
    the task's TaskSpec sets its dataset id and actions per plan."""
    import policies

    env = "tests.external.my_task:ext/Fork-v0"
    assert main(["demos", "generate", env, "--episodes", "6", "--workers", "1"]) == 0
    assert "ext/fork/scripted-v0" in capsys.readouterr().out
    out = tmp_path / "fork"
    user_policy = "tests.external.my_policy:BCPolicy"
    rc = main([
        "compare", "--env", env, "--policies", f"dp,{user_policy}", "--train-steps", "30",
        "--episodes", "4", "--out", str(out), "--dataset", "ext/fork/scripted-v0",
    ])  # fmt: skip
    assert rc == 0
    assert "| BCPolicy |" in capsys.readouterr().out
    record = json.loads((out / "results.json").read_text())
    assert list(record["policies"]) == ["dp", user_policy]
    assert record["policies"][user_policy]["n_episodes"] == 4
    trained = policies.load_policy(out / "checkpoints" / user_policy.replace(":", "-"))
    assert type(trained).__name__ == "BCPolicy" and trained.config.n_action_steps == 2
    assert (out / "trajectories.png").exists()  # drawn from the task's map_geometry()


def test_unknown_names_get_one_clear_error(tmp_path):
    """Unknown env ids, policy names and protocols are refused before any work, each listing
    what is valid."""
    import vfp_envs
    from evaluation import CompareConfig, compare

    with pytest.raises(ValueError, match=r"unknown env id 'vfp/Nope-v0'.*vfp/Avoiding-v0"):
        compare(CompareConfig(env_id="vfp/Nope-v0", out=tmp_path))
    with pytest.raises(ValueError, match=r"unknown protocol 'fast'.*quickstart"):
        compare(CompareConfig(protocol="fast", out=tmp_path))
    with pytest.raises(ValueError, match=r"'nope'.*dp"):
        compare(CompareConfig(policies=("dp", "nope"), out=tmp_path))
    with pytest.raises(ValueError, match="unknown env id"):
        vfp_envs.task_spec("vfp/Nope-v0")
    with pytest.raises(ValueError, match="train_steps=0; expected an int >= 1"):
        CompareConfig(train_steps=0, out=tmp_path)
    assert not any(tmp_path.iterdir())  # nothing was written


def test_budget_scale_scales_every_policys_steps_and_keeps_their_split(avoiding_dataset, tmp_path):
    """``--budget-scale F``: the protocol's per-policy steps times F in every cell's training
    specification; a bad factor, or one beside ``train_steps``, is refused before any work."""
    from evaluation.compare import CompareConfig, plan_compare
    from policies import get_protocol

    proto = get_protocol("quickstart")
    config = CompareConfig(
        policies=("dp", "fp", "vfp"), protocol="quickstart", budget_scale=0.5,
        dataset_id=avoiding_dataset, out=tmp_path, progress=False,
    )  # fmt: skip
    steps = {cell.policy: cell.train_kwargs["steps"] for cell in plan_compare(config).cells}
    assert steps == {name: round(proto.steps_for(name) * 0.5) for name in ("dp", "fp", "vfp")}
    assert steps["dp"] == 6000 and steps["fp"] == 3350 and steps["vfp"] == 2800
    for bad in (0, -1.0, float("nan"), True):
        with pytest.raises(ValueError, match="budget_scale=.*expected a number > 0"):
            CompareConfig(budget_scale=bad)
    with pytest.raises(ValueError, match="budget_scale=0.5 with train_steps=5: give one of"):
        CompareConfig(budget_scale=0.5, train_steps=5)
    assert main(["quickstart", "--budget-scale", "0", "--out", str(tmp_path / "q")]) == 2
    assert not (tmp_path / "q").exists()  # refused before any demos or plots
