"""``vfp/CupsNesting-v0``: two grippers nest one of two identical tapered cups in the other."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import mujoco
import numpy as np

from vfp_envs.bimanual import GRIPPER_NAMES, BimanualEnv, add_tapered_wall
from vfp_envs.task import TaskSpec

#: Cup geometry (metres): wall centre line from radius 0.03 at the base to 0.042 at the top
#: (~8 deg taper), 85 mm tall, 4 mm walls of 16 boxes, a 3 mm bottom disc; 0.12 kg.
CUP_R_BOTTOM, CUP_R_TOP, CUP_HEIGHT, CUP_WALL = 0.03, 0.042, 0.085, 0.004
CUP_SEGMENTS, CUP_MASS = 16, 0.12
#: Names of the cups (and their colours), in observation order.
CUP_NAMES = ("blue", "red")
_CUP_COLOURS = ((0.2, 0.35, 0.85, 1.0), (0.85, 0.2, 0.2, 1.0))
#: Start ranges ((x_min, x_max), (y_min, y_max)) of the blue and the red cup.
CUP_STARTS = (((0.42, 0.58), (-0.14, -0.06)), ((0.42, 0.58), (0.06, 0.14)))
#: A cup whose base is this high above the table is lifted (decides the mode), metres: above
#: any pose a cup can take on the table (a cup lying on its side has its base at ~0.035-0.045).
LIFT_HEIGHT = 0.05
#: The lower cup of a nest stands on the table: its base is below this height, metres.
ON_TABLE = 0.01
#: Nested: the upper cup's base lies within this horizontal distance of the lower cup's axis
#: and between these heights above the lower cup's base (a dropped cup rests at ~0.038).
NEST_XY_TOL, NEST_HEIGHT = 0.01, (0.025, 0.05)
#: Upright: a cup's axis is within this angle of the vertical, degrees.
UPRIGHT_DEG = 10.0
_UPRIGHT_COS = math.cos(math.radians(UPRIGHT_DEG))
#: Resting: both cups move slower than this, m/s.
REST_SPEED = 0.02
#: Open: both grippers' fingers are at least this far apart (half-opening), metres.
OPEN_MIN = 0.055

NUM_MODES = 4
MODE_NAMES = tuple(
    f"{CUP_NAMES[top]} in {CUP_NAMES[1 - top]}, {GRIPPER_NAMES[g]} hand"
    for top in range(2)
    for g in range(2)
)


def upright_cos(quat: Sequence[float]) -> float:
    """z component of a body's z axis from its quaternion (w, x, y, z): cos of its tilt."""
    return 1.0 - 2.0 * (quat[1] ** 2 + quat[2] ** 2)


def add_cups(spec: mujoco.MjSpec) -> None:
    """Add the two cups to ``spec``'s world: per name of ``CUP_NAMES`` a free body (and free
    joint) of that name with a ``<name>_bottom`` disc and a tapered wall of ``CUP_SEGMENTS``
    boxes (see :func:`vfp_envs.bimanual.add_tapered_wall`); resets place them."""
    for name, rgba in zip(CUP_NAMES, _CUP_COLOURS, strict=True):
        cup = spec.worldbody.add_body(name=name, pos=[0.5, 0, 0])
        cup.add_freejoint(name=name)
        cup.add_geom(
            name=f"{name}_bottom",
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            pos=[0, 0, 0.0015],
            size=[CUP_R_BOTTOM, 0.0015, 0],
            mass=0.02,
            rgba=list(rgba),
        )
        add_tapered_wall(
            cup, name, CUP_R_BOTTOM, CUP_R_TOP, CUP_HEIGHT, CUP_WALL, CUP_SEGMENTS,
            CUP_MASS - 0.02, rgba,
        )  # fmt: skip


class CupsNestingEnv(BimanualEnv):
    """Nest one of two identical cups in the other with either of two grippers.

    ## Description
    Two parallel-jaw grippers (no arms; each pinch centre position-controlled in x, y, z, two
    fingers pinching along the world x axis) and two hollow cups of the same tapered shape
    (base radius 0.03 m, top radius 0.042 m, 85 mm tall, 0.12 kg, friction 0.3) stand on a
    table. Grasping is by contact and friction only (pad friction 1.5, grip force 6 N): opening
    the fingers drops the cup. Start: left gripper at (0.5, -0.25, 0.2), right at
    (0.5, 0.25, 0.2), both open; blue cup x in [0.42, 0.58], y in [-0.14, -0.06], red cup x in
    [0.42, 0.58], y in [0.06, 0.14], each with a random yaw, drawn from ``np_random``.

    ## Action space
    `Box((8,), float32)`, per gripper (left first, then right):

    | index  | action                              | unit | range           |
    |--------|-------------------------------------|------|-----------------|
    | 0, 4   | delta desired x                     | m    | [-0.005, 0.005] |
    | 1, 5   | delta desired y                     | m    | [-0.005, 0.005] |
    | 2, 6   | delta desired z                     | m    | [-0.005, 0.005] |
    | 3, 7   | grip (+1 close, -1 open, rate)      | -    | [-1, 1]         |

    The desired finger half-opening moves by ``-grip * 0.007`` m per step inside [0, 0.07]
    (open to closed in 10 steps, 0.2 s). Values outside the ranges are clipped; desired
    positions are kept in x [0.25, 0.75], y [-0.35, 0.35], z [0.033, 0.35]. A wrong shape or
    a NaN/inf raises ``ValueError`` and leaves the simulator untouched.

    ## Observation space
    `Box((45,), float32)` (`Box((30,), float32)`, rows 0-29, with ``relative_obs=False``); a
    gripper's position is its pinch centre (between the pad centres), a cup's position the
    centre of its base, its quaternion the body orientation:

    | index    | observation                              | unit |
    |----------|------------------------------------------|------|
    | 0-2      | left desired x, y, z                     | m    |
    | 3-5      | left hand x, y, z                        | m    |
    | 6, 7     | left desired / actual finger half-opening| m    |
    | 8-15     | the same for the right gripper           |      |
    | 16-18    | blue cup x, y, z                         | m    |
    | 19-22    | blue cup quaternion w, x, y, z           | -    |
    | 23-25    | red cup x, y, z                          | m    |
    | 26-29    | red cup quaternion w, x, y, z            | -    |
    | 30-32    | tanh((blue cup - left hand) / 0.02), x, y, z | - |
    | 33-35    | tanh((red cup - left hand) / 0.02)       | -    |
    | 36-41    | the same for the right hand              | -    |
    | 42-44    | tanh((blue cup - red cup) / 0.02)        | -    |

    Rows 30-44 repeat positions as differences squashed by ``tanh(d / 0.02)`` (about linear
    within +-2 cm): whether a hand is over a cup, or one cup over the other, to millimetres.

    ## Rewards and success
    Reward is 1.0 on the step that succeeds, 0 otherwise. The episode terminates with
    ``info["is_success"] = True`` when one cup rests inside the other - its base within
    0.01 m of the lower cup's axis and 0.025-0.05 m above the lower cup's base (a cup dropped
    in settles at ~0.038) - the lower cup stands on the table, both cups are upright (tilt
    < 10 deg) and slower than 0.02 m/s, and both grippers are open (half-opening >= 0.055 m).
    Registered with ``max_episode_steps=500``. A simulator instability raises
    ``RuntimeError``.

    ## Modes
    ``info["mode"]`` is -1 until a cup's base is first lifted 0.05 m above the table (higher
    than a cup knocked over on the table), then
    ``2 * cup + gripper``: the lifted cup (0 blue / 1 red; the one that ends on top) and the
    gripper nearest to it in x-y, which carries it (0 left / 1 right).
    ``mode_names[i]`` reads e.g. ``"red in blue, left hand"``.

    ## Reset options
    - ``cup_poses``: ``[[x, y, z, qw, qx, qy, qz]] * 2`` (blue, red) instead of random cups.
    - ``gripper_positions``: ``[[x, y, z]] * 2`` pinch centres instead of the homes.
    - ``finger_openings``: ``[left, right]`` half-openings (default 0.07, open).

    ## Arguments
    - ``render_mode``: ``None`` or ``"rgb_array"`` (renderer created lazily).
    - ``width``, ``height``: frame size in pixels (default 480 x 480).
    - ``camera``: ``"side"`` (default) or ``"top"``.
    - ``relative_obs``: rows 30-44 (default ``True``).
    - ``action_noise``, ``noise_hold``: DART-style perturbations of the hands' position
      deltas, for recording demonstrations (``vfp demos generate`` uses 1 mm; see
      :class:`vfp_envs.bimanual.BimanualEnv`). Evaluation never perturbs.

    ## Version history
    - v0: initial release.
    """

    num_modes = NUM_MODES
    mode_names = MODE_NAMES
    task_spec = TaskSpec(
        expert="demos.experts.bimanual:CupsNestingExpert",
        dataset_name="cups-nesting",
        demo_env_kwargs={"action_noise": 0.001},
    )
    object_names = CUP_NAMES
    poses_option = "cup_poses"
    lift_height = LIFT_HEIGHT
    scene_name = "vfp_cups_nesting"

    add_objects = staticmethod(add_cups)

    def _random_poses(self) -> np.ndarray:
        return self._upright_poses(CUP_STARTS, (0.0, 2 * math.pi), 0.0)

    def _info(self, qpos: list[float]) -> dict[str, Any]:
        poses = self._pose_lists(qpos)
        self._update_mode(poses, qpos)
        return {"is_success": self._nested(poses), "mode": self._mode}

    def _nested(self, poses: list[list[float]]) -> bool:
        upper, lower = (0, 1) if poses[0][2] > poses[1][2] else (1, 0)
        rise = poses[upper][2] - poses[lower][2]
        return bool(
            math.dist(poses[upper][:2], poses[lower][:2]) < NEST_XY_TOL
            and NEST_HEIGHT[0] < rise < NEST_HEIGHT[1]
            and poses[lower][2] < ON_TABLE
            and min(upright_cos(poses[0][3:]), upright_cos(poses[1][3:])) > _UPRIGHT_COS
            and self.object_speeds().max() < REST_SPEED
            and self.finger_openings().min() >= OPEN_MIN
        )
