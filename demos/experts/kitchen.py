"""Scripted experts of ``vfp/Kitchen-v0``, ``-v1`` and ``-v2``: Cartesian control of the
Franka hand through the arm Jacobian, one primitive per task, joint-space transits between
tasks; joint-velocity or joint-position actions."""

from __future__ import annotations

import functools
from collections.abc import Iterator, Sequence

import mujoco
import numpy as np

from demos.experts.base import ScriptedExpert
from vfp_envs.kitchen import (
    JOINT_LIMITS,
    SUCCESS_TASKS,
    TASKS,
    check_action_type,
    check_obs_type,
    kitchen_model_path,
)

# --- controller ---------------------------------------------------------------------------------
#: Largest joint displacement one action can command: clip(2 a) * dt = 0.16 rad.
STEP_RAD = 0.16
#: Tracking gain: the position servos cover about half a commanded displacement per step.
TRACK_GAIN = 2.0
#: Damped least squares: damping, per-step error clips (m, rad), null-space pull gain.
DLS_DAMPING = 0.03
MAX_POS_STEP = 0.03
MAX_ROT_STEP = 0.15
NULL_GAIN = 0.05
#: Posture the null space pulls toward (joint 2 well off its lower limit at -1.76).
Q_REST = np.array([0.0, -1.2, 1.8, -2.3, 0.3, 1.2, 1.6])
#: Arm joint bounds: the tighter of the MJCF ranges and FrankaKitchen's ``franka_config.xml``
#: (which clips ctrl: joint 4 <= 0, joint 6 >= 0), with a margin before a joint is dropped.
CONFIG_BOUNDS = np.array(
    [[-2.9, 2.9], [-1.8, 1.8], [-2.9, 2.9], [-3.1, 0.0], [-2.9, 2.9], [0.0, 3.8], [-2.9, 2.9]]
)
LIMIT_MARGIN = 0.03
#: Joint-space transits: largest step per action (rad) and arrival tolerance.
TRANSIT_STEP = 0.12
TRANSIT_TOL = 0.03
#: Gripper commands for action indices 7, 8.
OPEN, CLOSE = 1.0, -1.0

#: Hand orientation with the gripper pointing along world +y and the fingers spread along world
#: x (columns: the ``end_effector`` site's axes in world coordinates; its z axis points out of
#: the hand).
R_FORWARD = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])


def rot(axis: str, angle: float) -> np.ndarray:
    """Rotation matrix about a world axis ``"x"``, ``"y"`` or ``"z"``."""
    c, s = np.cos(angle), np.sin(angle)
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    r = np.eye(3)
    r[i, i] = r[j, j] = c
    r[i, j], r[j, i] = -s, s
    return r


#: Hand orientations per primitive.
R_KETTLE = rot("y", -np.pi / 2) @ R_FORWARD  # rolled: fingers spread vertically
# --- the primitives' waypoints, all in one place ------------------------------------------------
# Offsets are metres in world axes relative to the task's site (``site``); the pads sit 2-4.5 cm
# ahead of the hand site, so a grasp puts the site 3 cm in front (-y) of a handle. ``speed`` is
# metres per step of a scripted motion, ``close_steps`` the steps the fingers get to close.
PRIMITIVES: dict[str, dict] = {
    "microwave": {
        "site": "microhandle_site",
        "joint": "microwave",
        "pregrasp": (0.0, -0.12, 0.0),  # open hand 12 cm in front of the vertical handle
        "grasp": (0.0, -0.025, 0.0),
        "close_steps": 7,
        "lead": -0.08,  # the hand target runs 0.12 rad ahead of the door on its arc
        "yaw_gain": -0.5,  # hand yaw = yaw_gain * (door angle + lead); +0.5 loses the handle
        "done": -0.85,  # door angle to stop at (goal -0.75)
        "retreat": (0.0, -0.10, 0.0),
    },
    "kettle": {
        "site": "kettle_site",
        "pregrasp": (0.0, -0.12, 0.0),  # rolled hand in front of the handle (a bar along x)
        "grasp": (0.0, -0.03, 0.0),
        "approach_speed": 0.015,  # a fast approach shoves the kettle
        "close_steps": 8,
        "lift": 0.10,  # 6 cm lets the kettle yaw and land short
        "carry": (0.04, 0.40, 0.0),  # kettle body from its start to the goal (-0.23, 0.75)
        "speed": 0.03,
        "place": 0.005,  # lower to this height above the start height before opening
        "retreat": (0.0, -0.12, 0.02),
    },
    "light switch": {
        "site": "light_site",
        "pregrasp": (0.06, -0.13, 0.0),  # closed hand 6 cm right of the lever, backed off
        "start": (0.06, -0.03, 0.0),
        "push": (-1.0, 0.0, 0.0),  # direction; the target leads the hand by ``lead``
        "lead": 0.05,
        "done": -0.65,  # light_switch joint (goal -0.69)
        "retreat": (0.0, -0.10, 0.0),
    },
    "slide cabinet": {
        "site": "slide_site",
        "pregrasp": (-0.07, -0.13, 0.0),  # closed hand 7 cm left of the handle, backed off
        "start": (-0.07, -0.03, 0.0),
        "push": (1.0, 0.0, 0.0),
        "lead": 0.05,
        "done": 0.40,  # slide_cabinet joint (goal 0.37)
        "retreat": (0.0, -0.10, 0.0),
    },
    "hinge cabinet": {
        "site": "hinge_site2",
        "joint": "right_hinge_cabinet",
        "pregrasp": (0.0, -0.12, 0.0),
        "grasp": (0.0, -0.015, 0.0),  # deep: the pull along the fingers relies on the grip
        "close_steps": 7,
        "lead": 0.12,
        "yaw_gain": 0.8,  # the hand turns with the door, a little less (1.0 slips off)
        "done": 1.25,  # door angle (goal 1.45, completed above 1.15; the arm stalls ~1.3)
        "retreat": (0.0, -0.15, 0.0),  # along the open door's outward normal
    },
    "bottom burner": {
        "site": "knob2_site",
        "joint": "knob_Joint_2",
        "pregrasp": (0.0, -0.12, 0.0),
        "grasp": (0.0, -0.025, 0.0),  # 2.5 cm short of the knob site
        # Hand pitched 0.25 rad about world x (pointing slightly down at the knob): with a level
        # hand joint 6 sits at its upper limit (2.11) and the hand drifts 2-4 cm toward -x on
        # the approach (8/50 perturbed starts missed the knob); pitched, joint 6 stays near
        # 1.98 at the grasp and the pre-grasp is reached within 1 cm. Approach and grasp only:
        # the twist levels the hand (a pitched twist swings it into the light lever: 29/40
        # random orders instead of 39/40).
        "pitch": -0.25,
        "approach_speed": 0.015,
        "pregrasp_tol": 0.01,
        "close_steps": 7,
        "twist_speed": 0.1,  # rad per step about world +y
        "twist_max": 1.35,
        "done": -1.03,  # knob angle: 0.15 past the goal -0.88
        "retreat": (0.0, -0.10, 0.0),
    },
    "top burner": {
        "site": "knob4_site",
        "joint": "knob_Joint_4",
        "pregrasp": (0.0, -0.12, 0.0),
        "grasp": (0.0, -0.025, 0.0),
        "approach_speed": 0.015,
        "pregrasp_tol": 0.02,
        "close_steps": 7,
        "twist_speed": 0.1,
        "twist_max": 1.35,
        "done": -1.07,  # goal -0.92
        "retreat": (0.0, -0.10, 0.0),
    },
}
#: Via point (world, m) for moves that must pass below the open right hinge door.
VIA_BELOW_DOOR = (0.0, 0.25, 2.30)
#: Uniform per-episode jitter of the pre-grasp points (m): demos of one order differ.
PREGRASP_JITTER = 0.008
#: Step budgets of one motion phase (bounded loops: a joint at its limit leaves mm errors).
PHASE_STEPS = 45
TASK_STEPS = 100

#: obs index of an object joint: obs[18:39] = qpos[9:30].
OBS_QPOS0 = 18


@functools.lru_cache(maxsize=1)
def _kitchen_model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(kitchen_model_path()))


class KitchenArm:
    """The expert's own kinematic copy of the kitchen (its own ``MjData`` of the same model),
    set from each observation: site poses, the hand Jacobian, gravity torques.

    Nothing is read from the env's simulator; the observation carries every joint position.
    """

    def __init__(self, obs_type: str = "full") -> None:
        # Where the object joints start in the observation (obs[:9] is the robot's qpos).
        self.qpos0 = OBS_QPOS0 if check_obs_type(obs_type) == "full" else 9
        self.model = _kitchen_model()
        self.data = mujoco.MjData(self.model)
        self.site = self.model.site("end_effector").id
        self.kp = self.model.actuator_gainprm[:7, 0].copy()
        rng = self.model.jnt_range[:7]
        self.lo = np.maximum(rng[:, 0], CONFIG_BOUNDS[:, 0]) + LIMIT_MARGIN
        self.hi = np.minimum(rng[:, 1], CONFIG_BOUNDS[:, 1]) - LIMIT_MARGIN
        self._jac = np.zeros((6, self.model.nv))
        self._bias = np.zeros(self.model.nv)
        self.q = np.zeros(7)

    def observe(self, obs: np.ndarray) -> None:
        d = self.data
        d.qpos[:9] = obs[:9]
        d.qpos[9:] = obs[self.qpos0 : self.qpos0 + self.model.nq - 9]
        self._update()

    def _update(self) -> None:
        m, d = self.model, self.data
        d.qvel[:] = 0.0
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_comVel(m, d)
        mujoco.mj_rne(m, d, 0, self._bias)  # qvel = 0: gravity only
        self.q = d.qpos[:7].copy()

    # -- geometry ---------------------------------------------------------------------------
    def hand(self) -> tuple[np.ndarray, np.ndarray]:
        return self.data.site_xpos[self.site].copy(), self.data.site_xmat[self.site].reshape(3, 3)

    def site_pos(self, name: str) -> np.ndarray:
        return self.data.site(name).xpos.copy()

    def joint_q(self, name: str) -> float:
        return float(self.data.qpos[self.model.joint(name).qposadr[0]])

    def joint_anchor(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        j = self.model.joint(name).id
        return self.data.xanchor[j].copy(), self.data.xaxis[j].copy()

    # -- control ----------------------------------------------------------------------------
    def cartesian_dq(self, p_goal: np.ndarray, r_goal: np.ndarray) -> np.ndarray:
        """Joint displacement toward the hand pose (damped least squares, limits, null space)."""
        p, r = self.hand()
        e = np.concatenate(
            [_clip_norm(p_goal - p, MAX_POS_STEP), _clip_norm(_rotvec(r_goal @ r.T), MAX_ROT_STEP)]
        )
        mujoco.mj_jacSite(self.model, self.data, self._jac[:3], self._jac[3:], self.site)
        jac = self._jac[:, :7]
        active = np.ones(7, dtype=bool)
        pull = NULL_GAIN * (Q_REST - self.q)
        dq = np.zeros(7)
        for _ in range(7):
            ja = jac[:, active]
            pinv = ja.T @ np.linalg.inv(ja @ ja.T + DLS_DAMPING**2 * np.eye(6))
            # The null-space projector uses the exact pseudo-inverse: a damped one leaks the
            # posture pull into the hand motion (a 1-2 cm standing error near joint limits).
            null = np.eye(active.sum()) - np.linalg.pinv(ja, rcond=1e-3) @ ja
            dqa = pinv @ e + null @ pull[active]
            dq = np.zeros(7)
            dq[active] = dqa
            over = ((self.q + dq < self.lo) & (dq < 0)) | ((self.q + dq > self.hi) & (dq > 0))
            if not over.any():
                break
            active &= ~over
            if not active.any():
                return np.zeros(7)
        return dq

    def command(self, dq: np.ndarray, grip: float) -> np.ndarray:
        """Action for a joint displacement ``dq`` from the observed posture.

        The env sets ``ctrl = observed qpos + clip(2 a) dt``: the displacement is relative to
        the observation the expert used, and ``qfrc_bias / kp`` cancels the servos' sag.
        """
        a = np.empty(9, dtype=np.float32)
        a[:7] = np.clip((TRACK_GAIN * dq + self._bias[:7] / self.kp) / STEP_RAD, -1.0, 1.0)
        a[7:] = grip
        return a

    def solve_ik(self, q_seed: np.ndarray, p_goal: np.ndarray, r_goal: np.ndarray) -> np.ndarray:
        """Joint posture for a hand pose (kinematic iterations of :meth:`cartesian_dq` from
        ``q_seed``); the observed state is restored afterwards."""
        saved = self.data.qpos.copy()
        self.data.qpos[:7] = q_seed
        self._update()
        for _ in range(150):
            dq = self.cartesian_dq(p_goal, r_goal)
            self.data.qpos[:7] = np.clip(
                self.q + dq, self.lo - LIMIT_MARGIN, self.hi + LIMIT_MARGIN
            )
            self._update()
            if np.abs(dq).max() < 1e-4:
                break
        q = self.q.copy()
        self.data.qpos[:] = saved
        self._update()
        return q


def _hand_rot(name: str) -> np.ndarray:
    """Hand orientation of a task's pre-grasp and grasp (``pitch``: about world x)."""
    if name == "kettle":
        return R_KETTLE
    return rot("x", PRIMITIVES[name].get("pitch", 0.0)) @ R_FORWARD


def _clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v if n <= limit else v * (limit / n)


def _rotvec(r: np.ndarray) -> np.ndarray:
    quat, vel = np.zeros(4), np.zeros(3)
    mujoco.mju_mat2Quat(quat, r.reshape(-1))
    mujoco.mju_quat2Vel(vel, quat, 1.0)
    return vel


def _rotate_about(point: np.ndarray, anchor: np.ndarray, axis: np.ndarray, angle: float):
    """``point`` rotated by ``angle`` about the line through ``anchor`` along ``axis``."""
    v = point - anchor
    k = axis / np.linalg.norm(axis)
    c, s = np.cos(angle), np.sin(angle)
    return anchor + v * c + np.cross(k, v) * s + k * np.dot(k, v) * (1 - c)


class KitchenExpert(ScriptedExpert):
    """Completes four (or ``num_tasks``) kitchen tasks in a chosen order.

    The mode is the first task; the other tasks are drawn at random (distinct) from ``rng``,
    or the whole sequence is given as ``order`` (task names or indices in ``TASKS``). Control:
    each step the expert sets its own kinematic copy of the kitchen (:class:`KitchenArm`) to
    the observed joints, computes a joint displacement - damped least squares on the hand
    Jacobian toward the current waypoint, or a bounded joint-space step during transits - and
    turns it into the env's joint-velocity action with gravity compensation. Between tasks the
    arm moves in joint space to the task's pre-grasp posture (inverse kinematics from the start
    posture), which keeps the wrist from winding up. Waypoints: :data:`PRIMITIVES`.
    Demos of one order differ by the env's observation noise and by the pre-grasp jitter.

    ``action_type`` is the env's action mode: ``"joint_velocity"`` (``vfp/Kitchen-v0``), or
    ``"joint_position"``, where the action is the joint target the expert steers to this step,
    the servo setpoint its velocity command would produce (``observed q + 0.16 a``, gravity
    compensation included; clipped to the joint limits) and the fingers' 0.04 (open) / 0
    (closed): the same control. ``obs_type`` is the env's observation mode (``"full"`` or
    ``"positions"``); the expert reads joint positions only, which both carry.
    """

    env_id = "vfp/Kitchen-v0"
    num_modes = len(TASKS)

    def __init__(
        self,
        order: Sequence[str | int] | None = None,
        num_tasks: int = SUCCESS_TASKS,
        action_type: str = "joint_velocity",
        obs_type: str = "full",
    ) -> None:
        super().__init__()
        self.action_type = check_action_type(action_type)
        self.fixed_order = None if order is None else tuple(_task_index(t) for t in order)
        if self.fixed_order is not None and len(set(self.fixed_order)) != len(self.fixed_order):
            raise ValueError(f"order {order!r} repeats a task; expected distinct tasks")
        self.num_tasks = int(num_tasks)
        self.arm = KitchenArm(obs_type)
        self.order: tuple[int, ...] = ()

    @property
    def mode_names(self) -> tuple[str, ...]:
        return TASKS

    def reset(self, obs: np.ndarray, rng: np.random.Generator, mode: int | None = None) -> int:
        if self.fixed_order is not None and mode is None:
            mode = self.fixed_order[0]
        return super().reset(obs, rng, mode)

    def _plan(self, obs: np.ndarray, rng: np.random.Generator) -> None:
        if self.fixed_order is not None and self.fixed_order[0] == self.mode:
            self.order = self.fixed_order
        else:
            self.order = self._draw_order(rng)
        self.arm.observe(obs)
        self.q_start = self.arm.q.copy()
        self.jitter = rng.uniform(-PREGRASP_JITTER, PREGRASP_JITTER, (len(self.order), 3))
        self.obs = obs
        self._script = self._run()

    def _draw_order(self, rng: np.random.Generator) -> tuple[int, ...]:
        """The episode's tasks after the first (``self.mode``): distinct, at random."""
        rest = [t for t in range(len(TASKS)) if t != self.mode]
        picks = rng.permutation(rest)[: self.num_tasks - 1]
        return (self.mode, *(int(t) for t in picks))

    def act(self, obs: np.ndarray) -> np.ndarray:
        self.obs = np.asarray(obs, dtype=np.float64)
        self.arm.observe(self.obs)
        action = next(self._script)
        if self.action_type == "joint_velocity":
            return action
        target = np.empty(9)
        target[:7] = self.obs[:7] + STEP_RAD * action[:7]
        target[7:] = np.where(action[7:] > 0, JOINT_LIMITS[7:, 1], JOINT_LIMITS[7:, 0])
        return np.clip(target, JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1]).astype(np.float32)

    # -- script -----------------------------------------------------------------------------
    def _run(self) -> Iterator[np.ndarray]:
        done: list[str] = []
        for k, task in enumerate(self.order):
            name = TASKS[task]
            yield from self._transit(name, done, self.jitter[k])
            yield from getattr(self, "_" + name.replace(" ", "_"))(PRIMITIVES[name])
            done.append(name)
        while True:  # all tasks done (the env terminates at its success count): hold still
            yield self.arm.command(np.zeros(7), OPEN)

    def _pregrasp_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        p = PRIMITIVES[name]
        pos = self.arm.site_pos(p["site"]) + p["pregrasp"]
        return pos, _hand_rot(name)

    def _transit(self, name: str, done: list[str], jitter: np.ndarray) -> Iterator[np.ndarray]:
        grip = CLOSE if name in ("light switch", "slide cabinet") else OPEN
        pos, r = self._pregrasp_pose(name)
        pos = pos + jitter
        if "hinge cabinet" in done and name in ("slide cabinet", "top burner", "light switch"):
            yield from self._reach(np.array(VIA_BELOW_DOOR), R_FORWARD, grip, tol=0.03)
        q_goal = self.arm.solve_ik(self.q_start, pos, r)
        for _ in range(PHASE_STEPS * 2):
            err = q_goal - self.arm.q
            if np.abs(err).max() < TRANSIT_TOL:
                break
            yield self.arm.command(np.clip(err, -TRANSIT_STEP, TRANSIT_STEP), grip)
        tol = PRIMITIVES[name].get("pregrasp_tol", 0.01)
        yield from self._reach(pos, r, grip, tol=tol, rot_tol=0.03, steps=PHASE_STEPS // 2)

    def _reach(
        self,
        pos: np.ndarray,
        r: np.ndarray,
        grip: float,
        tol: float = 0.01,
        rot_tol: float = 0.05,
        steps: int = PHASE_STEPS,
        speed: float | None = None,
    ) -> Iterator[np.ndarray]:
        """Move the hand to ``pos``/``r`` (optionally along a line at ``speed`` m/step)."""
        start, _ = self.arm.hand()
        dist = float(np.linalg.norm(pos - start))
        for t in range(steps):
            p, rm = self.arm.hand()
            if np.linalg.norm(pos - p) < tol and np.linalg.norm(_rotvec(r @ rm.T)) < rot_tol:
                return
            goal = pos
            if speed is not None and dist > 0:
                goal = start + (pos - start) * min(1.0, (t + 1) * speed / dist)
            yield self.arm.command(self.arm.cartesian_dq(goal, r), grip)

    def _hold(self, grip: float, steps: int) -> Iterator[np.ndarray]:
        p, r = self.arm.hand()
        r = r.copy()
        for _ in range(steps):
            yield self.arm.command(self.arm.cartesian_dq(p, r), grip)

    def _obj(self, joint: str) -> float:
        return self.arm.joint_q(joint)

    # -- primitives -------------------------------------------------------------------------
    def _grasp(self, p: dict, r: np.ndarray) -> Iterator[np.ndarray]:
        site = self.arm.site_pos(p["site"])
        speed = p.get("approach_speed")
        yield from self._reach(site + p["grasp"], r, OPEN, tol=0.005, speed=speed)
        yield from self._hold(CLOSE, p["close_steps"])

    def _door(self, p: dict) -> Iterator[np.ndarray]:
        """Grasp a door handle and follow the door's arc (microwave, hinge cabinet)."""
        yield from self._grasp(p, R_FORWARD)
        h0, _ = self.arm.hand()
        anchor, axis = self.arm.joint_anchor(p["joint"])
        theta0 = self._obj(p["joint"])
        sign = np.sign(p["done"])
        for _ in range(TASK_STEPS):
            theta = self._obj(p["joint"])
            if sign * theta > sign * p["done"]:
                break
            target = _rotate_about(h0, anchor, axis, theta + p["lead"] - theta0)
            r = rot("z", p["yaw_gain"] * (theta + p["lead"] - theta0)) @ R_FORWARD
            yield self.arm.command(self.arm.cartesian_dq(target, r), CLOSE)
        yield from self._hold(OPEN, 4)
        p_hand, r_hand = self.arm.hand()
        theta = self._obj(p["joint"]) - theta0
        back = rot("z", theta if p["yaw_gain"] > 0 else 0.0) @ np.asarray(p["retreat"])
        yield from self._reach(p_hand + back, r_hand.copy(), OPEN, tol=0.02, steps=15)

    _microwave = _door
    _hinge_cabinet = _door

    def _push(self, p: dict, joint: str) -> Iterator[np.ndarray]:
        """Closed hand beside a lever/handle, pushed along ``push`` (light, slide)."""
        site = self.arm.site_pos(p["site"])
        yield from self._reach(site + p["start"], R_FORWARD, CLOSE, tol=0.01)
        direction = np.asarray(p["push"])
        sign = np.sign(p["done"])
        for _ in range(TASK_STEPS):
            if sign * self._obj(joint) > sign * p["done"]:
                break
            hand, _ = self.arm.hand()
            target = hand + direction * p["lead"]
            target[1:] = (site + p["start"])[1:] if direction[0] else target[1:]
            yield self.arm.command(self.arm.cartesian_dq(target, R_FORWARD), CLOSE)
        hand, _ = self.arm.hand()
        yield from self._reach(hand + p["retreat"], R_FORWARD, CLOSE, tol=0.02, steps=15)

    def _light_switch(self, p: dict) -> Iterator[np.ndarray]:
        yield from self._push(p, "light_switch")

    def _slide_cabinet(self, p: dict) -> Iterator[np.ndarray]:
        yield from self._push(p, "slide_cabinet")

    def _burner(self, p: dict) -> Iterator[np.ndarray]:
        yield from self._grasp(p, rot("x", p.get("pitch", 0.0)) @ R_FORWARD)
        # The twist levels the hand again (a pitched hand's twist swings it into the light).
        r0 = R_FORWARD
        p_hand, _ = self.arm.hand()
        phi = 0.0
        for _ in range(TASK_STEPS):
            if self._obj(p["joint"]) < p["done"]:
                break
            phi = min(phi + p["twist_speed"], p["twist_max"])
            yield self.arm.command(self.arm.cartesian_dq(p_hand, rot("y", phi) @ r0), CLOSE)
        yield from self._hold(OPEN, 4)
        hand, r = self.arm.hand()
        yield from self._reach(hand + p["retreat"], r.copy(), OPEN, tol=0.02, steps=15)

    _bottom_burner = _burner
    _top_burner = _burner

    def _kettle(self, p: dict) -> Iterator[np.ndarray]:
        yield from self._grasp(p, R_KETTLE)
        hand, _ = self.arm.hand()
        up = hand + (0.0, 0.0, p["lift"])
        yield from self._reach(up, R_KETTLE, CLOSE, tol=0.01, steps=20)
        over = up + p["carry"]
        yield from self._reach(over, R_KETTLE, CLOSE, tol=0.01, speed=p["speed"])
        down = hand + p["carry"] + (0.0, 0.0, p["place"])
        yield from self._reach(down, R_KETTLE, CLOSE, tol=0.01, steps=25)
        yield from self._hold(OPEN, 6)
        hand, _ = self.arm.hand()
        yield from self._reach(hand + p["retreat"], R_KETTLE, OPEN, tol=0.02, steps=15)


class KitchenV1Expert(KitchenExpert):
    """:class:`KitchenExpert` for ``vfp/Kitchen-v1``: joint-position actions by default."""

    env_id = "vfp/Kitchen-v1"

    def __init__(
        self,
        order: Sequence[str | int] | None = None,
        num_tasks: int = SUCCESS_TASKS,
        action_type: str = "joint_position",
        obs_type: str = "full",
    ) -> None:
        super().__init__(order, num_tasks, action_type, obs_type)


#: The task sequences ``vfp/Kitchen-v2``'s demos are drawn from: two per first task, 14 in
#: all, among them the D4RL orders (microwave, kettle, bottom burner, light switch) and
#: (microwave, kettle, light switch, slide cabinet). The human Kitchen demonstrations
#: Diffusion Policy and VFP report on were recorded as named task sequences, not uniformly
#: random orders; random 4-of-7 orders (840 of them) leave 200 demos with about one demo per
#: sequence, too few for a policy to learn the later tasks from (docs/results/kitchen.md).
#: The sequences avoid the slide cabinet after the hinge door (the open door is in the way).
TASK_SEQUENCES: tuple[tuple[str, ...], ...] = (
    ("microwave", "kettle", "bottom burner", "light switch"),
    ("microwave", "kettle", "light switch", "slide cabinet"),
    ("kettle", "microwave", "light switch", "slide cabinet"),
    ("kettle", "bottom burner", "top burner", "slide cabinet"),
    ("light switch", "slide cabinet", "microwave", "kettle"),
    ("light switch", "top burner", "bottom burner", "hinge cabinet"),
    ("slide cabinet", "hinge cabinet", "microwave", "kettle"),
    ("slide cabinet", "top burner", "bottom burner", "light switch"),
    ("hinge cabinet", "microwave", "kettle", "top burner"),
    ("hinge cabinet", "kettle", "bottom burner", "top burner"),
    ("bottom burner", "top burner", "light switch", "slide cabinet"),
    ("bottom burner", "kettle", "microwave", "hinge cabinet"),
    ("top burner", "bottom burner", "light switch", "slide cabinet"),
    ("top burner", "microwave", "kettle", "hinge cabinet"),
)


class KitchenV2Expert(KitchenV1Expert):
    """:class:`KitchenV1Expert` for ``vfp/Kitchen-v2``: each demo follows one of
    :data:`TASK_SEQUENCES` (of the two that start with the episode's mode, one at random)
    instead of a random order. ``order`` still fixes the whole sequence when given."""

    env_id = "vfp/Kitchen-v2"

    def _draw_order(self, rng: np.random.Generator) -> tuple[int, ...]:
        options = [s for s in _SEQUENCE_INDICES if s[0] == self.mode]
        return options[int(rng.integers(len(options)))]


def _task_index(task: str | int) -> int:
    if isinstance(task, int | np.integer) and 0 <= task < len(TASKS):
        return int(task)
    if task in TASKS:
        return TASKS.index(task)
    raise ValueError(f"unknown Kitchen task {task!r}; expected one of {list(TASKS)} (or 0..6)")


_SEQUENCE_INDICES = tuple(tuple(_task_index(t) for t in seq) for seq in TASK_SEQUENCES)
