"""demos.ambiguity: the averaging gap finds multi-modality where it is, and not in noise."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from gymnasium import spaces

import demos

EPISODES, STEPS, SPLIT, HORIZON = 20, 40, 20, 10


def _write(dataset_id: str, observations, actions, modes=None, obs_space=None) -> str:
    """A Minari dataset of the given episodes (observations [T+1, ...], actions [T, A])."""
    from minari.data_collector import EpisodeBuffer

    buffers = []
    for i, (obs, act) in enumerate(zip(observations, actions, strict=True)):
        t = len(act)
        infos = {} if modes is None else {"demo_mode": np.full(t + 1, modes[i], dtype=np.int64)}
        buffers.append(
            EpisodeBuffer(
                id=i,
                observations=obs,
                actions=np.asarray(act, dtype=np.float32),
                rewards=[0.0] * t,
                terminations=[False] * (t - 1) + [True],
                truncations=[False] * t,
                infos=infos,
            )
        )
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*(eval_env|env_spec).*")
        _create(dataset_id, buffers, obs_space)
    return dataset_id


def _create(dataset_id, buffers, obs_space) -> None:
    import minari

    minari.create_dataset_from_buffers(
        dataset_id=dataset_id,
        buffer=buffers,
        observation_space=obs_space or spaces.Box(-np.inf, np.inf, (2,), np.float32),
        action_space=spaces.Box(-2.0, 2.0, (2,), np.float32),
        algorithm_name="synthetic",
        author="vfp-suite",
        author_email="none@example.com",
        code_permalink="https://example.com",
        description="synthetic chunks for the ambiguity tests",
    )


def _fork(dataset_id: str, noise: float = 0.0, split: bool = True, seed: int = 0) -> str:
    """Every episode sees the same states (a clock); all move +x for SPLIT steps, then half go
    +y and half -y (``split``), or all +y; ``noise`` is Gaussian per action entry."""
    rng = np.random.default_rng(seed)
    clock = np.arange(STEPS + 1, dtype=np.float32) / STEPS
    obs = np.stack([clock, clock**2], axis=1)
    observations, actions, modes = [], [], []
    for e in range(EPISODES):
        sign = 1.0 if (e < EPISODES // 2 or not split) else -1.0
        act = np.zeros((STEPS, 2))
        act[:SPLIT, 0] = 1.0
        act[SPLIT:, 1] = sign
        observations.append(obs)
        actions.append(act + noise * rng.standard_normal(act.shape))
        modes.append(0 if sign > 0 else 1)
    return _write(dataset_id, observations, actions, modes)


def _fork_expectation() -> tuple[float, float]:
    """Score and mean gap of :func:`_fork` without noise, k = 19 (every other episode).

    Windows start at -1 .. STEPS - HORIZON + 7 = 37 (39 states); the chunk of start w holds
    m = clip(w - 10, 0, 10) steps after the split. Neighbours are the other 19 episodes at the
    same start: 9 of the own branch and 10 of the other, so the mean chunk's y is -+1/19 on those
    m steps and the nearer branch (the other one) is 18/19 away there, 0 elsewhere:
    gap = (m / 10) * 18/19 in a motion of 1 per step. The branches are two clusters when they
    differ by more than a quarter of the motion, 2 m / 10 > 0.25, so m >= 2; the gap exceeds
    0.25 for m >= 3, i.e. w >= 13: 25 of the 39 states. Sum of the gaps: (2 + ... + 9 + 18 * 10)
    = 224 tenths of 18/19.
    """
    return 25 / 39, 224 / 10 * (18 / 19) / 39


def test_two_chunks_per_state_score_their_known_value(tmp_path):
    dataset_id = _fork("test/ambiguity/fork-v0")
    report = demos.ambiguity(dataset_id, horizon=HORIZON, k=EPISODES - 1, progress=False)
    score, mean_gap = _fork_expectation()
    assert report.n_states == EPISODES * 39
    assert report.score == pytest.approx(score, abs=1e-6)
    assert report.mean_gap == pytest.approx(mean_gap, rel=1e-4)
    assert report.local_modes.max() == 2
    assert set(report.per_mode) == {"0", "1"}
    assert report.per_mode["1"]["score"] == pytest.approx(score, abs=1e-6)
    assert report.per_decision_point is None  # no env, so no decision points
    assert demos.plot_ambiguity(report, tmp_path / "fork.png").stat().st_size > 1000


def test_neighbours_are_the_nearest_window_of_each_nearest_other_episode():
    import sys

    search = sys.modules["demos.ambiguity"]._neighbours
    rng = np.random.default_rng(0)
    lengths = rng.integers(3, 12, size=15)
    episode = np.repeat(np.arange(15), lengths)
    states = rng.standard_normal((len(episode), 5))
    query = np.arange(0, len(episode), 3)
    found = search(states, episode, query, 4, progress=False)
    for q, row in zip(query, found, strict=True):
        d = np.linalg.norm(states - states[q], axis=1)
        best = {e: np.flatnonzero(episode == e)[d[episode == e].argmin()] for e in range(15)}
        expected = sorted((i for e, i in best.items() if e != episode[q]), key=lambda i: d[i])
        assert row.tolist() == expected[:4]


def test_a_sample_of_states_estimates_the_whole_dataset(avoiding_dataset):
    full = demos.ambiguity(avoiding_dataset, max_states=None, progress=False)
    part = demos.ambiguity(avoiding_dataset, max_states=full.n_states // 3, progress=False)
    assert (part.n_states, part.total_states) == (full.n_states // 3, full.n_states)
    assert part.score == pytest.approx(full.score, abs=0.05)
    assert part.to_dict()["total_states"] == full.n_states
    again = demos.ambiguity(avoiding_dataset, max_states=full.n_states // 3, progress=False)
    assert again.score == part.score  # the same seed draws the same states


def test_absolute_targets_are_compared_by_where_they_go():
    """Groups of four episodes, the groups 1 apart, each episode holding its own height while
    x runs with the clock; the target is the next position. A state's neighbours are its own
    group's three and one of the next group, which starts elsewhere, but every chunk goes the
    same way: one mode. Compared as they are, the targets would be two clusters 1 apart."""
    clock = np.arange(STEPS + 1, dtype=np.float32) / STEPS
    observations, actions = [], []
    for e in range(EPISODES):
        height = e // 4 + 0.01 * (e % 4)
        observations.append(np.stack([clock, np.full_like(clock, height)], axis=1))
        actions.append(np.stack([clock[1:], np.full(STEPS, height)], axis=1))
    dataset_id = _write("test/ambiguity/absolute-v0", observations, actions)
    report = demos.ambiguity(dataset_id, horizon=HORIZON, k=4, actions="absolute", progress=False)
    assert report.score == 0.0 and report.multimodal_share == 0.0


def test_noise_within_one_mode_does_not_read_as_ambiguity():
    noisy = _fork("test/ambiguity/noise-v0", noise=0.3, split=False)
    report = demos.ambiguity(noisy, horizon=HORIZON, k=EPISODES - 1, progress=False)
    assert report.score < 0.02
    assert report.multimodal_share < 0.05
    # Noise on top of the two branches leaves their score where it was.
    forked = _fork("test/ambiguity/noisy-fork-v0", noise=0.1, seed=1)
    report = demos.ambiguity(forked, horizon=HORIZON, k=EPISODES - 1, progress=False)
    assert report.score == pytest.approx(_fork_expectation()[0], abs=0.08)


def test_avoiding_in_one_mode_scores_far_below_all_modes(avoiding_dataset):
    one = demos.generate_dataset(
        "vfp/Avoiding-v0", 24, seed=3, mode=7, dataset_id="test/ambiguity/one-mode-v0",
        progress=False,
    )  # fmt: skip
    full = demos.ambiguity(avoiding_dataset, progress=False)
    single = demos.ambiguity(one.dataset_id, progress=False)
    assert full.score > 0.2
    assert single.score < 0.5 * full.score
    assert set(single.per_mode) == {"7"} and len(full.per_mode) == 24
    assert set(full.per_decision_point) <= {"0", "1", "2", "3"}


def test_avoiding_is_ambiguous_in_the_passages_of_the_rows_not_between_them():
    from vfp_envs.avoiding import ROW_Y

    dataset_id = "test/ambiguity/avoiding-128-v0"
    demos.generate_dataset("vfp/Avoiding-v0", 128, seed=5, dataset_id=dataset_id, progress=False)
    report = demos.ambiguity(dataset_id, progress=False)
    y = report.state[:, 3]
    # Rows 1 and 2 are followed by a choice of gap; between the rows the path is committed.
    passage = np.abs(y[:, None] - np.asarray(ROW_Y[:2])).min(axis=1) < 0.05
    between = np.abs(y[:, None] - (np.asarray(ROW_Y[:2]) + np.asarray(ROW_Y[1:])) / 2).min(1) < 0.03
    assert report.fraction[passage].mean() > 3 * report.fraction[between].mean()


def test_cli_writes_the_per_dataset_fields(avoiding_dataset, tmp_path, capsys):
    from evaluation.cli import main

    out, png = tmp_path / "ambiguity.json", tmp_path / "ambiguity.png"
    args = ["demos", "ambiguity", avoiding_dataset, "--json", str(out), "--plot", str(png)]
    assert main([*args, "--k", "6", "--horizon", "8", "--n-obs-steps", "1"]) == 0
    assert "score" in capsys.readouterr().out
    record = json.loads(out.read_text())
    for key in ("score", "mean_gap", "per_mode", "n_states", "k", "horizon", "threshold"):
        assert key in record
    assert (record["k"], record["horizon"], record["n_obs_steps"]) == (6, 8, 1)
    assert 0 <= record["score"] <= 1 and len(record["per_mode"]) == 24
    assert png.stat().st_size > 1000
    assert main(["demos", "ambiguity", "test/no-such-dataset-v0"]) == 2
    assert "not found" in capsys.readouterr().err


@pytest.mark.parametrize(
    "space",
    [
        spaces.Dict({"pos": spaces.Box(-1, 1, (2,)), "vel": spaces.Box(-1, 1, (2,))}),
        spaces.Box(0.0, 1.0, (3, 3), np.float32),
    ],
    ids=["dict", "image"],
)
def test_non_flat_observation_space_is_refused(space):
    name = f"test/ambiguity/{'dict' if isinstance(space, spaces.Dict) else 'image'}-v0"
    t = 6
    rng = np.random.default_rng(0)
    obs = [
        {k: rng.uniform(-1, 1, (t + 1, 2)).astype(np.float32) for k in space.spaces}
        if isinstance(space, spaces.Dict)
        else rng.uniform(0, 1, (t + 1, 3, 3)).astype(np.float32)
        for _ in range(3)
    ]
    dataset_id = _write(name, obs, [np.zeros((t, 2))] * 3, obs_space=space)
    with pytest.raises(ValueError, match="observation space .*needs a flat Box observation"):
        demos.ambiguity(dataset_id, progress=False)


def test_bad_arguments_name_the_value():
    dataset_id = _fork("test/ambiguity/args-v0")
    for kwargs, message in (
        ({"k": 0}, "k=0; expected an integer >= 1"),
        ({"horizon": 0}, "horizon=0; expected an integer >= 1"),
        ({"k": EPISODES}, f"k must be at most {EPISODES - 1}"),
        ({"actions": "velocity"}, "actions='velocity'; expected one of delta, absolute"),
        ({"max_states": 0}, "max_states=0; expected an integer >= 1 or None"),
        ({"range_eps": -1.0}, "range_eps=-1.0; expected a positive number"),
    ):
        with pytest.raises(ValueError, match=message):
            demos.ambiguity(dataset_id, progress=False, **kwargs)
    with pytest.raises(FileNotFoundError, match="not found"):
        demos.ambiguity("test/ambiguity/missing-v0")
