"""Plots people would rather look at: trajectories over a task map, mode histograms."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # headless; never opens a window
    import matplotlib.pyplot as plt

    return plt


def _mode_colour(mode: int, num_modes: int):
    plt = _pyplot()
    if mode < 0:
        return (0.55, 0.55, 0.55, 0.6)
    cmap = plt.get_cmap("tab20" if num_modes <= 20 else "gist_rainbow")
    return cmap(mode / max(1, num_modes - (0 if num_modes <= 20 else 1)))


def _save(fig, path: str | Path) -> Path:
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    _pyplot().close(fig)
    return path


def draw_map(ax, geometry: Mapping[str, Any]) -> None:
    """Obstacles, targets, zones, finish line and start of a 2-D task
    (``env.unwrapped.map_geometry()``)."""
    plt = _pyplot()
    for x, y, r in geometry.get("circles", []):
        ax.add_patch(plt.Circle((x, y), r, color=(0.8, 0.15, 0.15), zorder=3))
    for x, y, r in geometry.get("targets", []):
        ax.add_patch(plt.Circle((x, y), r, fill=False, color="0.35", lw=1.2, ls="--", zorder=1))
    for ((x0, x1), (y0, y1)), colour in geometry.get("zones", []):
        ax.add_patch(plt.Rectangle((x0, y0), x1 - x0, y1 - y0, color=colour, alpha=0.15, zorder=0))
    if "finish_y" in geometry:
        ax.axhline(geometry["finish_y"], color="green", lw=1.5, ls="--", zorder=1)
    if "start" in geometry:
        ax.plot(*geometry["start"], marker="o", color="navy", ms=5, zorder=4)
    ax.set_xlim(*geometry["xlim"])
    ax.set_ylim(*geometry["ylim"])
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def plot_trajectory_panels(
    panels: Sequence[Mapping[str, Any]],
    geometry: Mapping[str, Any],
    path: str | Path,
    num_modes: int,
    suptitle: str | None = None,
) -> Path:
    """One panel per entry of ``panels``; each entry has ``title``, ``trajectories`` (list of
    [T, 2] xy arrays), ``colours_by`` (per trajectory one int - its mode - or an int array with
    one id per point, e.g. the expert that planned each step), optional
    ``colour_count`` (number of distinct ids, default ``num_modes``), ``label`` for the legend,
    ``failed`` (bools: failed rollouts are drawn dashed) and ``objects`` (thin grey-coloured
    object paths drawn underneath, as from :func:`object_paths`)."""
    plt = _pyplot()
    from matplotlib.collections import LineCollection

    n = len(panels)
    fig, axes = plt.subplots(1, n, figsize=(3.6 * n, 4.2), squeeze=False)
    for ax, panel in zip(axes[0], panels, strict=True):
        draw_map(ax, geometry)
        count = panel.get("colour_count", num_modes)
        failed = panel.get("failed", [False] * len(panel["trajectories"]))
        for xy, colour in panel.get("objects", []):
            ax.plot(xy[:, 0], xy[:, 1], color=colour, lw=0.6, alpha=0.35, zorder=1)
            ax.plot(xy[-1, 0], xy[-1, 1], marker="s", color=colour, ms=2.5, alpha=0.5, zorder=1)
        for traj, cid, bad in zip(panel["trajectories"], panel["colours_by"], failed, strict=True):
            traj = np.asarray(traj)
            ids = np.atleast_1d(np.asarray(cid))
            if bad:
                ax.plot(traj[:, 0], traj[:, 1], color=(0.1, 0.1, 0.1, 0.8), lw=0.9, ls=":")
            elif len(ids) == 1:
                colour = _mode_colour(int(ids[0]), count)
                ax.plot(traj[:, 0], traj[:, 1], color=colour, lw=0.9, alpha=0.75)
            else:  # one id per point (e.g. the expert that planned each step): coloured segments
                segments = np.stack([traj[:-1, :2], traj[1:, :2]], axis=1)
                colours = [_mode_colour(int(i), count) for i in ids[: len(segments)]]
                ax.add_collection(LineCollection(segments, colors=colours, lw=0.9, alpha=0.75))
        ax.set_title(panel["title"], fontsize=9)
        if panel.get("label"):
            ax.set_xlabel(panel["label"], fontsize=8)
    if suptitle:
        fig.suptitle(suptitle, fontsize=10)
    return _save(fig, path)


def object_paths(observations: Sequence[np.ndarray], geometry: Mapping[str, Any]) -> list:
    """(xy path, colour) of every object (box) per recorded observation sequence, for tasks
    whose ``map_geometry()`` names ``box_slices`` and ``box_colours``; empty otherwise."""
    slices, colours = geometry.get("box_slices", []), geometry.get("box_colours", [])
    return [
        (np.asarray(obs)[:, lo:hi], colour)
        for obs in observations
        for (lo, hi), colour in zip(slices, colours, strict=True)
    ]


def plot_mode_histograms(
    counts: Mapping[str, Sequence[int]], mode_names: Sequence[str], path: str | Path, title: str
) -> Path:
    """Grouped bar chart: how often each policy (key) ended in each mode."""
    plt = _pyplot()
    names = list(counts)
    k = len(mode_names)
    width = 0.8 / max(1, len(names))
    fig, ax = plt.subplots(figsize=(max(6, 0.38 * k + 2), 3.4))
    for i, name in enumerate(names):
        c = np.asarray(counts[name], dtype=float)
        ax.bar(np.arange(k) + i * width, c, width=width, label=name)
    ax.set_xticks(np.arange(k) + 0.4 - width / 2)
    ax.set_xticklabels(mode_names, rotation=70, fontsize=7, ha="right")
    ax.set_ylabel("successful rollouts")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_dataset(dataset_id: str, path: str | Path, max_episodes: int | None = None) -> Path:
    """All demo trajectories of a 2-D task dataset over its map, coloured by demo mode."""
    import vfp_envs
    from demos import load_minari

    data = load_minari(dataset_id)
    env = data.recover_environment()
    task = vfp_envs.task_of(env)
    geometry = task.map_geometry()
    if geometry is None:
        raise ValueError(
            f"{dataset_id!r} was recorded on {env.spec.id if env.spec else env}, which has no 2-D "
            "map to draw (only tasks with map_geometry(), e.g. vfp/Avoiding-v0)"
        )
    lo, hi = geometry["xy_slice"]
    trajs, modes, observations = [], [], []
    for i, ep in enumerate(data.iterate_episodes()):
        if max_episodes is not None and i >= max_episodes:
            break
        observations.append(np.asarray(ep.observations))
        trajs.append(observations[-1][:, lo:hi])
        info = ep.infos or {}
        modes.append(int(np.asarray(info.get("demo_mode", info.get("mode", [-1])))[-1]))
    num_modes = task.num_modes
    env.close()
    present = len(set(m for m in modes if m >= 0))
    return plot_trajectory_panels(
        [
            {
                "title": f"{dataset_id}: {len(trajs)} demos, {present}/{num_modes} modes",
                "trajectories": trajs,
                "colours_by": modes,
                "objects": object_paths(observations, geometry),
                "label": "rod coloured by mode; thin: box paths",
            }
        ],
        geometry,
        path,
        num_modes,
    )
