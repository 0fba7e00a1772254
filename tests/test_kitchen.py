"""vfp/Kitchen-v0, -v1 and -v2 (wrapped FrankaKitchen-v1), the scripted expert in both action
modes and along v2's task sequences, DART recording, and Kitchen-layout data."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import demos
from demos.experts.kitchen import KitchenExpert, KitchenV1Expert
from vfp_envs.kitchen import DART_NOISE, JOINT_LIMITS, TASKS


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


def test_decision_point_is_the_first_task_until_one_completes():
    """Kitchen's one decision, the first task, is open exactly while the env reports no task
    done, in both observation layouts."""
    import vfp_envs

    for kwargs in ({}, {"obs_type": "positions"}):
        env = gym.make("vfp/Kitchen-v1", tasks=["light switch", "microwave"], **kwargs)
        ep = demos.run_expert_episode(env, demos.make_expert("vfp/Kitchen-v1", kwargs), seed=1)
        task = vfp_envs.task_of(env)
        points = [task.decision_point(o, ep.demo_mode) for o in ep.observations]
        undecided = ep.infos["mode"] == -1
        assert undecided[0] and not undecided[-1]
        assert points == [(0, ep.demo_mode) if u else (1, -1) for u in undecided]
        env.close()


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
    with pytest.raises(ValueError, match="mode 7 is not valid.*valid modes are 0=microwave"):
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


# --- vfp/Kitchen-v1: joint-position actions, DART recording ---------------------------------


def test_v1_acts_in_joint_positions_bounded_by_the_servo_limits():
    env = gym.make("vfp/Kitchen-v1")
    u = env.unwrapped
    assert u.action_type == "joint_position" and env.spec.max_episode_steps == 650
    np.testing.assert_array_equal(env.action_space.low, JOINT_LIMITS[:, 0].astype(np.float32))
    np.testing.assert_array_equal(env.action_space.high, JOINT_LIMITS[:, 1].astype(np.float32))
    # the limits are the wrapped env's: its clip of the control, and the actuators' ctrlrange
    wrapped = np.stack(
        [
            np.maximum(u._robot.robot_pos_bound[:9, 0], u.model.actuator_ctrlrange[:, 0]),
            np.minimum(u._robot.robot_pos_bound[:9, 1], u.model.actuator_ctrlrange[:, 1]),
        ],
        axis=1,
    )
    np.testing.assert_array_equal(JOINT_LIMITS, wrapped)
    assert gym.make("vfp/Kitchen-v0").unwrapped.action_type == "joint_velocity"
    env.close()


def test_joint_position_target_is_the_setpoint_and_the_arm_moves_to_it():
    env = gym.make("vfp/Kitchen-v1")
    obs, _ = env.reset(seed=0)
    u = env.unwrapped
    target = obs[:9].astype(np.float64)
    target[0] += 0.05  # within one step's reach: the servo setpoint is the target itself
    target[7:] = (0.04, 0.0)  # one finger open, one closed
    env.step(target.astype(np.float32))
    np.testing.assert_allclose(u.data.ctrl[:9], target.astype(np.float32), atol=1e-6)
    target[0] += 0.5  # beyond one step: the setpoint moves 0.16 rad towards it per step
    errors = []
    for _ in range(16):
        obs, *_ = env.step(target.astype(np.float32))
        errors.append(abs(target[0] - obs[0]))
    assert u.data.ctrl[0] == pytest.approx(target[0], abs=1e-6)
    assert all(b < a for a, b in zip(errors[:8], errors[1:9], strict=True))  # closing in
    assert max(errors[-3:]) < 0.005  # arrived and holding
    np.testing.assert_allclose(obs[1:7], target[1:7], atol=0.04)  # the others held (sagging)
    env.close()


def test_out_of_range_targets_act_as_the_joint_limits():
    a, b = gym.make("vfp/Kitchen-v1"), gym.make("vfp/Kitchen-v1")
    a.reset(seed=1)
    b.reset(seed=1)
    at_limits = np.where(np.arange(9) % 2, JOINT_LIMITS[:, 1], JOINT_LIMITS[:, 0])
    beyond = at_limits + np.where(np.arange(9) % 2, 3.0, -3.0)
    assert not a.action_space.contains(beyond.astype(np.float32))
    for _ in range(4):
        oa, *_ = a.step(at_limits.astype(np.float32))
        ob, *_ = b.step(beyond.astype(np.float32))
        np.testing.assert_allclose(oa, ob, atol=1e-6)  # the float32 limits round inwards
        ctrl = b.unwrapped.data.ctrl[:9]
        assert np.all(ctrl >= JOINT_LIMITS[:, 0] - 1e-9) and np.all(ctrl <= JOINT_LIMITS[:, 1])
    a.close()
    b.close()


def test_unknown_action_type_lists_the_valid_ones():
    with pytest.raises(ValueError, match="action_type='torque'.*'joint_velocity', 'joint_posi"):
        gym.make("vfp/Kitchen-v1", action_type="torque")
    with pytest.raises(ValueError, match="action_type='cartesian'.*'joint_velocity'"):
        KitchenExpert(action_type="cartesian")
    with pytest.raises(ValueError, match=r"action_noise=0.5 must be in \[0, 0.16\] rad"):
        gym.make("vfp/Kitchen-v1", action_noise=0.5)


def test_v1_check_env_with_dart_recording_on():
    from gymnasium.utils.env_checker import check_env

    spec = gym.spec("vfp/Kitchen-v1")
    env = gym.make("vfp/Kitchen-v1", **{**spec.kwargs, "action_noise": DART_NOISE})
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


@pytest.mark.parametrize(
    ("env_id", "kwargs", "seed"),
    [
        ("vfp/Kitchen-v0", {}, 3),
        ("vfp/Kitchen-v1", {}, 3),
        ("vfp/Kitchen-v1", {"action_noise": DART_NOISE}, 5),
    ],
)
def test_expert_completes_four_tasks_in_each_action_mode(env_id, kwargs, seed):
    env = gym.make(env_id, **kwargs)
    expert = demos.make_expert(env_id, kwargs)
    ep = demos.run_expert_episode(env, expert, seed)
    assert ep.success and ep.rewards.sum() == 4.0 and len(ep) < 650
    assert all(env.action_space.contains(a) for a in ep.actions)
    env.close()


def test_expert_position_targets_are_its_velocity_commands_as_setpoints():
    env = gym.make("vfp/Kitchen-v0")
    obs, _ = env.reset(seed=2)
    vel, pos = KitchenExpert(order=["microwave"]), KitchenV1Expert(order=["microwave"])
    assert pos.env_id == "vfp/Kitchen-v1" and pos.action_type == "joint_position"
    vel.reset(obs, np.random.default_rng(0))
    pos.reset(obs, np.random.default_rng(0))
    for _ in range(30):
        a, target = vel.act(obs), pos.act(obs)
        expected = np.clip(obs[:7] + 0.16 * a[:7], JOINT_LIMITS[:7, 0], JOINT_LIMITS[:7, 1])
        np.testing.assert_allclose(target[:7], expected, atol=1e-6)
        np.testing.assert_allclose(target[7:], np.where(a[7:] > 0, 0.04, 0.0), atol=1e-8)
        obs, *_ = env.step(a)
    env.close()


def _light_switch_demo(env_id, **kwargs):
    env = gym.make(env_id, tasks=["light switch"], **kwargs)
    expert = demos.make_expert(env_id, kwargs)
    return demos.run_expert_episode(env, expert, seed=4, mode=2), expert


def test_dart_recording_stores_the_experts_clean_actions():
    ep, _ = _light_switch_demo("vfp/Kitchen-v1", action_noise=DART_NOISE)
    clean, _ = _light_switch_demo("vfp/Kitchen-v1")
    assert ep.success and clean.success
    n = min(len(ep), len(clean))
    assert np.abs(ep.observations[1:n, :7] - clean.observations[1:n, :7]).max() > 0.005
    replay = KitchenV1Expert()  # the recorded actions are what the expert asked for
    replay.reset(ep.observations[0], np.random.default_rng(4), mode=2)
    for t in range(len(ep)):
        np.testing.assert_array_equal(replay.act(ep.observations[t]), ep.actions[t])


def test_v1_dataset_records_its_action_type_and_rebuilds_the_env():
    import minari

    dataset_id = demos.default_dataset_id("vfp/Kitchen-v1")
    assert dataset_id == "vfp/kitchen/scripted-v1"
    assert demos.default_dataset_id("vfp/Kitchen-v0") == "vfp/kitchen/scripted-v0"
    env_kwargs = {"tasks": ["light switch"]}
    demos.generate_dataset("vfp/Kitchen-v1", 1, mode=2, env_kwargs=env_kwargs, progress=False)
    data = minari.load_dataset(dataset_id)
    assert data.env_spec.id == "vfp/Kitchen-v1"
    assert data.env_spec.kwargs["action_type"] == "joint_position"
    assert data.env_spec.kwargs["action_noise"] == DART_NOISE
    env = data.recover_environment()
    assert env.unwrapped.action_type == "joint_position"
    assert env.action_space == gym.make("vfp/Kitchen-v1").action_space == data.action_space
    env.close()
    velocity = gym.make("vfp/Kitchen-v1", action_type="joint_velocity")
    assert velocity.spec.kwargs["action_type"] == "joint_velocity"
    assert type(demos.make_expert("vfp/Kitchen-v1", velocity.spec.kwargs)) is KitchenV1Expert
    assert demos.make_expert("vfp/Kitchen-v1", velocity.spec.kwargs).action_type == (
        "joint_velocity"
    )


def test_a_policy_trained_on_one_action_type_is_refused_on_the_other(tmp_path):
    import json

    from evaluation import evaluate
    from policies import load_policy, train_policy

    tiny = {"mlp_width": 16, "mlp_depth": 1}
    light = {"tasks": ["light switch"]}
    for version, other in (("v0", "v1"), ("v1", "v0")):
        dataset_id = f"test/kitchen-light/scripted-{version}"
        demos.generate_dataset(
            f"vfp/Kitchen-{version}", 1, mode=2, dataset_id=dataset_id, env_kwargs=light,
            progress=False,
        )  # fmt: skip
        out = tmp_path / version
        train_policy("dp", dataset_id, out, steps=1, overrides=tiny, progress=False)
        record = json.loads((out / "config.json").read_text())["trained_on"]
        assert record["env_id"] == f"vfp/Kitchen-{version}" and record["dataset_id"] == dataset_id
        assert load_policy(out).trained_on == record
        with pytest.raises(ValueError, match=f"trained on vfp/Kitchen-{version}.*another env"):
            evaluate(out, f"vfp/Kitchen-{other}", n_episodes=1, env_kwargs=light, progress=False)


def test_positions_observation_is_the_joint_positions_of_the_full_one():
    from gymnasium.utils.env_checker import check_env

    from vfp_envs.kitchen import POSITION_OBS

    full, pos = gym.make("vfp/Kitchen-v1"), gym.make("vfp/Kitchen-v1", obs_type="positions")
    assert pos.observation_space.shape == (30,)
    obs_f, _ = full.reset(seed=4)
    obs_p, _ = pos.reset(seed=4)
    expert = demos.make_expert("vfp/Kitchen-v1", {"obs_type": "positions"})
    expert.reset(obs_p, np.random.default_rng(4))
    for _ in range(40):
        np.testing.assert_array_equal(obs_p, obs_f[POSITION_OBS])
        action = expert.act(obs_p)
        obs_f, *_ = full.step(action)
        obs_p, *_ = pos.step(action)
    ep = demos.run_expert_episode(pos, expert, 3)
    assert ep.success and ep.observations.shape[1] == 30
    check_env(pos.unwrapped, skip_render_check=True)
    with pytest.raises(ValueError, match="obs_type='pixels'.*'full', 'positions'"):
        gym.make("vfp/Kitchen-v1", obs_type="pixels")
    full.close()
    pos.close()


def test_probe_hands_over_after_the_experts_tasks_and_names_the_failure_phase(tmp_path):
    from evaluation.probe import PHASES, format_probe, probe
    from policies import train_policy

    two = {"tasks": ["light switch", "slide cabinet"]}
    dataset_id = "test/kitchen-two/scripted-v1"
    demos.generate_dataset("vfp/Kitchen-v1", 2, dataset_id=dataset_id, env_kwargs=two,
                           progress=False)  # fmt: skip
    out = tmp_path / "dp"
    train_policy("dp", dataset_id, out, steps=2, overrides={"mlp_width": 16, "mlp_depth": 1},
                 progress=False)  # fmt: skip
    report = probe(out, "vfp/Kitchen-v1", handovers=(0, 1), n_episodes=1, env_kwargs=two,
                   dataset_id=dataset_id, progress=False, max_episode_steps=150)  # fmt: skip
    assert report["max_episode_steps"] == 150
    alone, after_one = report["levels"]
    # The expert's first task counts for the episode, not for the policy.
    assert after_one["tasks_per_episode"] - after_one["policy_tasks_per_episode"] == 1.0
    assert alone["tasks_per_episode"] == alone["policy_tasks_per_episode"]
    for level in report["levels"]:
        failures = round(level["episodes"] * (1 - level["success"]))
        assert sum(level["phases"].values()) == failures
        assert set(level["phases"]) <= set(PHASES)
        assert level["off_support"] > 0
    assert report["demo_support"] > 0
    assert "| 1 |" in format_probe(report)
    for level in report["levels"]:
        assert sum(level["phase_tasks"].values()) == sum(level["phases"].values())
        assert set(level["target_dwell_m"]) <= set(two["tasks"])


def test_a_lever_bumped_on_the_way_is_not_the_failed_attempt():
    from evaluation.probe import _phase

    # The hand dwelt 7 cm from the bottom burner's knob (nearest 4.9 cm) and brushed the
    # light switch on the way: the failure is at the burner, the switch was bumped.
    start, end = (
        {"light switch": 0.69, "bottom burner": 0.8},
        {"light switch": 0.5, "bottom burner": 0.8},
    )
    closest, dwell = (
        {"light switch": 0.05, "bottom burner": 0.049},
        {"light switch": 0.12, "bottom burner": 0.07},
    )
    assert _phase(start, end, closest, dwell, 0.05) == (
        "reached",
        "bottom burner",
        ["light switch"],
    )
    end["bottom burner"] = 0.6  # the knob turned part of the way
    assert _phase(start, end, closest, dwell, 0.05)[:2] == ("contact", "bottom burner")
    assert _phase(start, start, {}, {"kettle": 0.4}, 0.001) == ("transit (stalled)", "kettle", [])


def test_evaluation_starts_from_perturbed_starts_when_asked():
    from evaluation import evaluate
    from evaluation.compare import format_table

    env = gym.make("vfp/Kitchen-v1")
    nominal, _ = env.reset(seed=7)
    perturbed, _ = env.reset(seed=7, options={"perturb": 1.0})
    env.close()
    result = evaluate("expert", "vfp/Kitchen-v1", n_episodes=1, seed=7, num_envs=1,
                      reset_options={"perturb": 1.0}, progress=False)  # fmt: skip
    np.testing.assert_array_equal(result.trajectories[0][0], perturbed)
    assert not np.array_equal(perturbed, nominal) and result.success_rate == 1.0
    # DP's Kitchen table: the share of episodes completing at least 1, 2, 3, 4 tasks.
    assert result.return_shares == [1.0, 1.0, 1.0, 1.0] and result.episode_returns == [4.0]
    table = format_table({"expert": result}, "tasks / episode")
    assert "| p1 / p2 / p3 / p4 |" in table and "| 1.00 / 1.00 / 1.00 / 1.00 |" in table


# --- vfp/Kitchen-v2: v1's env, demos along fixed task sequences -----------------------------


def test_v2_demos_follow_the_fixed_task_sequences():
    from demos.experts.kitchen import TASK_SEQUENCES, KitchenV2Expert

    assert len(set(TASK_SEQUENCES)) == 14 and all(len(set(s)) == 4 for s in TASK_SEQUENCES)
    assert sorted(s[0] for s in TASK_SEQUENCES) == sorted(TASKS * 2)  # two per first task
    expert = demos.make_expert("vfp/Kitchen-v2")
    assert type(expert) is KitchenV2Expert and expert.action_type == "joint_position"
    assert demos.default_dataset_id("vfp/Kitchen-v2") == "vfp/kitchen/scripted-v2"
    obs, _ = gym.make("vfp/Kitchen-v2").reset(seed=0)
    rng, seen = np.random.default_rng(0), set()
    for mode in range(len(TASKS)):
        for _ in range(12):
            assert expert.reset(obs, rng, mode) == mode
            seen.add(tuple(TASKS[i] for i in expert.order))
    assert seen == set(TASK_SEQUENCES)
    v1, orders = demos.make_expert("vfp/Kitchen-v1"), set()  # v1's orders stay random
    for _ in range(30):
        v1.reset(obs, rng, 0)
        orders.add(tuple(v1.order))
    assert len(orders) > 10


def test_v2_expert_completes_its_sequence_with_dart_noise():
    kwargs = {"action_noise": DART_NOISE}
    env = gym.make("vfp/Kitchen-v2", **kwargs)
    expert = demos.make_expert("vfp/Kitchen-v2", kwargs)
    ep = demos.run_expert_episode(env, expert, seed=1)
    assert ep.success and ep.rewards.sum() == 4.0
    assert env.unwrapped._get_info()["completion_order"] == expert.order
    env.close()
