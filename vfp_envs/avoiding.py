"""``vfp/Avoiding-v0``: D3IL-style obstacle avoidance with 24 ground-truth behaviour modes."""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np
from gymnasium import spaces

from vfp_envs.rod import MAX_DELTA, ROD_RADIUS, START_XY, RodTaskEnv
from vfp_envs.task import TaskSpec

#: Obstacles as (x, y, radius), row by row (D3IL geometry).
OBSTACLES = (
    (0.5, -0.1, 0.03),
    (0.425, 0.08, 0.025),
    (0.575, 0.08, 0.025),
    (0.35, 0.26, 0.025),
    (0.5, 0.26, 0.025),
    (0.65, 0.26, 0.025),
)
#: y coordinate of each obstacle row; a row is passed when the rod centre crosses it.
ROW_Y = (-0.1, 0.08, 0.26)
#: Obstacle x positions per row: the gaps of a row lie between and beside them.
ROW_OBSTACLE_X = ((0.5,), (0.425, 0.575), (0.35, 0.5, 0.65))
#: Gap names per row, left (small x) to right.
GAP_NAMES = (("L", "R"), ("left", "mid", "right"), ("left", "left-mid", "right-mid", "right"))
#: The episode succeeds once the rod centre is beyond this y.
FINISH_Y = 0.35
#: Desired positions are kept inside this box (x_min, x_max, y_min, y_max), metres.
WORKSPACE = (0.2, 0.85, -0.35, 0.45)

NUM_MODES = 2 * 3 * 4


def gap_index(row: int, x: float) -> int:
    """Index of the gap of ``row`` (0..2) that contains ``x`` (left to right)."""
    return sum(x > ox for ox in ROW_OBSTACLE_X[row])


def mode_id(gaps: tuple[int, int, int]) -> int:
    """Path id 0..23 from (row-1 side, row-2 gap, row-3 gap)."""
    side, gap2, gap3 = gaps
    return (side * 3 + gap2) * 4 + gap3


def mode_gaps(mode: int) -> tuple[int, int, int]:
    """Inverse of :func:`mode_id`."""
    if not 0 <= int(mode) < NUM_MODES:
        raise ValueError(f"mode {mode!r} is not a valid Avoiding mode; expected 0..{NUM_MODES - 1}")
    mode = int(mode)
    return mode // 12, (mode // 4) % 3, mode % 4


MODE_NAMES = tuple(
    "|".join(GAP_NAMES[row][g] for row, g in enumerate(mode_gaps(m))) for m in range(NUM_MODES)
)


class AvoidingEnv(RodTaskEnv):
    """Drive a rod past three rows of obstacles to the finish line, in one of 24 ways.

    ## Description
    A D3IL-style multi-modal task in real MuJoCo physics. A rod end-effector (radius 0.01 m)
    slides in the x-y plane; two position actuators make it track a *desired* position that the
    agent moves. Starting at (0.525, -0.28) it must reach the finish line y > 0.35 past six
    cylinders: (0.5, -0.1) r 0.03; (0.425, 0.08), (0.575, 0.08) r 0.025; (0.35, 0.26),
    (0.5, 0.26), (0.65, 0.26) r 0.025. Any contact with an obstacle ends the episode.

    ## Action space
    `Box(-0.01, 0.01, (2,), float32)`: change of the desired position per step.

    | index | action        | unit | range        |
    |-------|---------------|------|--------------|
    | 0     | delta desired x | m  | [-0.01, 0.01] |
    | 1     | delta desired y | m  | [-0.01, 0.01] |

    Values outside the range are clipped; the desired position is kept inside the workspace
    x in [0.2, 0.85], y in [-0.35, 0.45]. A wrong shape or a NaN/inf raises ``ValueError`` and
    leaves the simulator untouched.

    ## Observation space
    `Box(low, high, (4,), float32)`; desired xy lies in the workspace, rod xy within 0.05 m of it:

    | index | observation | unit |
    |-------|-------------|------|
    | 0     | desired x   | m    |
    | 1     | desired y   | m    |
    | 2     | rod x       | m    |
    | 3     | rod y       | m    |

    ## Rewards and success
    Reward is 1.0 on the step that crosses the finish line, 0 otherwise. The episode terminates
    with ``info["is_success"] = True`` when the rod centre passes y > 0.35, and with
    ``is_success = False`` (``info["collision"] = True``) on any contact with an obstacle.
    Registered with ``max_episode_steps=200`` (truncation).

    ## Modes
    ``info["mode"]`` is -1 until the rod has crossed all three rows, then the path id
    ``(side * 3 + gap2) * 4 + gap3`` in 0..23: side of the first obstacle (L, R) x gap of row 2
    (left, mid, right) x gap of row 3 (left, left-mid, right-mid, right), read at the moment the
    rod centre crosses each row. ``mode_names[i]`` reads e.g. ``"L|mid|left-mid"``.

    ## Arguments
    - ``render_mode``: ``None`` or ``"rgb_array"`` (top-down camera, created lazily).
    - ``width``, ``height``: frame size in pixels (default 480 x 480).
    - ``frame_skip``: physics steps of 2 ms per env step (default 5, so ``dt`` = 0.01 s and
      ``render_fps`` = 100).

    ## Version history
    - v0: initial release.
    """

    num_modes = NUM_MODES
    mode_names = MODE_NAMES
    task_spec = TaskSpec(
        expert="demos.experts.avoiding:AvoidingExpert", dataset_name="avoiding", n_action_steps=4
    )
    workspace = WORKSPACE

    def __init__(
        self,
        render_mode: str | None = None,
        width: int = 480,
        height: int = 480,
        frame_skip: int = 5,
    ) -> None:
        super().__init__("avoiding.xml", frame_skip, render_mode, width, height)
        self.action_space = spaces.Box(-MAX_DELTA, MAX_DELTA, shape=(2,), dtype=np.float32)
        # The rod tracks the desired position within a few cm even when pushed by a contact.
        self.observation_space = spaces.Box(*self._rod_bounds(0.05), dtype=np.float32)
        self._desired: tuple[float, float] = START_XY
        self._crossed: list[int] = []
        self._mode = -1

    # -- gymnasium API ----------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._reset_simulation()
        self.data.qpos[:] = START_XY
        self._desired = START_XY
        self.data.ctrl[:] = self._desired
        # mj_forward is not needed for the observation (qpos only) but keeps contacts and
        # rendering consistent with the new state.
        mujoco.mj_forward(self.model, self.data)
        self._crossed = []
        self._mode = -1
        return self._get_obs(), self._get_info(False, False)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        dx, dy = self._move_desired(action)
        qpos = self._qpos
        prev_y = qpos[1]
        ctrl = self._ctrl
        ctrl[0], ctrl[1] = dx, dy  # two scalar writes cost a quarter of a slice assignment
        self._simulate()
        x, y = qpos.tolist()
        if len(self._crossed) < 3 and prev_y <= ROW_Y[len(self._crossed)] < y:
            self._crossed.append(gap_index(len(self._crossed), x))
            if len(self._crossed) == 3:
                self._mode = mode_id(tuple(self._crossed))
        collision = self.data.ncon > 0
        success = (not collision) and y > FINISH_Y
        return (
            np.array((dx, dy, x, y), dtype=np.float32),
            1.0 if success else 0.0,
            collision or success,
            False,
            self._get_info(success, collision),
        )

    def render(self) -> np.ndarray | None:
        """Top-down ``rgb_array`` frame: obstacles (red), rod (blue), desired position (orange)."""
        self.data.mocap_pos[0, :2] = self._desired
        return super().render()

    # -- helpers ----------------------------------------------------------------------------
    def _get_obs(self) -> np.ndarray:
        return np.array((*self._desired, *self._qpos), dtype=np.float32)

    def _get_info(self, success: bool, collision: bool) -> dict[str, Any]:
        return {"is_success": success, "mode": self._mode, "collision": collision}

    @staticmethod
    def map_geometry() -> dict[str, Any]:
        """The task's 2-D map for plots: obstacle circles, finish line, start, plot bounds."""
        return {
            "circles": [(x, y, r) for x, y, r in OBSTACLES],
            "finish_y": FINISH_Y,
            "start": START_XY,
            "xlim": (0.2, 0.85),
            "ylim": (-0.32, 0.40),
            "xy_slice": (2, 4),
        }

    @staticmethod
    def decision_point(observation: np.ndarray, mode: int) -> tuple[int, int]:
        """(upcoming row 0..3, the gap the demo of ``mode`` takes there) for a rod position.

        Used by ``vfp diagnose`` to measure how latents align with *local* decisions: row 3
        means all rows are passed (no decision left, label -1).
        """
        row = sum(float(observation[3]) > y for y in ROW_Y)
        return row, (mode_gaps(mode)[row] if row < 3 and mode >= 0 else -1)

    def observation_clearance(self, observations: np.ndarray) -> float:
        """Smallest rod-to-obstacle surface distance over a recorded observation sequence."""
        return float(self.obstacle_clearance(np.asarray(observations)[:, 2:4]).min())

    @staticmethod
    def obstacle_clearance(xy: np.ndarray) -> np.ndarray:
        """Distance from rod surface to the nearest obstacle surface for points ``xy [..., 2]``."""
        xy = np.asarray(xy, dtype=np.float64)
        obs = np.asarray(OBSTACLES)
        dist = np.linalg.norm(xy[..., None, :] - obs[:, :2], axis=-1) - obs[:, 2] - ROD_RADIUS
        return dist.min(axis=-1)
