"""Two-gripper rig shared by the bimanual tasks (CupsNesting, TubesPlacement).

Two parallel-jaw grippers without arms hang above a table: each hand body sits on x/y/z slide
joints with gravity compensation, its position tracks a *desired* position through position
actuators, and two fingers on slides pinch along the world x axis. Objects are held by contact
and friction only (no welds). The scene is composed with ``mujoco.MjSpec``: :func:`build_scene`
attaches one :func:`gripper_model` twice (as ``left_*`` and ``right_*``) and lets the task add its
objects.

Physics settings: ``solref 0.005 1`` and ``solimp 0.95 0.99 0.001`` everywhere, elliptic
cones, ``impratio 10``, ``implicitfast``, margin 0; box pads 24 x 8 x 60 mm with friction 1.5
and condim 4; finger actuators kp 500 with +-6 N force range (the grip force) and a finger
target ramped over 0.2 s; hand actuators kp 3000, +-60 N, joint damping 90; timestep 2 ms x 10
substeps (a 20 ms control step).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import mujoco
import numpy as np
from gymnasium import spaces

from vfp_envs.base import (
    MujocoTaskEnv,
    add_camera,
    add_position_actuator,
    add_top_light,
    table_scene,
)

#: Physics timestep (s) and physics steps per env step.
TIMESTEP, FRAME_SKIP = 0.002, 10
#: Largest change of a desired hand coordinate per step, metres (0.25 m/s).
MAX_DELTA = 0.005
#: Finger half-opening (inner pad face to the pinch centre) when fully open, metres.
OPEN_WIDTH = 0.07
#: Largest change of the desired finger half-opening per step (open <-> closed in 0.2 s).
FINGER_STEP = OPEN_WIDTH / 10
#: Desired hand positions are kept inside this box (x, y, z ranges), metres. The lower z
#: bound keeps the pad tips (0.03 m below the pinch centre) 3 mm above the table.
WORKSPACE = ((0.25, 0.75), (-0.35, 0.35), (0.033, 0.35))
#: Names of the two grippers, in observation and action order.
GRIPPER_NAMES = ("left", "right")
#: Start of each gripper's pinch centre (x, y, z), metres.
GRIPPER_HOMES = ((0.5, -0.25, 0.2), (0.5, 0.25, 0.2))
#: Observation entries per gripper: desired xyz, hand xyz, desired and actual half-opening.
GRIPPER_OBS = 8
#: Observation entries per free object: position xyz and quaternion (w, x, y, z).
OBJECT_OBS = 7
#: Relative entries appended after the objects (``relative_obs=True``): each object's position
#: minus each hand's (gripper-major, 3 each), then the first object's minus the second's, each
#: as ``tanh(difference / RELATIVE_SCALE)``: about linear within +-2 cm, where a grasp or a
#: release must be placed to a few millimetres, and saturating beyond (far away, only the
#: direction matters; the absolute positions are in the observation as well).
RELATIVE_OBS_PER_PAIR = 3
RELATIVE_SCALE = 0.02

#: Actuators of a gripper (named ``<gripper>_<actuator>``), in control order, and the entry of
#: its desired ``[x, y, z, half-opening]`` each tracks (both fingers track the half-opening).
GRIPPER_ACTUATORS = ("x", "y", "z", "finger_a", "finger_b")
_ACTUATOR_TARGETS = (0, 1, 2, 3, 3)
#: Palm colours (RGBA) of the two grippers.
GRIPPER_COLOURS = ((0.3, 0.45, 0.8, 1.0), (0.85, 0.55, 0.2, 1.0))
#: Friction (sliding, torsional, rolling) of the objects and the table.
OBJECT_FRICTION, TABLE_FRICTION = (0.3, 0.005, 0.0001), (1.0, 0.005, 0.0001)


def set_contact_defaults(spec: mujoco.MjSpec) -> None:
    """Make every geom created in ``spec`` from now on use the rig's contact settings: stiff
    soft-contact ``solref`` / ``solimp``, no margin, ``OBJECT_FRICTION``."""
    geom = spec.default.geom
    geom.solref[:] = (0.005, 1.0)
    geom.solimp[:3] = (0.95, 0.99, 0.001)
    geom.margin = 0.0
    geom.friction[:] = OBJECT_FRICTION


def gripper_model() -> mujoco.MjSpec:
    """One gripper without an arm: a gravity-compensated ``hand`` body on ``x``, ``y``, ``z``
    slides (the pinch centre) with a ``palm``, and two fingers ``finger_a`` / ``finger_b``
    whose pads (24 x 8 x 60 mm, friction 1.5) slide along -x / +x from the pinch centre up to
    ``OPEN_WIDTH``; the fingers do not collide with each other. Position actuators named like
    their joints: hand kp 3000 within +-60 N, fingers kp 500 within +-6 N (the grip force).
    Attach it with a prefix (``left_``) to name its parts."""
    spec = mujoco.MjSpec()
    set_contact_defaults(spec)
    pad = spec.add_default("pad", spec.default)
    pad.geom.type = mujoco.mjtGeom.mjGEOM_BOX
    pad.geom.size[:] = (0.004, 0.012, 0.03)
    pad.geom.friction[:] = (1.5, 0.02, 0.001)
    pad.geom.condim = 4
    pad.geom.mass = 0.02
    pad.geom.rgba[:] = (0.2, 0.2, 0.2, 1.0)
    hand = spec.worldbody.add_body(name="hand", gravcomp=1)
    for axis, direction in zip("xyz", np.eye(3), strict=True):
        hand.add_joint(name=axis, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=direction, damping=90)
    hand.add_geom(
        name="palm",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        pos=[0, 0, 0.04],
        size=[0.09, 0.015, 0.01],
        mass=0.56,
    )
    for finger, sign in (("a", -1.0), ("b", 1.0)):
        body = hand.add_body(name=f"finger_{finger}", gravcomp=1)
        body.add_joint(
            name=f"finger_{finger}",
            type=mujoco.mjtJoint.mjJNT_SLIDE,
            axis=[sign, 0, 0],
            range=[0, OPEN_WIDTH],
            damping=4,
        )
        body.add_geom(pad, name=f"pad_{finger}", pos=[sign * 0.004, 0, 0])
    spec.add_exclude(bodyname1="finger_a", bodyname2="finger_b")
    for joint in GRIPPER_ACTUATORS:
        kp, force = (500, 6) if joint.startswith("finger") else (3000, 60)
        add_position_actuator(spec, joint, kp=kp, forcerange=[-force, force])
    return spec


def quat_mul(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float, float]:
    """Hamilton product of two quaternions (w, x, y, z)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def add_tapered_wall(
    body: mujoco.MjsBody,
    name: str,
    r_bottom: float,
    r_top: float,
    height: float,
    thickness: float,
    segments: int,
    mass: float,
    rgba: tuple[float, ...],
) -> None:
    """Add to ``body`` a hollow, tapered ring wall (cups, buckets) standing on z = 0: geoms
    ``<name>_wall<k>``.

    ``segments`` boxes whose centre line runs from radius ``r_bottom`` at z = 0 to ``r_top``
    at the top, tilted outward; each is ~3 mm wider than its share of the top circumference so the
    wall has no gaps. ``mass`` is the whole wall's. Positions, orientations, sizes and masses
    are rounded to 6 decimals (micrometres), which is part of the geometry the tasks define."""
    taper = math.atan2(r_top - r_bottom, height)
    slant = math.hypot(r_top - r_bottom, height)
    r_mid = (r_bottom + r_top) / 2
    half_width = round(math.pi * r_top / segments + 0.0016, 6)
    tilt = (math.cos(taper / 2), 0.0, math.sin(taper / 2), 0.0)  # about the local y axis
    for k in range(segments):
        phi = 2 * math.pi * k / segments
        quat = quat_mul((math.cos(phi / 2), 0.0, 0.0, math.sin(phi / 2)), tilt)
        body.add_geom(
            name=f"{name}_wall{k}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=[round(v, 6) for v in (r_mid * math.cos(phi), r_mid * math.sin(phi), height / 2)],
            quat=[round(q, 6) for q in quat],
            size=[thickness / 2, half_width, round(slant / 2, 6)],
            mass=round(mass / segments, 6),
            rgba=list(rgba),
        )


def build_scene(model: str, add_objects: Callable[[mujoco.MjSpec], None]) -> mujoco.MjModel:
    """Compose and compile the rig: the table, two cameras (``top``, ``side``), the
    :func:`gripper_model` attached once per name of ``GRIPPER_NAMES`` (prefixed ``left_``,
    ``right_``), then the task's objects, which ``add_objects(spec)`` adds to the world."""
    spec = table_scene(model, TIMESTEP)
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10
    set_contact_defaults(spec)
    add_top_light(spec, 2.0)
    add_camera(spec, "top", (0.5, 0, 2.2), (1, 0, 0, 0, 1, 0), fovy=22)
    add_camera(spec, "side", (1.25, 0, 0.45), (0, 1, 0, -0.4, 0, 1), fovy=45)
    spec.worldbody.add_geom(
        name="table",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        pos=[0.5, 0, 0],
        size=[0.5, 0.5, 0.01],
        material="table",
        friction=list(TABLE_FRICTION),
    )
    gripper = gripper_model()
    for name, rgba in zip(GRIPPER_NAMES, GRIPPER_COLOURS, strict=True):
        # attach() takes the child's elements over, so every gripper gets its own copy.
        spec.attach(gripper.copy(), prefix=f"{name}_", frame=spec.worldbody.add_frame())
        spec.geom(f"{name}_palm").rgba = list(rgba)
    add_objects(spec)
    return spec.compile()


class BimanualEnv(MujocoTaskEnv):
    """Base of the bimanual tasks: two grippers, free objects, action and observation layout.

    Action (8, float32), per gripper in the order ``left``, ``right``:
    ``[dx, dy, dz, grip]`` - change of the desired pinch-centre position (metres, clipped to
    +-``MAX_DELTA``; the desired position is kept inside ``WORKSPACE``) and a finger command in
    [-1, 1]: the desired finger half-opening moves by ``-grip * FINGER_STEP`` per step inside
    [0, ``OPEN_WIDTH``] (+1 closes, -1 opens, fully in 10 steps). A closed finger target lies
    inside the grasped object, so the grip force sits at the actuator's 6 N limit.

    Observation: per gripper ``[desired x, y, z, hand x, y, z, desired half-opening, actual
    half-opening]`` (``GRIPPER_OBS`` = 8), then per object in ``object_names`` order
    ``[x, y, z, qw, qx, qy, qz]`` (``OBJECT_OBS`` = 7; the body frame's world pose); with
    ``relative_obs`` (default) then, per gripper and per object, ``tanh((object xyz - hand
    xyz) / 0.02)``, and ``tanh((first object xyz - second object xyz) / 0.02)`` (the same
    positions as differences, resolved finely within ~2 cm: a policy need not subtract two
    absolute coordinates to millimetres to see whether a hand is over its target).
    Subclasses give the objects (:meth:`add_objects`), the start distribution, success and
    modes.

    Args:
        render_mode: ``None`` or ``"rgb_array"`` (renderer created lazily).
        width, height: frame size in pixels.
        camera: ``"side"`` or ``"top"``.
        relative_obs: append the relative positions (see above); ``False`` gives the
            absolute positions only.
        action_noise, noise_hold: DART-style perturbations, for recording demonstrations
            only: every step's position deltas (not the grip commands) get a normal draw of
            std ``action_noise`` metres per axis (default 0: none, at most ``MAX_DELTA``)
            from ``np_random``, redrawn every ``noise_hold`` steps (default 1).
    """

    #: Free bodies whose poses are observed, in observation order; set by subclasses.
    object_names: tuple[str, ...] = ()
    noise_axes = (0, 1, 2, 4, 5, 6)  # both grippers' x, y, z deltas
    #: Name of the reset option that places the objects (``[n, 7]`` xyz + quaternion).
    poses_option: str = "object_poses"
    #: An object whose origin rises above this height is lifted; the first one lifted decides
    #: the mode (see :meth:`_update_mode`). Metres; set by subclasses.
    lift_height: float = 0.05

    #: Model name of the compiled scene; set by subclasses.
    scene_name: str = "vfp_bimanual"

    def __init__(
        self,
        render_mode: str | None = None,
        width: int = 480,
        height: int = 480,
        camera: str = "side",
        relative_obs: bool = True,
        action_noise: float = 0.0,
        noise_hold: int = 1,
    ) -> None:
        self.relative_obs = bool(relative_obs)
        self._setup_noise(action_noise, noise_hold, MAX_DELTA)
        model = build_scene(self.scene_name, self.add_objects)
        super().__init__(model, FRAME_SKIP, render_mode, width, height, camera)
        m = self.model
        n_obj = len(self.object_names)

        def qpos_of(joint: str) -> int:
            return int(m.joint(joint).qposadr[0])

        # Index arrays cached from the names: per gripper the qpos of its hand's x, y, z and of
        # its two fingers, and its actuators (``GRIPPER_ACTUATORS`` order); per object the qpos
        # of its free joint (position, quaternion) and its linear velocity in qvel.
        self._hand_qpos = np.array([[qpos_of(f"{g}_{a}") for a in "xyz"] for g in GRIPPER_NAMES])
        self._finger_qpos = np.array(
            [[qpos_of(f"{g}_finger_{f}") for f in "ab"] for g in GRIPPER_NAMES]
        )
        free = [m.joint(name) for name in self.object_names]
        self._obj_qpos = np.array([j.qposadr[0] + np.arange(7) for j in free]).reshape(n_obj, 7)
        self._obj_linvel = np.array([j.dofadr[0] + np.arange(3) for j in free]).reshape(n_obj, 3)
        n_rel = (2 * n_obj + (n_obj == 2)) * RELATIVE_OBS_PER_PAIR if self.relative_obs else 0
        one = [MAX_DELTA] * 3 + [1.0]
        self.action_space = spaces.Box(
            -np.array(one * 2, np.float32), np.array(one * 2, np.float32), dtype=np.float32
        )
        (x0, x1), (y0, y1), (z0, z1) = WORKSPACE
        margin = 0.1
        g_low = [x0, y0, z0, x0 - margin, y0 - margin, z0 - margin, 0.0, 0.0]
        g_high = [x1, y1, z1, x1 + margin, y1 + margin, z1 + margin, OPEN_WIDTH, OPEN_WIDTH]
        # Objects may be carried anywhere the hands reach, or dropped off the table.
        o_low = [x0 - 0.5, y0 - 0.5, -1.0, -1.0, -1.0, -1.0, -1.0]
        o_high = [x1 + 0.5, y1 + 0.5, 1.0, 1.0, 1.0, 1.0, 1.0]
        self.observation_space = spaces.Box(
            np.array(g_low * 2 + o_low * n_obj + [-1.0] * n_rel, np.float32),
            np.array(g_high * 2 + o_high * n_obj + [1.0] * n_rel, np.float32),
            dtype=np.float32,
        )
        # Per gripper: desired x, y, z, half-opening (Python floats: the step reads and writes
        # single values, which costs a fraction of numpy's per-call overhead).
        self._desired = [[0.0] * 4 for _ in GRIPPER_NAMES]
        # Per desired entry: the largest change per step, then the range it is kept in.
        limits = [MAX_DELTA] * 3 + [FINGER_STEP]
        self._action_bounds = [
            (d, lo, hi) for d, (lo, hi) in zip(limits, [*WORKSPACE, (0.0, OPEN_WIDTH)], strict=True)
        ]
        # The same indices as plain lists for the step, which reads qpos once as a list: every
        # actuator's (gripper, desired entry), and the first qpos index of every object.
        sources = {
            m.actuator(f"{gripper}_{name}").id: (g, target)
            for g, gripper in enumerate(GRIPPER_NAMES)
            for name, target in zip(GRIPPER_ACTUATORS, _ACTUATOR_TARGETS, strict=True)
        }
        if sorted(sources) != list(range(m.nu)):
            raise RuntimeError(f"{self.scene_name}: every actuator must be a gripper actuator")
        self._ctrl_sources = [sources[a] for a in range(m.nu)]
        self._hand_index = self._hand_qpos.tolist()
        self._finger_index = self._finger_qpos.tolist()
        self._obj_start = self._obj_qpos[:, 0].tolist()
        self._mode = -1

    # -- episode ----------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        poses = self._random_poses()
        n = len(self.object_names)
        given = self._option_array(options, self.poses_option, (n, 7), "xyz + quaternion each")
        grippers = self._option_array(options, "gripper_positions", (2, 3), "xyz per gripper")
        widths = self._option_array(options, "finger_openings", (2,), "half-opening, metres")
        self._reset_rig(grippers, poses if given is None else given, widths)
        self._mode = -1
        self._reset_noise()
        qpos = self._qpos.tolist()
        return self._get_obs(qpos), self._info(qpos)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self._advance(action)
        qpos = self._qpos.tolist()  # read once for the info and the observation
        info = self._info(qpos)
        success = info["is_success"]
        return self._get_obs(qpos), 1.0 if success else 0.0, success, False, info

    @staticmethod
    def add_objects(spec: mujoco.MjSpec) -> None:
        """Add the task's objects to ``spec``'s world: one body per name of ``object_names``
        with a free joint of the same name (and any fixed bodies)."""
        raise NotImplementedError

    def _random_poses(self) -> np.ndarray:
        """Start poses of the objects, ``[n, 7]``, drawn from ``np_random``."""
        raise NotImplementedError

    def _upright_poses(self, starts: tuple, yaw_range: tuple[float, float], z: float) -> np.ndarray:
        """One pose per ``((x_min, x_max), (y_min, y_max))`` of ``starts``: x, y and a yaw
        about the vertical uniform from ``np_random``, at height ``z``."""
        rng = self.np_random
        poses = np.zeros((len(starts), 7))
        for i, ((x0, x1), (y0, y1)) in enumerate(starts):
            yaw = rng.uniform(*yaw_range)
            poses[i, :3] = rng.uniform(x0, x1), rng.uniform(y0, y1), z
            poses[i, 3:] = math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)
        return poses

    def _info(self, qpos: list[float]) -> dict[str, Any]:
        """Step info: at least ``is_success`` (bool) and ``mode`` (int); ``qpos`` is the
        current ``data.qpos`` as a list."""
        raise NotImplementedError

    def _pose_lists(self, qpos: list[float]) -> list[list[float]]:
        """Every object's ``[x, y, z, qw, qx, qy, qz]`` from ``qpos`` (``data.qpos`` as a list)."""
        return [qpos[i : i + OBJECT_OBS] for i in self._obj_start]

    def _update_mode(self, poses: list[list[float]], qpos: list[float]) -> None:
        """Once an object is first lifted, set the mode ``2 * object + gripper``: the highest
        lifted object (the first of equals) and the gripper nearest to it in x-y (the one
        carrying it). ``poses`` as :meth:`_pose_lists` gives them, ``qpos`` as a list."""
        if self._mode >= 0:
            return
        lifted = [i for i, pose in enumerate(poses) if pose[2] > self.lift_height]
        if lifted:
            obj = max(lifted, key=lambda i: poses[i][2])
            ox, oy = poses[obj][:2]
            dist = [math.hypot(qpos[ix] - ox, qpos[iy] - oy) for ix, iy, _ in self._hand_index]
            self._mode = 2 * obj + dist.index(min(dist))

    # -- state ------------------------------------------------------------------------------
    def _reset_rig(
        self, grippers: np.ndarray | None, object_poses: np.ndarray, widths: np.ndarray | None
    ) -> None:
        """Reset the simulator: grippers at ``grippers`` ([2, xyz], home when None) with
        half-openings ``widths`` ([2], open when None), objects at ``object_poses``
        ([n, 7] xyz + quaternion)."""
        self._reset_simulation()
        qpos = self.data.qpos
        grippers = np.asarray(GRIPPER_HOMES) if grippers is None else grippers
        widths = np.full(2, OPEN_WIDTH) if widths is None else widths
        for g in range(2):
            qpos[self._hand_qpos[g]] = grippers[g]
            qpos[self._finger_qpos[g]] = widths[g]
            self._desired[g] = [*map(float, grippers[g]), float(widths[g])]
        for index, pose in zip(self._obj_qpos, object_poses, strict=True):
            quat = np.asarray(pose[3:], dtype=np.float64)
            qpos[index[:3]] = pose[:3]
            qpos[index[3:]] = quat / np.linalg.norm(quat)
        self._write_ctrl()
        mujoco.mj_forward(self.model, self.data)

    def _write_ctrl(self) -> None:
        desired = self._desired
        self._ctrl[:] = [desired[g][j] for g, j in self._ctrl_sources]

    @staticmethod
    def _option_array(
        options: dict[str, Any] | None, key: str, shape: tuple[int, ...], meaning: str
    ) -> np.ndarray | None:
        """``options[key]`` as a finite float array of ``shape``, None if absent, else
        ``ValueError`` naming the expected layout."""
        if not options or options.get(key) is None:
            return None
        value = np.asarray(options[key], dtype=np.float64)
        if value.shape != shape or not np.all(np.isfinite(value)):
            raise ValueError(
                f"options[{key!r}] must be a finite array of shape {shape} ({meaning}); "
                f"got shape {value.shape}"
            )
        return value

    def _advance(self, action: Any) -> None:
        """Validate ``action`` (``ValueError``, state untouched), add the DART perturbation (if
        any), move the desired positions and finger openings, simulate one env step."""
        values = self._validate_action(self._perturb(action))
        # In Python floats (numpy's float64 results, without its per-call overhead on 8 values):
        # per gripper x, y, z, then the finger command, +1 closing (the opening shrinks).
        # Unrolled: a loop over the 8 entries costs more than the rest of this method.
        (mx, x0, x1), (my, y0, y1), (mz, z0, z1), (mf, f0, f1) = self._action_bounds
        for g, d in enumerate(self._desired):
            dx, dy, dz, grip = values[4 * g : 4 * g + 4]
            d[0] = min(max(d[0] + min(max(dx, -mx), mx), x0), x1)
            d[1] = min(max(d[1] + min(max(dy, -my), my), y0), y1)
            d[2] = min(max(d[2] + min(max(dz, -mz), mz), z0), z1)
            d[3] = min(max(d[3] + min(max(-grip * FINGER_STEP, -mf), mf), f0), f1)
        self._write_ctrl()
        self._simulate_checked()

    def object_poses(self) -> np.ndarray:
        """World pose of every object, ``[n, (x, y, z, qw, qx, qy, qz)]`` (a copy)."""
        return self._qpos[self._obj_qpos]

    def object_speeds(self) -> np.ndarray:
        """Linear speed of every object, m/s."""
        return np.array([math.hypot(*v) for v in self.data.qvel[self._obj_linvel].tolist()])

    def hand_positions(self) -> np.ndarray:
        """Actual pinch-centre position of each gripper, ``[2, xyz]`` (a copy)."""
        return self._qpos[self._hand_qpos]

    def finger_openings(self) -> np.ndarray:
        """Actual finger half-opening of each gripper (mean of its two fingers), metres."""
        fingers = self._qpos[self._finger_qpos]
        return (fingers[:, 0] + fingers[:, 1]) / 2  # the mean, without np.mean's overhead

    def _get_obs(self, qpos: list[float] | None = None) -> np.ndarray:
        # Assembled from Python floats, which costs a fraction of numpy's per-call overhead and
        # gives the same float64 arithmetic; the array rounds each value to float32 once.
        q = self._qpos.tolist() if qpos is None else qpos
        values, hands = [], []
        for d, (x, y, z), (f0, f1) in zip(
            self._desired, self._hand_index, self._finger_index, strict=True
        ):
            hand = (q[x], q[y], q[z])
            hands.append(hand)
            values += (d[0], d[1], d[2], *hand, d[3], (q[f0] + q[f1]) / 2)
        poses = self._pose_lists(q)
        for pose in poses:
            values += pose
        if self.relative_obs:
            # object - hand for every (gripper, object), gripper-major, then object 0 - object 1
            pairs = [(p, h) for h in hands for p in poses]
            if len(poses) == 2:
                pairs.append((poses[0], poses[1]))
            # math.tanh, not numpy's SIMD tanh: the two differ in the last bit of a float64
            # now and then, never in the float32 the observation keeps (checked on 2 million
            # draws), and math's costs no array round trip.
            tanh, scale = math.tanh, RELATIVE_SCALE
            for p, h in pairs:
                values += (
                    tanh((p[0] - h[0]) / scale),
                    tanh((p[1] - h[1]) / scale),
                    tanh((p[2] - h[2]) / scale),
                )
        return np.array(values, dtype=np.float32)
