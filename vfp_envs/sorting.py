"""``vfp/Sorting-v0``: D3IL-style sorting of red and blue boxes into their colour zones."""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np

from vfp_envs.boxes import BoxTaskEnv, marker_rect
from vfp_envs.rod import START_XY
from vfp_envs.task import TaskSpec

#: Colour zones (x range, y range), metres (D3IL): a box is sorted when its centre is inside
#: the zone of its colour.
RED_ZONE = ((0.3, 0.5), (0.22, 0.41))
BLUE_ZONE = ((0.525, 0.725), (0.22, 0.41))
ZONES = (RED_ZONE, BLUE_ZONE)
#: D3IL's six start slots (x range, y range); a reset shuffles them and gives the first
#: ``num_boxes / 2`` to the red boxes, the next to the blue ones. Yaw in [-90, 90] deg.
START_SLOTS = (
    ((0.4, 0.5), (-0.15, -0.1)),
    ((0.4, 0.5), (-0.05, 0.0)),
    ((0.4, 0.5), (0.05, 0.1)),
    ((0.55, 0.65), (-0.15, -0.1)),
    ((0.55, 0.65), (-0.05, 0.0)),
    ((0.55, 0.65), (0.05, 0.1)),
)
#: Episode step limit per number of boxes (D3IL: 500 / 700 / 1200); the env truncates itself,
#: because the limit depends on ``num_boxes``.
MAX_STEPS = {2: 500, 4: 700, 6: 1200}
COLOUR_NAMES = ("red", "blue")


def colour_sequences(num_boxes: int) -> tuple[tuple[int, ...], ...]:
    """Every distinct order of colours (0 red, 1 blue) in which ``num_boxes`` boxes, half of
    each colour, can be placed, sorted; the index of a sequence is its mode id."""
    half = num_boxes // 2
    return tuple(sorted(set(itertools.permutations((0,) * half + (1,) * half))))


def sequence_names(num_boxes: int) -> tuple[str, ...]:
    """Readable mode names, e.g. ``"RBBR"``, in the order of :func:`colour_sequences`."""
    return tuple("".join("RB"[c] for c in seq) for seq in colour_sequences(num_boxes))


class SortingEnv(BoxTaskEnv):
    """Push each red box into the red zone and each blue box into the blue zone.

    ## Description
    The planar rod of ``vfp/Avoiding-v0`` pushes ``num_boxes`` boxes (half red, half blue;
    half-size 0.03 m, real contact and friction) into two zones at the far side of the table:
    red x in (0.3, 0.5), blue x in (0.525, 0.725), both y in (0.22, 0.41). Start: rod at
    (0.525, -0.28); boxes in D3IL's six start slots (x in [0.4, 0.5] or [0.55, 0.65]; y in
    [-0.15, -0.1], [-0.05, 0] or [0.05, 0.1]), shuffled, yaw in [-90, 90] deg, all from
    ``np_random``.

    ## Action space
    `Box(-0.01, 0.01, (2,), float32)`: change of the desired rod position per step; clipped,
    kept inside x in [0.2, 0.85], y in [-0.35, 0.45] and within 0.03 m (per axis) of the rod.
    A wrong shape or a NaN/inf raises ``ValueError`` and leaves the simulator untouched.

    ## Observation space
    `Box((6 + 8 * num_boxes,), float32)` (22 / 38 / 54 values for 2 / 4 / 6 boxes): ``[desired
    x, desired y, rod x, rod y]``, then per box ``[x, y, sin(yaw), cos(yaw)]`` - red boxes first
    (``red_0, red_1, ...``), then blue (``blue_0, ...``); ``env.unwrapped.box_names`` lists the
    order - then the rod-relative features (``B = 4 + 4 * num_boxes``, n = ``num_boxes``):

    | index                  | observation                           | unit |
    |------------------------|---------------------------------------|------|
    | 0, 1                   | desired x, y                          | m    |
    | 2, 3                   | rod x, y                              | m    |
    | 4 + 4i, 5 + 4i         | box i x, y                            | m    |
    | 6 + 4i, 7 + 4i         | box i sin(yaw), cos(yaw)              | -    |
    | B, B + 1               | desired - rod, x, y                   | m    |
    | B + 2 + 2i, B + 3 + 2i | box i - rod, x, y, clipped to +-0.1   | m    |
    | B + 2 + 2n + 2i, + 1   | tanh((box i - rod) / 0.02), x, y      | -    |

    Indices 0 to B - 1 are the layout every box task shares; the rest repeat, relative to the
    rod, what pushing is a feedback on, as in ``vfp/Pushing-v0`` (``BoxTaskEnv.relative_features``).

    ## Rewards and success
    Reward per step = number of boxes that entered their zone for the first time on it (so
    the return counts boxes sorted). The episode terminates with ``info["is_success"] = True``
    when every box is inside the zone of its colour. The env truncates itself after
    ``max_episode_steps`` = 500 / 700 / 1200 steps for 2 / 4 / 6 boxes (D3IL's limits; the
    registered spec sets none because the limit depends on ``num_boxes``). A simulator
    instability raises ``RuntimeError``.

    ## Modes
    A box is *placed* the first time its centre enters the zone of its colour.
    ``info["placed"]`` counts the boxes placed so far; ``info["mode"]`` is -1
    until every box has been placed, then the index of the sequence in
    ``colour_sequences(num_boxes)`` (``num_modes`` = C(n, n/2): 2, 6 or 20 sequences).
    ``mode_names[i]`` reads e.g. ``"RBBR"``.

    ## Reset options
    ``reset(options={"box_poses": [[x, y, yaw], ...]})`` starts the boxes (in observation
    order) at the given poses (metres, radians) instead of random ones.

    ## Arguments
    - ``num_boxes``: 2, 4 (default) or 6.
    - ``render_mode``: ``None`` or ``"rgb_array"`` (top-down camera, created lazily).
    - ``width``, ``height``: frame size in pixels (default 480 x 480).
    - ``action_noise``, ``noise_hold``: DART-style perturbations of the executed actions, for
      recording demonstrations only (as ``vfp/Pushing-v0``; ``BoxTaskEnv``); evaluate with the
      default 0.

    ## Version history
    - v0: initial release.
    """

    #: What an episode's return counts (``vfp compare`` reports its mean).
    return_label = "boxes sorted / episode"
    task_spec = TaskSpec(
        expert="demos.experts.pushing:SortingExpert",
        dataset_name="sorting-{num_boxes}",
        dataset_name_defaults={"num_boxes": 4},
        demo_env_kwargs={"action_noise": 0.004},
        n_action_steps=2,
        rollouts_per_context=4,
    )
    #: The observation carries the rod-relative features (``BoxTaskEnv``).
    relative_features = True

    def __init__(
        self,
        num_boxes: int = 4,
        render_mode: str | None = None,
        width: int = 480,
        height: int = 480,
        action_noise: float = 0.0,
        noise_hold: int = 1,
    ) -> None:
        if isinstance(num_boxes, bool) or num_boxes not in MAX_STEPS:
            raise ValueError(f"num_boxes={num_boxes!r} is not supported; expected one of 2, 4, 6")
        half = num_boxes // 2
        boxes = [(f"red_{i}", "red") for i in range(half)] + [
            (f"blue_{i}", "blue") for i in range(half)
        ]
        markers = [
            marker_rect("zone_red", *RED_ZONE, (0.9, 0.4, 0.4, 0.35)),
            marker_rect("zone_blue", *BLUE_ZONE, (0.4, 0.5, 0.9, 0.35)),
        ]
        super().__init__(
            f"vfp_sorting_{num_boxes}",
            boxes,
            markers,
            render_mode,
            width,
            height,
            action_noise,
            noise_hold,
        )
        self.colours = np.array([0] * half + [1] * half)
        self._zones = [ZONES[c] for c in self.colours]  # each box's zone
        self.sequences = colour_sequences(num_boxes)
        self.num_modes = len(self.sequences)
        self.mode_names = sequence_names(num_boxes)
        self.max_episode_steps = MAX_STEPS[num_boxes]
        self._placed_boxes: list[int] = []
        self._steps = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        rng = self.np_random
        slots = rng.permutation(len(START_SLOTS))[: self.num_boxes]
        poses = []
        for slot in slots:
            (x0, x1), (y0, y1) = START_SLOTS[slot]
            poses.append(
                (rng.uniform(x0, x1), rng.uniform(y0, y1), math.radians(rng.uniform(-90, 90)))
            )
        given = self._given_poses(options)
        self._reset_to(np.asarray(poses) if given is None else given)
        self._placed_boxes, self._steps = [], 0
        poses = self._pose_list()
        return self._get_obs(poses), self._info(poses, [False] * self.num_boxes)[0]

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        poses = self._advance(action)
        self._steps += 1
        before = len(self._placed_boxes)
        # each box inside its colour's zone, strict bounds (Python floats: a few boxes)
        inside = [
            x0 < x < x1 and y0 < y < y1
            for (x, y, _), ((x0, x1), (y0, y1)) in zip(poses, self._zones, strict=True)
        ]
        for i, box_inside in enumerate(inside):
            if box_inside and i not in self._placed_boxes:
                self._placed_boxes.append(i)
        info, success = self._info(poses, inside)
        truncated = not success and self._steps >= self.max_episode_steps
        return (
            self._get_obs(poses),
            float(len(self._placed_boxes) - before),
            success,
            truncated,
            info,
        )

    def _info(
        self, poses: list[tuple[float, float, float]], inside: list[bool]
    ) -> tuple[dict[str, Any], bool]:
        placed = tuple(int(self.colours[i]) for i in self._placed_boxes)
        mode = self.sequences.index(placed) if len(placed) == self.num_boxes else -1
        success = all(inside)
        return {"is_success": success, "mode": mode, "placed": len(placed)}, success

    def map_geometry(self) -> dict[str, Any]:
        """The task's 2-D map for plots: zones, start, bounds, rod and box xy slices."""
        return {
            "zones": [(RED_ZONE, "tab:red"), (BLUE_ZONE, "tab:blue")],
            "start": START_XY,
            "xlim": (0.2, 0.85),
            "ylim": (-0.32, 0.45),
            "xy_slice": (2, 4),
            "box_slices": BoxTaskEnv.box_xy_slices(self.num_boxes),
            "box_colours": ["tab:red" if c == 0 else "tab:blue" for c in self.colours],
        }
