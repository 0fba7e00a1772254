"""Scripted experts of the bimanual tasks: grippers carry objects one after another.

``vfp/CupsNesting-v0``: one gripper carries the chosen cup into the other.
``vfp/TubesPlacement-v0``: one gripper lays the chosen tube in the bucket, then the other
gripper lays the other tube beside it.
"""

from __future__ import annotations

import abc

import numpy as np

from demos.experts.base import ScriptedExpert
from vfp_envs import cups, tubes
from vfp_envs.bimanual import GRIPPER_HOMES, GRIPPER_OBS, OBJECT_OBS, OPEN_WIDTH

#: A waypoint is reached when the hand is this close to it (per axis), metres.
TOLERANCE = 0.003
#: Proportional gain of the hand: a step moves the desired position by this fraction of its
#: distance to the waypoint, capped at the episode's speed (so it slows down over the last
#: ~2 cm instead of stopping dead, and every step depends on where the waypoint is).
GAIN = 0.2
#: Closing ends once the desired half-opening is this small (10 steps from open); opening
#: ends once the desired half-opening is within this of ``OPEN_WIDTH`` and the fingers are
#: at least ``OPENED`` apart. Both are in the observation: no hidden step counter.
CLOSED_EPS = 1e-4
OPENED = 0.055
#: Per-episode speed range, metres per step (the norm of the step; the action limit is 0.005
#: per axis).
SPEED_RANGE = (0.0035, 0.0048)
#: Per-episode uniform offset of the grasp point from the object's centre (x, y), metres.
GRASP_JITTER = 0.002


class PickAndPlaceExpert(ScriptedExpert):
    """Base of the bimanual experts: a sequence of (gripper, object) pick-and-place tasks.

    Phases of the working gripper, per task: above the object at ``travel_z``, down to
    ``grasp_height`` above the object's origin, close, lift straight up from where the fingers
    closed, measure the object's offset in the hand, move so that the *object* (not the hand)
    lies above its place, descend to the release height, open, rise. The other gripper waits at
    its park point (home x-y at ``park_z``); a task starts once it is there. Waypoints are
    recomputed from the current observation, so the expert follows where the objects really are;
    the hand moves in a straight line at the episode's speed and slows down proportionally over
    the last ~2 cm of each leg (``GAIN``); closing and opening end on the observed finger
    opening, not on a step count. Noise per episode: the speed and a +-``GRASP_JITTER`` offset
    of each grasp point.
    """

    #: Pinch-centre height above the object's origin when grasping, metres.
    grasp_height: float
    #: Pinch-centre height while carrying, metres.
    travel_z: float
    #: Height at which an idle gripper waits, metres.
    park_z: float

    @abc.abstractmethod
    def _tasks(self) -> list[tuple[int, int]]:
        """(gripper, object) pairs in the order they are carried, for ``self.mode``."""

    @abc.abstractmethod
    def _place(self, obs: np.ndarray, task: int) -> tuple[np.ndarray, float]:
        """Where task ``task`` puts its object: (object origin x-y, its release height)."""

    def _plan(self, obs: np.ndarray, rng: np.random.Generator) -> None:
        self.tasks = self._tasks()
        self.speed = float(rng.uniform(*SPEED_RANGE))
        self.grasp_jitter = rng.uniform(-GRASP_JITTER, GRASP_JITTER, size=(len(self.tasks), 2))
        self.task, self.phase = 0, 0
        self.offset = np.zeros(3)  # object origin relative to the pinch centre, once grasped
        self.lift_xy: np.ndarray | None = None  # hand x-y where the fingers closed

    @staticmethod
    def _object(obs: np.ndarray, index: int) -> np.ndarray:
        base = 2 * GRIPPER_OBS + OBJECT_OBS * index
        return np.asarray(obs[base : base + 3], dtype=np.float64)

    def _park(self, gripper: int) -> np.ndarray:
        return np.array([*GRIPPER_HOMES[gripper][:2], self.park_z])

    def _waypoint(self, obs: np.ndarray) -> tuple[np.ndarray | None, float]:
        """(target pinch centre, grip command) of the current phase; None holds position."""
        obj = self._object(obs, self.tasks[self.task][1])
        grasp_xy = obj[:2] + self.grasp_jitter[self.task]
        # The lift goes straight up from where the fingers closed: the held object moves with
        # the hand (and may sit a few mm off-centre), so a waypoint recomputed from it would
        # move with the hand and never be reached.
        lift_xy = grasp_xy if self.lift_xy is None else self.lift_xy
        place_xy, release_z = self._place(obs, self.task)
        place_xy = place_xy - self.offset[:2]
        release_z -= self.offset[2]
        phases = (
            (np.array([*grasp_xy, self.travel_z]), -1.0),  # 0 above the object, open
            (np.array([*grasp_xy, obj[2] + self.grasp_height]), -1.0),  # 1 down
            (None, 1.0),  # 2 close
            (np.array([*lift_xy, self.travel_z]), 1.0),  # 3 lift
            (np.array([*place_xy, self.travel_z]), 1.0),  # 4 over the place
            (np.array([*place_xy, release_z]), 1.0),  # 5 down to the release height
            (None, -1.0),  # 6 open
            (np.array([*place_xy, self.travel_z]), -1.0),  # 7 rise
        )
        return phases[self.phase]

    def _gripper_delta(self, obs: np.ndarray, gripper: int, target: np.ndarray) -> np.ndarray:
        """Step of the desired position towards ``target``: ``GAIN`` times the distance,
        along the straight line, at most ``self.speed`` long."""
        desired = np.asarray(obs[GRIPPER_OBS * gripper : GRIPPER_OBS * gripper + 3])
        step = GAIN * (target - desired)
        norm = float(np.linalg.norm(step))
        return step * (self.speed / norm) if norm > self.speed else step

    @staticmethod
    def _hand(obs: np.ndarray, gripper: int) -> np.ndarray:
        base = GRIPPER_OBS * gripper + 3
        return np.asarray(obs[base : base + 3], dtype=np.float64)

    def act(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float64)
        action = np.zeros(8)
        action[[3, 7]] = -1.0  # the idle gripper stays open
        worker, obj = self.tasks[self.task]
        idle = 1 - worker
        action[4 * idle : 4 * idle + 3] = self._gripper_delta(obs, idle, self._park(idle))
        if self.phase == 0 and np.any(np.abs(self._hand(obs, idle) - self._park(idle)) > 0.01):
            return action.astype(np.float32)  # the idle gripper is still in the way
        target, grip = self._waypoint(obs)
        hand = self._hand(obs, worker)
        action[4 * worker + 3] = grip
        if target is None:  # fingers closing (phase 2) or opening (phase 6), hand still
            desired_open = obs[GRIPPER_OBS * worker + 6]
            actual_open = obs[GRIPPER_OBS * worker + 7]
            if self.phase == 2:
                done = desired_open <= CLOSED_EPS
            else:
                done = desired_open >= OPEN_WIDTH - CLOSED_EPS and actual_open >= OPENED
            if done:
                if self.phase == 2:
                    self.lift_xy = hand[:2].copy()
                self.phase += 1
            return action.astype(np.float32)
        if self.phase == 3 and hand[2] > target[2] - 0.05:
            self.offset = self._object(obs, obj) - hand  # measured once lifted
        action[4 * worker : 4 * worker + 3] = self._gripper_delta(obs, worker, target)
        if np.all(np.abs(target - hand) < TOLERANCE):
            if self.phase < 7:
                self.phase += 1
            elif self.task + 1 < len(self.tasks):  # next task; this gripper goes to its park
                self.task, self.phase, self.offset = self.task + 1, 0, np.zeros(3)
                self.lift_xy = None
        return action.astype(np.float32)


class CupsNestingExpert(PickAndPlaceExpert):
    """Carries the mode's top cup with the mode's gripper and drops it into the other cup:
    grasped on the outer wall 70 mm up, released with its base 10 mm below the lower rim."""

    env_id = "vfp/CupsNesting-v0"
    num_modes = cups.NUM_MODES
    grasp_height = 0.07
    travel_z = 0.21  # the carried cup's base clears the other rim by ~5 cm
    park_z = GRIPPER_HOMES[0][2]

    @property
    def mode_names(self) -> tuple[str, ...]:
        return cups.MODE_NAMES

    def _tasks(self) -> list[tuple[int, int]]:
        top_cup, gripper = divmod(self.mode, 2)
        return [(gripper, top_cup)]

    def _place(self, obs: np.ndarray, task: int) -> tuple[np.ndarray, float]:
        lower = self._object(obs, 1 - self.tasks[0][1])
        return lower[:2], lower[2] + cups.CUP_HEIGHT - 0.01


class TubesPlacementExpert(PickAndPlaceExpert):
    """The mode's gripper lays the mode's tube in the bucket, then the other gripper lays the
    other tube beside it: grasped with the finger tips 3 mm above the table, released 1 cm
    above the rim, the first at x - 0.03 and the second at x + 0.03 of the bucket's axis."""

    env_id = "vfp/TubesPlacement-v0"
    num_modes = tubes.NUM_MODES
    grasp_height = 0.033 - tubes.TUBE_RADIUS  # finger tips (0.03 below) 3 mm above the table
    travel_z = 0.14
    park_z = 0.3  # above a working gripper's palm (travel_z + 0.05)

    @property
    def mode_names(self) -> tuple[str, ...]:
        return tubes.MODE_NAMES

    def _tasks(self) -> list[tuple[int, int]]:
        first, gripper = divmod(self.mode, 2)
        return [(gripper, first), (1 - gripper, 1 - first)]

    def _place(self, obs: np.ndarray, task: int) -> tuple[np.ndarray, float]:
        x, y = tubes.BUCKET_XY
        xy = np.array([x + (0.03 if task else -0.03), y])
        return xy, tubes.BUCKET_HEIGHT + tubes.TUBE_RADIUS + 0.01
