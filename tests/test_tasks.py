"""The declared task interface: every task says what the suite needs, in one place."""

from __future__ import annotations

import gymnasium as gym
import pytest

import demos
import vfp_envs
from policies.protocols import DEFAULT_PROTOCOL, get_protocol
from vfp_envs import MultiModalTask, TaskSpec


@pytest.mark.parametrize("env_id", vfp_envs.ENV_IDS)
def test_every_task_declares_its_modes_expert_and_defaults(env_id):
    cls = vfp_envs.task_class(env_id)
    assert issubclass(cls, MultiModalTask)
    spec = vfp_envs.task_spec(env_id)
    assert isinstance(spec, TaskSpec)
    expert = demos.make_expert(env_id)
    assert isinstance(expert, demos.ScriptedExpert) and expert.env_id == env_id
    env = gym.make(env_id, **spec.demo_env_kwargs)  # the demo recording arguments are valid
    task = vfp_envs.task_of(env)
    assert task.num_modes == expert.num_modes == len(task.mode_names) >= 2
    env.close()
    assert demos.default_dataset_id(env_id).endswith(f"/scripted-v{env_id.rpartition('-v')[2]}")


def test_task_defaults_are_read_from_the_task():
    assert vfp_envs.task_spec("vfp/Avoiding-v0").policy_overrides() == {"n_action_steps": 4}
    assert vfp_envs.task_spec("vfp/Pushing-v0").rollouts_per_context == 4
    assert vfp_envs.task_spec("vfp/TubesPlacement-v0").demo_kwargs({"action_noise": 0.0}) == {
        "action_noise": 0.0
    }  # a caller's arguments win over the recording defaults
    assert demos.default_dataset_id("vfp/Sorting-v0", {"num_boxes": 6}) == (
        "vfp/sorting-6/scripted-v0"
    )
    assert demos.default_dataset_id("Meta-World/MT1", {"env_name": "hammer"}) == (
        "vfp/metaworld-hammer/scripted-v0"
    )
    assert vfp_envs.task_spec("vfp/MetaWorld-v0").protocol == "metaworld"
    kitchen = get_protocol(vfp_envs.task_spec("vfp/Kitchen-v1").protocol)
    assert kitchen.name == "kitchen"  # v0 keeps the standard budget
    assert vfp_envs.task_spec("vfp/Kitchen-v0").protocol == DEFAULT_PROTOCOL
    assert get_protocol(None).name == DEFAULT_PROTOCOL
    assert kitchen.n_eval_episodes == 100 and kitchen.steps_for("dp") > kitchen.steps_for("vfp")
    longer = get_protocol(vfp_envs.task_spec("vfp/Kitchen-v2").protocol)
    assert longer.name == "kitchen-long" and longer.steps_for("dp") == 2 * kitchen.steps_for("dp")


def test_a_plain_gymnasium_env_answers_with_the_defaults():
    assert vfp_envs.task_spec("CartPole-v1") == TaskSpec()
    env = gym.make("CartPole-v1")
    task = vfp_envs.task_of(env)
    assert task.num_modes == 0 and task.map_geometry() is None and task.modes_need_success
    env.close()
    with pytest.raises(ValueError, match="no scripted expert for env id 'CartPole-v1'"):
        demos.make_expert("CartPole-v1")


def test_a_task_of_a_users_package_is_found_by_module_name():
    spec = vfp_envs.task_spec("tests.external.my_task:ext/Fork-v0")  # imports, registers
    assert spec.dataset_id("ext/Fork-v0") == "ext/fork/scripted-v0"
    assert type(demos.make_expert("ext/Fork-v0")).__name__ == "ForkExpert"


def test_bad_task_declarations_are_refused():
    with pytest.raises(ValueError, match="expert='demos.experts.avoiding'.*module:Class"):
        TaskSpec(expert="demos.experts.avoiding")
    with pytest.raises(ValueError, match="n_action_steps=0"):
        TaskSpec(n_action_steps=0)
    with pytest.raises(ValueError, match=r"policy_config\['vfp'\]='velocity'; expected a mapping"):
        TaskSpec(policy_config={"vfp": "velocity"})
    with pytest.raises(ValueError, match="entry_point=.*'module:Class'"):
        vfp_envs.register_task("ext/Bad-v0", "tests.external.my_task.ForkEnv")
    assert "ext/Bad-v0" not in gym.registry


def test_a_rendering_script_exits_without_a_traceback():
    """A script that renders and never closes its env ends cleanly: the GL context is freed
    before MuJoCo's EGL display is terminated at exit."""
    import os
    import subprocess
    import sys

    script = (
        "import gymnasium as gym, vfp_envs\n"
        "env = gym.make('vfp/Avoiding-v0', render_mode='rgb_array')\n"
        "env.reset(seed=0)\n"
        "print(env.render().shape)\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120,
        env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")},
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "(480, 480, 3)" in done.stdout
    assert "Traceback" not in done.stderr and "Exception ignored" not in done.stderr
