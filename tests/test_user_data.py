"""A user's own data on an env the suite does not define: Adroit (Gymnasium-Robotics) from a
Minari dataset laid out as Minari's D4RL ones, named by the plain Gymnasium id."""

from __future__ import annotations

import json

import gymnasium as gym
import minari
import numpy as np
import pytest
from minari.data_collector import EpisodeBuffer

from evaluation.cli import main

ENV_ID = "AdroitHandPen-v1"
DATASET_ID = "D4RL/pen/expert-v2"
#: Episodes from this reset seed, with the hand at rest, reach the pen's goal orientation on
#: 24 of their first 40 steps (the env's own ``info["success"]``).
SEED = 1
STEPS = 40


@pytest.fixture(scope="module")
def pen_dataset(minari_root) -> str:
    """Two 40-step pen episodes with the hand at rest (zero actions), written as a user's
    dataset: its env spec is AdroitHandPen-v1's, so ``recover_environment`` rebuilds it."""
    import vfp_envs

    vfp_envs.resolve_env(ENV_ID)  # registers Gymnasium-Robotics' envs
    env = gym.make(ENV_ID, max_episode_steps=STEPS)
    buffers = []
    for k in range(2):
        obs = [env.reset(seed=SEED + k)[0]]
        actions = np.zeros((STEPS, 24), np.float32)
        for a in actions:
            obs.append(env.step(a)[0])
        buffers.append(
            EpisodeBuffer(
                id=k,
                observations=np.array(obs),
                actions=actions,
                rewards=[0.0] * STEPS,
                terminations=[False] * STEPS,
                truncations=[False] * (STEPS - 1) + [True],
                infos={},
            )  # fmt: skip
        )
    minari.create_dataset_from_buffers(
        dataset_id=DATASET_ID, buffer=buffers, env=env, algorithm_name="zero actions",
        author="vfp-suite", author_email="none@example.com", code_permalink="https://example.com",
        description="AdroitHandPen-v1 at rest",
    )  # fmt: skip
    env.close()
    return DATASET_ID


@pytest.mark.slow
def test_compare_on_adroit_reads_the_envs_own_success_flag(pen_dataset, tmp_path, capsys):
    """``vfp compare --env AdroitHandPen-v1 --dataset D4RL/pen/expert-v2`` trains and evaluates
    end to end; success is Adroit's ``info["success"]``, counted per step with
    ``--success-steps`` (DP3's rule)."""
    out = tmp_path / "cmp"
    args = ["compare", "--env", ENV_ID, "--dataset", pen_dataset, "--out", str(out)]
    args += ["--policies", "tests.external.my_policy:BCPolicy", "--train-steps", "30"]
    args += ["--episodes", "1", "--workers", "1", "--success-steps", "1"]
    args += ["--env-kwargs", f"max_episode_steps={STEPS}"]
    # Evaluation starts from seed 10000 by default; this episode's start reaches the goal at
    # rest, so it must start from SEED: evaluate the checkpoint again below from there.
    assert main(args) == 0
    record = json.loads((out / "results.json").read_text())
    assert record["env_id"] == ENV_ID
    ckpt = out / "checkpoints" / "tests.external.my_policy-BCPolicy"
    assert (ckpt / "model.safetensors").is_file()

    def success(steps: int | None) -> float:
        path = tmp_path / f"eval_{steps}.json"
        cmd = ["eval", "--checkpoint", str(ckpt), "--env", ENV_ID, "--episodes", "1"]
        cmd += [
            "--seed",
            str(SEED),
            "--out",
            str(path),
            "--env-kwargs",
            f"max_episode_steps={STEPS}",
        ]
        if steps is not None:
            cmd += ["--success-steps", str(steps)]
        assert main(cmd) == 0
        result = json.loads(path.read_text())
        assert result["success_steps"] == steps
        return result["success_rate"]

    # The policy learned the demos' rest actions: the goal is reached on some of the 40 steps,
    # never on all of them.
    assert success(1) == 1.0
    assert success(STEPS) == 0.0
    capsys.readouterr()
    assert main(["eval", "--checkpoint", str(ckpt), "--env", ENV_ID, "--success-steps", "0"]) == 2
    assert "success_steps=0; expected an int >= 1" in capsys.readouterr().err


def test_plain_gymnasium_robotics_ids_resolve():
    import vfp_envs

    assert vfp_envs.resolve_env(ENV_ID) == (ENV_ID, {})
    assert ENV_ID in gym.registry
    with pytest.raises(ValueError, match="unknown env id 'AdroitHandPen-v9'"):
        vfp_envs.task_class("AdroitHandPen-v9")
