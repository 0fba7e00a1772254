"""How multi-modal is a demonstration dataset, and where: the averaging gap of its action chunks.

Flow matching regresses, at every state, the average of the action chunks demonstrated from
there; integrated in one step from t = 0 it outputs that average, the conditional mean
``E[a | s]``, which may match no demonstration (the mean of "left of the obstacle" and "right of
it" drives into it). :func:`ambiguity` measures, before any training, how far that average lies
from what the demonstrations do, state by state.

A state is a training window, exactly as :class:`~demos.SequenceDataset` builds them: the
``n_obs_steps`` observations that condition the policies and the ``horizon``-step action chunk
they regress, padded at episode ends by repeating the first / last step. Per state:

1. **Neighbours**: the ``k`` nearest windows of *other* episodes, at most one per episode (its
   nearest window), by Euclidean distance between the flattened observation windows in min-max
   normalised units (each dimension scaled as the policies' normaliser scales it to [-1, 1]).
   One window per episode keeps a slow demonstration from filling the neighbourhood with its own
   consecutive steps: the neighbourhood is the ``k`` demonstrations that pass closest.
2. **Chunk distance** ``d(a, b) = mean_t ||a_t - b_t||``: the Euclidean norm per step, averaged
   over the chunk's ``horizon`` steps, in the env's action units. With ``actions="absolute"``
   (target positions) every chunk is first taken relative to its own first action, ``a_t -
   a_0``: neighbours start from slightly different states, and targets carry that difference
   whole where displacements do not. The price: two modes whose targets differ by a constant
   offset from the first step on, and move alike, read as one.
3. **Local modes**: single-linkage clusters of the ``k`` neighbour chunks under ``d``, cut at
   ``tau = max(SPREAD_FACTOR * s, MIN_SEPARATION * m)``, where ``s`` is the median over the
   chunks of the distance to their nearest other chunk (how far apart noise alone puts chunks of
   one mode) and ``m`` the motion (5). Two groups of chunks are two modes when no chunk of one
   lies within ``tau`` of a chunk of the other. Every cluster counts, singletons included.
4. **Averaging gap** ``g = min_c d(mean chunk, centre_c)``: the distance from the mean of the
   ``k`` chunks (what a one-step averaging policy outputs) to the nearest mode centre (the mean
   of one cluster's chunks). With one mode the centre *is* the mean and ``g = 0`` however noisy
   the chunks are; the distance to the nearest single chunk would not do: in a chunk of
   ``horizon x action_dim`` numbers every noisy chunk lies about as far from the cloud's mean as
   the noise is large.
5. **Motion** ``m``: the mean over the ``k`` chunks of ``mean_t ||a_t - r_t||``, what a chunk
   moves per step: ``r_t = 0`` for ``actions="delta"`` (displacements or velocities, as in every
   ``vfp/*`` task), ``r_t = a_0`` for ``actions="absolute"`` (target positions: the chunk's
   displacement from its first action). The **gap fraction** is
   ``f = g / max(m, MOTION_FLOOR * median_states(m))``, so states where the demos stand still do
   not divide by zero. Two equally likely modes that move in opposite directions give
   ``f = 1``; two diagonals 90 degrees apart ``f = 0.71``.

The neighbour search is exact: squared distances to every window by blocks of matrix products
(a KD-tree degrades to a slower brute force in the tens of dimensions that two stacked
observations reach), the nearest window per other episode by a segmented minimum. Its cost
grows with (states analysed) x (all states), so larger datasets are analysed on a uniform draw
of ``max_states`` states (20,000 by default) whose neighbours are searched among all states.

Per dataset: the **score** is the share of states with ``f > threshold`` (default 0.25: the
averaged chunk is off the nearest demonstrated behaviour by more than a quarter of its motion),
next to the mean gap ``g`` (action units per step) and mean ``f``; the same per ground-truth
mode (the episodes' ``demo_mode`` labels, as ``SequenceDataset.window_mode`` reads them) and per
decision point, for tasks whose ``decision_point(observation, mode)`` names them
(``vfp/Avoiding-v0``: the obstacle row ahead).

How ``k`` and ``horizon`` move the score: ``k`` sets how far a neighbourhood reaches. Where
the demonstrations are sparse (few per mode, ``k`` a sizeable share of the episodes) it reaches
demonstrations that pass farther away, whose chunks differ because their states differ, not
because a choice is made, and that reads as ambiguity; so the score falls as a dataset grows,
towards the ambiguity of the task itself, and scores compare best between datasets of similar
size (read a small dataset's score as an upper bound). A mode that fewer than about ``k / 4``
neighbours follow barely moves the mean, so a small ``k`` misses rare branches and leaves single
states noisy. The gap is measured over the whole chunk, so a longer ``horizon`` sees a branch
that lies ahead earlier (more states score) and more strongly (the branches have diverged
further by the chunk's end); ``horizon = 1`` scores only the disagreement in the next action.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from demos.dataset import SequenceDataset, _flat_observation_key, load_minari, min_max_scale

__all__ = ["AmbiguityReport", "ambiguity", "plot_ambiguity"]

#: Clusters split only where their chunks lie this many times the within-mode spread apart
#: (the median nearest-other-chunk distance): a Gaussian cloud's longest single-linkage edge is
#: close to its median nearest-neighbour distance in the dimensions of a chunk.
SPREAD_FACTOR = 3.0
#: ... and at least this fraction of the motion apart: noise-free chunks that vary smoothly
#: with the state (spread near 0) are one mode until they differ by a quarter of a step's motion.
MIN_SEPARATION = 0.25
#: The gap fraction divides by at least this fraction of the dataset's median motion.
MOTION_FLOOR = 0.1
#: Default share-of-motion threshold of the score.
DEFAULT_THRESHOLD = 0.25
#: Default number of states analysed (drawn uniformly from larger datasets).
DEFAULT_MAX_STATES = 20_000
#: Action conventions the motion is measured in.
ACTION_KINDS = ("delta", "absolute")

_BATCH_ELEMENTS = 1 << 22  # floats per batch of pairwise chunk differences
_BLOCK_ELEMENTS = 1 << 24  # squared distances per block of the neighbour search


@dataclass(eq=False)
class AmbiguityReport:
    """How multi-modal a dataset is per state, as :func:`ambiguity` measures it.

    The per-dataset numbers are fields; ``to_dict`` / ``save_json`` write them (the per-state
    arrays stay in memory, for :func:`plot_ambiguity` and your own analysis).

    Attributes:
        dataset_id, env_id: the Minari dataset and the env it was recorded on (None if unknown).
        k, n_obs_steps, horizon, n_action_steps: neighbourhood size and windowing.
        threshold: gap fraction above which a state counts as ambiguous.
        actions: ``"delta"`` or ``"absolute"``, how the motion is measured.
        range_eps: the normaliser's range epsilon the states were scaled with.
        total_states: training windows in the dataset; ``n_states`` of them were analysed.
        score: share of states whose gap fraction exceeds ``threshold``.
        mean_gap: mean averaging gap, env action units per step.
        mean_fraction: mean gap fraction (gap over motion).
        multimodal_share: share of states with more than one local mode.
        per_mode: per ground-truth mode id (as a string): ``name``, ``n_states``, ``score``,
            ``mean_gap``, ``mean_fraction``, ``mean_local_modes``; empty without mode labels.
        per_decision_point: the same per decision-point index of the task, None when the task
            declares none.
        gap, fraction, local_modes, motion: per state (window), see the module docstring.
        window_episode, window_start, window_mode: episode, start step and demo mode per state.
        state: the current (last) observation of each state's window, env units.
        episode_lengths: steps per episode.
        geometry: the task's ``map_geometry()`` for planar tasks, else None.
        mode_names: the task's mode names (empty when the env declares none).
    """

    dataset_id: str
    env_id: str | None
    k: int
    n_obs_steps: int
    horizon: int
    n_action_steps: int
    threshold: float
    actions: str
    range_eps: float
    total_states: int
    score: float
    mean_gap: float
    mean_fraction: float
    multimodal_share: float
    per_mode: dict[str, dict[str, Any]]
    per_decision_point: dict[str, dict[str, Any]] | None
    gap: np.ndarray = field(repr=False)
    fraction: np.ndarray = field(repr=False)
    local_modes: np.ndarray = field(repr=False)
    motion: np.ndarray = field(repr=False)
    window_episode: np.ndarray = field(repr=False)
    window_start: np.ndarray = field(repr=False)
    window_mode: np.ndarray = field(repr=False)
    state: np.ndarray = field(repr=False)
    episode_lengths: np.ndarray = field(repr=False)
    geometry: dict[str, Any] | None = field(default=None, repr=False)
    mode_names: tuple[str, ...] = ()

    @property
    def n_states(self) -> int:
        """Number of states (training windows) analysed (``max_states`` of larger datasets)."""
        return len(self.gap)

    @property
    def n_episodes(self) -> int:
        """Number of episodes in the dataset."""
        return len(self.episode_lengths)

    def to_dict(self) -> dict[str, Any]:
        """The per-dataset fields, JSON-ready."""
        return {
            "dataset_id": self.dataset_id,
            "env_id": self.env_id,
            "n_episodes": self.n_episodes,
            "n_states": self.n_states,
            "total_states": self.total_states,
            "k": self.k,
            "n_obs_steps": self.n_obs_steps,
            "horizon": self.horizon,
            "n_action_steps": self.n_action_steps,
            "threshold": self.threshold,
            "actions": self.actions,
            "range_eps": self.range_eps,
            "score": self.score,
            "mean_gap": self.mean_gap,
            "mean_fraction": self.mean_fraction,
            "multimodal_share": self.multimodal_share,
            "per_mode": self.per_mode,
            "per_decision_point": self.per_decision_point,
        }

    def save_json(self, path: str | Path) -> Path:
        """Write :meth:`to_dict` to ``path`` (parents created); returns the path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=2))
        return path

    def format(self) -> str:
        """A short table: the score and mean gap, per mode and per decision point."""
        lines = [
            f"ambiguity of {self.dataset_id} ({self.env_id or 'env unknown'}): "
            f"{self.n_episodes} episodes, {self.n_states} of {self.total_states} states, "
            f"k={self.k}, horizon={self.horizon}, n_obs_steps={self.n_obs_steps}",
            f"score {self.score:.3f} (share of states whose averaging gap exceeds "
            f"{self.threshold:g} of the chunk's motion)",
            f"mean gap {self.mean_gap:.4g} (action units per step), mean gap/motion "
            f"{self.mean_fraction:.3f}, states with > 1 local mode {self.multimodal_share:.1%}",
        ]
        for title, groups in (("mode", self.per_mode), ("decision", self.per_decision_point)):
            if not groups:
                continue
            lines.append(
                f"  {title:>8s} {'name':24s} {'states':>7s} {'score':>6s} {'mean gap':>9s}"
            )
            for key, row in groups.items():
                lines.append(
                    f"  {key:>8s} {row.get('name', ''):24s} {row['n_states']:7d} "
                    f"{row['score']:6.3f} {row['mean_gap']:9.4g}"
                )
        return "\n".join(lines)


def ambiguity(
    dataset_id: str,
    *,
    n_obs_steps: int = 2,
    horizon: int = 16,
    k: int = 8,
    n_action_steps: int | None = None,
    threshold: float = DEFAULT_THRESHOLD,
    actions: str = "delta",
    range_eps: float = 1e-6,
    max_states: int | None = DEFAULT_MAX_STATES,
    seed: int = 0,
    progress: bool = True,
) -> AmbiguityReport:
    """Per-state averaging gap and local mode count of a Minari dataset; see the module docstring.

    Args:
        dataset_id: a Minari dataset with a flat (1-D) Box observation and action space (or a
            goal-env Dict space with a 1-D Box ``observation`` entry, read through it as the
            policies train on it).
        n_obs_steps, horizon: the windowing, the policies' defaults unless given.
        k: neighbour demonstrations per state (fewer than the dataset's episodes).
        n_action_steps: sets the padding after episode ends, as in training; default the task's
            ``TaskSpec.n_action_steps`` or the policies' 8, at most ``horizon - n_obs_steps + 1``.
        threshold: gap fraction above which a state counts as ambiguous (the score).
        actions: ``"delta"`` (actions are displacements / velocities) or ``"absolute"`` (target
            positions); sets how a chunk's motion is measured.
        range_eps: the normaliser's ``range_eps`` (``PolicyConfig.range_eps``), so that the
            distances between states are the ones the policies see.
        max_states: analyse at most this many states, drawn uniformly without replacement
            (their neighbours are still searched among all states); None analyses every state.
            The score's standard error at 20,000 states is below 0.004.
        seed: seed of that draw.
        progress: show progress bars over the neighbour search and the gaps.
    """
    _check_arguments(n_obs_steps, horizon, k, n_action_steps, threshold, actions)
    if max_states is not None and (isinstance(max_states, bool) or max_states < 1):
        raise ValueError(f"max_states={max_states!r}; expected an integer >= 1 or None")
    if not (math.isfinite(range_eps) and range_eps > 0):
        raise ValueError(f"range_eps={range_eps!r}; expected a positive number")
    data = load_minari(dataset_id)
    _check_spaces(dataset_id, data)
    env_id, task, env = _task(data)
    try:
        if n_action_steps is None:
            declared = task.task_spec.n_action_steps if task is not None else None
            n_action_steps = min(declared or 8, horizon - n_obs_steps + 1)
        windows = SequenceDataset(dataset_id, n_obs_steps, horizon, n_action_steps)
        n_episodes = len(windows.episode_lengths)
        if k >= n_episodes:
            raise ValueError(
                f"k={k} neighbours per state, but {dataset_id!r} has {n_episodes} episodes: the "
                f"neighbours come from other episodes, so k must be at most {n_episodes - 1}"
            )
        batch = windows.get_batch(np.arange(len(windows)))
        states = _normalised_states(batch["obs"], windows.stats, range_eps)
        chunks = batch["action"].astype(np.float64)
        if actions == "absolute":  # compare where the chunks go, not where they start
            chunks = chunks - chunks[:, :1]
        query = np.arange(len(windows))
        if max_states is not None and max_states < len(query):
            query = np.sort(np.random.default_rng(seed).choice(query, max_states, replace=False))
        neighbours = _neighbours(states, windows.window_episode, query, k, progress)
        # motion: mean_t ||a_t - r_t|| per chunk (r_t = a_0 for targets, 0 for displacements)
        motion = np.linalg.norm(chunks, axis=-1).mean(axis=-1)[neighbours].mean(axis=1)
        floor = MOTION_FLOOR * float(np.median(motion))
        scale = np.maximum(motion, floor if floor > 0 else np.finfo(float).tiny)
        gap, local_modes = _gaps(chunks, neighbours, scale, progress)
        fraction = gap / scale

        current = batch["obs"][query, -1]
        modes = windows.window_mode[query]
        mode_names = tuple(getattr(task, "mode_names", ()) or ())
        per_mode = {}
        for mode in np.unique(modes[modes >= 0]).tolist():
            name = mode_names[mode] if mode < len(mode_names) else ""
            summary = _summary(gap, fraction, local_modes, modes == mode, threshold)
            per_mode[str(mode)] = {"name": name, **summary}
        per_point = _per_decision_point(task, current, modes, gap, fraction, local_modes, threshold)
        geometry = task.map_geometry() if task is not None else None
    finally:
        if env is not None:
            env.close()
    overall = _summary(gap, fraction, local_modes, np.ones(len(gap), bool), threshold)
    return AmbiguityReport(
        dataset_id=dataset_id,
        env_id=env_id,
        k=k,
        n_obs_steps=n_obs_steps,
        horizon=horizon,
        n_action_steps=n_action_steps,
        threshold=float(threshold),
        actions=actions,
        range_eps=float(range_eps),
        total_states=len(windows),
        score=overall["score"],
        mean_gap=overall["mean_gap"],
        mean_fraction=overall["mean_fraction"],
        multimodal_share=float((local_modes > 1).mean()),
        per_mode=per_mode,
        per_decision_point=per_point,
        gap=gap,
        fraction=fraction,
        local_modes=local_modes,
        motion=motion,
        window_episode=windows.window_episode[query],
        window_start=windows.window_start[query],
        window_mode=modes,
        state=current,
        episode_lengths=windows.episode_lengths,
        geometry=geometry,
        mode_names=mode_names,
    )


def _check_arguments(n_obs_steps, horizon, k, n_action_steps, threshold, actions) -> None:
    for name, value in (("n_obs_steps", n_obs_steps), ("horizon", horizon), ("k", k)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
            raise ValueError(f"{name}={value!r}; expected an integer >= 1")
    if horizon < n_obs_steps:
        raise ValueError(
            f"horizon={horizon} is shorter than n_obs_steps={n_obs_steps}; the chunk starts at "
            "the window's first observation, so expected horizon >= n_obs_steps"
        )
    if n_action_steps is not None and not 1 <= n_action_steps <= horizon - n_obs_steps + 1:
        raise ValueError(
            f"n_action_steps={n_action_steps!r}; expected 1..{horizon - n_obs_steps + 1} "
            f"(the executed actions must lie inside the horizon={horizon} chunk)"
        )
    if not (isinstance(threshold, int | float) and math.isfinite(threshold) and threshold >= 0):
        raise ValueError(f"threshold={threshold!r}; expected a fraction of motion >= 0")
    if actions not in ACTION_KINDS:
        raise ValueError(f"actions={actions!r}; expected one of {', '.join(ACTION_KINDS)}")


def _check_spaces(dataset_id: str, data) -> None:
    from gymnasium import spaces

    obs_space = data.observation_space
    key = _flat_observation_key(obs_space)
    spaces_to_check = (
        ("observation", obs_space[key] if key else obs_space),
        ("action", data.action_space),
    )
    for name, space in spaces_to_check:
        if not isinstance(space, spaces.Box) or len(space.shape) != 1:
            raise ValueError(
                f"dataset {dataset_id!r} has {name} space {space}; the ambiguity analysis needs "
                f"a flat Box {name} space (one 1-D vector per step; images, Dict and Tuple "
                "spaces are not supported, except a goal-env Dict with a 1-D Box "
                "'observation' entry)"
            )


def _task(data):
    """``(env id, task, env)`` of the env a dataset was recorded on; ``(id, None, None)`` when
    that env cannot be built here (then no modes, map or decision points are known)."""
    import gymnasium as gym

    import vfp_envs

    spec = data.env_spec
    if spec is None:
        return None, None, None
    if spec.id not in gym.registry and isinstance(spec.entry_point, str):
        gym.register(id=spec.id, entry_point=spec.entry_point)
    try:
        env = data.recover_environment()
    except Exception:  # an env of a package not installed here: analyse the data alone
        return spec.id, None, None
    return spec.id, vfp_envs.task_of(env), env


def _normalised_states(obs: np.ndarray, stats: dict, range_eps: float) -> np.ndarray:
    """Observation windows ``[N, n_obs_steps, obs_dim]`` flattened and scaled per dimension as
    ``policies.Normalizer`` scales them (:func:`~demos.dataset.min_max_scale`). The offset does
    not change distances, so it is left out."""
    scale, _ = min_max_scale(stats["obs"]["min"], stats["obs"]["max"], range_eps)
    return (obs.astype(np.float64) * scale).reshape(len(obs), -1)


def _neighbours(
    states: np.ndarray, episode: np.ndarray, query: np.ndarray, k: int, progress: bool
) -> np.ndarray:
    """Indices ``[len(query), k]`` of each queried state's nearest window in each of its ``k``
    nearest other episodes, nearest episode first.

    Exact, by brute force in blocks of queries: squared distances to every window through one
    matrix product per block, the nearest window per episode by a segmented minimum over the
    episode's windows (contiguous: ``SequenceDataset`` builds them episode by episode), which
    gives one window per episode directly. Float64 throughout: in float32 the expanded
    ``|x|^2 - 2 x.y + |y|^2`` loses the small distances that rank the nearest windows."""
    n = len(states)
    starts = np.flatnonzero(np.r_[True, episode[1:] != episode[:-1]])
    lengths = np.diff(np.r_[starts, n])
    block_of = np.cumsum(np.r_[False, episode[1:] != episode[:-1]])  # window -> episode block
    offsets = np.arange(lengths.max())
    x = states.astype(np.float64)
    norms = np.einsum("ij,ij->i", x, x)
    minus_2xt = -2.0 * x.T
    rows = max(1, _BLOCK_ELEMENTS // n)  # bounds the memory of one block of distances
    buffer = np.empty((min(rows, len(query)), n))
    out = np.empty((len(query), k), dtype=np.int64)
    blocks = range(0, len(query), rows)
    for lo in tqdm(blocks, desc="neighbours", unit="block", disable=not progress):
        q = query[lo : lo + rows]
        # Squared distances less the query's own |q|^2, which ranks nothing: |y|^2 - 2 q.y.
        d = np.matmul(x[q], minus_2xt, out=buffer[: len(q)])
        d += norms
        per_episode = np.minimum.reduceat(d, starts, axis=1)  # [r, episodes]
        per_episode[np.arange(len(q)), block_of[q]] = np.inf  # never the state's own episode
        near = np.argpartition(per_episode, k - 1, axis=1)[:, :k]
        order = np.argsort(np.take_along_axis(per_episode, near, axis=1), axis=1, kind="stable")
        near = np.take_along_axis(near, order, axis=1)  # [r, k] episode blocks, nearest first
        cols = starts[near][..., None] + offsets  # [r, k, longest episode]
        inside = offsets < lengths[near][..., None]
        flat = np.minimum(cols, n - 1).reshape(len(q), -1)
        within = np.where(inside, np.take_along_axis(d, flat, axis=1).reshape(cols.shape), np.inf)
        out[lo : lo + rows] = starts[near] + within.argmin(axis=-1)
    return out


def _gaps(
    chunks: np.ndarray, neighbours: np.ndarray, motion: np.ndarray, progress: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Averaging gap and local-mode count per state (``chunks`` float64), in batches."""
    n, k = neighbours.shape
    _, horizon, action_dim = chunks.shape
    size = max(1, _BATCH_ELEMENTS // (k * k * horizon * action_dim))
    gap = np.empty(n)
    local_modes = np.empty(n, dtype=np.int64)
    starts = range(0, n, size)
    for lo in tqdm(starts, desc="ambiguity", unit="batch", disable=not progress):
        sel = slice(lo, min(n, lo + size))
        gap[sel], local_modes[sel] = _gaps_of_batch(chunks[neighbours[sel]], motion[sel])
    return gap, local_modes


def _gaps_of_batch(c: np.ndarray, motion: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gap and mode count for neighbour chunks ``c [B, k, H, A]`` with motion ``[B]``."""
    b, k, horizon, action_dim = c.shape
    mean = c.mean(axis=1)
    dist = np.linalg.norm(c[:, :, None] - c[:, None], axis=-1).mean(axis=-1)  # [B, k, k]
    if k > 1:
        nearest = np.where(np.eye(k, dtype=bool), np.inf, dist).min(axis=-1)
        spread = np.median(nearest, axis=-1)
    else:
        spread = np.zeros(b)
    cut = np.maximum(SPREAD_FACTOR * spread, MIN_SEPARATION * motion)
    # Single-linkage clusters at the cut are the connected components of the graph linking
    # chunks within the cut; squaring its reachability matrix doubles the path length covered.
    reach = dist <= cut[:, None, None]
    for _ in range(max(1, math.ceil(math.log2(k)))):
        f = reach.astype(np.float32)
        reach = (f @ f) > 0
    label = reach.argmax(axis=-1)  # each component named by its first member
    member = label[:, :, None] == np.arange(k)  # [B, chunk, cluster]
    size = member.sum(axis=1)
    centres = np.einsum("bic,bid->bcd", member.astype(np.float64), c.reshape(b, k, -1))
    centres = centres / np.maximum(size, 1)[:, :, None]
    to_mean = np.linalg.norm(
        centres.reshape(b, k, horizon, action_dim) - mean[:, None], axis=-1
    ).mean(axis=-1)
    gap = np.where(size > 0, to_mean, np.inf).min(axis=-1)
    return gap, (size > 0).sum(axis=-1)


def _summary(gap, fraction, local_modes, sel, threshold) -> dict[str, Any]:
    return {
        "n_states": int(sel.sum()),
        "score": float((fraction[sel] > threshold).mean()),
        "mean_gap": float(gap[sel].mean()),
        "mean_fraction": float(fraction[sel].mean()),
        "mean_local_modes": float(local_modes[sel].mean()),
    }


def _per_decision_point(task, current, modes, gap, fraction, local_modes, threshold):
    """Per decision-point index, for tasks that answer ``decision_point(observation, mode)``."""
    if task is None:
        return None
    answers = [task.decision_point(o, int(m)) for o, m in zip(current, modes, strict=True)]
    # -1: a state near no decision point (the task answered None there).
    index = np.asarray([-1 if a is None else int(a[0]) for a in answers])
    if not (index >= 0).any():
        return None
    return {
        str(point): _summary(gap, fraction, local_modes, index == point, threshold)
        for point in np.unique(index[index >= 0]).tolist()
    }


def plot_ambiguity(report: AmbiguityReport, path: str | Path) -> Path:
    """PNG of where a dataset is ambiguous. Planar tasks (those with ``map_geometry()``): the
    workspace with every state coloured by its gap fraction, the demos drawn thinly beneath.
    Other datasets: the gap fraction along normalised episode time (40 bins), its mean and
    interquartile band over the states. Returns the path written."""
    import matplotlib

    matplotlib.use("Agg")  # headless; never opens a window
    import matplotlib.pyplot as plt

    from evaluation.plots import draw_map

    title = (
        f"{report.dataset_id}\nscore {report.score:.2f} "
        f"(gap > {report.threshold:g} of motion), k={report.k}, H={report.horizon}"
    )
    shown = np.clip(report.fraction, 0.0, 1.0)
    geometry = report.geometry
    if geometry is not None and "xy_slice" in geometry:
        order = np.lexsort((report.window_start, report.window_episode))
        episodes = np.split(order, np.flatnonzero(np.diff(report.window_episode[order])) + 1)
        lo, hi = geometry["xy_slice"]
        xy = report.state[:, lo:hi]
        fig, ax = plt.subplots(figsize=(5.2, 5.2))
        draw_map(ax, geometry)
        for rows in episodes:
            ax.plot(xy[rows, 0], xy[rows, 1], color="0.55", lw=0.4, alpha=0.6, zorder=1)
        up = np.argsort(shown, kind="stable")  # ambiguous states drawn last, on top
        dots = ax.scatter(
            xy[up, 0], xy[up, 1], c=shown[up], s=4, cmap="magma_r", vmin=0, vmax=1, zorder=2
        )
    else:
        fig, ax = plt.subplots(figsize=(6.4, 3.8))
        lengths = report.episode_lengths[report.window_episode]
        step = np.clip(report.window_start + report.n_obs_steps - 1, 0, lengths - 1)
        bins = np.minimum((step / np.maximum(lengths - 1, 1) * 40).astype(int), 39)
        centres, rows = (np.arange(40) + 0.5) / 40, [shown[bins == b] for b in range(40)]
        seen = np.array([len(r) > 0 for r in rows])
        quartiles = np.array([np.percentile(r, (25, 75)) for r in rows if len(r)])
        ax.fill_between(
            centres[seen], quartiles[:, 0], quartiles[:, 1], color="C3", alpha=0.2,
            lw=0, label="25-75% of states",
        )  # fmt: skip
        ax.plot(centres[seen], [r.mean() for r in rows if len(r)], color="C3", lw=2, label="mean")
        ax.axhline(report.threshold, color="k", lw=0.8, ls="--", label="threshold")
        ax.set_xlabel("normalised episode time")
        ax.set_ylabel("averaging gap / chunk motion")
        ax.set_ylim(0, 1.05)
        ax.legend(fontsize=8)
        dots = None
    ax.set_title(title, fontsize=9)
    if dots is not None:
        fig.colorbar(dots, ax=ax, fraction=0.046, pad=0.04, label="averaging gap / chunk motion")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
