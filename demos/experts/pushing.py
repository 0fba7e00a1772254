"""Scripted experts of ``vfp/Pushing-v0`` and ``vfp/Sorting-v0``: one box-pushing controller.

The controller pushes one box at a time to a goal point, seeing only observations:

1. **Box path**: from the box to its goal, planned (A* on a 1 cm grid, shortcut by line of
   sight) so the box keeps ``BOX_CLEARANCES`` from the other boxes - a box shoved into another
   is the main hazard of these tasks - and ``BOX_MARGIN`` inside the workspace (a box pushed
   against the edge can never be reached from behind again).
2. **Approach**: the rod goes around the boxes (``ROD_CLEARANCE`` from every box centre) to a
   park point ``PARK_BEHIND`` behind the box on the line from the box's next waypoint through
   it, replanning every ``REPLAN_EVERY`` steps.
3. **Push**: the rod moves along d (box -> its waypoint) at ``PUSH_SPEED``, correcting
   sideways toward the box's centre line plus an offset toward the side the box drifts to
   (proportional to its sideways velocity, capped at ``DRIFT_CAP``). It re-approaches when it
   ends up nearly level with the box, off the push line, or pushing more than
   ``ANGLE_LIMIT`` off the push direction, and stops ``GOAL_TOLERANCE`` from the goal (a box
   slides < 1 cm after the rod stops), then backs off. A push still unfinished after
   ``MAX_PUSH_STEPS`` is given up.

The task experts choose the order (and targets) from the mode; after the planned pushes a
final pass re-pushes any box that drifted more than ``RECHECK`` from its goal.
Measured facts behind these numbers: ``shared/notes/pushing-facts.md``.
"""

from __future__ import annotations

import heapq
import math

import numpy as np

from demos.experts.base import ScriptedExpert
from vfp_envs.pushing import MODE_NAMES as PUSHING_MODE_NAMES
from vfp_envs.pushing import NUM_MODES as PUSHING_MODES
from vfp_envs.pushing import TARGETS
from vfp_envs.rod import MAX_DELTA
from vfp_envs.sorting import colour_sequences, sequence_names

#: Planning grid: workspace bounds (x_min, x_max, y_min, y_max) and cell size, metres.
GRID_BOUNDS, GRID_CELL = (0.2, 0.85, -0.35, 0.45), 0.01
#: Box paths stay this far inside the workspace, so the park point behind a box (0.075 m)
#: is always reachable by the rod: a box pushed to the edge can never be pushed back.
BOX_MARGIN = 0.09
#: Rod centre keeps this distance from every box centre while travelling (box half-diagonal
#: 0.042 + rod radius 0.01 + margin 0.01).
ROD_CLEARANCE = 0.062
#: A pushed box's path keeps this distance from the other boxes' centres (0.11 m; in a
#: crowded start with no such path, the next smaller one: 0.085 m is the two boxes'
#: half-diagonals, the least that never touches).
BOX_CLEARANCES = (0.11, 0.095, 0.085)
#: Park point: this far behind the box centre, on the push line; pushing starts within
#: ``PARK_TOLERANCE`` of it.
PARK_BEHIND, PARK_TOLERANCE = 0.075, 0.012
#: Replan the rod's route every this many steps while approaching.
REPLAN_EVERY = 8
#: Speeds of the desired position, metres per step: travelling and pushing.
TRAVEL_SPEED, PUSH_SPEED = 0.009, 0.006
#: The desired position leads the rod by this many steps of motion: one step ahead plus the
#: servo's lag (damping / kp = 0.04 s, about 1.1 control steps of 35 ms).
LEAD = 2.2
#: Lookahead of the box's waypoint along its path, metres; the path is replanned when the box
#: is farther than ``PATH_DEVIATION`` from it (or it is blocked).
BOX_LOOKAHEAD, PATH_DEVIATION = 0.06, 0.04
#: Sideways correction: gain on the box's lateral offset (per step) and on its sideways
#: velocity (steps of lead), and the cap of the drift offset, metres.
LATERAL_GAIN, DRIFT_LEAD, DRIFT_CAP = 0.35, 6.0, 0.015
#: Re-approach when the rod is within this of level with the box centre (along the push) or
#: farther than this off the push line, metres.
LEVEL_LIMIT, OFFLINE_LIMIT = 0.03, 0.03
#: ... or when the rod -> box direction is more than this off the push direction, degrees
#: (pushing on regardless drives the box sideways, off its path).
ANGLE_LIMIT = 30.0
#: A push ends when the box centre is this close to its goal; the final pass re-pushes boxes
#: farther than ``RECHECK`` from their goal.
GOAL_TOLERANCE, RECHECK = 0.015, 0.03
#: A push that has not finished after this many steps is given up (the final pass retries).
MAX_PUSH_STEPS = 300
#: After a push the rod backs off this far before travelling on.
BACK_OFF = 0.04
#: Per-episode noise: goal jitter (m) and speed factor range.
GOAL_JITTER, SPEED_FACTOR = 0.005, (0.85, 1.0)


class GridPlanner:
    """A* on a fixed grid over the workspace with circular obstacles, shortcut by sight."""

    def __init__(self, bounds=GRID_BOUNDS, cell=GRID_CELL) -> None:
        self.x0, x1, self.y0, y1 = bounds
        self.cell = cell
        self.nx = int(round((x1 - self.x0) / cell)) + 1
        self.ny = int(round((y1 - self.y0) / cell)) + 1
        gx, gy = np.meshgrid(
            self.x0 + cell * np.arange(self.nx), self.y0 + cell * np.arange(self.ny), indexing="ij"
        )
        self.points = np.stack([gx, gy], axis=-1)  # [nx, ny, 2]

    @staticmethod
    def clear(a: np.ndarray, b: np.ndarray, circles: np.ndarray) -> bool:
        """Whether segment a-b stays outside every circle (rows x, y, r)."""
        if len(circles) == 0:
            return True
        ab = b - a
        denom = float(ab @ ab)
        t = np.zeros(len(circles)) if denom < 1e-12 else (circles[:, :2] - a) @ ab / denom
        closest = a + np.clip(t, 0.0, 1.0)[:, None] * ab
        return bool(np.all(np.linalg.norm(circles[:, :2] - closest, axis=1) >= circles[:, 2]))

    def plan(
        self, start: np.ndarray, goal: np.ndarray, circles: np.ndarray, fallback: bool = True
    ) -> np.ndarray | None:
        """Waypoints from ``start`` to ``goal`` avoiding ``circles``; circles that contain the
        start or goal are shrunk to exclude them. Without a path: the straight line, or None
        when ``fallback`` is False."""
        circles = np.asarray(circles, dtype=np.float64).reshape(-1, 3).copy()
        for p in (start, goal):
            if len(circles):
                d = np.linalg.norm(circles[:, :2] - p, axis=1)
                circles[:, 2] = np.where(d < circles[:, 2], d - 1e-3, circles[:, 2])
        if self.clear(start, goal, circles):
            return np.array([start, goal])
        d = np.linalg.norm(self.points[:, :, None, :] - circles[None, None, :, :2], axis=-1)
        free = np.all(d >= circles[:, 2], axis=-1)
        s, g = self._cell(start), self._cell(goal)
        free[s], free[g] = True, True
        cells = self._astar(free, s, g)
        if cells is None:
            return np.array([start, goal]) if fallback else None
        path = [start] + [self.points[c] for c in cells[1:-1]] + [goal]
        return self._shortcut(np.asarray(path), circles)

    def _cell(self, p: np.ndarray) -> tuple[int, int]:
        i = int(round((p[0] - self.x0) / self.cell))
        j = int(round((p[1] - self.y0) / self.cell))
        return min(max(i, 0), self.nx - 1), min(max(j, 0), self.ny - 1)

    def _astar(self, free: np.ndarray, s: tuple[int, int], g: tuple[int, int]):
        steps = [(1, 0, 1.0), (-1, 0, 1.0), (0, 1, 1.0), (0, -1, 1.0)]
        steps += [(a, b, math.sqrt(2)) for a in (1, -1) for b in (1, -1)]
        gx, gy = g
        best = {s: 0.0}
        parent = {s: None}
        heap = [(0.0, s)]
        nx, ny = self.nx, self.ny
        while heap:
            _, cur = heapq.heappop(heap)
            if cur == g:
                out = []
                while cur is not None:
                    out.append(cur)
                    cur = parent[cur]
                return out[::-1]
            ci, cj = cur
            base = best[cur]
            for di, dj, cost in steps:
                ni, nj = ci + di, cj + dj
                if 0 <= ni < nx and 0 <= nj < ny and free[ni, nj]:
                    new = base + cost
                    if new < best.get((ni, nj), math.inf):
                        best[(ni, nj)] = new
                        parent[(ni, nj)] = cur
                        h = math.hypot(ni - gx, nj - gy)
                        heapq.heappush(heap, (new + h, (ni, nj)))
        return None

    def _shortcut(self, path: np.ndarray, circles: np.ndarray) -> np.ndarray:
        out, i = [path[0]], 0
        while i < len(path) - 1:
            j = len(path) - 1
            while j > i + 1 and not self.clear(path[i], path[j], circles):
                j -= 1
            out.append(path[j])
            i = j
        return np.asarray(out)


def _nearest_on_path(path: np.ndarray, p: np.ndarray) -> tuple[int, float]:
    """(segment index, fraction along it) of the point of polyline ``path`` nearest ``p``."""
    a, b = path[:-1], path[1:]
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum((ab * ab).sum(1), 1e-12), 0, 1)
    d = np.linalg.norm(a + t[:, None] * ab - p, axis=1)
    i = int(np.argmin(d))
    return i, float(t[i])


def _point_on(path: np.ndarray, seg: int, t: float) -> np.ndarray:
    return path[seg] + t * (path[seg + 1] - path[seg])


def _along(path: np.ndarray, start: np.ndarray, distance: float) -> np.ndarray:
    """The point ``distance`` along polyline ``path`` from its point nearest ``start``."""
    seg, _ = _nearest_on_path(path, start)
    pts = np.vstack([start, path[seg + 1 :]])
    for a, b in zip(pts[:-1], pts[1:], strict=True):
        seg = float(np.linalg.norm(b - a))
        if seg >= distance:
            return a + (b - a) * (distance / max(seg, 1e-9))
        distance -= seg
    return pts[-1]


class BoxPusher:
    """Pushes box ``index`` of a box task to ``goal``; ``act`` returns None once it is there."""

    def __init__(self, planner: GridPlanner, speed: float = 1.0) -> None:
        self.planner = planner
        x0, x1, y0, y1 = GRID_BOUNDS
        m = BOX_MARGIN
        self.box_planner = GridPlanner((x0 + m, x1 - m, y0 + m, y1 - m))
        self.speed = speed
        self.index = -1
        self.goal = np.zeros(2)

    def start(self, index: int, goal: np.ndarray) -> None:
        self.index, self.goal = index, np.asarray(goal, dtype=np.float64)
        self.phase = "approach"
        self.route: np.ndarray | None = None
        self.route_age = REPLAN_EVERY
        self.prev_box: np.ndarray | None = None
        self.back_off_steps = 0
        self.box_path: np.ndarray | None = None
        self.box_clearance = BOX_CLEARANCES[0]
        self.steps = 0

    @staticmethod
    def boxes(obs: np.ndarray) -> np.ndarray:
        return np.asarray(obs[4:], dtype=np.float64).reshape(-1, 4)[:, :2]

    def _waypoint(self, boxes: np.ndarray) -> np.ndarray:
        """The box's next waypoint on its path to the goal. The path is kept while the box
        stays near it and it stays clear of the other boxes (replanning at every step lets
        the route flip between the two sides of a box, and the push with it). Crowded starts
        may leave no path at the full clearance: smaller ones are tried before the straight
        line."""
        box = boxes[self.index]
        others = np.delete(boxes, self.index, axis=0)
        path = self.box_path
        if path is not None:
            circles = np.column_stack([others, np.full(len(others), self.box_clearance)])
            if not self._path_holds(path, box, circles):
                path = None
        if path is None:
            for clearance in BOX_CLEARANCES:
                circles = np.column_stack([others, np.full(len(others), clearance)])
                path = self.box_planner.plan(box, self.goal, circles, fallback=False)
                if path is not None:
                    break
            if path is None:
                path = np.array([box, self.goal])
            self.box_path, self.box_clearance = path, clearance
        if len(path) <= 2:
            return self.goal
        return _along(path, box, BOX_LOOKAHEAD)

    def _path_holds(self, path: np.ndarray, box: np.ndarray, circles: np.ndarray) -> bool:
        seg, t = _nearest_on_path(path, box)
        if float(np.linalg.norm(_point_on(path, seg, t) - box)) > PATH_DEVIATION:
            return False
        shrunk = circles.copy()
        d = np.linalg.norm(shrunk[:, :2] - box, axis=1)
        shrunk[:, 2] = np.minimum(shrunk[:, 2], d - 1e-3)  # the box may start inside one
        rest = np.vstack([box, path[seg + 1 :]])
        return all(
            GridPlanner.clear(a, b, shrunk) for a, b in zip(rest[:-1], rest[1:], strict=True)
        )

    def act(self, obs: np.ndarray) -> np.ndarray | None:
        desired = np.asarray(obs[:2], dtype=np.float64)
        rod = np.asarray(obs[2:4], dtype=np.float64)
        boxes = self.boxes(obs)
        box = boxes[self.index]
        velocity = np.zeros(2) if self.prev_box is None else box - self.prev_box
        self.prev_box = box.copy()
        self.steps += 1
        if self.steps > MAX_PUSH_STEPS and self.phase != "back_off":
            return None  # stuck: give up on this push; the final pass comes back to it
        if self.phase == "back_off":
            self.back_off_steps -= 1
            if self.back_off_steps <= 0:
                return None
            return self._toward(desired, rod + self.back_dir * 0.02, TRAVEL_SPEED)
        to_goal = self.goal - box
        if np.linalg.norm(to_goal) < GOAL_TOLERANCE:
            self.phase, self.back_off_steps = "back_off", int(BACK_OFF / (TRAVEL_SPEED * 0.5))
            self.back_dir = _unit(rod - box)
            return self._toward(desired, rod, TRAVEL_SPEED)
        waypoint = self._waypoint(boxes)
        d = _unit(waypoint - box)
        if self.phase == "push":
            rel = box - rod
            n = np.array([-d[1], d[0]])
            along, lateral = float(rel @ d), float(rel @ n)
            misaligned = abs(lateral) > along * math.tan(math.radians(ANGLE_LIMIT))
            if along < LEVEL_LIMIT or abs(lateral) > OFFLINE_LIMIT or misaligned:
                self.phase, self.route = "approach", None
            else:
                drift = float(np.clip(DRIFT_LEAD * (velocity @ n), -DRIFT_CAP, DRIFT_CAP))
                speed = min(PUSH_SPEED * self.speed, float(np.linalg.norm(to_goal)) * 0.5 + 1e-3)
                move = speed * d + LATERAL_GAIN * (lateral + drift) * n
                return self._toward(desired, rod + LEAD * move, MAX_DELTA)
        # approach: travel around the boxes to the park point behind the box
        park = box - PARK_BEHIND * d
        if np.linalg.norm(park - rod) < PARK_TOLERANCE:
            self.phase = "push"
            return self._toward(desired, rod + PUSH_SPEED * d, MAX_DELTA)
        self.route_age += 1
        if self.route is None or self.route_age >= REPLAN_EVERY:
            circles = np.column_stack([boxes, np.full(len(boxes), ROD_CLEARANCE)])
            self.route, self.route_age = self.planner.plan(rod, park, circles), 0
        carrot = self.route[-1]
        for p in self.route[1:]:
            if np.linalg.norm(p - rod) > 1e-3:
                carrot = p
                break
        step = min(TRAVEL_SPEED * self.speed, float(np.linalg.norm(carrot - rod)))
        return self._toward(desired, rod + LEAD * step * _unit(carrot - rod), MAX_DELTA)

    @staticmethod
    def _toward(desired: np.ndarray, target: np.ndarray, limit: float) -> np.ndarray:
        """Action moving the desired position toward ``target``, at most ``limit`` long."""
        delta = target - desired
        norm = float(np.linalg.norm(delta))
        if norm > limit:
            delta = delta * (limit / norm)
        return np.clip(delta, -MAX_DELTA, MAX_DELTA)


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-9 else np.array([0.0, 1.0])


class _SequentialPushExpert(ScriptedExpert):
    """Runs a list of (box index, goal) pushes, then re-pushes boxes that drifted."""

    def _start_plan(self, obs: np.ndarray, rng: np.random.Generator, plan) -> None:
        self.pusher = BoxPusher(GridPlanner(), speed=float(rng.uniform(*SPEED_FACTOR)))
        self.plan = [
            (i, np.asarray(g) + rng.uniform(-GOAL_JITTER, GOAL_JITTER, 2)) for i, g in plan
        ]
        self.goals = dict(self.plan)
        self.queue = list(self.plan)
        self.idle = np.zeros(2, dtype=np.float32)
        self._next(obs)

    def _next(self, obs: np.ndarray) -> bool:
        if not self.queue:  # final pass: any box farther than RECHECK from its goal
            boxes = BoxPusher.boxes(obs)
            for i, goal in self.goals.items():
                if np.linalg.norm(boxes[i] - goal) > RECHECK:
                    self.queue.append((i, goal))
                    break
        if not self.queue:
            return False
        index, goal = self.queue.pop(0)
        self.pusher.start(index, goal)
        return True

    def act(self, obs: np.ndarray) -> np.ndarray:
        for _ in range(3):
            action = self.pusher.act(obs)
            if action is not None:
                return action.astype(np.float32)
            if not self._next(obs):
                return self.idle
        return self.idle


class PushingExpert(_SequentialPushExpert):
    """Pushes the box of its mode to the mode's target first, then the other box to the other
    target (modes: ``vfp_envs.pushing.MODE_NAMES``)."""

    env_id = "vfp/Pushing-v0"
    num_modes = PUSHING_MODES

    @property
    def mode_names(self) -> tuple[str, ...]:
        return PUSHING_MODE_NAMES

    def _plan(self, obs: np.ndarray, rng: np.random.Generator) -> None:
        first, target = divmod(self.mode, 2)
        plan = [(first, TARGETS[target]), (1 - first, TARGETS[1 - target])]
        self._start_plan(obs, rng, plan)


#: Goal slots inside the colour zones, per colour, in the order they are filled (back row
#: first, so a later box never has to pass a placed one): 0.10 m apart at y = 0.31 for up to
#: two boxes of a colour; with three, two at the back (y = 0.355) and one in front (0.265).
SORT_SLOTS = {
    1: {0: [(0.40, 0.31)], 1: [(0.625, 0.31)]},
    2: {0: [(0.35, 0.31), (0.45, 0.31)], 1: [(0.575, 0.31), (0.675, 0.31)]},
    3: {
        0: [(0.35, 0.355), (0.45, 0.355), (0.40, 0.265)],
        1: [(0.575, 0.355), (0.675, 0.355), (0.625, 0.265)],
    },
}


class SortingExpert(_SequentialPushExpert):
    """Sorts the boxes in the colour order of its mode (``colour_sequences(num_boxes)``): each
    step pushes the unsorted box of that colour farthest forward (largest y: nothing stands
    between it and the zones) to the next free slot of its zone."""

    env_id = "vfp/Sorting-v0"

    def __init__(self, num_boxes: int = 4) -> None:
        super().__init__()
        self.sequences = colour_sequences(num_boxes)
        self.num_boxes = num_boxes
        self.num_modes = len(self.sequences)

    @property
    def mode_names(self) -> tuple[str, ...]:
        return sequence_names(self.num_boxes)

    def _plan(self, obs: np.ndarray, rng: np.random.Generator) -> None:
        n = (len(obs) - 4) // 4
        if n != self.num_boxes:
            raise ValueError(
                f"observation holds {n} boxes; this SortingExpert was made for "
                f"num_boxes={self.num_boxes}"
            )
        half = n // 2
        boxes = BoxPusher.boxes(obs)
        remaining = {0: list(range(half)), 1: list(range(half, n))}
        slots = {c: list(SORT_SLOTS[half][c]) for c in (0, 1)}
        plan = []
        for colour in self.sequences[self.mode]:
            index = max(remaining[colour], key=lambda i: boxes[i, 1])
            remaining[colour].remove(index)
            plan.append((index, slots[colour].pop(0)))
        self._start_plan(obs, rng, plan)
