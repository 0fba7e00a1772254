"""Suite-wide environment contract, parametrised over every registered ``vfp/`` id."""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import vfp_envs

ENV_IDS = list(vfp_envs.ENV_IDS)
#: Every id with its default arguments, plus the other Sorting sizes.
ENV_CASES = [(env_id, {}) for env_id in ENV_IDS] + [
    ("vfp/Sorting-v0", {"num_boxes": 2}),
    ("vfp/Sorting-v0", {"num_boxes": 6}),
]


def _rollout(env: gym.Env, seed: int, steps: int = 60) -> list[np.ndarray]:
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    out = [obs]
    for _ in range(steps):
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        out.append(obs)
        if terminated or truncated:
            obs, _ = env.reset()
            out.append(obs)
    return out


@pytest.mark.parametrize(("env_id", "kwargs"), ENV_CASES)
def test_check_env(env_id, kwargs):
    env = gym.make(env_id, **kwargs)
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


@pytest.mark.parametrize(("env_id", "kwargs"), ENV_CASES)
def test_same_seed_same_trajectory(env_id, kwargs):
    a, b = gym.make(env_id, **kwargs), gym.make(env_id, **kwargs)
    ta, tb = _rollout(a, seed=7), _rollout(b, seed=7)
    assert len(ta) == len(tb)
    for x, y in zip(ta, tb, strict=True):
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize(
    ("env_id", "kwargs"), [case for case in ENV_CASES if not case[0].startswith("vfp/Kitchen")]
)
def test_step_observation_is_the_simulator_state(env_id, kwargs):
    """The step assembles its observation from one read of the simulator state (the fast
    path); it must equal the observation read afresh from the simulator after the step."""
    env = gym.make(env_id, **kwargs).unwrapped
    env.reset(seed=3)
    env.action_space.seed(3)
    for _ in range(80):
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        assert obs.dtype == np.float32
        np.testing.assert_array_equal(obs, env._get_obs())
        if terminated or truncated:
            env.reset()
    env.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_spaces_info_and_modes(env_id):
    env = gym.make(env_id)
    obs, info = env.reset(seed=0)
    assert env.observation_space.dtype == np.float32 and obs.dtype == np.float32
    assert env.action_space.dtype == np.float32 and len(env.action_space.shape) == 1
    assert info["mode"] == -1 and info["is_success"] is False
    u = env.unwrapped
    assert u.num_modes == len(u.mode_names) > 1
    _, _, _, _, info = env.step(env.action_space.sample())
    assert {"mode", "is_success"} <= set(info)
    # observations must not share memory with the simulator
    obs2, *_ = env.step(np.zeros(env.action_space.shape, np.float32))
    assert not np.shares_memory(obs, obs2)
    env.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_bad_actions_rejected_and_state_untouched(env_id):
    env = gym.make(env_id)
    env.reset(seed=0)
    env.step(env.action_space.sample())
    u = env.unwrapped
    qpos, ctrl, t = u.data.qpos.copy(), u.data.ctrl.copy(), u.data.time
    shape = env.action_space.shape
    with pytest.raises(ValueError, match=r"expected \(" + str(shape[0])):
        env.step(np.zeros(shape[0] + 1, np.float32))
    for bad in (np.nan, np.inf):
        action = np.zeros(shape, np.float32)
        action[0] = bad
        with pytest.raises(ValueError, match="NaN or inf"):
            env.step(action)
    np.testing.assert_array_equal(u.data.qpos, qpos)
    np.testing.assert_array_equal(u.data.ctrl, ctrl)
    assert u.data.time == t
    env.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_copy_and_async_vector_env(env_id):
    env = gym.make(env_id)
    env.reset(seed=1)
    clone = copy.deepcopy(env.unwrapped)  # the same reduce protocol, no pickled bytes
    a = env.action_space.sample()
    np.testing.assert_array_equal(env.unwrapped.step(a)[0], clone.step(a)[0])
    env.close()
    vec = gym.make_vec(env_id, num_envs=2, vectorization_mode="async")
    obs, _ = vec.reset(seed=[0, 1])
    assert obs.shape == (2, *env.observation_space.shape)
    for _ in range(5):
        obs, rew, term, trunc, info = vec.step(vec.action_space.sample())
    assert obs.shape[0] == 2 and rew.shape == (2,) and "mode" in info
    vec.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_rgb_array_render(env_id):
    env = gym.make(env_id, render_mode="rgb_array", width=96, height=96)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (96, 96, 3) and frame.dtype == np.uint8
    assert frame.std() > 5  # not a blank image
    assert env.metadata["render_fps"] == round(1 / env.unwrapped.dt)
    env.close()


# --- Avoiding-specific behaviour ------------------------------------------------------------


def test_avoiding_collision_ends_episode_as_failure():
    env = gym.make("vfp/Avoiding-v0")
    env.reset(seed=0)
    # Straight up from (0.525, -0.28) runs into the first obstacle at (0.5, -0.1), r 0.03.
    for _ in range(200):
        _, reward, terminated, truncated, info = env.step(np.array([0.0, 0.01], np.float32))
        if terminated or truncated:
            break
    assert terminated and not truncated
    assert info["collision"] and not info["is_success"] and reward == 0.0
    assert info["mode"] == -1
    env.close()


def test_avoiding_finish_ends_episode_as_success_with_mode():
    import demos

    env = gym.make("vfp/Avoiding-v0")
    expert = demos.AvoidingExpert()
    mode = expert.mode_names.index("L|mid|left-mid")
    ep = demos.run_expert_episode(env, expert, seed=0, mode=mode)
    assert ep.terminations[-1] and not ep.truncations.any()
    assert ep.success and ep.rewards[-1] == 1.0
    assert ep.final_mode == mode
    assert ep.observations[-1, 3] > 0.35
    # -1 until all three rows are passed, then the path id
    assert ep.infos["mode"][0] == -1 and ep.infos["mode"][-1] == mode
    env.close()


def test_avoiding_action_clipped_to_limit():
    env = gym.make("vfp/Avoiding-v0")
    obs, _ = env.reset(seed=0)
    obs2, *_ = env.step(np.array([0.5, -0.5], np.float32))
    np.testing.assert_allclose(obs2[:2] - obs[:2], [0.01, -0.01], atol=1e-6)
    env.close()


def test_make_without_import_and_mode_names():
    env = gym.make("vfp_envs:vfp/Avoiding-v0")
    u = env.unwrapped
    assert u.num_modes == 24 and len(set(u.mode_names)) == 24
    assert "L|mid|left-mid" in u.mode_names
    assert env.spec.max_episode_steps == 200
    env.close()
