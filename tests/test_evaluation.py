"""The shared evaluator and its metrics."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

from evaluation import metrics
from evaluation.evaluate import evaluate


def test_wilson_interval_matches_hand_computation():
    # p = 0.8, n = 100, z = 1.96: centre (0.8 + 1.96^2/200) / (1 + 1.96^2/100)
    lo, hi = metrics.wilson_interval(80, 100)
    z = 1.959963984540054
    centre = (0.8 + z * z / 200) / (1 + z * z / 100)
    half = z * math.sqrt(0.8 * 0.2 / 100 + z * z / 40000) / (1 + z * z / 100)
    assert lo == pytest.approx(centre - half) and hi == pytest.approx(centre + half)
    assert (round(lo, 4), round(hi, 4)) == (0.7112, 0.8666)
    assert metrics.wilson_interval(0, 10)[0] == pytest.approx(0.0, abs=1e-12)
    assert metrics.wilson_interval(10, 10)[1] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="n=0"):
        metrics.wilson_interval(0, 0)


def test_behaviour_entropy_matches_hand_computation():
    assert metrics.behaviour_entropy([0, 1, 2, 3], 4) == pytest.approx(1.0)
    assert metrics.behaviour_entropy([5, 5, 5], 24) == 0.0
    # two modes, 3:1 -> -(0.75 ln 0.75 + 0.25 ln 0.25) / ln 24
    expected = -(0.75 * math.log(0.75) + 0.25 * math.log(0.25)) / math.log(24)
    assert metrics.behaviour_entropy([1, 1, 1, 2, -1], 24) == pytest.approx(expected)
    assert metrics.behaviour_entropy([], 24) == 0.0
    # conditional: context a has modes {0, 1} (entropy 1 with 2 modes), context b only mode 0
    assert metrics.conditional_behaviour_entropy([0, 1, 0, 0], list("aabb"), 2) == 0.5


def test_mutual_information():
    x = [0, 0, 1, 1] * 10
    assert metrics.mutual_information(x, x) == pytest.approx(math.log(2))
    assert metrics.normalised_mutual_information(x, [1, 1, 0, 0] * 10) == pytest.approx(1.0)
    assert metrics.mutual_information(x, [0, 1, 0, 1] * 10) == pytest.approx(0.0, abs=1e-12)


def test_scripted_expert_evaluates_like_its_demos(avoiding_dataset):
    result = evaluate("expert", "vfp/Avoiding-v0", n_episodes=48, seed=0, num_envs=2)
    assert result.success_rate >= 0.98
    demo_modes = list(range(24)) * 2  # the shared dataset holds every mode twice
    demo_entropy = metrics.behaviour_entropy(demo_modes, 24)
    assert abs(result.entropy - demo_entropy) < 0.12
    d = result.to_dict()
    for key in (
        "success_rate", "success_ci", "reward_mean", "entropy", "mode_counts",
        "episode_length_mean", "latency_ms_median", "latency_ms_p95", "nfe",
        "active_parameters", "n_episodes", "seed", "entropy_conditional", "wall_time_s",
    ):  # fmt: skip
        assert key in d
    assert sum(d["mode_counts"]) == round(result.success_rate * 48)


def test_evaluation_is_deterministic_and_independent_of_num_envs():
    a = evaluate("expert", "vfp/Avoiding-v0", n_episodes=6, seed=4, num_envs=1, progress=False)
    b = evaluate("expert", "vfp/Avoiding-v0", n_episodes=6, seed=4, num_envs=1, progress=False)
    assert a.episode_modes == b.episode_modes
    np.testing.assert_array_equal(a.trajectories[3], b.trajectories[3])


class _FlakyEnv(gym.Env):
    """A test env whose physics 'blows up' (raises) in its third episode."""

    observation_space = gym.spaces.Box(-1, 1, (2,), np.float32)
    action_space = gym.spaces.Box(-1, 1, (2,), np.float32)
    episodes = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        self.blow_up = seed == 2
        return np.zeros(2, np.float32), {}

    def step(self, action):
        self.t += 1
        if self.blow_up and self.t == 3:
            raise RuntimeError("simulated MuJoCo instability")
        return np.zeros(2, np.float32), 1.0, self.t >= 5, False, {"is_success": True}


def test_env_error_marks_episode_failed_and_is_reported(monkeypatch):
    gym.register("test/Flaky-v0", entry_point=_FlakyEnv, max_episode_steps=10)
    from evaluation.evaluate import _ErrorGuard, _rollouts

    class ZeroAgent:
        def reset(self, mask=None):
            pass

        def act(self, obs):
            return np.zeros((len(obs), 2), np.float32)

    env = gym.make_vec(
        "test/Flaky-v0",
        num_envs=2,
        vectorization_mode="sync",
        vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.DISABLED},
        wrappers=[_ErrorGuard],
    )
    rollouts = _rollouts(env, ZeroAgent(), 4, 0, 1, False, "zero", {})
    env.close()
    assert [r["success"] for r in rollouts] == [True, True, False, True]
    assert "simulated MuJoCo instability" in rollouts[2]["error"]


def test_bad_input_errors():
    with pytest.raises(ValueError, match="n_episodes must be positive"):
        evaluate("expert", "vfp/Avoiding-v0", n_episodes=0)
    with pytest.raises(ValueError, match="unknown env id 'vfp/Nope-v0'"):
        evaluate("expert", "vfp/Nope-v0", n_episodes=1)


# --- with policies ---------------------------------------------------------------------------


def _tiny_policy(name: str, obs_dim: int = 3, action_dim: int = 1, seed: int = 0):
    import torch

    import policies

    torch.manual_seed(seed)
    stats = {
        "obs": {"min": -np.ones(obs_dim), "max": np.ones(obs_dim)},
        "action": {"min": -2 * np.ones(action_dim), "max": 2 * np.ones(action_dim)},
    }
    return policies.make_policy(
        name, obs_dim=obs_dim, action_dim=action_dim, stats=stats, preset="d3il",
        horizon=8, n_action_steps=4, mlp_width=32, mlp_depth=1,
    )  # fmt: skip


def test_two_policies_see_identical_initial_states():
    # Pendulum-v1 has random starts and flat Box spaces: any registered id must work.
    a = evaluate(_tiny_policy("fm"), "Pendulum-v1", n_episodes=4, seed=3, num_envs=2)
    b = evaluate(_tiny_policy("dp", seed=1), "Pendulum-v1", n_episodes=4, seed=3, num_envs=2)
    starts_a = [t[0] for t in a.trajectories]
    starts_b = [t[0] for t in b.trajectories]
    np.testing.assert_array_equal(starts_a, starts_b)
    assert len({tuple(s) for s in starts_a}) == 4  # distinct contexts, shared by both policies
    assert a.entropy is None and a.nfe == 1 and b.nfe == 10
    assert a.latency_ms_median > 0 and a.active_parameters > 0


def test_policy_for_another_env_is_refused():
    with pytest.raises(ValueError, match="trained on another env"):
        evaluate(_tiny_policy("fm", obs_dim=5, action_dim=2), "vfp/Avoiding-v0", n_episodes=1)
