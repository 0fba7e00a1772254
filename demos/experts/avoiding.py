"""Scripted expert of ``vfp/Avoiding-v0``: smooth, speed-limited paths through chosen gaps."""

from __future__ import annotations

import numpy as np

from demos.experts.base import ScriptedExpert
from vfp_envs.avoiding import FINISH_Y, MAX_DELTA, MODE_NAMES, NUM_MODES, ROW_Y, mode_gaps

#: Where the expert passes each row, per gap (x, metres). Inner gaps are passed at their centre;
#: outer gaps 0.075 m beside the outermost obstacle, as far out as an inner gap is wide.
GAP_X = (
    (0.41, 0.59),  # row 1: left / right of the big obstacle (surface clearance 0.05 m)
    (0.335, 0.5, 0.665),  # row 2
    (0.275, 0.425, 0.575, 0.725),  # row 3
)
#: Half-length of the straight vertical passage through each row, metres: the rod crosses a
#: row moving straight up, so lateral moves (the decisions) happen between rows, in free space.
PASSAGE_HALF = 0.03
#: The path ends this far above the finish line, so the last chunk still points forward.
OVERSHOOT = 0.05
#: Per-episode uniform jitter of each passage x, metres (demos differ, clearance stays > 0.025).
GAP_JITTER = 0.005
#: Per-episode path speed range, metres per step (the action limit is 0.01 per axis).
SPEED_RANGE = (0.0075, 0.0095)
#: Steps over which the speed ramps up from rest.
RAMP_STEPS = 5


def _smootherstep(u: np.ndarray) -> np.ndarray:
    # Zero first and second derivatives at both ends: no jerk where segments meet.
    return u * u * u * (u * (6.0 * u - 15.0) + 10.0)


class AvoidingExpert(ScriptedExpert):
    """Drives the desired position along a smooth path through the gaps of its mode.

    The path is x(y): straight up through each row's gap (±``PASSAGE_HALF``), and between rows
    a smootherstep lateral move to the next gap. The desired position advances along the path's
    arc length at a constant per-episode speed, so the rod tracks it with a few mm of lag.
    Noise per episode: the passage x of each row (±``GAP_JITTER``) and the speed.
    """

    env_id = "vfp/Avoiding-v0"
    num_modes = NUM_MODES

    @property
    def mode_names(self) -> tuple[str, ...]:
        return MODE_NAMES

    def _plan(self, obs: np.ndarray, rng: np.random.Generator) -> None:
        gaps = mode_gaps(self.mode)
        jitter = rng.uniform(-GAP_JITTER, GAP_JITTER, size=3)
        xs = [GAP_X[row][g] + jitter[row] for row, g in enumerate(gaps)]
        knots = [(obs[0], obs[1])]
        for x, y in zip(xs, ROW_Y, strict=True):
            knots += [(x, y - PASSAGE_HALF), (x, y + PASSAGE_HALF)]
        knots.append((xs[-1], FINISH_Y + OVERSHOOT))
        u = np.linspace(0.0, 1.0, 64)
        pieces = [
            np.stack([xa + (xb - xa) * _smootherstep(u), ya + (yb - ya) * u], axis=1)[:-1]
            for (xa, ya), (xb, yb) in zip(knots[:-1], knots[1:], strict=True)
        ]
        self.path = np.concatenate(pieces + [np.asarray(knots[-1:])])
        seg = np.linalg.norm(np.diff(self.path, axis=0), axis=1)
        self.arc = np.concatenate([[0.0], np.cumsum(seg)])
        self.speed = float(rng.uniform(*SPEED_RANGE))
        self.s = 0.0
        self.t = 0

    def act(self, obs: np.ndarray) -> np.ndarray:
        self.t += 1
        self.s = min(self.s + self.speed * min(1.0, self.t / RAMP_STEPS), self.arc[-1])
        target = np.array(
            [
                np.interp(self.s, self.arc, self.path[:, 0]),
                np.interp(self.s, self.arc, self.path[:, 1]),
            ]
        )
        if self.s >= self.arc[-1]:
            target[1] = obs[1] + self.speed  # path ran out before the finish: keep going
        delta = np.clip(target - np.asarray(obs[:2], dtype=np.float64), -MAX_DELTA, MAX_DELTA)
        return delta.astype(np.float32)
