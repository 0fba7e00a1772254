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

from evaluation.evaluate import EvalResult, evaluate

__all__ = ["POLICY_LABELS", "CompareConfig", "CompareReport", "compare", "format_table"]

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
    train_steps: int | None = None
    """Steps for EVERY policy (equal steps); None: the protocol's per-policy steps."""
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
    progress: bool = True
    """Progress bars and per-policy summaries while running."""

    def __post_init__(self) -> None:
        for name in ("train_seeds", "train_steps", "n_episodes", "rollouts_per_context"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or int(value) != value or value < 1):
                raise ValueError(f"{name}={value!r}; expected an int >= 1 (or None: the default)")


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


def _checkpoint_name(name: str, seed: int, train_seeds: int) -> str:
    base = name.replace(":", "-")  # "mypkg.policy:MyPolicy" names a directory too
    return f"{base}-seed{seed}" if train_seeds > 1 else base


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


def compare(config: CompareConfig | None = None) -> CompareReport:
    """Train each policy (or load ``config.checkpoints[policy]``), evaluate all on the same
    seeds, and write ``results.json``, checkpoints, plots (and videos) into ``config.out``.

    ``Meta-World/MT1`` (``env_kwargs={"env_name": task}``) is resolved to ``vfp/MetaWorld-v0``;
    :func:`evaluation.suite.compare_suite` runs a whole Meta-World group.
    """
    import demos
    import policies as zoo
    import vfp_envs

    cfg = config or CompareConfig()
    env_id, env_kwargs = vfp_envs.resolve_env(cfg.env_id, cfg.env_kwargs)
    task = vfp_envs.task_spec(env_id)
    proto = zoo.get_protocol(cfg.protocol or task.protocol)
    for name in cfg.policies:  # unknown names and config fields fail here, before any work
        overrides = {**task.policy_overrides(), **cfg.overrides.get(name, {})}
        zoo.make_policy(name, obs_dim=1, action_dim=1, preset=cfg.preset, **overrides)
    proto = replace(
        proto,
        train_seeds=cfg.train_seeds or proto.train_seeds,
        n_eval_episodes=cfg.n_episodes or proto.n_eval_episodes,
    )
    if cfg.train_steps:
        proto = replace(proto, train_steps=cfg.train_steps, policy_steps={})
    rollouts_per_context = cfg.rollouts_per_context or task.rollouts_per_context
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    checkpoints = cfg.checkpoints
    start = time.perf_counter()
    dataset_id = cfg.dataset_id
    if any(not checkpoints.get(name) for name in cfg.policies):
        dataset_id = demos.ensure_dataset(
            env_id, proto.n_demos, proto.demo_seed, dataset_id, env_kwargs, cfg.progress
        )
    results: dict[str, EvalResult] = {}
    timings: dict[str, float] = {}
    dataset = None
    for name in cfg.policies:
        t0 = time.perf_counter()
        trained = list(checkpoints.get(name) or [])
        for k in range(0 if trained else proto.train_seeds):
            ckpt = out / "checkpoints" / _checkpoint_name(name, k, proto.train_seeds)
            _, dataset = zoo.train_policy(
                name, dataset_id, ckpt, seed=k, preset=cfg.preset, protocol=proto,
                device=cfg.device, overrides=cfg.overrides.get(name), progress=cfg.progress,
                dataset=dataset, env_id=env_id,
            )  # fmt: skip
            trained.append(str(ckpt))
        timings[f"{name}_train_s"] = time.perf_counter() - t0
        results[name] = evaluate(
            trained if len(trained) > 1 else trained[0], env_id,
            n_episodes=proto.n_eval_episodes, seed=proto.eval_seed, progress=cfg.progress,
            name=name, env_kwargs=env_kwargs, rollouts_per_context=rollouts_per_context,
        )  # fmt: skip
        if cfg.progress:
            print(results[name].summary())
    wall = time.perf_counter() - start
    table = format_table(results, _return_label(env_id))
    paths = write_plots(results, env_id, out, env_kwargs=env_kwargs)
    if cfg.video:
        from evaluation.video import record_video

        for name in results:
            given = checkpoints.get(name)
            ckpt = (
                given[0]
                if given
                else str(out / "checkpoints" / _checkpoint_name(name, 0, proto.train_seeds))
            )
            agent = zoo.ActionChunkController(zoo.load_policy(ckpt), num_envs=1)
            paths[f"video_{name}"] = record_video(
                agent, env_id, out / f"video_{name}.mp4", seed=proto.eval_seed,
                env_kwargs=env_kwargs,
            )  # fmt: skip
    record = {
        "env_id": env_id,
        "protocol": proto.name,
        "dataset_id": dataset_id,
        "preset": cfg.preset,
        "train_steps": {n: proto.steps_for(n) for n in cfg.policies if not checkpoints.get(n)},
        "train_seeds": proto.train_seeds,
        "eval_seed": proto.eval_seed,
        "env_kwargs": env_kwargs,
        "rollouts_per_context": rollouts_per_context,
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
