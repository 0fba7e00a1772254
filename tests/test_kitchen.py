"""vfp/Kitchen-v0 (wrapped FrankaKitchen-v1), its scripted expert, and Kitchen-layout data."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import demos
from demos.experts.kitchen import KitchenExpert
from vfp_envs.kitchen import TASKS


@pytest.fixture(scope="module")
def env():
    env = gym.make("vfp/Kitchen-v0")
    yield env
    env.close()


def _run(env, expert, seed, n_tasks, steps=400, options=None):
    obs, info = env.reset(seed=seed, options=options)
    expert.reset(obs, np.random.default_rng(seed))
    infos, rewards = [info], []
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(expert.act(obs))
        infos.append(info)
        rewards.append(reward)
        if len(info["completion_order"]) >= n_tasks or terminated or truncated:
            break
    return infos, rewards


@pytest.mark.parametrize("task", TASKS)
def test_each_primitive_completes_its_task(env, task):
    infos, rewards = _run(env, KitchenExpert(order=[task], num_tasks=1), seed=0, n_tasks=1)
    assert infos[-1]["tasks_completed"] == [task]
    assert infos[-1]["mode"] == TASKS.index(task) and sum(rewards) == 1.0


def test_two_task_demo_follows_the_asked_order(env):
    order = ("kettle", "light switch")
    infos, rewards = _run(env, KitchenExpert(order=order, num_tasks=2), seed=3, n_tasks=2)
    assert infos[-1]["tasks_completed"] == list(order)
    assert infos[-1]["completion_order"] == (1, 2)
    assert infos[-1]["mode"] == 1 and sum(rewards) == 2.0
    assert not infos[-1]["is_success"]  # 2 of the 4 tasks that success needs


def test_success_terminates_and_mode_is_the_first_task():
    env = gym.make("vfp/Kitchen-v0", tasks=["light switch", "microwave"])
    assert env.unwrapped.success_tasks == 2 and env.unwrapped.num_modes == 7
    expert = KitchenExpert(order=["microwave", "light switch"], num_tasks=2)
    ep = demos.run_expert_episode(env, expert, seed=1)
    assert ep.success and ep.terminations[-1] and ep.rewards.sum() == 2.0
    assert ep.demo_mode == 0 and ep.final_mode == 0
    first = int(np.argmax(ep.infos["mode"] >= 0))
    assert first > 0 and (ep.infos["mode"][:first] == -1).all()
    assert not ep.infos["is_success"][:-1].any()
    env.close()


def test_unknown_task_lists_the_seven():
    with pytest.raises(ValueError, match="unknown: \\['oven'\\].*'microwave', 'kettle'") as err:
        gym.make("vfp/Kitchen-v0", tasks=["microwave", "oven"])
    assert all(task in str(err.value) for task in TASKS)


def test_expert_modes_and_random_orders():
    expert = KitchenExpert()
    obs = np.zeros(59)
    obs[:9] = (0.148, -1.768, 1.844, -2.477, 0.26, 0.713, 1.595, 0.048, 0.037)
    orders = set()
    for seed in range(6):
        assert expert.reset(obs, np.random.default_rng(seed), mode=4) == 4
        assert expert.order[0] == 4 and len(set(expert.order)) == 4
        orders.add(expert.order)
    assert len(orders) > 1
    with pytest.raises(ValueError, match="expected an int in 0..6"):
        expert.reset(obs, np.random.default_rng(0), mode=7)


def test_perturbed_start_is_seeded_and_demos_of_one_order_differ(env):
    a, _ = env.reset(seed=5, options={"perturb": 1.0})
    b, _ = env.reset(seed=5, options={"perturb": 1.0})
    c, _ = env.reset(seed=6, options={"perturb": 1.0})
    d, _ = env.reset(seed=5)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a[:7] - c[:7]).max() > 0.01 and np.abs(a[:7] - d[:7]).max() > 0.01
    assert np.abs(d[32:34] - (-0.269, 0.35)).max() < 0.01  # default start: kettle in place
    expert = KitchenExpert(order=["light switch"], num_tasks=1)
    ep1 = demos.run_expert_episode(gym.make("vfp/Kitchen-v0", tasks=["light switch"]), expert, 1)
    ep2 = demos.run_expert_episode(gym.make("vfp/Kitchen-v0", tasks=["light switch"]), expert, 2)
    assert ep1.success and ep2.success
    n = min(len(ep1), len(ep2))
    assert not np.allclose(ep1.actions[:n], ep2.actions[:n])


def test_render_rgb_array_headless():
    env = gym.make("vfp/Kitchen-v0", render_mode="rgb_array", width=64, height=48)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8 and frame.std() > 5
    env.close()


def test_d4rl_kitchen_layout_dataset_reads_the_observation_entry(minari_root):
    import minari
    from gymnasium import spaces
    from minari.data_collector import EpisodeBuffer

    goal = {t: spaces.Box(-np.inf, np.inf, (2,), np.float64) for t in ("microwave", "kettle")}
    obs_space = spaces.Dict(
        {
            "observation": spaces.Box(-np.inf, np.inf, (59,), np.float64),
            "achieved_goal": spaces.Dict(goal),
            "desired_goal": spaces.Dict(goal),
        }
    )
    rng = np.random.default_rng(0)
    buffers = []
    for k, t in enumerate((12, 20)):
        obs = {
            "observation": rng.normal(size=(t + 1, 59)),
            "achieved_goal": {g: rng.normal(size=(t + 1, 2)) for g in goal},
            "desired_goal": {g: np.zeros((t + 1, 2)) for g in goal},
        }
        buffers.append(
            EpisodeBuffer(
                id=k,
                observations=obs,
                actions=rng.uniform(-1, 1, (t, 9)),
                rewards=[0.0] * t,
                terminations=[False] * t,
                truncations=[False] * (t - 1) + [True],
                infos={},
            )
        )
    minari.create_dataset_from_buffers(
        dataset_id="test/kitchen/d4rl-layout-v0",
        buffer=buffers,
        observation_space=obs_space,
        action_space=spaces.Box(-1, 1, (9,), np.float32),
        algorithm_name="random",
        author="vfp-suite",
        author_email="none@example.com",
        code_permalink="https://example.com",
        description="D4RL kitchen observation layout",
    )
    ds = demos.SequenceDataset("test/kitchen/d4rl-layout-v0", 2, horizon=8, n_action_steps=4)
    assert ds.obs_dim == 59 and ds.action_dim == 9
    np.testing.assert_allclose(ds.obs[:12], buffers[0].observations["observation"][:12], 1e-6)
    assert ds[0]["obs"].shape == (2, 59) and ds[0]["action"].shape == (8, 9)


def test_demos_video_cli(tmp_path, capsys):
    from evaluation.cli import main

    out = tmp_path / "avoiding.mp4"
    assert main(["demos", "video", "vfp/Avoiding-v0", "--episodes", "1", "--out", str(out)]) == 0
    assert out.stat().st_size > 1000
    args = ["demos", "video", "vfp/Kitchen-v0", "--episodes", "1", "--size", "48"]
    args += ["--frame-every", "15", "--mode", "2", "--out", str(tmp_path / "k.mp4")]
    assert main([*args, "--env-kwargs", 'tasks=["light switch"]']) == 0
    assert (tmp_path / "k.mp4").stat().st_size > 500
    assert main(["demos", "video", "vfp/Kitchen-v0", "--mode", "9"]) == 2
    assert "valid modes are 0=microwave" in capsys.readouterr().err
