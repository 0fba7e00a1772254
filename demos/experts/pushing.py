"""Scripted experts of ``vfp/Pushing-v0`` and ``vfp/Sorting-v0``: box-pushing controllers.

Both controllers push one box at a time to a goal point, seeing only observations.

``FeedbackPusher`` (Pushing) makes every action a function of the current observation (given
the box it pushes and its goal), so a policy that sees the observations can imitate it (no
replan timer, phase hysteresis or back-off counter the policy cannot see):

1. **Box route**: from the box to its goal around the other boxes (``BOX_CLEARANCES``; a box
   shoved into another is the main hazard of these tasks) and ``BOX_MARGIN`` inside the
   workspace, on a tangent visibility graph (``TangentPlanner``) recomputed every step; the
   push direction d points from the box to its route ``BOX_LOOKAHEAD`` ahead.
2. **Push** while the rod is in the cone behind the box (``CONE_ANGLE``, ``CONE_RANGE``): along
   d at ``FEEDBACK_PUSH_SPEED``, correcting sideways toward the box's centre line
   (``FEEDBACK_LATERAL_GAIN``), slower the farther off the line it is.
3. **Travel** otherwise: out of any box's ``ROD_CLEARANCE`` circle radially, then along the
   tangent route around the boxes to the park point ``PARK_BEHIND`` behind the box.

A push ends ``GOAL_TOLERANCE`` from the goal, or within ``FINISH_RADIUS`` once the rod leaves
the cone. Against ``BoxPusher`` it re-approaches a box far less often and turns its action
direction less per step (docs/results/pushing.md).

``BoxPusher`` (Sorting) plans the box path with A* on a 1 cm grid (shortcut by line of sight)
and keeps it while the box follows it; the rod approaches on A* routes replanned every
``REPLAN_EVERY`` steps; it pushes along d at ``PUSH_SPEED`` with the same kind of sideways
correction (``LATERAL_GAIN``, ``DRIFT_LEAD``, capped at ``DRIFT_CAP``), re-approaches when it
ends up nearly level with the box, off the push line, or pushing more than ``ANGLE_LIMIT``
off the push direction, stops ``GOAL_TOLERANCE`` from the goal (a box slides < 1 cm after the
rod stops) and backs off. A push still unfinished after ``MAX_PUSH_STEPS`` is given up (both).

The task experts choose the order (and targets) from the mode; after the planned pushes a
final pass re-pushes any box that drifted more than ``RECHECK`` from its goal.
"""

from __future__ import annotations

import heapq
import math

import numpy as np

from demos.experts.base import ScriptedExpert
from vfp_envs.pushing import BASE_OBS_DIM as PUSHING_BASE_OBS_DIM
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
#: Sides of the polygons the tangent planner puts around circles (15 deg turns per vertex).
TANGENT_SIDES = 24
#: Push cone of ``FeedbackPusher``: the rod pushes while it is within this angle of the line
#: behind the box (degrees) and this close to the box centre (metres; the park point is
#: 0.075 behind).
CONE_ANGLE, CONE_RANGE = 30.0, 0.09
#: ``FeedbackPusher``'s sideways correction: gain on the box's offset from the push line (as
#: ``LATERAL_GAIN``, but with no term on the box's velocity, so that the action is a function
#: of one observation).
FEEDBACK_LATERAL_GAIN = 0.8
#: ``FeedbackPusher``'s push speed, metres per step: a policy executing 8-step action chunks
#: corrects the box once per 8 x this of push, so a slower push leaves it more corrections per
#: centimetre before the box turns away; fast enough that the longest episodes stay well
#: inside the step limit.
FEEDBACK_PUSH_SPEED = 0.0035
#: ``FeedbackPusher`` ends a push this close to the goal once the rod leaves the push cone (the
#: box -> goal direction swings fast near the goal, where re-approaches happened). Equal to
#: ``RECHECK``, so the final pass leaves such boxes alone.
FINISH_RADIUS = 0.03
#: ``FeedbackPusher`` leaves a box's clearance circle radially while it is deeper inside it
#: than this (metres) and not pushing.
BACK_OFF_SLACK = 0.005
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


#: Where box paths are planned: the workspace shrunk by ``BOX_MARGIN`` on every side.
BOX_BOUNDS = (
    GRID_BOUNDS[0] + BOX_MARGIN,
    GRID_BOUNDS[1] - BOX_MARGIN,
    GRID_BOUNDS[2] + BOX_MARGIN,
    GRID_BOUNDS[3] - BOX_MARGIN,
)


class _Pusher:
    """State both pushers share: the rod's planner, the box-path planner, speed, box and goal."""

    def __init__(self, planner, box_planner, speed: float) -> None:
        self.planner, self.box_planner, self.speed = planner, box_planner, speed
        self.index = -1
        self.goal = np.zeros(2)

    def start(self, index: int, goal: np.ndarray) -> None:
        self.index, self.goal = index, np.asarray(goal, dtype=np.float64)
        self.prev_box: np.ndarray | None = None
        self.steps = 0

    @staticmethod
    def boxes(obs: np.ndarray) -> np.ndarray:
        return np.asarray(obs[4:], dtype=np.float64).reshape(-1, 4)[:, :2]

    def _observe(self, obs: np.ndarray) -> tuple[np.ndarray, ...]:
        """One step's reading: desired, rod, all boxes, this box and its velocity (the
        difference of two observations); counts the step."""
        desired = np.asarray(obs[:2], dtype=np.float64)
        rod = np.asarray(obs[2:4], dtype=np.float64)
        boxes = self.boxes(obs)
        box = boxes[self.index]
        velocity = np.zeros(2) if self.prev_box is None else box - self.prev_box
        self.prev_box = box.copy()
        self.steps += 1
        return desired, rod, boxes, box, velocity


class BoxPusher(_Pusher):
    """Pushes box ``index`` of a box task to ``goal``; ``act`` returns None once it is there."""

    def __init__(self, planner: GridPlanner, speed: float = 1.0) -> None:
        super().__init__(planner, GridPlanner(BOX_BOUNDS), speed)

    def start(self, index: int, goal: np.ndarray) -> None:
        super().start(index, goal)
        self.phase = "approach"
        self.route: np.ndarray | None = None
        self.route_age = REPLAN_EVERY
        self.back_off_steps = 0
        self.box_path: np.ndarray | None = None
        self.box_clearance = BOX_CLEARANCES[0]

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
        desired, rod, boxes, box, velocity = self._observe(obs)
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


class TangentPlanner:
    """Shortest routes around circles on a visibility graph, a pure function of its input.

    The nodes are the vertices of a polygon of ``TANGENT_SIDES`` sides circumscribed about
    every circle (so the edge between neighbours never enters the circle; a route around a
    circle follows it like an arc), plus the start and the goal; edges join every pair that
    sees each other past all circles. Unlike A* on a grid, whose shortcut paths jump between
    cell corners and change with the cell the rod is in, the route changes smoothly with the
    state, so it can be recomputed at every step (no replan timer to remember)."""

    def __init__(self, bounds=GRID_BOUNDS, sides: int | None = None) -> None:
        self.bounds = bounds
        sides = TANGENT_SIDES if sides is None else sides
        angles = 2 * math.pi * np.arange(sides) / sides
        self.ring = np.stack([np.cos(angles), np.sin(angles)], axis=1) / math.cos(math.pi / sides)

    def plan(
        self, start: np.ndarray, goal: np.ndarray, circles: np.ndarray, fallback: bool = True
    ) -> np.ndarray | None:
        """Waypoints from ``start`` to ``goal`` around ``circles`` (rows x, y, r); circles that
        contain the start or goal are shrunk to exclude them. Without a route: the straight
        line, or None when ``fallback`` is False."""
        start, goal = np.asarray(start, np.float64), np.asarray(goal, np.float64)
        circles = np.asarray(circles, dtype=np.float64).reshape(-1, 3).copy()
        for p in (start, goal):
            if len(circles):
                d = np.linalg.norm(circles[:, :2] - p, axis=1)
                circles[:, 2] = np.where(d < circles[:, 2], d - 1e-3, circles[:, 2])
        if GridPlanner.clear(start, goal, circles):
            return np.array([start, goal])
        nodes = (circles[:, None, :2] + circles[:, None, 2:] * self.ring[None]).reshape(-1, 2)
        x0, x1, y0, y1 = self.bounds
        inside = (nodes[:, 0] >= x0) & (nodes[:, 0] <= x1) & (nodes[:, 1] >= y0)
        inside &= nodes[:, 1] <= y1
        dist = np.linalg.norm(nodes[:, None] - circles[None, :, :2], axis=-1)
        nodes = nodes[inside & np.all(dist >= circles[:, 2] - 1e-9, axis=1)]
        pts = np.vstack([start, goal, nodes])
        seen = self._visible(pts, circles)
        cost = np.where(seen, np.linalg.norm(pts[:, None] - pts[None], axis=-1), np.inf)
        order = self._dijkstra(cost)
        if order is None:
            return np.array([start, goal]) if fallback else None
        return pts[order]

    @staticmethod
    def _visible(pts: np.ndarray, circles: np.ndarray) -> np.ndarray:
        """[N, N] whether segment i-j stays outside every circle (a hair's tolerance, since
        polygon edges touch their circle)."""
        a, ab = pts[:, None, None, :], (pts[None, :, None, :] - pts[:, None, None, :])
        c = circles[None, None, :, :2]
        denom = np.maximum((ab * ab).sum(-1), 1e-12)
        t = np.clip(((c - a) * ab).sum(-1) / denom, 0.0, 1.0)
        gap = np.linalg.norm(a + t[..., None] * ab - c, axis=-1)
        return np.all(gap >= circles[:, 2] - 1e-6, axis=-1)

    @staticmethod
    def _dijkstra(cost: np.ndarray) -> list[int] | None:
        """Node indices of the cheapest path from node 0 to node 1 of the dense ``cost``."""
        n = len(cost)
        best = np.full(n, np.inf)
        best[0] = 0.0
        parent = np.full(n, -1)
        done = np.zeros(n, dtype=bool)
        while True:
            cur = int(np.argmin(np.where(done, np.inf, best)))
            if not np.isfinite(best[cur]) or done[cur]:
                return None
            if cur == 1:
                break
            done[cur] = True
            new = best[cur] + cost[cur]
            better = (new < best) & ~done
            best[better], parent[better] = new[better], cur
        out = [1]
        while out[-1] != 0:
            out.append(int(parent[out[-1]]))
        return out[::-1]


class FeedbackPusher(_Pusher):
    """Pushes box ``index`` to ``goal`` with actions that are a function of the observation.

    Demonstrations are imitated by policies that see the last two observations, so nothing
    the expert does may depend on what they cannot see (a replan timer, a phase kept with
    hysteresis, a back-off counter). Every step, from the observation alone:

    1. the box's route to its goal (``TangentPlanner``, ``BOX_CLEARANCES`` from the other
       boxes, ``BOX_MARGIN`` inside the workspace) gives the push direction d (box -> the
       point ``BOX_LOOKAHEAD`` along it);
    2. if the rod is in the push cone behind the box (at most ``CONE_ANGLE`` off -d and
       ``CONE_RANGE`` from the box centre) it pushes along d at ``FEEDBACK_PUSH_SPEED``, correcting
       sideways toward the box's centre line (``FEEDBACK_LATERAL_GAIN``), slower the farther it
       is off;
    3. otherwise it travels at ``TRAVEL_SPEED`` along the tangent route around the boxes
       (``ROD_CLEARANCE``) to the park point ``PARK_BEHIND`` behind the box, leaving a box's
       clearance circle radially first when it is inside one.

    ``act`` returns None once the box is ``GOAL_TOLERANCE`` from its goal, or ``FINISH_RADIUS``
    once the rod is out of the cone (or, a safety net, after ``MAX_PUSH_STEPS``)."""

    def __init__(self, planner: TangentPlanner | None = None, speed: float = 1.0) -> None:
        super().__init__(planner or TangentPlanner(), TangentPlanner(BOX_BOUNDS), speed)

    def start(self, index: int, goal: np.ndarray) -> None:
        super().start(index, goal)
        #: "push" or "travel": what the last action did (for diagnostics; never read back).
        self.regime = "travel"

    def _waypoint(self, boxes: np.ndarray) -> np.ndarray:
        """Where the box heads: the goal, or the point ``BOX_LOOKAHEAD`` along its route."""
        box = boxes[self.index]
        others = np.delete(boxes, self.index, axis=0)
        path = None
        for clearance in BOX_CLEARANCES:
            circles = np.column_stack([others, np.full(len(others), clearance)])
            path = self.box_planner.plan(box, self.goal, circles, fallback=False)
            if path is not None:
                break
        if path is None or len(path) <= 2:
            return self.goal
        return _along(path, box, BOX_LOOKAHEAD)

    def act(self, obs: np.ndarray) -> np.ndarray | None:
        desired, rod, boxes, box, _ = self._observe(obs)
        remaining = float(np.linalg.norm(self.goal - box))
        if remaining < GOAL_TOLERANCE or self.steps > MAX_PUSH_STEPS:
            return None
        waypoint = self._waypoint(boxes)
        d = _unit(waypoint - box)
        n = np.array([-d[1], d[0]])
        rel = box - rod
        along, lateral = float(rel @ d), float(rel @ n)
        reach = along * math.tan(math.radians(CONE_ANGLE))
        pushing = 0.0 < along < CONE_RANGE and abs(lateral) < reach
        if not pushing and remaining < FINISH_RADIUS:
            return None  # near enough; going round again for the last centimetre is not worth it
        if pushing:
            speed = min(FEEDBACK_PUSH_SPEED * self.speed, remaining * 0.5 + 1e-3)
            speed *= 1.0 - abs(lateral) / reach  # re-centre before pushing on
            self.regime = "push"
            move = speed * d + FEEDBACK_LATERAL_GAIN * lateral * n
            return BoxPusher._toward(desired, rod + LEAD * move, MAX_DELTA)
        self.regime = "travel"
        step = TRAVEL_SPEED * self.speed
        away = rod - boxes
        gap = np.linalg.norm(away, axis=1)
        deepest = int(np.argmin(gap - ROD_CLEARANCE))
        if gap[deepest] < ROD_CLEARANCE - BACK_OFF_SLACK:  # inside a box's circle: leave it
            return BoxPusher._toward(desired, rod + LEAD * step * _unit(away[deepest]), MAX_DELTA)
        park = box - PARK_BEHIND * d
        circles = np.column_stack([boxes, np.full(len(boxes), ROD_CLEARANCE)])
        route = self.planner.plan(rod, park, circles)
        carrot = next((p for p in route[1:] if np.linalg.norm(p - rod) > 1e-3), route[-1])
        step = min(step, float(np.linalg.norm(carrot - rod)))
        return BoxPusher._toward(desired, rod + LEAD * step * _unit(carrot - rod), MAX_DELTA)


class _SequentialPushExpert(ScriptedExpert):
    """Runs a list of (box index, goal) pushes, then re-pushes boxes that drifted."""

    def _make_pusher(self, speed: float) -> _Pusher:
        """The controller that pushes one box at a time, its speeds scaled by ``speed``."""
        raise NotImplementedError

    def _start_plan(self, obs: np.ndarray, rng: np.random.Generator, plan) -> None:
        self.pusher = self._make_pusher(float(rng.uniform(*SPEED_FACTOR)))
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

    def _make_pusher(self, speed: float) -> FeedbackPusher:
        return FeedbackPusher(speed=speed)

    @property
    def mode_names(self) -> tuple[str, ...]:
        return PUSHING_MODE_NAMES

    def _plan(self, obs: np.ndarray, rng: np.random.Generator) -> None:
        first, target = divmod(self.mode, 2)
        plan = [(first, TARGETS[target]), (1 - first, TARGETS[1 - target])]
        self._start_plan(obs[:PUSHING_BASE_OBS_DIM], rng, plan)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The pushers read the absolute part of the observation (its first 12 entries; the
        rod-relative features after it repeat what they compute themselves)."""
        return super().act(np.asarray(obs)[:PUSHING_BASE_OBS_DIM])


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

    def _absolute(self, obs: np.ndarray) -> np.ndarray:
        """The absolute part of a Sorting observation (``4 + 4 n`` values; the rod-relative
        features after it, ``2 + 4 n`` values when present, repeat what the pushers compute)."""
        n, base = self.num_boxes, 4 + 4 * self.num_boxes
        if len(obs) not in (base, base + 2 + 4 * n):
            raise ValueError(
                f"observation of {len(obs)} values does not hold {n} boxes; this SortingExpert "
                f"was made for num_boxes={n}"
            )
        return np.asarray(obs)[:base]

    def act(self, obs: np.ndarray) -> np.ndarray:
        return super().act(self._absolute(obs))

    def _make_pusher(self, speed: float) -> BoxPusher:
        return BoxPusher(GridPlanner(), speed=speed)

    def _plan(self, obs: np.ndarray, rng: np.random.Generator) -> None:
        obs = self._absolute(obs)
        n = self.num_boxes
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
