"""Env stepping speed vs a raw MuJoCo loop of the same model, and demo generation speed.

The env-overhead ratios (target: every env at >= 0.8 of its raw loop, a wrapper at >= 0.9 of
the env it wraps) come from :func:`test_env_overhead_ratio`: the env and its baseline timed in
alternation, the baseline replaying the very controls and resets of the env's own run, so that
both sides simulate the same states. MuJoCo steps on one thread, so torch's thread count does
not enter these ratios.
"""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import demos
import vfp_envs
from tests.benchmarks.conftest import interleave, rate, ratio, record

STEPS = 2000
#: Env steps/s targets per core (issues): the box tasks must stay fast enough for evaluation.
STEP_TARGETS = {"vfp/Pushing-v0": 2000, "vfp/Sorting-v0": 2000}


def _actions(space: gym.spaces.Box) -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.uniform(space.low, space.high, size=(STEPS, *space.shape)).astype(np.float32)


#: Envs that wrap another Gymnasium env: their baseline is the wrapped env's own step
#: (Kitchen-v0 acts in joint velocities, v1 and v2 in joint positions).
WRAPPERS = {env_id for env_id in vfp_envs.ENV_IDS if env_id.startswith("vfp/Kitchen-")}
#: Wrapped-env baselines must keep this fraction of their speed (Kitchen: < 10% overhead).
WRAPPER_TARGET = 0.9
#: Both sides of a wrapper comparison reset every this many steps: random actions without
#: resets wander into contact-heavy states whose physics costs 10x more (measured), which
#: would compare states, not wrappers.
WRAPPER_EPISODE = 250
MUJOCO_IDS = [env_id for env_id in vfp_envs.ENV_IDS if env_id not in WRAPPERS]


def _env_actions(env_id: str, env: gym.Env) -> np.ndarray:
    """The env's actions for the step benchmark: random ones, except for Kitchen's joint-position
    mode, whose random targets would swing the arm through the kitchen (another, contact-heavy
    state): there the targets that replay the wrapped env's random velocity commands (the
    setpoints they produce, recorded from a joint-velocity run with the same resets)."""
    if getattr(env, "action_type", None) != "joint_position":
        return _actions(env.action_space)
    from vfp_envs.kitchen import JOINT_LIMITS

    source = gym.make(env_id, action_type="joint_velocity").unwrapped
    velocities = _actions(source.action_space)
    targets = np.empty_like(velocities)
    for i, a in enumerate(velocities):
        if i % WRAPPER_EPISODE == 0:
            source.reset(seed=0)
        setpoint = source._robot._last_robot_qpos + source._reach * a
        targets[i] = np.clip(setpoint, JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1])
        source.step(a)
    source.close()
    return targets


@pytest.mark.parametrize("env_id", sorted(WRAPPERS))
def test_wrapped_env_step(benchmark, env_id):
    """Baseline of a wrapper: the wrapped env's step (Kitchen: Gymnasium-Robotics'
    ``FrankaKitchen-v1`` class, seven tasks, no termination), with the same actions."""
    wrapped = gym.make(env_id).unwrapped._kitchen
    actions = _actions(wrapped.action_space)

    benchmark.extra_info["steps_per_call"] = STEPS
    benchmark(_fixed_episodes, wrapped, actions)  # the same episodes as the wrapper's run
    record(benchmark, f"raw:{env_id}")
    wrapped.close()


def _fixed_episodes(env: gym.Env, actions: np.ndarray) -> None:
    """Step ``env`` through ``actions`` in episodes of ``WRAPPER_EPISODE`` steps from seed 0."""
    for i, a in enumerate(actions):
        if i % WRAPPER_EPISODE == 0:
            env.reset(seed=0)
        env.step(a)


@pytest.mark.parametrize("env_id", MUJOCO_IDS)
def test_raw_mujoco_loop(benchmark, env_id):
    """Baseline: ``mj_step`` with the env's substeps and nothing around it."""
    env = gym.make(env_id).unwrapped
    env.reset(seed=0)
    model, data, n = env.model, env.data, env.frame_skip
    # the reset's controls held (an env's action need not be its ctrl vector: the bimanual rig
    # drives 10 actuators from 8 action entries)
    ctrl = np.broadcast_to(data.ctrl.copy(), (STEPS, model.nu))

    def run():
        for c in ctrl:
            data.ctrl[:] = c
            mujoco.mj_step(model, data, nstep=n)

    benchmark.extra_info["steps_per_call"] = STEPS
    benchmark(run)
    record(benchmark, f"raw:{env_id}")
    env.close()


@pytest.mark.parametrize("env_id", vfp_envs.ENV_IDS)
def test_env_step_random_actions(benchmark, env_id):
    """The env's own step (unwrapped) with random actions, resetting on episode end."""
    env = gym.make(env_id).unwrapped
    actions = _env_actions(env_id, env)
    env.reset(seed=0)
    episode = WRAPPER_EPISODE if env_id in WRAPPERS else None

    def run():
        for i, a in enumerate(actions):
            if episode and i % episode == 0:
                env.reset(seed=0)
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()

    benchmark.extra_info["steps_per_call"] = STEPS
    benchmark(run)
    record(benchmark, f"env:{env_id}")
    rate(f"{env_id} env steps/s (one core)", f"env:{env_id}", STEPS, STEP_TARGETS.get(env_id))
    env.close()


#: Env steps per second as a fraction of the raw loop replaying the env's controls.
RAW_TARGET = 0.8


def _seeded_run(env: gym.Env, actions: np.ndarray, record_controls: bool = False):
    """Step ``env`` through ``actions``, resetting with seeds 0, 1, ... at each episode's end;
    with ``record_controls`` also return every step's controls and the physics state at every
    reset (what a raw loop needs to simulate the same states)."""
    model, data = env.model, env.data
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    controls, resets = [], {}
    episode = 0
    env.reset(seed=episode)
    if record_controls:
        resets[0] = _state(model, data, spec)
    for i, a in enumerate(actions):
        _, _, terminated, truncated, _ = env.step(a)
        if record_controls:
            controls.append(data.ctrl.copy())
        if terminated or truncated:
            episode += 1
            env.reset(seed=episode)
            if record_controls:
                resets[i + 1] = _state(model, data, spec)
    return np.array(controls), resets


def _state(model: mujoco.MjModel, data: mujoco.MjData, spec) -> np.ndarray:
    state = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, state, spec)
    return state


@pytest.mark.parametrize("env_id", vfp_envs.ENV_IDS)
def test_env_overhead_ratio(env_id):
    """The env's step against its baseline, 21 alternating rounds of ``STEPS`` steps: for a
    MuJoCo env a raw ``mj_step`` loop replaying the env's own controls and resets, for a wrapper
    the wrapped env's step with the same commands."""
    env = gym.make(env_id).unwrapped
    if env_id in WRAPPERS:
        wrapped = env._kitchen
        commands = _actions(wrapped.action_space)
        targets = _env_actions(env_id, env)

        def baseline() -> None:
            _fixed_episodes(wrapped, commands)

        def own() -> None:
            _fixed_episodes(env, targets)

        label, target = "wrapped env", WRAPPER_TARGET
    else:
        actions = _actions(env.action_space)
        controls, resets = _seeded_run(env, actions, record_controls=True)
        model, data, n = env.model, env.data, env.frame_skip
        spec = mujoco.mjtState.mjSTATE_INTEGRATION

        def baseline() -> None:
            for i, c in enumerate(controls):
                if i in resets:
                    mujoco.mj_setState(model, data, resets[i], spec)
                data.ctrl[:] = c
                mujoco.mj_step(model, data, nstep=n)

        def own() -> None:
            _seeded_run(env, actions)

        label, target = "raw loop replaying its controls", RAW_TARGET
    interleave({f"base:{env_id}": baseline, f"own:{env_id}": own}, rounds=21, warmup=1)
    # env speed as a fraction of the baseline = baseline time / env time
    ratio(f"{env_id} env steps/s as a fraction of the {label}", f"base:{env_id}",
          f"own:{env_id}", target)  # fmt: skip
    env.close()


@pytest.mark.parametrize("env_id", vfp_envs.ENV_IDS)
def test_scripted_demo_episodes(benchmark, env_id):
    """Scripted expert episodes (one process), including env resets."""
    env = gym.make(env_id)
    expert = demos.make_expert(env_id)
    seeds = iter(range(10**9))

    def run():
        for _ in range(20):
            demos.run_expert_episode(env, expert, seed=next(seeds))

    benchmark.extra_info["episodes_per_call"] = 20
    benchmark.pedantic(run, rounds=3, iterations=1)
    record(benchmark, f"demos:{env_id}")
    rate(f"{env_id} scripted demo episodes/min (one process)", f"demos:{env_id}", 20 * 60)
    env.close()
