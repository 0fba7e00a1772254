"""A task of a user's own package, added the documented way: one env class with a ``TaskSpec``,
one expert, one registration line. Named on the command line as ``tests.external.my_task:
ext/Fork-v0`` (Gymnasium imports the module, which registers the id).

The task: a point starts at the origin and must cross the line ``x = 1`` within 60 steps without
touching a disc at ``(0.5, 0)``; it passes above (mode 0) or below (mode 1).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

import demos
import vfp_envs

OBSTACLE, RADIUS, MAX_STEP = np.array([0.5, 0.0]), 0.2, 0.05


class ForkEnv(vfp_envs.MultiModalTask, gym.Env):
    """Point mass that passes a disc above or below. obs = ``[x, y]``, action = ``[dx, dy]``
    clipped to ``[-0.05, 0.05]``; success: ``x >= 1`` without contact; mode: the side of the disc
    at ``x = 0.5`` (-1 before)."""

    metadata = {"render_modes": []}
    num_modes = 2
    mode_names = ("above", "below")
    task_spec = vfp_envs.TaskSpec(
        expert="tests.external.my_task:ForkExpert", dataset_name="fork", n_action_steps=2
    )

    def __init__(self) -> None:
        self.observation_space = gym.spaces.Box(-2.0, 2.0, (2,), np.float32)
        self.action_space = gym.spaces.Box(-MAX_STEP, MAX_STEP, (2,), np.float32)
        self.pos, self.mode = np.zeros(2), -1

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.pos, self.mode = self.np_random.uniform(-0.02, 0.02, 2), -1
        return self.pos.astype(np.float32), {"is_success": False, "mode": -1}

    def step(self, action):
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (2,) or not np.isfinite(action).all():
            raise ValueError(f"action {action!r}; expected 2 finite values")
        before = self.pos[0]
        self.pos = self.pos + np.clip(action, -MAX_STEP, MAX_STEP)
        if before < OBSTACLE[0] <= self.pos[0]:
            self.mode = 0 if self.pos[1] > 0 else 1
        hit = np.linalg.norm(self.pos - OBSTACLE) < RADIUS
        success = bool(self.pos[0] >= 1.0 and not hit)
        info = {"is_success": success, "mode": self.mode}
        return self.pos.astype(np.float32), float(success), bool(hit or success), False, info

    def map_geometry(self):
        return {"circles": [(*OBSTACLE, RADIUS)], "xlim": (-0.1, 1.1), "ylim": (-0.5, 0.5),
                "xy_slice": (0, 2)}  # fmt: skip


class ForkExpert(demos.ScriptedExpert):
    """Goes diagonally to a waypoint above or below the disc, then to the finish line."""

    env_id = "ext/Fork-v0"
    num_modes = 2
    mode_names = ForkEnv.mode_names

    def _plan(self, obs, rng):
        side = 1.0 if self.mode == 0 else -1.0
        self.waypoints = [np.array([0.5, side * rng.uniform(0.3, 0.35)]), np.array([1.1, 0.0])]

    def act(self, obs):
        if len(self.waypoints) > 1 and np.linalg.norm(self.waypoints[0] - obs) < 0.03:
            self.waypoints.pop(0)
        delta = self.waypoints[0] - obs
        return (delta * min(1.0, MAX_STEP / (np.abs(delta).max() + 1e-9))).astype(np.float32)


vfp_envs.register_task("ext/Fork-v0", "tests.external.my_task:ForkEnv", max_episode_steps=60)
