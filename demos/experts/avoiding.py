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
#: row moving straight up; between rows it moves on a straight diagonal to the next gap.
PASSAGE_HALF = 0.05
#: Corners of the polyline are rounded with a quadratic Bezier over this length on each side.
CORNER_CUT = 0.03
#: The path ends this far above the finish line, so the last chunk still points forward.
OVERSHOOT = 0.05
#: Per-episode uniform jitter of each passage x, metres (demos differ, clearance stays > 0.025).
GAP_JITTER = 0.005
#: Per-episode path speed range, metres per step (the action limit is 0.01 per axis).
SPEED_RANGE = (0.0075, 0.0095)
#: Steps over which the speed ramps up from rest.
RAMP_STEPS = 5


def rounded_polyline(points: np.ndarray, cut: float, samples: int = 24) -> np.ndarray:
    """Dense points along a polyline whose interior corners are replaced by quadratic Beziers
    that start ``cut`` metres (at most half a segment) before the corner and end as far after."""
    out = [points[0]]
    u = np.linspace(0.0, 1.0, samples)[:, None]
    for a, b, c in zip(points[:-2], points[1:-1], points[2:], strict=True):
        la, lc = np.linalg.norm(b - a), np.linalg.norm(c - b)
        d = min(cut, la / 2, lc / 2)
        p0, p2 = b + (a - b) / la * d, b + (c - b) / lc * d
        out.extend((1 - u) ** 2 * p0 + 2 * u * (1 - u) * b + u * u * p2)
    out.append(points[-1])
    return np.asarray(out)


class AvoidingExpert(ScriptedExpert):
    """Drives the desired position along a smooth path through the gaps of its mode.

    The path is a polyline with rounded corners: straight up through each row's gap
    (±``PASSAGE_HALF``), and from the start and between rows a straight diagonal to the next
    gap. A diagonal commits to its gap from its first step, so soon after each decision the
    position tells which way the demo went. The desired position advances along the path's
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
        self.path = rounded_polyline(np.asarray(knots, dtype=np.float64), CORNER_CUT)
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
