"""``vfp/TubesPlacement-v0``: two grippers lay two tubes in a bucket, in either order."""

from __future__ import annotations

import math
from typing import Any

import mujoco
import numpy as np

from vfp_envs.bimanual import GRIPPER_NAMES, BimanualEnv, add_tapered_wall
from vfp_envs.task import TaskSpec

#: Tube (capsule lying along its body's y axis): radius, half-length of the cylinder, mass.
TUBE_RADIUS, TUBE_HALF_LENGTH, TUBE_MASS = 0.012, 0.04, 0.05
#: Names of the tubes (and their colours), in observation order.
TUBE_NAMES = ("blue", "red")
_TUBE_COLOURS = ((0.2, 0.35, 0.85, 1.0), (0.85, 0.2, 0.2, 1.0))
#: Fixed bucket (static, so its walls make no contacts with the table): axis x-y, wall centre
#: radius at the base and the rim, height, metres.
BUCKET_XY, BUCKET_R_BOTTOM, BUCKET_R_TOP, BUCKET_HEIGHT = (0.5, 0.0), 0.08, 0.09, 0.05
#: Start ranges ((x_min, x_max), (y_min, y_max)) of the blue and the red tube; yaw +-0.15 rad.
TUBE_STARTS = (((0.42, 0.58), (-0.23, -0.18)), ((0.42, 0.58), (0.18, 0.23)))
TUBE_YAW = 0.15
#: A tube whose centre is this high is lifted (decides the mode): above a tube standing on end.
LIFT_HEIGHT = 0.06
#: In the bucket: centre within this distance of the axis and below the rim, metres, and
#: lying (axis within this angle of the horizontal, degrees).
INSIDE_RADIUS, LYING_DEG = BUCKET_R_BOTTOM - 0.004, 20.0
_LYING_SIN = math.sin(math.radians(LYING_DEG))
#: Resting: both tubes slower than this, m/s; open: both grippers' half-opening at least this.
REST_SPEED, OPEN_MIN = 0.02, 0.055

NUM_MODES = 4
MODE_NAMES = tuple(
    f"{TUBE_NAMES[first]} first, {GRIPPER_NAMES[g]} hand" for first in range(2) for g in range(2)
)

#: Colour of the bucket (RGBA).
_BUCKET_COLOUR = (0.55, 0.55, 0.5, 1.0)
#: Friction of the tubes and the bucket (sliding, torsional, rolling).
_FRICTION = (1.0, 0.005, 0.0001)


def add_tubes(spec: mujoco.MjSpec) -> None:
    """Add the fixed bucket (a ``bucket_bottom`` disc and a tapered wall of 24 boxes, see
    :func:`vfp_envs.bimanual.add_tapered_wall`) and the two tubes (per name of ``TUBE_NAMES``
    a free body, free joint and capsule geom of that name; resets place them) to ``spec``'s
    world."""
    world = spec.worldbody
    bucket = world.add_body(name="bucket", pos=[BUCKET_XY[0], BUCKET_XY[1], 0])
    bucket.add_geom(
        name="bucket_bottom",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        pos=[0, 0, 0.0015],
        size=[BUCKET_R_BOTTOM, 0.0015, 0],
        friction=list(_FRICTION),
        rgba=list(_BUCKET_COLOUR),
    )
    add_tapered_wall(
        bucket, "bucket", BUCKET_R_BOTTOM, BUCKET_R_TOP, BUCKET_HEIGHT, 0.004, 24, 0.2,
        _BUCKET_COLOUR,
    )  # fmt: skip
    for name, rgba in zip(TUBE_NAMES, _TUBE_COLOURS, strict=True):
        tube = world.add_body(name=name, pos=[0.5, 0, TUBE_RADIUS])
        tube.add_freejoint(name=name)
        tube.add_geom(
            name=name,
            type=mujoco.mjtGeom.mjGEOM_CAPSULE,
            fromto=[0, -TUBE_HALF_LENGTH, 0, 0, TUBE_HALF_LENGTH, 0],
            size=[TUBE_RADIUS, 0, 0],
            mass=TUBE_MASS,
            friction=list(_FRICTION),
            rgba=list(rgba),
        )


class TubesPlacementEnv(BimanualEnv):
    """Lay two tubes in a bucket with two grippers, in either order and hand assignment.

    ## Description
    The two-gripper rig of ``vfp/CupsNesting-v0`` (see :class:`vfp_envs.bimanual.BimanualEnv`),
    two tubes (capsules of radius 0.012 m and 0.104 m length, 0.05 kg, friction 1.0) lying on
    the table along y, and a fixed bucket (wall radius 0.08 m at the base to 0.09 m at the
    rim, 0.05 m tall) at (0.5, 0). Grasping is by contact and friction only. Start: grippers
    at their homes, open; blue tube x in [0.42, 0.58], y in [-0.23, -0.18], red tube x in
    [0.42, 0.58], y in [0.18, 0.23], yaw +-0.15 rad, drawn from ``np_random``.

    ## Action space
    `Box((8,), float32)`, the same as ``vfp/CupsNesting-v0``: per gripper (left, right)
    ``[dx, dy, dz, grip]``, |d| <= 0.005 m, grip in [-1, 1] (+1 closes at 0.007 m per step).
    Out-of-range values are clipped; a wrong shape or NaN/inf raises ``ValueError`` with the
    simulator untouched.

    ## Observation space
    `Box((45,), float32)` (`Box((30,), float32)`, rows 0-29, with ``relative_obs=False``):

    | index    | observation                              | unit |
    |----------|------------------------------------------|------|
    | 0-7      | left desired xyz, hand xyz, desired / actual finger half-opening | m |
    | 8-15     | the same for the right gripper           | m    |
    | 16-18    | blue tube centre x, y, z                 | m    |
    | 19-22    | blue tube quaternion w, x, y, z (axis = body y) | - |
    | 23-25    | red tube centre x, y, z                  | m    |
    | 26-29    | red tube quaternion w, x, y, z           | -    |
    | 30-32    | tanh((blue tube - left hand) / 0.02), x, y, z | - |
    | 33-35    | tanh((red tube - left hand) / 0.02)      | -    |
    | 36-41    | the same for the right hand              | -    |
    | 42-44    | tanh((blue tube - red tube) / 0.02)      | -    |

    ## Rewards and success
    Reward is 1.0 on the step that succeeds, 0 otherwise. The episode terminates with
    ``info["is_success"] = True`` when both tubes lie in the bucket - centre within 0.076 m of
    its axis and below its rim, axis within 20 deg of the horizontal - slower than 0.02 m/s,
    and both grippers are open (half-opening >= 0.055 m). Registered with
    ``max_episode_steps=900``. ``info["tubes_in_bucket"]`` counts the tubes inside (lying,
    at any speed).

    ## Modes
    ``info["mode"]`` is -1 until a tube's centre first rises 0.06 m above the table, then
    ``2 * tube + gripper``: the tube lifted first (0 blue / 1 red) and the gripper nearest to
    it in x-y (0 left / 1 right). ``mode_names[i]`` reads e.g. ``"red first, left hand"``.

    ## Reset options
    ``tube_poses`` (``[[x, y, z, qw, qx, qy, qz]] * 2``), ``gripper_positions``
    (``[[x, y, z]] * 2``), ``finger_openings`` (``[left, right]``), as in CupsNesting.

    ## Arguments
    ``render_mode`` (``None`` / ``"rgb_array"``), ``width``, ``height``, ``camera``
    (``"side"`` / ``"top"``), ``relative_obs`` (default ``True``: rows 30-44), ``action_noise``
    / ``noise_hold`` (DART-style perturbations of the hands' position deltas, for recording
    demonstrations: ``vfp demos generate`` uses 2 mm; see :class:`vfp_envs.bimanual.BimanualEnv`).

    ## Version history
    - v0: initial release.
    """

    num_modes = NUM_MODES
    mode_names = MODE_NAMES
    task_spec = TaskSpec(
        expert="demos.experts.bimanual:TubesPlacementExpert",
        dataset_name="tubes-placement",
        demo_env_kwargs={"action_noise": 0.002},
    )
    object_names = TUBE_NAMES
    poses_option = "tube_poses"
    lift_height = LIFT_HEIGHT
    scene_name = "vfp_tubes_placement"

    add_objects = staticmethod(add_tubes)

    def _random_poses(self) -> np.ndarray:
        return self._upright_poses(TUBE_STARTS, (-TUBE_YAW, TUBE_YAW), TUBE_RADIUS)

    def _info(self, qpos: list[float]) -> dict[str, Any]:
        poses = self._pose_lists(qpos)
        self._update_mode(poses, qpos)
        # Plain floats: for two tubes, Python arithmetic costs a fraction of numpy's per-call
        # overhead, and gives the same IEEE results.
        in_bucket = 0
        for px, py, pz, w, x, y, z in poses:
            dx, dy = px - BUCKET_XY[0], py - BUCKET_XY[1]
            axis_z = 2.0 * (y * z + w * x)  # world z of the body y axis (the tube's axis)
            in_bucket += (
                math.sqrt(dx * dx + dy * dy) < INSIDE_RADIUS
                and pz < BUCKET_HEIGHT
                and abs(axis_z) < _LYING_SIN
            )
        success = bool(
            in_bucket == len(poses)
            and self.object_speeds().max() < REST_SPEED
            and self.finger_openings().min() >= OPEN_MIN
        )
        return {"is_success": success, "mode": self._mode, "tubes_in_bucket": in_bucket}
