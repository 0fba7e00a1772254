"""Meta-World: the env wrapper, demos from Meta-World's scripted experts, the paper's task
groups, and `vfp compare` on one task (tiny budgets)."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import demos
from demos.experts.metaworld import expert_policy_class
from evaluation.cli import main
from evaluation.metrics import wilson_interval
from evaluation.suite import SUITES, format_group_table, format_summary, suite_groups, summarise
from vfp_envs.metaworld import TASK_GROUPS, canonical_task, resolve_env, task_names

#: Two short tasks (about 50 and 70 expert steps per episode).
TASKS = ("reach", "drawer-close")


def test_task_groups_match_the_paper_and_exist():
    assert {g: len(t) for g, t in TASK_GROUPS.items()} == {
        "easy": 21, "medium": 4, "hard": 4, "very-hard": 5,
    }  # fmt: skip
    every = [t for tasks in TASK_GROUPS.values() for t in tasks]
    assert len(every) == len(set(every)) == 34
    installed = set(task_names())
    assert len(installed) == 50 and set(every) <= installed
    for task in every:  # every grouped task has a scripted expert
        assert expert_policy_class(task).__name__.startswith("Sawyer")
    assert suite_groups("metaworld-hard") == {"hard": TASK_GROUPS["hard"]}
    assert len(suite_groups("metaworld")) == 4 and set(SUITES) >= {"metaworld-very-hard"}


def test_bad_task_names_and_ids_are_explained():
    with pytest.raises(ValueError, match="hamer.*assembly.*window-open"):
        canonical_task("hamer")
    with pytest.raises(ValueError, match="needs the task"):
        resolve_env("Meta-World/MT1", {})
    with pytest.raises(ValueError, match="not supported"):
        resolve_env("Meta-World/MT1", {"env_name": "reach", "num_goals": 5})
    with pytest.raises(ValueError, match="unknown Meta-World task"):
        demos.make_expert("Meta-World/MT1", {"env_name": "not-a-task"})
    with pytest.raises(ValueError, match="no scripted expert for env id 'CartPole-v1'"):
        demos.make_expert("CartPole-v1")
    with pytest.raises(ValueError, match="unknown suite 'metaworld-extreme'.*metaworld-hard"):
        suite_groups("metaworld-extreme")
    assert resolve_env("Meta-World/MT1", {"env_name": "hammer-v3"}) == (
        "vfp/MetaWorld-v0", {"env_name": "hammer"},
    )  # fmt: skip
    assert resolve_env("vfp/Avoiding-v0", None) == ("vfp/Avoiding-v0", {})
    assert main(["demos", "generate", "Meta-World/MT1", "--env-kwargs", "env_name=hamer"]) == 2


def test_group_means_carry_the_wilson_interval_of_their_pooled_episodes():
    # Three tasks x two training seeds of 10 episodes: successes 3 + 5, 9 + 9 and 2 + 3.
    seeds = [{"success_rate": r, "n_episodes": 10} for r in (0.3, 0.5, 0.9, 0.9, 0.2, 0.3)]
    per_task = {
        task: {"policies": {"vfp": {"success_rate": rate, "n_episodes": 10, "per_seed": runs}}}
        for task, rate, runs in (
            ("a", 0.4, seeds[:2]), ("b", 0.9, seeds[2:4]), ("c", 0.25, seeds[4:]),
        )
    }  # fmt: skip
    groups = {"hard": ("a", "b"), "medium": ("c",)}
    full = summarise(groups, per_task, ["vfp"])
    summary = full["vfp"]
    assert summary["hard"]["mean"] == pytest.approx(0.65)  # seed means 0.6 and 0.7
    assert summary["hard"]["std"] == pytest.approx(0.05)
    assert summary["hard"]["ci"] == pytest.approx(wilson_interval(26, 40))
    assert summary["medium"]["ci"] == pytest.approx(wilson_interval(5, 20))
    assert summary["average"]["ci"] == pytest.approx(wilson_interval(31, 60))
    lo, hi = wilson_interval(26, 40)
    table = format_group_table("Hard", groups["hard"], per_task, ["vfp"])
    assert f"| **mean** (95% CI) | 65.0 ({100 * lo:.0f}-{100 * hi:.0f}) |" in table
    assert f"65.0 ± 5.0 ({100 * lo:.0f}-{100 * hi:.0f})" in format_summary(full, groups, ["vfp"])


def test_env_contract():
    env = gym.make("vfp/MetaWorld-v0", env_name="reach")
    check_env(env.unwrapped, skip_render_check=True)
    assert env.spec.max_episode_steps == 200
    obs, info = env.reset(seed=5)
    assert obs.shape == (39,) and obs.dtype == np.float32
    assert info == {"is_success": False, "mode": -1}
    again, _ = env.reset(seed=5)
    other, _ = env.reset(seed=6)
    np.testing.assert_array_equal(obs, again)  # same seed, same start (goal at obs[36:])
    assert not np.array_equal(obs[36:], other[36:])  # a fresh goal per seed
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([np.nan, 0, 0, 0], np.float32))
    with pytest.raises(ValueError, match=r"expected \(4,\)"):
        env.step(np.zeros(3, np.float32))
    env.close()


@pytest.mark.parametrize("task", TASKS)
def test_expert_succeeds_on_fixed_seeds(task):
    env = gym.make("vfp/MetaWorld-v0", env_name=task)
    expert = demos.make_expert("Meta-World/MT1", {"env_name": task})
    episodes = [demos.run_expert_episode(env, expert, seed) for seed in range(20)]
    env.close()
    rate = np.mean([ep.success for ep in episodes])
    assert rate >= 0.95, f"{task} expert succeeded in {rate:.0%} of seeds 0-19"
    ep = episodes[0]
    assert ep.terminations[-1] and ep.infos["is_success"][-1]  # the episode ends at success
    assert len(ep) < 200 and (ep.infos["mode"] == -1).all()


def test_demo_generation_two_tasks(tmp_path):
    for task in TASKS:
        rc = main([
            "demos", "generate", "Meta-World/MT1", "--env-kwargs", f"env_name={task}",
            "--episodes", "3", "--seed", "4",
        ])  # fmt: skip
        assert rc == 0
        dataset_id = f"vfp/metaworld-{task}/scripted-v0"
        record = json.loads(
            (demos.dataset_path(dataset_id) / "generation_summary.json").read_text()
        )
        assert record["seed"] == 4 and record["env_kwargs"] == {"env_name": task}
        assert record["kept"] == 3
        ds = demos.load_minari(dataset_id)
        assert ds.total_episodes == 3 and ds.spec.env_spec.kwargs["env_name"] == task
        ep = next(ds.iterate_episodes())
        assert ep.observations.shape[1] == 39 and ep.actions.shape[1] == 4
        assert np.abs(ep.actions).max() <= 1.0
        windows = demos.SequenceDataset(dataset_id, n_obs_steps=2, horizon=16)
        assert windows[0]["obs"].shape == (2, 39)
    # a seed determines the demos
    a, _ = demos.writer.collect_episodes(
        "Meta-World/MT1", 1, seed=4, progress=False, env_kwargs={"env_name": TASKS[0]}
    )
    b, _ = demos.writer.collect_episodes(
        "vfp/MetaWorld-v0", 1, seed=4, progress=False, env_kwargs={"env_name": TASKS[0]}
    )
    np.testing.assert_array_equal(a[0].actions, b[0].actions)


@pytest.mark.slow
def test_vfp_compare_one_task_end_to_end(tmp_path, capsys):
    out = tmp_path / "mw"
    rc = main([
        "compare", "--env", "Meta-World/MT1", "--env-kwargs", "env_name=reach",
        "--policies", "dp,vfp", "--train-steps", "20", "--episodes", "2", "--out", str(out),
    ])  # fmt: skip
    assert rc == 0
    record = json.loads((out / "results.json").read_text())
    assert record["env_id"] == "vfp/MetaWorld-v0" and record["protocol"] == "metaworld"
    assert record["env_kwargs"] == {"env_name": "reach"}
    # the default id, or the protocol's own when the default holds other demos (10, seed 0)
    assert record["dataset_id"] in (
        "vfp/metaworld-reach/scripted-v0", "vfp/metaworld-reach/scripted-10-v0",
    )  # fmt: skip
    for result in record["policies"].values():
        assert result["n_episodes"] == 2 and result["entropy"] is None
    assert "| VFP | 1 (+1 prior) |" in capsys.readouterr().out

    # `vfp train --env` trains on the env's default dataset; `vfp eval` takes the MT1 id
    ckpt = tmp_path / "dp"
    assert main([
        "train", "--policy", "dp", "--env", "Meta-World/MT1", "--env-kwargs", "env_name=reach",
        "--steps", "5", "--out", str(ckpt),
    ]) == 0  # fmt: skip
    assert main([
        "eval", "--checkpoint", str(ckpt), "--env", "Meta-World/MT1", "--env-kwargs",
        "env_name=reach", "--episodes", "2", "--num-envs", "1",
    ]) == 0  # fmt: skip
    assert json.loads((ckpt / "eval.json").read_text())["env_id"] == "vfp/MetaWorld-v0"

    # the suite tables, built from this task's record standing in for a two-task group
    groups = {"hard": ("reach", "reach-again")}
    per_task = {"reach": record, "reach-again": record}
    summary = summarise(groups, per_task, ["dp", "vfp"])
    dp = record["policies"]["dp"]["success_rate"]
    assert summary["dp"]["hard"]["mean"] == pytest.approx(dp)
    assert summary["dp"]["average"]["mean"] == pytest.approx(dp)
    assert "| **mean** (95% CI) |" in format_group_table(
        "Hard", groups["hard"], per_task, ["dp", "vfp"]
    )
    assert "| DP | 10 |" in format_summary(summary, groups, ["dp", "vfp"])
