"""The planar rod end-effector shared by the D3IL-style tasks (Avoiding, Pushing, Sorting).

A rod slides on x/y joints (``qpos[0:2]``); two position actuators make it track a *desired*
position, and the agent's action moves the desired position by at most ``MAX_DELTA`` per axis
and step (D3IL's action). The desired position is kept inside the task's workspace and, for
contact-rich tasks, within a leash of the actual rod so it cannot run far ahead while the rod
is blocked by an object.
"""

from __future__ import annotations

import numpy as np

from vfp_envs.base import MujocoTaskEnv

#: Largest change of the desired position per step and axis, metres.
MAX_DELTA = 0.01
#: Start of the rod (x, y), metres (D3IL).
START_XY = (0.525, -0.28)
#: Rod radius, metres.
ROD_RADIUS = 0.01
#: Names of the rod's slide joints along x and y (every rod scene has them).
ROD_JOINTS = ("rod_x", "rod_y")


class RodTaskEnv(MujocoTaskEnv):
    """Base of the tasks driven by the planar rod: moves the desired position by an action.

    Subclasses set ``workspace`` (x_min, x_max, y_min, y_max) and optionally ``leash`` (largest
    per-axis distance of the desired position from the rod, metres; ``None``: unlimited); their
    scene names the rod's slide joints ``ROD_JOINTS``. Arguments as :class:`MujocoTaskEnv`.
    """

    workspace: tuple[float, float, float, float] = (0.2, 0.85, -0.35, 0.45)
    leash: float | None = None

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        #: qpos addresses of the rod's x and y joints.
        self._rod_x, self._rod_y = (int(self.model.joint(j).qposadr[0]) for j in ROD_JOINTS)

    def _move_desired(self, action: object) -> tuple[float, float]:
        """Validate ``action`` (``ValueError``, state untouched), clip it to ``MAX_DELTA``,
        move the desired position, clamp it to the workspace (and leash) and return it."""
        a0, a1 = self._validate_action(action)
        x_min, x_max, y_min, y_max = self.workspace
        m = MAX_DELTA
        # Each clip is min(max(v, low), high) written out, which gives the same value (signed
        # zeros included) without two builtin calls: this runs at every step.
        a0 = -m if a0 < -m else (m if a0 > m else a0)
        a1 = -m if a1 < -m else (m if a1 > m else a1)
        dx, dy = self._desired
        dx, dy = dx + a0, dy + a1
        dx = x_min if dx < x_min else (x_max if dx > x_max else dx)
        dy = y_min if dy < y_min else (y_max if dy > y_max else dy)
        if self.leash is not None:
            q, leash = self._qpos, self.leash
            rx, ry = q[self._rod_x], q[self._rod_y]
            dx = min(max(dx, rx - leash), rx + leash)
            dy = min(max(dy, ry - leash), ry + leash)
        self._desired = (dx, dy)
        return self._desired

    def _rod_bounds(self, margin: float) -> tuple[np.ndarray, np.ndarray]:
        """Observation bounds of [desired xy, rod xy]: the workspace, and ``margin`` beyond it."""
        x_min, x_max, y_min, y_max = self.workspace
        low = [x_min, y_min, x_min - margin, y_min - margin]
        high = [x_max, y_max, x_max + margin, y_max + margin]
        return np.array(low, dtype=np.float32), np.array(high, dtype=np.float32)

    @property
    def rod_xy(self) -> np.ndarray:
        """Current rod position (x, y), metres (a copy)."""
        return self.data.qpos[[self._rod_x, self._rod_y]]
