"""``vfp/Pushing-v0``: D3IL-style pushing of two boxes onto two targets, 4 behaviour modes."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from vfp_envs.boxes import BoxTaskEnv, marker_disc
from vfp_envs.rod import START_XY
from vfp_envs.task import TaskSpec

#: Target centres (x, y), metres (D3IL).
TARGETS = ((0.42, 0.30), (0.63, 0.30))
#: A box is on a target when its centre is closer than this, metres.
TARGET_RADIUS = 0.05
#: Start ranges (x_min, x_max), (y_min, y_max) of the red and the green box; yaw in +-90 deg.
RED_START = ((0.4, 0.5), (-0.15, 0.0))
GREEN_START = ((0.55, 0.65), (-0.15, 0.0))
BOXES = ("red", "green")
TARGET_NAMES = ("left", "right")
NUM_MODES = 4
MODE_NAMES = tuple(f"{b} first->{t}" for b in BOXES for t in TARGET_NAMES)
#: Size of the absolute part of the observation (desired, rod, two box poses); the
#: rod-relative features (``BoxTaskEnv.relative_features``) follow it.
BASE_OBS_DIM = 12


def pushing_mode(box: int, target: int) -> int:
    """Mode id from (box placed first: 0 red / 1 green, its target: 0 left / 1 right)."""
    return 2 * box + target


class PushingEnv(BoxTaskEnv):
    """Push a red and a green box onto two targets, in either assignment and either order.

    ## Description
    The planar rod of ``vfp/Avoiding-v0`` (radius 0.01 m, position-controlled in x-y) pushes two
    boxes (half-size 0.03 m, 0.05 kg, real contact and friction) across a table onto the
    targets (0.42, 0.30) and (0.63, 0.30). Start: rod at (0.525, -0.28); red box x in
    [0.4, 0.5], green box x in [0.55, 0.65], both y in [-0.15, 0], yaw in [-90, 90] deg, drawn
    from ``np_random``.

    ## Action space
    `Box(-0.01, 0.01, (2,), float32)`: change of the desired rod position per step.

    | index | action          | unit | range         |
    |-------|-----------------|------|---------------|
    | 0     | delta desired x | m    | [-0.01, 0.01] |
    | 1     | delta desired y | m    | [-0.01, 0.01] |

    Values outside the range are clipped; the desired position is kept inside the workspace
    x in [0.2, 0.85], y in [-0.35, 0.45] and within 0.03 m (per axis) of the rod. A wrong shape
    or a NaN/inf raises ``ValueError`` and leaves the simulator untouched.

    ## Observation space
    `Box((22,), float32)`:

    | index  | observation                                  | unit |
    |--------|----------------------------------------------|------|
    | 0, 1   | desired x, y                                 | m    |
    | 2, 3   | rod x, y                                     | m    |
    | 4, 5   | red box x, y                                 | m    |
    | 6, 7   | red box sin, cos yaw                         | -    |
    | 8, 9   | green box x, y                               | m    |
    | 10, 11 | green box sin, cos yaw                       | -    |
    | 12, 13 | desired - rod, x, y                          | m    |
    | 14, 15 | red box - rod, x, y, clipped to +-0.1        | m    |
    | 16, 17 | green box - rod, x, y, clipped to +-0.1      | m    |
    | 18, 19 | tanh((red box - rod) / 0.02), x, y           | -    |
    | 20, 21 | tanh((green box - rod) / 0.02), x, y         | -    |

    Indices 0-11 are the layout every box task shares (``BoxTaskEnv``); 12-21 repeat, relative
    to the rod, what pushing is a feedback on: the desired position's lead over the rod (a few
    millimetres) and where each box sits against the rod at contact range. A policy with
    per-dimension min-max normalisation cannot resolve those millimetres from the absolute
    coordinates, whose range is the whole workspace (``BoxTaskEnv.relative_features``).

    ## Rewards and success
    Reward is 1.0 on the step that succeeds, 0 otherwise. The episode terminates with
    ``info["is_success"] = True`` when both box centres are within 0.05 m of the two targets,
    in either assignment. Registered with ``max_episode_steps=420`` (D3IL uses 400). A simulator
    instability raises ``RuntimeError``.

    ## Modes
    ``info["mode"]`` is -1 until the first box comes within 0.05 m of a target, then
    ``2 * box + target``: box 0 red / 1 green, target 0 left (0.42, 0.30) / 1 right
    (0.63, 0.30). ``mode_names[i]`` reads e.g. ``"green first->left"``.
    ``info["boxes_on_target"]`` is the number of targets holding a box.

    ## Reset options
    ``reset(options={"box_poses": [[x, y, yaw], [x, y, yaw]]})`` starts the red and green box
    at the given poses (metres, radians) instead of random ones.

    ## Arguments
    - ``render_mode``: ``None`` or ``"rgb_array"`` (top-down camera, created lazily).
    - ``width``, ``height``: frame size in pixels (default 480 x 480).
    - ``action_noise``: standard deviation (metres, per axis) of a perturbation added to every
      action before it is applied, redrawn from ``np_random`` every ``noise_hold`` steps
      (default 0: none). For recording demonstrations only (DART, Laskey et al. 2017): the
      dataset keeps the expert's clean action while the perturbed states show how the expert
      corrects the desired position, the rod and the box (without perturbations the desired
      position always sits where the previous action put it, and the demonstrations show no
      correction). ``vfp demos generate vfp/Pushing-v0`` records with 0.004 unless told
      otherwise (``task_spec.demo_env_kwargs``); evaluate with the default.
    - ``noise_hold``: steps each perturbation is held (default 1).

    ## Version history
    - v0: initial release.
    """

    num_modes = NUM_MODES
    mode_names = MODE_NAMES
    task_spec = TaskSpec(
        expert="demos.experts.pushing:PushingExpert",
        dataset_name="pushing",
        demo_env_kwargs={"action_noise": 0.004},
        n_action_steps=2,
        rollouts_per_context=4,
    )
    relative_features = True

    def __init__(
        self,
        render_mode: str | None = None,
        width: int = 480,
        height: int = 480,
        action_noise: float = 0.0,
        noise_hold: int = 1,
    ) -> None:
        markers = [
            marker_disc(f"target_{name}", xy, TARGET_RADIUS, (0.55, 0.55, 0.55, 0.45))
            for name, xy in zip(TARGET_NAMES, TARGETS, strict=True)
        ]
        super().__init__(
            "vfp_pushing",
            [("red", "red"), ("green", "green")],
            markers,
            render_mode,
            width,
            height,
            action_noise,
            noise_hold,
        )
        self._mode = -1

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        rng = self.np_random
        poses = [
            (rng.uniform(*xr), rng.uniform(*yr), np.deg2rad(rng.uniform(-90.0, 90.0)))
            for xr, yr in (RED_START, GREEN_START)
        ]
        given = self._given_poses(options)
        self._reset_to(np.asarray(poses) if given is None else given)
        self._mode = -1
        poses = self._pose_list()
        return self._get_obs(poses), self._info(poses)[0]

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        poses = self._advance(action)
        info, success = self._info(poses)
        return self._get_obs(poses), 1.0 if success else 0.0, success, False, info

    def _info(self, poses: list[tuple[float, float, float]]) -> tuple[dict[str, Any], bool]:
        # Plain floats for 2 boxes x 2 targets: a fraction of numpy's per-call overhead, the
        # same IEEE results. on[b][t]: box b within TARGET_RADIUS of target t.
        on, nearest = [[False, False], [False, False]], None
        for b, (x, y, _) in enumerate(poses):
            for t, (tx, ty) in enumerate(TARGETS):
                dx, dy = x - tx, y - ty
                dist = math.sqrt(dx * dx + dy * dy)
                if dist < TARGET_RADIUS:
                    on[b][t] = True
                    if nearest is None or dist < nearest[0]:  # the first of equals, as argmin
                        nearest = (dist, b, t)
        if self._mode < 0 and nearest is not None:
            self._mode = pushing_mode(nearest[1], nearest[2])
        success = (on[0][0] and on[1][1]) or (on[0][1] and on[1][0])
        info = {
            "is_success": success,
            "mode": self._mode,
            "boxes_on_target": (on[0][0] or on[1][0]) + (on[0][1] or on[1][1]),
        }
        return info, success

    @staticmethod
    def map_geometry() -> dict[str, Any]:
        """The task's 2-D map for plots: target circles, start, bounds, rod xy slice."""
        return {
            "targets": [(x, y, TARGET_RADIUS) for x, y in TARGETS],
            "start": START_XY,
            "xlim": (0.2, 0.85),
            "ylim": (-0.32, 0.45),
            "xy_slice": (2, 4),
            "box_slices": BoxTaskEnv.box_xy_slices(2),
            "box_colours": ["tab:red", "tab:green"],
        }
