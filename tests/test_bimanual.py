"""vfp/CupsNesting-v0, vfp/TubesPlacement-v0 and their two-gripper rig: contact-only grasping,
success and mode detection on hand-placed states, bad input, the experts' success and modes.

The suite-wide contract (``check_env``, same-seed trajectories, pickling, async vector envs,
rendering) runs on this id in ``tests/test_envs.py``."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import demos
import vfp_envs  # noqa: F401
from vfp_envs.bimanual import GRIPPER_OBS, MAX_DELTA, OBJECT_OBS, OPEN_WIDTH

ENV_ID = "vfp/CupsNesting-v0"
ZERO = np.zeros(8, np.float32)
UPRIGHT = (1.0, 0.0, 0.0, 0.0)
#: Blue and red cup standing apart on the table.
APART = [[0.5, -0.1, 0.0, *UPRIGHT], [0.5, 0.1, 0.0, *UPRIGHT]]


def _cup(obs: np.ndarray, cup: int) -> np.ndarray:
    base = 2 * GRIPPER_OBS + OBJECT_OBS * cup
    return obs[base : base + 3]


def _settle(env: gym.Env, steps: int = 40) -> tuple[bool, dict]:
    """Zero actions for ``steps`` steps; whether any step succeeded, and the last info."""
    info = {}
    for _ in range(steps):
        _, _, terminated, _, info = env.step(ZERO)
        if terminated:
            return True, info
    return False, info


@pytest.fixture
def env():
    env = gym.make(ENV_ID)
    yield env
    env.close()


def test_reset_randomises_cups_per_seed(env):
    a, _ = env.reset(seed=3)
    b, _ = env.reset(seed=3)
    c, _ = env.reset(seed=4)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(_cup(a, 0), _cup(c, 0))
    assert env.observation_space.contains(a)
    # cups start on the table, upright, on their own side
    for obs in (a, c):
        assert _cup(obs, 0)[1] < 0 < _cup(obs, 1)[1]
        np.testing.assert_allclose([_cup(obs, 0)[2], _cup(obs, 1)[2]], 0.0, atol=1e-9)


def test_relative_rows_are_squashed_differences(env):
    obs, _ = env.reset(seed=5)
    assert obs.shape == (45,)
    hands = [obs[GRIPPER_OBS * g + 3 : GRIPPER_OBS * g + 6] for g in range(2)]
    rel = [_cup(obs, c) - hands[g] for g in range(2) for c in range(2)]
    rel.append(_cup(obs, 0) - _cup(obs, 1))
    np.testing.assert_allclose(obs[30:], np.tanh(np.concatenate(rel) / 0.02), atol=1e-5)
    plain = gym.make(ENV_ID, relative_obs=False)
    first, _ = plain.reset(seed=5)
    plain.close()
    np.testing.assert_array_equal(first, obs[:30])


def test_bad_actions_name_the_value(env):
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(4,\); expected \(8,\)"):
        env.step(np.zeros(4, np.float32))
    action = ZERO.copy()
    action[5] = np.nan
    with pytest.raises(ValueError, match="nan"):
        env.step(action)
    with pytest.raises(ValueError, match="gripper_positions"):
        env.reset(seed=0, options={"gripper_positions": [[0.5, 0.0]]})


def test_out_of_range_actions_are_clipped(env):
    obs, _ = env.reset(seed=0)
    obs2, *_ = env.step(np.array([1, -1, 1, 1, 0, 0, 0, -1], np.float32))
    np.testing.assert_allclose(obs2[:3] - obs[:3], [MAX_DELTA, -MAX_DELTA, MAX_DELTA], atol=1e-7)
    assert obs2[6] == pytest.approx(OPEN_WIDTH - OPEN_WIDTH / 10)  # closing at the rate limit
    assert obs2[GRIPPER_OBS + 6] == pytest.approx(OPEN_WIDTH)  # opening past open: clipped


def test_grasped_cup_is_held_only_by_contact(env):
    # left pinch centre at the blue cup, 70 mm up its wall
    env.reset(
        seed=0,
        options={"cup_poses": APART, "gripper_positions": [[0.5, -0.1, 0.07], [0.5, 0.25, 0.2]]},
    )
    close, lift, release = ZERO.copy(), ZERO.copy(), ZERO.copy()
    close[3] = lift[3] = 1.0
    lift[2] = MAX_DELTA
    release[3] = -1.0
    for _ in range(15):
        obs, *_ = env.step(close)
    assert 0.03 < obs[7] < 0.05  # fingers stopped by the cup wall, not closed
    for _ in range(25):
        obs, _, _, _, info = env.step(lift)
    assert _cup(obs, 0)[2] > 0.1  # lifted with the hand
    assert info["mode"] == 0  # blue lifted, nearest hand left: "blue in red, left hand"
    np.testing.assert_allclose(_cup(obs, 1), APART[1][:3], atol=1e-3)  # red untouched
    for _ in range(40):
        obs, _, _, _, info = env.step(release)
    assert _cup(obs, 0)[2] < 0.005  # opening the fingers dropped it on the table
    assert obs[3 + 2] > 0.15  # while the hand stayed up
    assert info["mode"] == 0  # the mode, once decided, stays


@pytest.mark.parametrize(
    ("cups", "openings", "success", "mode"),
    [
        # red dropped into blue: it self-centres and rests ~38 mm above blue's base
        ([[0.5, -0.1, 0.0, *UPRIGHT], [0.502, -0.1, 0.05, *UPRIGHT]], None, True, -1),
        # blue into red
        ([[0.45, 0.0, 0.05, *UPRIGHT], [0.45, 0.0, 0.0, *UPRIGHT]], None, True, -1),
        # nested, but the left gripper is closed
        ([[0.5, -0.1, 0.0, *UPRIGHT], [0.5, -0.1, 0.045, *UPRIGHT]], [0.0, OPEN_WIDTH], False, -1),
        # side by side
        (APART, None, False, -1),
        # dropped 18 mm off-axis: wedges tipped on the rim; placed above 0.05 m, so "lifted"
        # (red, nearest the left gripper)
        ([[0.5, -0.1, 0.0, *UPRIGHT], [0.518, -0.1, 0.09, *UPRIGHT]], None, False, 2),
        # blue lying on its side, red next to it
        (
            [
                [0.5, -0.1, 0.045, math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0],
                [0.5, 0.1, 0.0, *UPRIGHT],
            ],
            None,
            False,
            -1,
        ),
    ],
)
def test_success_on_hand_placed_states(env, cups, openings, success, mode):
    options = {"cup_poses": cups}
    if openings is not None:
        options["finger_openings"] = openings
    _, info = env.reset(seed=0, options=options)
    assert info["is_success"] is False  # not resting yet / checked only after a step
    succeeded, info = _settle(env)
    assert succeeded is success and info["is_success"] is success
    assert info["mode"] == mode  # -1: no cup rose above 0.05 m (a lying cup is lower)


#: Tubes lying along y inside the bucket (axis at (0.5, 0)), and one on the table.
IN_BUCKET = [[0.47, 0.0, 0.02, *UPRIGHT], [0.53, 0.0, 0.02, *UPRIGHT]]
ON_TABLE = [0.5, 0.2, 0.012, *UPRIGHT]


@pytest.mark.parametrize(
    ("tubes", "openings", "success", "inside"),
    [
        (IN_BUCKET, None, True, 2),
        (IN_BUCKET, [OPEN_WIDTH, 0.0], False, 2),  # the right gripper is closed
        ([IN_BUCKET[0], ON_TABLE], None, False, 1),
    ],
)
def test_tubes_success_on_hand_placed_states(tubes, openings, success, inside):
    env = gym.make("vfp/TubesPlacement-v0")
    options = {"tube_poses": tubes}
    if openings is not None:
        options["finger_openings"] = openings
    env.reset(seed=0, options=options)
    succeeded, info = _settle(env)
    assert succeeded is success and info["is_success"] is success
    assert info["tubes_in_bucket"] == inside
    env.close()


@pytest.mark.parametrize(
    ("env_id", "expert_cls"),
    [
        (ENV_ID, demos.experts.CupsNestingExpert),
        ("vfp/TubesPlacement-v0", demos.experts.TubesPlacementExpert),
    ],
)
def test_expert_succeeds_in_the_mode_asked(env_id, expert_cls):
    env = gym.make(env_id)
    expert = demos.make_expert(env_id)
    assert isinstance(expert, expert_cls)
    for mode in range(env.unwrapped.num_modes):
        ep = demos.run_expert_episode(env, expert, seed=10 + mode, mode=mode)
        assert ep.success, (mode, len(ep.actions))
        assert ep.final_mode == mode and ep.infos["mode"][0] == -1
        assert len(ep.actions) < env.spec.max_episode_steps
    env.close()


def test_tubes_expert_recovers_from_perturbed_actions():
    """With the env's DART perturbations (1 mm per axis per step on the hand deltas) the
    expert still finishes: a grasp that ends a few mm off-centre must not stall the lift
    (before the lift went straight up from the grasp, it stalled there)."""
    env = gym.make("vfp/TubesPlacement-v0", action_noise=0.001)
    expert = demos.experts.TubesPlacementExpert()
    for seed in (0, 1, 2, 3):
        ep = demos.run_expert_episode(env, expert, seed=seed, mode=seed % 4)
        assert ep.success, (seed, expert.task, expert.phase)
    env.close()


def test_action_noise_moves_only_the_hands_and_rejects_bad_values():
    """DART perturbations (demo recording): with ``action_noise`` a zero action moves the
    desired hand positions, seeded by the env; the finger targets never move; bad values fail."""

    def desired_after(steps: int, **kwargs) -> np.ndarray:
        env = gym.make("vfp/TubesPlacement-v0", **kwargs)
        obs, _ = env.reset(seed=3)
        for _ in range(steps):
            obs, *_ = env.step(np.zeros(8, dtype=np.float32))
        env.close()
        return obs[[0, 1, 2, 6, 8, 9, 10, 14]]

    still = desired_after(5)
    moved = desired_after(5, action_noise=0.002)
    assert np.allclose(moved[[3, 7]], still[[3, 7]])  # finger targets: grip commands untouched
    assert np.abs(moved - still)[[0, 1, 2, 4, 5, 6]].min() > 0
    assert np.array_equal(moved, desired_after(5, action_noise=0.002))  # seeded
    for bad in (-0.001, 0.01, float("nan"), True):
        with pytest.raises(ValueError, match="action_noise"):
            gym.make("vfp/TubesPlacement-v0", action_noise=bad)


def test_rig_is_one_gripper_attached_twice_and_driven_by_name(env):
    """Both grippers have the same named parts (prefixed ``left_`` / ``right_``) and geometry,
    and a step drives the actuators of the gripper it addresses, by name."""
    u = env.unwrapped
    env.reset(seed=0)
    for part in ("pad_a", "pad_b", "palm"):
        left, right = u.model.geom(f"left_{part}"), u.model.geom(f"right_{part}")
        np.testing.assert_array_equal(left.size, right.size)
        np.testing.assert_array_equal(left.friction, right.friction)
    names = ("left_x", "right_x", "left_finger_a", "right_finger_a")
    before = {name: float(u.data.actuator(name).ctrl[0]) for name in names}
    action = ZERO.copy()
    action[0] = MAX_DELTA  # left gripper: +x
    action[7] = 1.0  # right gripper: close
    env.step(action)
    ctrl = {name: float(u.data.actuator(name).ctrl[0]) for name in names}
    assert ctrl["left_x"] == pytest.approx(before["left_x"] + MAX_DELTA)
    assert ctrl["right_x"] == before["right_x"]
    assert ctrl["left_finger_a"] == before["left_finger_a"] == OPEN_WIDTH
    assert ctrl["right_finger_a"] == pytest.approx(OPEN_WIDTH - OPEN_WIDTH / 10)
    assert u.data.actuator("right_finger_b").ctrl[0] == ctrl["right_finger_a"]
