"""``vfp compare``: train (or load) several policies, evaluate them on the same seeds, and
report the paper-style table, ``results.json``, trajectory and mode plots, and videos.

>>> report = compare(CompareConfig(env_id="vfp/Avoiding-v0", policies=("dp", "fp", "vfp")))
>>> print(report.format())
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from evaluation.evaluate import EvalResult, check_int, combine_seeds
from evaluation.grid import (
    Cell,
    CellResult,
    Executor,
    GridRun,
    fingerprint,
    make_executor,
    remeasure_latency,
    run_grid,
)

__all__ = [
    "POLICY_LABELS",
    "CompareConfig",
    "ComparePlan",
    "CompareReport",
    "compare",
    "finish_compare",
    "format_table",
    "plan_compare",
]

POLICY_LABELS = {"dp": "DP", "fp": "FlowPolicy", "fm": "FM", "vfp": "VFP"}


@dataclass
class CompareConfig:
    """What ``vfp compare`` runs (its options set these fields: ``--env`` ``env_id``,
    ``--dataset`` ``dataset_id``, ``--episodes`` ``n_episodes``, the others by their names).

    Budgets (demos, steps, seeds, rollouts) come from ``protocol`` unless a field overrides
    them; task settings (actions per plan, rollouts per context, demo recording) from the task's
    ``TaskSpec``.
    """

    env_id: str = "vfp/Avoiding-v0"
    """Task to compare on (``Meta-World/MT1`` with ``env_kwargs={"env_name": ...}`` too)."""
    policies: tuple[str, ...] = ("dp", "fp", "vfp")
    """Policy names: built-in (dp, fp, fm, vfp) or ``"module:Class"`` of a user's policy."""
    protocol: str | None = None
    """Budget name in ``policies.PROTOCOLS``; None: the task's (``TaskSpec.protocol``)."""
    train_seeds: int | None = None
    """Training seeds per policy; None: the protocol's."""
    first_train_seed: int = 0
    """The seeds are ``first_train_seed, first_train_seed + 1, ...``: a later run (another
    machine, another day) adds seeds without retraining the first ones."""
    train_steps: int | None = None
    """Steps for EVERY policy (equal steps); None: the protocol's per-policy steps."""
    budget_scale: float = 1.0
    """Every policy's steps of the protocol times this (their split, equal CPU time, kept):
    e.g. 0.5 for a run in half the time that learns less; not with ``train_steps``."""
    checkpoints: dict[str, list[str]] = field(default_factory=dict)
    """Policy name -> trained checkpoint dirs (one per seed) to evaluate instead of training."""
    video: bool = False
    """Write a short mp4 per policy."""
    out: str | Path = "runs/compare"
    """Output directory: results.json, plots, videos and ``checkpoints/<policy>``."""
    preset: str = "d3il"
    """Network sizes (``policies.PRESETS``)."""
    dataset_id: str | None = None
    """Minari dataset to train on; None: the protocol's default dataset of the task."""
    n_episodes: int | None = None
    """Evaluation rollouts per policy; None: the protocol's."""
    device: str | None = None
    """Torch device for training; None: CUDA when available."""
    overrides: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Policy name -> config field overrides."""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """The env's arguments (e.g. Sorting's ``num_boxes``), for the demos and every rollout."""
    rollouts_per_context: int | None = None
    """Rollouts per start context; None: the task's (``TaskSpec.rollouts_per_context``)."""
    success_steps: int | None = None
    """An episode succeeds when the env's flag is on in at least this many steps (DP3's Adroit
    rule); None: the flag at its last step (:func:`evaluation.evaluate.evaluate`)."""
    progress: bool = True
    """Progress bars and per-policy summaries while running."""
    executor: str = "local"
    """How the train -> evaluate cells run (``evaluation.grid``): ``local`` or ``ray``."""
    workers: int | None = None
    """``local``: worker processes (None or 1: one cell after another in this process)."""
    address: str | None = None
    """``ray``: the cluster's address (None: ``RAY_ADDRESS``, else a local Ray)."""

    def __post_init__(self) -> None:
        for name in (
            "train_seeds", "train_steps", "n_episodes", "rollouts_per_context", "success_steps"
        ):  # fmt: skip
            if getattr(self, name) is not None:
                check_int(name, getattr(self, name), 1, " (or None: the default)")
        check_int("first_train_seed", self.first_train_seed, 0)
        from policies.protocols import check_budget_scale

        check_budget_scale(self.budget_scale)
        if self.train_steps is not None and self.budget_scale != 1:
            raise ValueError(
                f"budget_scale={self.budget_scale!r} with train_steps={self.train_steps}: give "
                "one of them (the protocol's steps scaled, or equal steps for every policy)"
            )
        if self.device is not None:
            from policies.trainer import resolve_device

            # a Ray cluster's workers may have GPUs its driver lacks: there, only the name
            resolve_device(self.device, here=self.executor == "local")


@dataclass
class CompareReport:
    """What :func:`compare` measured: per-policy results, the table, and where files went."""

    record: dict[str, Any]
    """Everything ``results.json`` holds."""
    results: dict[str, EvalResult]
    """Policy name -> evaluation (mean over training seeds where there are several)."""
    out: Path
    """The output directory."""

    @property
    def table(self) -> str:
        """The paper-style markdown table."""
        return self.record["table"]

    def to_dict(self) -> dict[str, Any]:
        """The ``results.json`` record."""
        return self.record

    def format(self) -> str:
        """The table, then the written files and the wall time, as ``vfp compare`` prints."""
        lines = ["", self.table, "", f"wrote {self.out / 'results.json'}"]
        lines += [f"{key}: {path}" for key, path in self.record["plots"].items()]
        lines.append(f"wall time {self.record['wall_time_s'] / 60:.1f} min")
        return "\n".join(lines)


def _label(name: str) -> str:
    return POLICY_LABELS.get(name, name.rpartition(":")[2])


def _checkpoint_name(name: str, seed: int, train_seeds: int, first_seed: int = 0) -> str:
    base = name.replace(":", "-")  # "mypkg.policy:MyPolicy" names a directory too
    return f"{base}-seed{seed}" if train_seeds > 1 or first_seed else base


def _trained_key(out: Path, name: str, seed: int, train_seeds: int, first_seed: int) -> str:
    """The cell key of a seed to train: :func:`_checkpoint_name`'s, except that seed 0 of a
    multi-seed grid is a one-seed run's ``<policy>`` where that run left it in ``out``."""
    key = _checkpoint_name(name, seed, train_seeds, first_seed)
    single = _checkpoint_name(name, 0, 1)
    checkpoints = out / "checkpoints"
    if seed == 0 and not (checkpoints / key).exists() and (checkpoints / single).exists():
        return single
    return key


def format_table(results: dict[str, EvalResult], return_label: str | None = None) -> str:
    """The paper-style markdown table (Tables II/III): method, NFE, success, entropy, speed;
    with a context-conditional entropy column when the rollouts repeated start contexts, and
    a mean-return column headed ``return_label`` when given (the env's ``return_label``, e.g.
    Kitchen's tasks completed per episode, the paper's Kitchen column), and the return shares
    p1 / ... / pn when the results carry them (Kitchen's ``return_levels``)."""
    conditional = any(r.entropy_conditional is not None for r in results.values())
    levels = max((len(r.return_shares or ()) for r in results.values()), default=0)
    shares = [" / ".join(f"p{j}" for j in range(1, levels + 1))] if levels else []
    columns = ["policy", "NFE", "success", *([return_label] if return_label else []), *shares]
    columns.append("entropy")
    columns += [*(["cond. entropy"] if conditional else []), "modes", "latency ms (p95)"]
    columns.append("active params")
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for key, r in results.items():
        std = f" ± {r.success_std:.2f}" if r.success_std is not None else ""
        ent_std = f" ± {r.entropy_std:.2f}" if r.entropy_std is not None else ""
        ent = "n/a" if r.entropy is None else f"{r.entropy:.2f}{ent_std}"
        if conditional:
            c = r.entropy_conditional
            ent += " | n/a" if c is None else f" | {c:.2f}"
        nfe = (
            "-"
            if r.nfe is None
            else str(r.nfe) + (f" (+{r.prior_nfe} prior)" if r.prior_nfe else "")
        )
        lat = (
            "-"
            if r.latency_ms_median is None
            else f"{r.latency_ms_median:.2f} ({r.latency_ms_p95:.2f})"
        )
        params = "-" if r.active_parameters is None else f"{r.active_parameters / 1e6:.2f} M"
        modes = f"{sum(1 for c in r.mode_counts if c > 0)}/{len(r.mode_counts)}"
        if not r.mode_counts:
            modes = "-"  # the task defines no modes (Meta-World)
        lines.append(
            f"| {_label(key)} | {nfe} | {r.success_rate:.2f}{std} | "
            + (f"{r.reward_mean:.2f} | " if return_label else "")
            + (f"{' / '.join(f'{x:.2f}' for x in r.return_shares or ())} | " if levels else "")
            + f"{ent} | "
            f"{modes} | {lat} | {params} |"
        )
    return "\n".join(lines)


def compare_cells(
    cfg: CompareConfig,
    env_id: str,
    env_kwargs: dict[str, Any],
    proto: Any,
    dataset_id: str | None,
    rollouts_per_context: int,
    out: Path,
) -> list[Cell]:
    """The grid of a comparison: one cell per policy and training seed (train, then evaluate
    on the shared seeds), or one per given checkpoint; seed by seed, so that the first cells
    done compare every policy."""
    import vfp_envs

    task = vfp_envs.task_spec(env_id)
    cells = []
    for name in cfg.policies:
        evaluation = {
            "n_episodes": proto.n_eval_episodes,
            "seed": proto.eval_seed,
            "env_kwargs": env_kwargs,
            "rollouts_per_context": rollouts_per_context,
            "name": name,
        }
        if cfg.success_steps is not None:  # only then: other cells keep their specs
            evaluation["success_steps"] = cfg.success_steps
        given = list(cfg.checkpoints.get(name) or [])
        for k, ckpt in enumerate(given):
            key = f"{_checkpoint_name(name, k, len(given))}-given"
            cell = Cell(key, str(out / "cells" / key), name, k, str(ckpt), env_id, evaluation)
            cells.append(replace(cell, fingerprint=fingerprint(ckpt)))
        first = cfg.first_train_seed
        for k in range(first, first + (0 if given else proto.train_seeds)):
            key = _trained_key(out, name, k, proto.train_seeds, first)
            # What the training depends on, and no more (not the number of seeds or
            # rollouts), so that a cell is reused by a grid with more seeds.
            train = {
                "dataset_id": dataset_id, "steps": proto.steps_for(name), "preset": cfg.preset,
                "batch_size": proto.batch_size, "lr": proto.lr, "device": cfg.device,
                "overrides": cfg.overrides.get(name),
            }  # fmt: skip
            if task.policy_config.get(name):  # in the spec, so that a change of it retrains
                train["overrides"] = {**task.policy_config[name], **(train["overrides"] or {})}
            ckpt = str(out / "checkpoints" / key)
            cells.append(
                Cell(key, str(out / "cells" / key), name, k, ckpt, env_id, evaluation, train)
            )
    return sorted(cells, key=lambda cell: cell.seed)


def write_plots(
    results: dict[str, EvalResult],
    env_id: str,
    out: Path,
    max_traj: int = 60,
    env_kwargs: dict[str, Any] | None = None,
):
    """Trajectory panels (2-D tasks) and the mode-histogram chart; returns written paths."""
    import gymnasium as gym

    import vfp_envs
    from evaluation.plots import object_paths, plot_mode_histograms, plot_trajectory_panels

    env = gym.make(env_id, **(env_kwargs or {}))
    task = vfp_envs.task_of(env)
    names, geometry = tuple(task.mode_names), task.map_geometry()
    env.close()
    paths = {}
    if geometry is not None:
        lo, hi = geometry["xy_slice"]
        panels = []
        for key, r in results.items():
            trajs = [t[:, lo:hi] for t in r.trajectories[:max_traj]]
            experts = r.chosen_experts[:max_traj]
            # Policies that report which expert acted (VFP) are coloured by it.
            by_expert = bool(experts) and max(int(e.max(initial=-1)) for e in experts) >= 0
            if by_expert:
                colours = [np.concatenate([e, e[-1:]]) for e in experts]  # one per point
                count, label = max(int(e.max()) for e in experts) + 1, "colour: chosen expert"
            else:
                colours, count, label = r.episode_modes[:max_traj], len(names), "colour: mode"
            ent = "n/a" if r.entropy is None else f"{r.entropy:.2f}"
            panels.append({
                "title": f"{_label(key)}: success {r.success_rate:.2f}, "
                         f"entropy {ent}",
                "trajectories": trajs,
                "colours_by": colours,
                "colour_count": count,
                "failed": [not s for s in r.episode_success[:max_traj]],
                "objects": object_paths(r.trajectories[:max_traj], geometry),
                "label": label + " (dotted: failed)",
            })  # fmt: skip
        paths["trajectories"] = plot_trajectory_panels(
            panels, geometry, out / "trajectories.png", len(names), suptitle=env_id
        )
    if names:
        paths["modes"] = plot_mode_histograms(
            {_label(k): r.mode_counts for k, r in results.items()},
            names,
            out / "modes.png",
            f"{env_id}: modes of successful rollouts",
        )
    return paths


@dataclass
class ComparePlan:
    """A comparison ready to run: its resolved settings and its grid of cells
    (:func:`plan_compare`); :func:`finish_compare` turns the cells' results into the report."""

    config: CompareConfig
    env_id: str
    env_kwargs: dict[str, Any]
    protocol: Any
    dataset_id: str | None
    rollouts_per_context: int
    out: Path
    cells: list[Cell]
    start: float


def plan_compare(config: CompareConfig | None = None) -> ComparePlan:
    """Check the configuration (unknown policies, config fields, executors fail here, before
    any work), make the demos if the protocol's dataset is missing, and lay out the cells."""
    import demos
    import policies as zoo
    import vfp_envs

    cfg = config or CompareConfig()
    env_id, env_kwargs = vfp_envs.resolve_env(cfg.env_id, cfg.env_kwargs)
    task = vfp_envs.task_spec(env_id)
    proto = zoo.get_protocol(cfg.protocol or task.protocol)
    for name in cfg.policies:
        overrides = {**task.policy_overrides(name), **cfg.overrides.get(name, {})}
        zoo.make_policy(name, obs_dim=1, action_dim=1, preset=cfg.preset, **overrides)
    proto = replace(
        proto,
        train_seeds=cfg.train_seeds or proto.train_seeds,
        n_eval_episodes=cfg.n_episodes or proto.n_eval_episodes,
    )
    if cfg.train_steps:
        proto = replace(proto, train_steps=cfg.train_steps, policy_steps={})
    if cfg.budget_scale != 1:
        proto = proto.scaled(cfg.budget_scale)
    rollouts_per_context = cfg.rollouts_per_context or task.rollouts_per_context
    make_executor(cfg.executor, cfg.workers, cfg.address)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    dataset_id = cfg.dataset_id
    if any(not cfg.checkpoints.get(name) for name in cfg.policies):
        dataset_id = demos.ensure_dataset(
            env_id, proto.n_demos, proto.demo_seed, dataset_id, env_kwargs, cfg.progress
        )
    cells = compare_cells(cfg, env_id, env_kwargs, proto, dataset_id, rollouts_per_context, out)
    return ComparePlan(
        cfg, env_id, env_kwargs, proto, dataset_id, rollouts_per_context, out, cells, start
    )


def compare(config: CompareConfig | None = None) -> CompareReport:
    """Train each policy (or load ``config.checkpoints[policy]``), evaluate all on the same
    seeds, and write ``results.json``, checkpoints, plots (and videos) into ``config.out``.

    The cells (one per policy and training seed) run through ``config.executor``
    (:mod:`evaluation.grid`); rerun into the same ``out``, finished cells are read back.
    ``Meta-World/MT1`` (``env_kwargs={"env_name": task}``) is resolved to ``vfp/MetaWorld-v0``;
    :func:`evaluation.suite.compare_suite` runs a whole Meta-World group.
    """
    plan = plan_compare(config)
    cfg = plan.config
    executor = make_executor(cfg.executor, cfg.workers, cfg.address)
    grid = run_grid(plan.cells, executor, cfg.progress, cell_reporter(executor, cfg.progress))
    return finish_compare(plan, grid)


def cell_reporter(executor: Executor, progress: bool):
    """Prints each cell's summary as it lands (where cells run beside each other)."""

    def report(cell: Cell, done: CellResult) -> None:
        if progress and not executor.inline:
            print(f"{cell.key}: {done.result.summary()}")

    return report


def finish_compare(plan: ComparePlan, grid: GridRun) -> CompareReport:
    """Merge the cells' results per policy (mean over training seeds), re-measure latencies
    one policy after another, write ``results.json``, the plots and videos."""
    import policies as zoo

    cfg, proto, out = plan.config, plan.protocol, plan.out
    env_id, env_kwargs, checkpoints = plan.env_id, plan.env_kwargs, cfg.checkpoints
    finished = {c.key: r for c, r in zip(plan.cells, grid.results, strict=True)}
    results: dict[str, EvalResult] = {}
    timings: dict[str, float] = {}
    for name in cfg.policies:
        own = [c for c in plan.cells if c.policy == name]
        parts = [finished[c.key] for c in own]
        timings[f"{name}_train_s"] = sum(p.train_s or 0.0 for p in parts)
        timings[f"{name}_eval_s"] = sum(p.eval_s for p in parts)
        seeds = [p.result for p in parts]
        merged = seeds[0] if len(seeds) == 1 else combine_seeds(seeds, name)
        results[name] = remeasure_latency(merged, own[0].checkpoint)
        if cfg.progress:
            print(results[name].summary())
    wall = time.perf_counter() - plan.start
    table = format_table(results, _return_label(env_id))
    paths = write_plots(results, env_id, out, env_kwargs=env_kwargs)
    if cfg.video:
        from evaluation.video import record_video

        for name in results:
            ckpt = next(c.checkpoint for c in plan.cells if c.policy == name)
            agent = zoo.ActionChunkController(zoo.load_policy(ckpt), num_envs=1)
            paths[f"video_{name}"] = record_video(
                agent, env_id, out / f"video_{name}.mp4", seed=proto.eval_seed,
                env_kwargs=env_kwargs,
            )  # fmt: skip
    record = {
        "env_id": env_id,
        "protocol": proto.name,
        "budget_scale": cfg.budget_scale,
        "dataset_id": plan.dataset_id,
        "preset": cfg.preset,
        "train_steps": {n: proto.steps_for(n) for n in cfg.policies if not checkpoints.get(n)},
        "train_seeds": proto.train_seeds,
        "first_train_seed": cfg.first_train_seed,
        "eval_seed": proto.eval_seed,
        "env_kwargs": env_kwargs,
        "rollouts_per_context": plan.rollouts_per_context,
        "executor": {"name": cfg.executor, "workers": cfg.workers, "address": cfg.address},
        "cells_run": grid.ran,
        "cells_reused": grid.reused,
        "wall_time_s": wall,
        "timings_s": timings,
        "policies": {name: r.to_dict() for name, r in results.items()},
        "table": table,
        "plots": {k: str(v) for k, v in paths.items()},
    }
    (out / "results.json").write_text(json.dumps(record, indent=2))
    return CompareReport(record=record, results=results, out=out)


def _return_label(env_id: str) -> str | None:
    """The task's ``return_label`` (what an episode's summed reward counts), if it declares
    one; read from the registered class, without building the env."""
    import vfp_envs

    cls = vfp_envs.task_class(env_id)
    is_task = isinstance(cls, type) and issubclass(cls, vfp_envs.MultiModalTask)
    return cls.return_label if is_task else None
