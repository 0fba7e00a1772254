"""Scripted expert, Minari dataset writing and training windows."""

from __future__ import annotations

from collections import Counter

import gymnasium as gym
import numpy as np
import pytest

import demos
from vfp_envs.avoiding import AvoidingEnv


def test_expert_succeeds_and_reports_the_asked_mode():
    env = gym.make("vfp/Avoiding-v0")
    expert = demos.AvoidingExpert()
    results = [demos.run_expert_episode(env, expert, seed=s) for s in range(100)]
    success = np.mean([ep.success for ep in results])
    assert success >= 0.98
    # the mode the env reports equals the mode the expert was asked for
    assert all(ep.final_mode == ep.demo_mode for ep in results if ep.success)
    for mode in (0, 7, 23):
        ep = demos.run_expert_episode(env, expert, seed=100 + mode, mode=mode)
        assert ep.success and ep.final_mode == mode
    env.close()


def test_expert_paths_keep_clear_of_obstacles_and_differ():
    env = gym.make("vfp/Avoiding-v0")
    expert = demos.AvoidingExpert()
    a = demos.run_expert_episode(env, expert, seed=1, mode=5)
    b = demos.run_expert_episode(env, expert, seed=2, mode=5)
    for ep in (a, b):
        assert AvoidingEnv.obstacle_clearance(ep.observations[:, 2:4]).min() > 0.025
        assert np.abs(ep.actions).max() <= 0.01 + 1e-7
    assert len(a) != len(b) or not np.allclose(a.observations, b.observations)
    env.close()


def test_generated_modes_cover_all_24_evenly():
    modes = demos.writer.episode_modes(seed=0, n=480, num_modes=24)
    counts = Counter(modes)
    assert len(counts) == 24
    assert all(0.5 * 20 <= c <= 2 * 20 for c in counts.values())
    # deterministic
    assert modes == demos.writer.episode_modes(seed=0, n=480, num_modes=24)


def test_unknown_mode_lists_valid_modes():
    with pytest.raises(ValueError, match=r"valid modes are 0=L\|left\|left"):
        demos.generate_dataset("vfp/Avoiding-v0", 2, mode=24, dataset_id="test/bad-v0")
    with pytest.raises(ValueError, match="no scripted expert"):
        demos.make_expert("CartPole-v1")


def test_dataset_round_trip(avoiding_dataset):
    import minari

    data = minari.load_dataset(avoiding_dataset)
    assert data.total_episodes == 48
    episodes = list(data.iterate_episodes())
    modes = [int(ep.infos["demo_mode"][0]) for ep in episodes]
    for ep, mode in zip(episodes, modes, strict=True):
        # env's label: -1 until decided, the demo mode at the end; one info per observation
        assert len(ep.infos["mode"]) == len(ep.observations) == len(ep.actions) + 1
        assert ep.infos["mode"][0] == -1 and ep.infos["mode"][-1] == mode
    assert len(set(modes)) == 24  # 48 stratified episodes: every mode twice
    seeds = [m["seed"] for m in data.storage.get_episode_metadata(range(48))]
    assert seeds == demos.writer.episode_seeds(3, 48)  # the seed is in the episode metadata
    env = data.recover_environment()
    assert env.spec.id == "vfp/Avoiding-v0"
    env.close()


def test_same_seed_same_demos(minari_root):
    s1 = demos.generate_dataset(
        "vfp/Avoiding-v0", 6, seed=11, dataset_id="test/seed-a-v0", progress=False
    )
    s2 = demos.generate_dataset(
        "vfp/Avoiding-v0", 6, seed=11, dataset_id="test/seed-b-v0", progress=False
    )
    a, b = demos.SequenceDataset("test/seed-a-v0"), demos.SequenceDataset("test/seed-b-v0")
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.obs, b.obs)
    assert s1.mode_counts == s2.mode_counts


def test_parallel_generation_equals_serial():
    serial, _ = demos.writer.collect_episodes("vfp/Avoiding-v0", 8, seed=5, workers=1)
    parallel, _ = demos.writer.collect_episodes("vfp/Avoiding-v0", 8, seed=5, workers=2)
    for a, b in zip(serial, parallel, strict=True):
        np.testing.assert_array_equal(a.actions, b.actions)


def test_existing_dataset_refused_and_overwrite_replaces(minari_root):
    dataset_id = "test/exists-v0"
    demos.generate_dataset("vfp/Avoiding-v0", 3, seed=0, dataset_id=dataset_id, progress=False)
    with pytest.raises(FileExistsError, match="--overwrite"):
        demos.generate_dataset("vfp/Avoiding-v0", 3, seed=1, dataset_id=dataset_id)
    demos.generate_dataset(
        "vfp/Avoiding-v0", 5, seed=1, dataset_id=dataset_id, overwrite=True, progress=False
    )
    assert len(demos.SequenceDataset(dataset_id).episode_lengths) == 5
    assert not any(p.name.startswith((".staging", ".trash")) for p in minari_root.iterdir())


def test_failed_write_leaves_no_partial_dataset(minari_root, monkeypatch):
    import minari

    def crash(*args, **kwargs):
        raise KeyboardInterrupt  # as if the user pressed Ctrl-C while writing

    monkeypatch.setattr(minari, "create_dataset_from_buffers", crash)
    with pytest.raises(KeyboardInterrupt):
        demos.generate_dataset("vfp/Avoiding-v0", 2, dataset_id="test/crash-v0", progress=False)
    assert not demos.dataset_path("test/crash-v0").exists()
    assert not any(p.name.startswith(".staging") for p in minari_root.iterdir())


def test_missing_dataset_names_minari_path():
    with pytest.raises(FileNotFoundError, match="MINARI_DATASETS_PATH"):
        demos.SequenceDataset("test/does-not-exist-v0")


def test_sequence_windows_and_padding_at_both_edges():
    t = 20
    episodes = [
        {
            "observations": np.arange(t + 1, dtype=np.float32)[:, None] + 100 * k,
            "actions": np.arange(t, dtype=np.float32)[:, None] + 100 * k,
            "mode": k,
        }
        for k in range(2)
    ]
    ds = demos.SequenceDataset.from_episodes(episodes, n_obs_steps=2, horizon=8, n_action_steps=4)
    # starts from -(n_obs-1) to T - horizon + n_action - 1, per episode
    assert len(ds) == 2 * (t - 8 + 3 + 1 + 1)
    first = ds[0]
    np.testing.assert_array_equal(first["obs"][:, 0], [0, 0])  # padded before the start
    np.testing.assert_array_equal(first["action"][:, 0], [0, 0, 1, 2, 3, 4, 5, 6])
    last = ds[len(ds) // 2 - 1]  # last window of episode 0
    np.testing.assert_array_equal(last["action"][:, 0], [15, 16, 17, 18, 19, 19, 19, 19])
    assert ds.window_mode[0] == 0 and ds.window_mode[-1] == 1
    second = ds[len(ds) // 2]
    assert second["obs"][0, 0] == 100  # never mixes episodes
    np.testing.assert_array_equal(ds.stats["action"]["min"], [0])
    np.testing.assert_array_equal(ds.stats["action"]["max"], [119])
    batch = ds.get_batch(np.array([0, 3, len(ds) - 1]))
    assert batch["obs"].shape == (3, 2, 1) and batch["action"].shape == (3, 8, 1)
    assert batch["obs"].dtype == np.float32


def test_sequence_dataset_from_minari(avoiding_dataset):
    ds = demos.SequenceDataset(avoiding_dataset, n_obs_steps=2, horizon=16)
    assert ds.obs_dim == 4 and ds.action_dim == 2
    item = ds[5]
    assert item["obs"].shape == (2, 4) and item["action"].shape == (16, 2)
    assert set(ds.window_mode.tolist()) == set(range(24))
    assert np.all(ds.stats["action"]["max"] <= 0.01 + 1e-7)


def test_sequence_dataset_rejects_bad_shapes():
    with pytest.raises(ValueError, match="exceeds horizon"):
        demos.SequenceDataset.from_episodes(
            [{"observations": np.zeros((5, 1)), "actions": np.zeros((4, 1))}], 2, 4, 4
        )
    with pytest.raises(ValueError, match="observations for"):
        demos.SequenceDataset.from_episodes(
            [{"observations": np.zeros((9, 1)), "actions": np.zeros((4, 1))}], 1, 4, 2
        )


def test_pushing_demos_are_recorded_with_dart_noise_by_default(minari_root):
    """Pushing demos perturb the executed actions (its TaskSpec.demo_env_kwargs) unless told
    otherwise."""
    import json

    summary = demos.generate_dataset("vfp/Pushing-v0", 1, seed=0, progress=False, workers=1)
    record = json.loads((summary.path / "generation_summary.json").read_text())
    assert record["env_kwargs"] == {"action_noise": 0.004}
    off = demos.generate_dataset(
        "vfp/Pushing-v0", 1, seed=0, dataset_id="test/push-clean-v0", progress=False,
        workers=1, env_kwargs={"action_noise": 0.0},
    )  # fmt: skip
    clean = json.loads((off.path / "generation_summary.json").read_text())
    assert clean["env_kwargs"] == {"action_noise": 0.0}


def test_sorting_demos_are_recorded_with_dart_noise_by_default(minari_root):
    """Sorting demos too: the executed actions are perturbed, the expert's clean ones recorded
    (so the desired position does not move by the recorded action)."""
    import json

    summary = demos.generate_dataset(
        "vfp/Sorting-v0", 1, seed=0, dataset_id="test/sort-dart-v0", progress=False, workers=1,
        env_kwargs={"num_boxes": 2},
    )  # fmt: skip
    record = json.loads((summary.path / "generation_summary.json").read_text())
    assert record["env_kwargs"] == {"action_noise": 0.004, "num_boxes": 2}
    ep = next(demos.load_minari(summary.dataset_id).iterate_episodes())
    moved = np.diff(ep.observations[:, :2], axis=0)
    assert np.median(np.abs(moved - ep.actions)) > 1e-3  # 4 mm std perturbations


@pytest.mark.parametrize(
    ("env_id", "noise"), [("vfp/CupsNesting-v0", 0.001), ("vfp/TubesPlacement-v0", 0.002)]
)
def test_bimanual_demos_are_recorded_with_dart_noise_by_default(minari_root, env_id, noise):
    """The bimanual demos perturb the executed hand deltas (CupsNesting 1 mm, TubesPlacement
    2 mm) and record the expert's clean actions: the desired positions move by more than them."""
    import json

    summary = demos.generate_dataset(env_id, 1, seed=0, progress=False, workers=1)
    record = json.loads((summary.path / "generation_summary.json").read_text())
    assert record["env_kwargs"] == {"action_noise": noise}
    ep = next(demos.load_minari(summary.dataset_id).iterate_episodes())
    desired = ep.observations[:, [0, 1, 2, 8, 9, 10]]  # both grippers' desired x, y, z
    off = np.diff(desired, axis=0) - ep.actions[:, [0, 1, 2, 4, 5, 6]]
    assert np.median(np.abs(off)) == pytest.approx(0.674 * noise, rel=0.2)  # |N(0, s)| median
