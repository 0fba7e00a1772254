"""Box-pushing scenes shared by ``vfp/Pushing-v0`` and ``vfp/Sorting-v0``.

The planar rod of Avoiding (:mod:`vfp_envs.rod`) pushes boxes of half-size 0.03 m on a table
with real contact and friction. The scene is composed with ``mujoco.MjSpec`` because the number
and colours of the boxes depend on the task's arguments: :func:`build_scene` attaches one
:func:`box_model` per box to the table scene. Physics settings: timestep 3.5 ms x 10 substeps
(a 35 ms control step, as D3IL's 1 ms x 35), position actuators kp 500 with joint damping 20 on
a 0.2 kg rod (critically damped), box-table friction 0.4, rod-box friction 0.1 (the rod's geom
has contact priority).
"""

from __future__ import annotations

import math
import struct
from typing import Any

import mujoco
import numpy as np
from gymnasium import spaces

from vfp_envs.base import add_camera, add_position_actuator, add_top_light, table_scene
from vfp_envs.rod import MAX_DELTA, ROD_JOINTS, ROD_RADIUS, START_XY, RodTaskEnv

#: Half the edge length of every box, metres.
BOX_HALF = 0.03
#: Mass of a box, kg.
BOX_MASS = 0.05
#: Physics timestep (s) and physics steps per env step.
TIMESTEP, FRAME_SKIP = 0.0035, 10
#: Largest distance of the desired position from the rod, per axis, metres: the desired
#: position cannot run ahead while the rod is blocked by a box.
LEASH = 0.03
#: The rod-relative box offsets a task may append to its observation
#: (``BoxTaskEnv.relative_features``) are clipped to this, metres (the push cone reaches
#: 0.09 m from the box centre): their normalised range then spans the contact scale instead of
#: the whole workspace.
RELATIVE_CLIP = 0.1
#: ... and repeated as ``tanh(offset / RELATIVE_FINE)``: about linear within +-1 cm, where the
#: push steers (the expert's sideways correction is 1.8 mm of action per mm of box offset).
RELATIVE_FINE = 0.02
# The two as numpy's float32 arithmetic sees them (Python scalars are cast to the array's type).
_RELATIVE_CLIP32 = float(np.float32(RELATIVE_CLIP))
_RELATIVE_FINE32 = float(np.float32(RELATIVE_FINE))
#: Sliding, torsional and rolling friction of the table and the boxes (the rod's is lower).
FRICTION = (0.4, 0.005, 0.0001)
#: RGBA of the box colours the tasks use.
COLOURS = {
    "red": (0.85, 0.15, 0.15, 1.0),
    "green": (0.15, 0.65, 0.2, 1.0),
    "blue": (0.15, 0.3, 0.85, 1.0),
}
#: Names of the position actuators driving the rod's x and y joints.
ROD_ACTUATORS = ("act_x", "act_y")


def marker_disc(
    name: str, xy: tuple[float, float], radius: float, rgba: tuple[float, ...]
) -> dict[str, Any]:
    """Geom attributes of a flat, non-colliding disc drawn on the table (targets)."""
    return {
        "name": name,
        "type": mujoco.mjtGeom.mjGEOM_CYLINDER,
        "pos": [xy[0], xy[1], 0.0005],
        "size": [radius, 0.0005, 0.0],
        "rgba": list(rgba),
        "contype": 0,
        "conaffinity": 0,
    }


def marker_rect(
    name: str, x: tuple[float, float], y: tuple[float, float], rgba: tuple[float, ...]
) -> dict[str, Any]:
    """Geom attributes of a flat, non-colliding rectangle drawn on the table (zones)."""
    cx, cy, hx, hy = (x[0] + x[1]) / 2, (y[0] + y[1]) / 2, (x[1] - x[0]) / 2, (y[1] - y[0]) / 2
    return {
        "name": name,
        "type": mujoco.mjtGeom.mjGEOM_BOX,
        "pos": [cx, cy, 0.0005],
        "size": [hx, hy, 0.0005],
        "rgba": list(rgba),
        "contype": 0,
        "conaffinity": 0,
    }


def box_model(name: str, rgba: tuple[float, ...]) -> mujoco.MjSpec:
    """One free box: a body, a free joint and a box geom, all called ``name``, resting on the
    table at (0.5, 0) (resets place it)."""
    spec = mujoco.MjSpec()
    body = spec.worldbody.add_body(name=name, pos=[0.5, 0.0, BOX_HALF])
    body.add_freejoint(name=name)
    body.add_geom(
        name=name,
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[BOX_HALF] * 3,
        mass=BOX_MASS,
        friction=list(FRICTION),
        rgba=list(rgba),
        contype=3,
        conaffinity=3,
    )
    return spec


def build_scene(
    model: str, box_colours: list[tuple[str, str]], markers: list[dict[str, Any]]
) -> mujoco.MjModel:
    """Compose and compile the scene: the table with ``markers`` (geom attributes, see
    :func:`marker_disc`) drawn on it, the rod and its desired-position marker, and one
    :func:`box_model` per (body name, colour key) of ``box_colours``."""
    spec = table_scene(model, TIMESTEP)
    spec.default.geom.friction = list(FRICTION)
    world = spec.worldbody
    add_top_light(spec, 3.0)
    add_camera(spec, "top", (0.525, 0.05, 4.0), (1, 0, 0, 0, 1, 0), fovy=11)
    world.add_geom(
        name="table",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        pos=[0.5, 0.05, 0.0],
        size=[0.45, 0.45, 0.01],
        material="table",
        contype=1,
        conaffinity=1,
    )
    for marker in markers:
        world.add_geom(**marker)
    desired = world.add_body(name="desired", mocap=True, pos=[*START_XY, 0.001])
    desired.add_geom(
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[0.006, 0.001, 0.0],
        rgba=[1.0, 0.6, 0.0, 0.8],
        contype=0,
        conaffinity=0,
    )
    rod = world.add_body(name="rod", pos=[0.0, 0.0, 0.045])
    for joint, axis in zip(ROD_JOINTS, ([1, 0, 0], [0, 1, 0]), strict=True):
        rod.add_joint(name=joint, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=axis, damping=20)
    # The rod's contact priority makes its lower friction the rod-box friction.
    rod.add_geom(
        name="rod",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[ROD_RADIUS, 0.03, 0.0],
        mass=0.2,
        rgba=[0.1, 0.1, 0.1, 1.0],
        contype=2,
        conaffinity=2,
        friction=[0.1, 0.005, 0.0001],
        priority=1,
    )
    for name, colour in box_colours:
        spec.attach(box_model(name, COLOURS[colour]), frame=world.add_frame())
    for joint, actuator in zip(ROD_JOINTS, ROD_ACTUATORS, strict=True):
        add_position_actuator(spec, joint, kp=500, name=actuator, ctrlrange=[-2, 2])
    return spec.compile()


def yaw_from_quat(w: float, x: float, y: float, z: float) -> float:
    """Rotation about the world z axis of a unit quaternion (w, x, y, z), radians."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


class BoxTaskEnv(RodTaskEnv):
    """Base of the box-pushing tasks: the rod, ``n`` free boxes, observation and bad input.

    Observation layout: ``[desired x, desired y, rod x, rod y]`` followed, per box in the
    order of ``box_names``, by ``[x, y, sin(yaw), cos(yaw)]`` (metres; yaw about the world z
    axis). Subclasses implement the start distribution, success and modes.

    ``action_noise`` / ``noise_hold`` (both tasks' constructor arguments) perturb every action
    before it is applied, for recording demonstrations only (DART, Laskey et al. 2017): a
    normal draw of std ``action_noise`` metres per axis (default 0: none) from ``np_random``,
    redrawn every ``noise_hold`` steps (default 1). :meth:`_advance` applies it and
    :meth:`_reset_to` forgets the held one, so subclasses need not.
    """

    leash = LEASH
    noise_axes = (0, 1)
    #: Readable name of every box, in observation order.
    box_names: tuple[str, ...] = ()
    #: Append the rod-relative features after the ``4 + 4 n`` absolute values: desired - rod
    #: (2), every box - rod clipped to ``RELATIVE_CLIP`` (2 n), then ``tanh((box - rod) /
    #: RELATIVE_FINE)`` (2 n). A policy with per-dimension min-max normalisation cannot resolve
    #: the millimetres pushing is a feedback on from absolute coordinates, whose range is the
    #: whole workspace.
    relative_features = False

    def __init__(
        self,
        model: str,
        box_colours: list[tuple[str, str]],
        markers: list[dict[str, Any]],
        render_mode: str | None = None,
        width: int = 480,
        height: int = 480,
        action_noise: float = 0.0,
        noise_hold: int = 1,
    ) -> None:
        self._setup_noise(action_noise, noise_hold, MAX_DELTA)
        super().__init__(
            build_scene(model, box_colours, markers), FRAME_SKIP, render_mode, width, height
        )
        self.box_names = tuple(name for name, _ in box_colours)
        self.num_boxes = len(box_colours)
        self.action_space = spaces.Box(-0.01, 0.01, shape=(2,), dtype=np.float32)
        low, high = self._rod_bounds(0.05)
        n = self.num_boxes
        # Boxes move only when pushed; 0.5 m beyond the workspace is out of practical reach.
        x_min, x_max, y_min, y_max = self.workspace
        box_low = np.tile(np.array([x_min - 0.5, y_min - 0.5, -1, -1], dtype=np.float32), n)
        box_high = np.tile(np.array([x_max + 0.5, y_max + 0.5, 1, 1], dtype=np.float32), n)
        low, high = np.concatenate([low, box_low]), np.concatenate([high, box_high])
        if self.relative_features:
            lead = self.leash + 0.05  # the desired position is leashed to the rod (+ margin)
            rel = np.array([lead] * 2 + [RELATIVE_CLIP] * (2 * n) + [1.0] * (2 * n), np.float32)
            low, high = np.concatenate([low, -rel]), np.concatenate([high, rel])
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self._desired: tuple[float, float] = START_XY
        m = self.model
        # Cached from the names: qpos indices of every box's free joint ([n, 7]: position
        # x, y, z, then the quaternion), the rod's actuators and the desired-position marker.
        self._box_qpos = np.array(
            [m.joint(b).qposadr[0] + np.arange(7) for b in self.box_names], dtype=np.intp
        ).reshape(n, 7)
        self._box_start = self._box_qpos[:, 0].tolist()  # each free joint's 7 qpos in a row
        # float32 rounding of the observation's absolute part and of the box - rod offsets
        # (strings, not struct.Struct objects, which do not pickle; struct caches the formats)
        self._obs_format, self._offset_format = f"{4 + 4 * n}f", f"{2 * n}f"
        self._act_x, self._act_y = (m.actuator(a).id for a in ROD_ACTUATORS)
        self._desired_mocap = int(m.body("desired").mocapid[0])

    # -- state ------------------------------------------------------------------------------
    def _given_poses(self, options: dict[str, Any] | None) -> np.ndarray | None:
        """``options["box_poses"]`` ([n, (x, y, yaw)], metres and radians) validated, or None.

        Lets users (and tests) start from a chosen context, e.g. a fixed list of start
        contexts for the context-conditional entropy, or a hand-placed state."""
        if not options or options.get("box_poses") is None:
            return None
        poses = np.asarray(options["box_poses"], dtype=np.float64)
        if poses.shape != (self.num_boxes, 3) or not np.all(np.isfinite(poses)):
            raise ValueError(
                f"options['box_poses'] must be a finite array of shape ({self.num_boxes}, 3) "
                f"- (x, y, yaw) per box in the order {self.box_names} - got shape {poses.shape}"
            )
        return poses

    def _reset_to(self, poses: np.ndarray) -> None:
        """Rod at the start, boxes resting on the table at ``poses`` [n, (x, y, yaw)]."""
        self._reset_simulation()
        qpos, ctrl = self._qpos, self._ctrl
        qpos[self._rod_x], qpos[self._rod_y] = START_XY
        for index, (x, y, yaw) in zip(
            self._box_qpos, np.asarray(poses, dtype=np.float64), strict=True
        ):
            qpos[index] = (x, y, BOX_HALF, math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        self._desired = START_XY
        ctrl[self._act_x], ctrl[self._act_y] = START_XY
        mujoco.mj_forward(self.model, self.data)
        self._reset_noise()

    def box_poses(self) -> np.ndarray:
        """Pose of every box, ``[n, (x, y, yaw)]`` (metres, radians; a copy)."""
        return np.array(self._pose_list())

    def _pose_list(self) -> list[tuple[float, float, float]]:
        """:meth:`box_poses` as Python floats, read from one copy of qpos (the step's form)."""
        q = self._qpos.tolist()
        return [
            (q[i], q[i + 1], yaw_from_quat(q[i + 3], q[i + 4], q[i + 5], q[i + 6]))
            for i in self._box_start
        ]

    def _advance(self, action: Any) -> list[tuple[float, float, float]]:
        """Move the desired position by ``action`` (plus the DART perturbation, if any), simulate
        one env step; the box poses after it (as :meth:`_pose_list`)."""
        ctrl = self._ctrl
        ctrl[self._act_x], ctrl[self._act_y] = self._move_desired(self._perturb(action))
        self._simulate_checked()
        return self._pose_list()

    def _get_obs(self, poses: list[tuple[float, float, float]] | None = None) -> np.ndarray:
        poses = self._pose_list() if poses is None else poses
        q = self._qpos
        values = [*self._desired, q[self._rod_x], q[self._rod_y]]
        # math's sin and cos: numpy's give the same float64 values (checked on 2 million
        # angles) without an array round trip.
        sin, cos = math.sin, math.cos
        for x, y, yaw in poses:
            values += (x, y, sin(yaw), cos(yaw))
        if not self.relative_features:
            return np.array(values, dtype=np.float32)
        # The rod-relative features in float32, as numpy's float32 arithmetic gives them, from
        # Python floats (a fraction of numpy's per-call cost). struct's float32 packing rounds
        # as numpy's cast does; the difference of two float32 values is exact in float64 and a
        # quotient of two is correctly rounded after one rounding to float32, so one rounding
        # gives numpy's float32 result; the clip compares float32 values; tanh is numpy's.
        pack, unpack = struct.pack, struct.unpack
        f = list(unpack(self._obs_format, pack(self._obs_format, *values)))
        rx, ry = f[2], f[3]
        offset = []
        for i in range(4, len(f), 4):
            offset += (f[i] - rx, f[i + 1] - ry)
        offset32 = unpack(self._offset_format, pack(self._offset_format, *offset))
        fine = np.tanh(np.array([v / _RELATIVE_FINE32 for v in offset32], dtype=np.float32))
        c = _RELATIVE_CLIP32
        f += (f[0] - rx, f[1] - ry)
        f += [-c if v < -c else (c if v > c else v) for v in offset32]  # min / max, written out
        return np.array(f + fine.tolist(), dtype=np.float32)

    def render(self) -> np.ndarray | None:
        """Top-down ``rgb_array`` frame: boxes, targets, rod (black), desired position (orange)."""
        self.data.mocap_pos[self._desired_mocap, :2] = self._desired
        return super().render()

    @staticmethod
    def box_xy_slices(num_boxes: int) -> list[tuple[int, int]]:
        """Observation slices holding each box's (x, y)."""
        return [(4 + 4 * i, 6 + 4 * i) for i in range(num_boxes)]
