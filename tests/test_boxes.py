"""vfp/Pushing-v0 and vfp/Sorting-v0: contact-only box motion, success and mode detection on
hand-placed states, experts' success rates and modes, bad arguments."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import demos
import vfp_envs  # noqa: F401
from vfp_envs.sorting import colour_sequences

ZERO = np.zeros(2, np.float32)


def _box_xy(obs: np.ndarray) -> np.ndarray:
    return obs[4:12].reshape(-1, 4)[:, :2]  # Pushing: the absolute part, two boxes


def test_boxes_move_only_by_contact():
    env = gym.make("vfp/Pushing-v0")
    obs, _ = env.reset(seed=0, options={"box_poses": [[0.45, -0.05, 0.0], [0.6, -0.05, 0.3]]})
    start = _box_xy(obs).copy()
    # the rod moves left, away from both boxes: nothing else moves
    for _ in range(20):
        obs, *_ = env.step(np.array([-0.01, 0.0], np.float32))
    np.testing.assert_allclose(_box_xy(obs), start, atol=1e-4)
    # then straight up under the red box (x 0.45): it is pushed, the green one stays
    env.reset(seed=0, options={"box_poses": [[0.525, -0.05, 0.0], [0.7, -0.1, 0.3]]})
    prev = _box_xy(env.unwrapped._get_obs()).copy()
    moved, max_jump = 0.0, 0.0
    for _ in range(40):
        obs, *_ = env.step(np.array([0.0, 0.01], np.float32))
        xy = _box_xy(obs)
        max_jump = max(max_jump, float(np.linalg.norm(xy[0] - prev[0])))
        prev = xy.copy()
    moved = float(np.linalg.norm(xy[0] - [0.525, -0.05]))
    assert moved > 0.05  # pushed forward by the rod
    assert max_jump < 0.02  # no teleport: never faster than the rod can go (0.014 per step)
    np.testing.assert_allclose(xy[1], [0.7, -0.1], atol=1e-4)
    env.close()


@pytest.mark.parametrize("n", [2, 4, 6])
def test_sorting_scene_has_one_named_free_box_per_box(n):
    """Every box is its own body, free joint and geom, named as ``box_names`` lists it, and a
    reset places it where ``box_poses`` says."""
    env = gym.make("vfp/Sorting-v0", num_boxes=n).unwrapped
    poses = [[0.3 + 0.08 * i, -0.1 + 0.02 * i, 0.1 * i] for i in range(n)]
    env.reset(seed=0, options={"box_poses": poses})
    assert env.box_names == tuple(f"{c}_{i}" for c in ("red", "blue") for i in range(n // 2))
    for name, (x, y, _) in zip(env.box_names, poses, strict=True):
        assert env.model.joint(name).type == mujoco.mjtJoint.mjJNT_FREE
        assert env.model.geom(name).bodyid == env.model.body(name).id
        np.testing.assert_allclose(env.data.joint(name).qpos[:2], (x, y))
    np.testing.assert_allclose(env.box_poses(), poses, atol=1e-12)
    env.close()


@pytest.mark.parametrize(
    ("poses", "success", "mode"),
    [
        ([[0.42, 0.30, 0.0], [0.63, 0.30, 0.0]], True, 0),  # red->left placed first (closest)
        ([[0.63, 0.26, 0.0], [0.42, 0.30, 0.0]], True, 2),  # green on left is closer: green first
        ([[0.42, 0.30 - 0.049, 0.0], [0.5, 0.0, 0.0]], False, 0),  # just inside, other away
        ([[0.42, 0.30 - 0.051, 0.0], [0.5, 0.0, 0.0]], False, -1),  # just outside
    ],
)
def test_pushing_success_and_mode_on_hand_placed_states(poses, success, mode):
    env = gym.make("vfp/Pushing-v0")
    env.reset(seed=0, options={"box_poses": poses})
    _, reward, terminated, _, info = env.step(ZERO)
    assert info["is_success"] is success and terminated is success
    assert reward == (1.0 if success else 0.0)
    assert info["mode"] == mode
    env.close()


def test_sorting_success_and_mode_on_hand_placed_states():
    env = gym.make("vfp/Sorting-v0", num_boxes=2)
    # red inside its zone (just), blue just outside its zone (x 0.525 is the bound)
    env.reset(seed=0, options={"box_poses": [[0.31, 0.3, 0.0], [0.52, 0.3, 0.0]]})
    _, reward, terminated, _, info = env.step(ZERO)
    assert info["placed"] == 1 and reward == 1.0 and not terminated and info["mode"] == -1
    env.reset(seed=0, options={"box_poses": [[0.45, 0.3, 0.0], [0.6, 0.3, 0.0]]})
    _, reward, terminated, _, info = env.step(ZERO)
    assert terminated and info["is_success"] and reward == 2.0
    # both placed on the same step: observation order (red first) - sequence "RB"
    assert env.unwrapped.mode_names[info["mode"]] == "RB"
    # a blue box in the red zone does not count
    env.reset(seed=0, options={"box_poses": [[0.6, 0.3, 0.0], [0.45, 0.3, 0.0]]})
    _, _, terminated, _, info = env.step(ZERO)
    assert info["placed"] == 0 and not terminated
    env.close()


def test_sorting_modes_and_limits_scale_with_num_boxes():
    for n, modes, limit in ((2, 2, 500), (4, 6, 700), (6, 20, 1200)):
        env = gym.make("vfp/Sorting-v0", num_boxes=n)
        u = env.unwrapped
        assert u.num_modes == modes == len(colour_sequences(n)) == len(set(u.mode_names))
        assert env.observation_space.shape == (6 + 8 * n,) and u.max_episode_steps == limit
        env.close()
    env = gym.make("vfp/Sorting-v0", num_boxes=2)
    env.reset(seed=0)
    steps = 0
    for _ in range(600):
        *_, terminated, truncated, _ = env.step(ZERO)
        steps += 1
        if terminated or truncated:
            break
    assert truncated and not terminated and steps == 500
    env.close()


@pytest.mark.parametrize("bad", [3, 0, 8, "4", True])
def test_sorting_rejects_bad_num_boxes(bad):
    with pytest.raises(ValueError, match="num_boxes=.*expected one of 2, 4, 6"):
        gym.make("vfp/Sorting-v0", num_boxes=bad)


def test_pushing_observation_appends_rod_relative_features():
    env = gym.make("vfp/Pushing-v0")
    obs, _ = env.reset(seed=0, options={"box_poses": [[0.5, -0.2, 0.0], [0.7, 0.2, 0.3]]})
    assert obs.shape == env.observation_space.shape == (22,)
    assert env.observation_space.contains(obs)
    rod = obs[2:4]
    np.testing.assert_allclose(obs[12:14], obs[0:2] - rod, atol=1e-6)
    np.testing.assert_allclose(obs[14:16], np.clip(obs[4:6] - rod, -0.1, 0.1), atol=1e-6)
    np.testing.assert_allclose(obs[16:18], [0.1, 0.1], atol=1e-6)  # far: clipped
    np.testing.assert_allclose(obs[18:20], np.tanh((obs[4:6] - rod) / 0.02), atol=1e-6)
    for _ in range(5):
        obs, *_ = env.step(np.array([0.01, 0.01], np.float32))
    np.testing.assert_allclose(obs[12:14], obs[0:2] - obs[2:4], atol=1e-6)
    env.close()


@pytest.mark.parametrize("n", [2, 4, 6])
def test_sorting_observation_appends_rod_relative_features(n):
    env = gym.make("vfp/Sorting-v0", num_boxes=n)
    env.reset(seed=1)
    poses = env.unwrapped.box_poses()
    poses[0] = [0.3, -0.25, 0.0]  # left of the rod's path, the others in their start slots
    env.reset(seed=1, options={"box_poses": poses})
    for _ in range(15):  # the rod moves left, toward box 0, to within the clip range
        obs, *_ = env.step(np.array([-0.01, 0.0], np.float32))
    base = 4 + 4 * n
    assert 0.05 < abs(obs[base + 2]) < 0.1  # box 0's x offset is not clipped
    assert obs.shape == env.observation_space.shape == (base + 2 + 4 * n,)
    assert env.observation_space.contains(obs)
    rod, boxes = obs[2:4], obs[4:base].reshape(n, 4)[:, :2]
    np.testing.assert_allclose(obs[base : base + 2], obs[:2] - rod, atol=1e-6)
    offset = (boxes - rod).reshape(-1)
    np.testing.assert_allclose(
        obs[base + 2 : base + 2 + 2 * n], np.clip(offset, -0.1, 0.1), atol=1e-6
    )
    np.testing.assert_allclose(obs[base + 2 + 2 * n :], np.tanh(offset / 0.02), atol=1e-6)
    expert = demos.make_expert("vfp/Sorting-v0", {"num_boxes": n})
    expert.reset(obs, np.random.default_rng(0), 0)  # the expert reads the absolute part
    assert expert.act(obs).shape == (2,)
    with pytest.raises(ValueError, match=f"does not hold {n} boxes"):
        expert.act(obs[:-1])
    env.close()


@pytest.mark.parametrize(
    ("env_id", "kwargs"), [("vfp/Pushing-v0", {}), ("vfp/Sorting-v0", {"num_boxes": 2})]
)
def test_action_noise_perturbs_only_when_asked(env_id, kwargs):
    """The DART perturbation (shared by both box tasks) moves the desired position only when
    asked, is drawn from the env's seed, redrawn every ``noise_hold`` steps and reset with it."""
    a = np.array([0.002, 0.002], np.float32)

    def desired_path(seed, **noise):
        env = gym.make(env_id, **kwargs, **noise)
        obs, _ = env.reset(seed=seed)
        path = [obs[:2]]
        for _ in range(6):
            obs, *_ = env.step(a)
            path.append(obs[:2])
        env.close()
        return np.diff(np.asarray(path, np.float64), axis=0)  # per-step moves

    clean = desired_path(3)
    np.testing.assert_allclose(clean, np.tile(a, (6, 1)), atol=1e-6)
    noisy = desired_path(3, action_noise=0.004)
    assert np.abs(noisy - a).max() > 1e-4
    np.testing.assert_array_equal(noisy, desired_path(3, action_noise=0.004))  # seeded
    assert np.abs(noisy - desired_path(4, action_noise=0.004)).max() > 1e-4
    held = desired_path(3, action_noise=0.004, noise_hold=3) - a
    np.testing.assert_allclose(held[0], held[2], atol=1e-6)  # one draw per 3 steps
    np.testing.assert_allclose(held[3], held[5], atol=1e-6)
    assert np.abs(held[0] - held[3]).max() > 1e-4
    for bad, value in (
        ({"action_noise": -0.001}, "-0.001"),
        ({"action_noise": 0.05}, "0.05"),
        ({"action_noise": float("nan")}, "nan"),
        ({"action_noise": "0.004"}, "'0.004'"),
        ({"noise_hold": 0}, "0"),
        ({"noise_hold": 2.0}, "2.0"),
    ):
        with pytest.raises(ValueError, match=f"{next(iter(bad))}={value}"):
            gym.make(env_id, **kwargs, **bad)


def test_pushing_expert_is_a_function_of_the_state():
    """DAgger-style labelling needs the expert to be queryable at any state: a fresh expert
    (same seed, so the same speed and goal jitter) acting once on any recorded state gives the
    recorded action, also on states perturbed by the DART noise."""
    env = gym.make("vfp/Pushing-v0", action_noise=0.004)
    expert = demos.make_expert("vfp/Pushing-v0")
    for seed, mode in ((0, 1), (1, 2)):
        ep = demos.run_expert_episode(env, expert, seed=seed, mode=mode)
        assert ep.success
        for obs, action in zip(ep.observations[:-1], ep.actions, strict=True):
            fresh = demos.make_expert("vfp/Pushing-v0")
            fresh.reset(ep.observations[0], np.random.default_rng(seed), mode)
            np.testing.assert_array_equal(fresh.act(obs), action)
    env.close()


def test_bad_box_poses_rejected():
    env = gym.make("vfp/Pushing-v0")
    with pytest.raises(ValueError, match=r"shape \(2, 3\)"):
        env.reset(seed=0, options={"box_poses": [[0.4, 0.0, 0.0]]})
    env.close()


def _expert_rate(env_id, seeds, env_kwargs=None):
    env = gym.make(env_id, **(env_kwargs or {}))
    expert = demos.make_expert(env_id, env_kwargs)
    ok = asked = 0
    for s in seeds:
        mode = s % expert.num_modes
        ep = demos.run_expert_episode(env, expert, seed=s, mode=mode)
        ok += ep.success
        asked += ep.success and ep.final_mode == mode
    env.close()
    return ok / len(seeds), asked / max(1, ok)


@pytest.mark.slow
def test_pushing_expert_succeeds_in_the_asked_mode():
    rate, mode_ok = _expert_rate("vfp/Pushing-v0", range(20))
    assert rate >= 0.95 and mode_ok == 1.0


@pytest.mark.slow
def test_sorting_experts_succeed_in_the_asked_mode():
    rate, mode_ok = _expert_rate("vfp/Sorting-v0", range(12), {"num_boxes": 4})
    assert rate >= 0.95 and mode_ok == 1.0
    rate, mode_ok = _expert_rate("vfp/Sorting-v0", range(6), {"num_boxes": 6})
    assert rate >= 5 / 6 and mode_ok == 1.0


def test_sorting_dataset_records_num_boxes(minari_root):
    summary = demos.generate_dataset(
        "vfp/Sorting-v0", 2, seed=0, env_kwargs={"num_boxes": 2}, progress=False
    )
    assert summary.dataset_id == "vfp/sorting-2/scripted-v0" and summary.kept == 2
    env = demos.load_minari(summary.dataset_id).recover_environment()
    assert env.unwrapped.num_boxes == 2
    env.close()
    ds = demos.SequenceDataset(summary.dataset_id, n_obs_steps=2, horizon=16)
    assert ds[0]["obs"].shape == (2, 22)  # 4 + 4 n absolute, 2 + 4 n rod-relative


def test_tangent_planner_routes_around_circles_deterministically():
    from demos.experts.pushing import GridPlanner, TangentPlanner

    planner = TangentPlanner()
    circles = np.array([[0.5, 0.0, 0.062], [0.62, 0.05, 0.062]])
    start, goal = np.array([0.5, -0.2]), np.array([0.55, 0.2])
    route = planner.plan(start, goal, circles)
    np.testing.assert_allclose(route[0], start)
    np.testing.assert_allclose(route[-1], goal)
    assert len(route) > 2  # the straight line is blocked
    for a, b in zip(route[:-1], route[1:], strict=True):
        assert GridPlanner.clear(a, b, circles - [0, 0, 1e-5])
    np.testing.assert_array_equal(route, planner.plan(start, goal, circles))


def test_pushing_expert_pushes_each_box_without_re_approach():
    """Re-approaches (the rod leaving the push cone and going round again) are what a policy
    imitating the demos cannot tell from the observation: the Pushing expert makes none."""
    env = gym.make("vfp/Pushing-v0")
    expert = demos.make_expert("vfp/Pushing-v0")
    for seed in range(4):
        rng = np.random.default_rng(seed)
        obs, _ = env.reset(seed=seed)
        expert.reset(obs, rng, mode=seed)
        regimes, info = [], {}
        for _ in range(400):
            action = expert.act(obs)
            regimes.append((expert.pusher.index, expert.pusher.regime))
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
        assert info["is_success"]
        for prev, cur in zip(regimes[:-1], regimes[1:], strict=True):
            assert not (prev[0] == cur[0] and prev[1] == "push" and cur[1] == "travel"), seed
    env.close()
