"""``vfp ablate``: the paper's ablations of VFP (Fig. 5) on one env, one budget, shared seeds."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from evaluation.compare import cell_reporter
from evaluation.evaluate import EvalResult
from evaluation.grid import Cell, make_executor, remeasure_latency, run_grid


def ablation_variants(
    num_experts=(1, 2, 4, 8), ot_weights=(0.01, 0.1, 1.0), env_id: str | None = None
) -> dict[str, dict]:
    """Variant label -> VFP config overrides (the full model first; duplicates of the default
    configuration are dropped, so K = default is the full model itself); ``env_id`` sets the
    task's default action horizon that the "actions per plan" variant departs from."""
    import policies
    import vfp_envs

    default = policies.make_policy("vfp", obs_dim=1, action_dim=1, preset="d3il").config
    variants: dict[str, dict[str, Any]] = {
        "VFP": {},
        "w/o OT": {"use_ot": False},
        "w/o MoE": {"use_moe": False},
        # This project's design choices, each undone on its own.
        "gate routing": {"assignment": "gate"},
        "assign at random t": {"e_step": "random_t"},
        "assign from noise draw": {"e_step": "draw_at_zero"},
        "velocity prediction": {"prediction": "velocity"},
        "prior T=1": {"prior_temperature": 1.0},
    }
    # The execution horizon: the task's (TaskSpec.n_action_steps; Avoiding 4) vs 8 / 4.
    task_n_act = vfp_envs.task_spec(env_id).n_action_steps if env_id is not None else None
    n_act = task_n_act or default.n_action_steps
    other = 8 if n_act != 8 else 4
    variants[f"{other} actions per plan"] = {"n_action_steps": other}
    for k in num_experts:
        if k != default.num_experts:
            variants[f"K={k}"] = {"num_experts": k}
    for w in ot_weights:
        if w != default.ot_weight:
            variants[f"OT weight {w:g}"] = {"ot_weight": w, "use_ot": True}
    return variants


def ablate(
    env_id: str = "vfp/Avoiding-v0",
    out: str | Path = "runs/ablate",
    train_steps: int | None = None,
    n_episodes: int | None = None,
    variants: dict[str, dict] | None = None,
    seed: int = 0,
    progress: bool = True,
    env_kwargs: dict | None = None,
    executor: str = "local",
    workers: int | None = None,
    address: str | None = None,
) -> dict[str, EvalResult]:
    """Train every variant with the standard budget (or ``train_steps``), evaluate all on
    the same seeds, print one table and write ``ablation.json`` and ``ablation.png``.
    ``env_kwargs`` are the env's arguments (demos and rollouts). The variants are the cells of
    a grid (:mod:`evaluation.grid`: ``executor``, ``workers``, ``address``); rerun into the
    same ``out``, finished variants are read back."""
    import demos
    import vfp_envs
    from policies.protocols import get_protocol

    env_id, env_kwargs = vfp_envs.resolve_env(env_id, env_kwargs)
    pool = make_executor(executor, workers, address)
    proto = get_protocol(None)  # the default budget
    steps = train_steps or proto.steps_for("vfp")
    episodes = n_episodes or proto.n_eval_episodes
    out = Path(out)
    variants = variants or ablation_variants(env_id=env_id)
    dataset_id = demos.ensure_dataset(env_id, proto.n_demos, proto.demo_seed, None, env_kwargs)
    start = time.perf_counter()
    cells = []
    for label, overrides in variants.items():
        slug = label.lower().replace("/", "").replace(" ", "-").replace("=", "")
        evaluation = {
            "n_episodes": episodes, "seed": proto.eval_seed, "env_kwargs": env_kwargs,
            "name": label,
        }  # fmt: skip
        train = {
            "dataset_id": dataset_id, "steps": steps, "protocol": proto, "overrides": overrides,
        }  # fmt: skip
        cells.append(
            Cell(
                slug,
                str(out / "cells" / slug),
                "vfp",
                seed,
                str(out / "checkpoints" / slug),
                env_id,
                evaluation,
                train,
            )
        )
    grid = run_grid(cells, pool, progress, cell_reporter(pool, progress))
    results: dict[str, EvalResult] = {}
    for label, cell, done in zip(variants, cells, grid.results, strict=True):
        results[label] = remeasure_latency(done.result, cell.checkpoint)
        print(results[label].summary())
    table = format_ablation(results)
    print()
    print(table)
    plot = plot_ablation(results, out / "ablation.png", f"{env_id}: VFP ablations ({steps} steps)")
    record = {
        "env_id": env_id,
        "env_kwargs": env_kwargs,
        "train_steps": steps,
        "n_episodes": episodes,
        "eval_seed": proto.eval_seed,
        "executor": {"name": executor, "workers": workers, "address": address},
        "wall_time_s": time.perf_counter() - start,
        "variants": {k: {"overrides": variants[k], **r.to_dict()} for k, r in results.items()},
        "table": table,
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "ablation.json").write_text(json.dumps(record, indent=2))
    print(f"wrote {out / 'ablation.json'} and {plot}")
    return results


def format_ablation(results: dict[str, EvalResult]) -> str:
    lines = ["| variant | success | entropy | modes | latency ms | active params |"]
    lines.append("|---|---|---|---|---|---|")
    for label, r in results.items():
        ent = "n/a" if r.entropy is None else f"{r.entropy:.2f}"
        modes = f"{sum(1 for c in r.mode_counts if c > 0)}/{len(r.mode_counts)}"
        lines.append(
            f"| {label} | {r.success_rate:.2f} | {ent} | {modes} | "
            f"{r.latency_ms_median:.2f} | {r.active_parameters / 1e6:.3f} M |"
        )
    return "\n".join(lines)


def plot_ablation(results: dict[str, EvalResult], path: Path, title: str) -> Path:
    """Grouped bars of success and entropy per variant (the paper's Fig. 5 layout)."""
    import numpy as np

    from evaluation.plots import _pyplot, _save

    plt = _pyplot()
    labels = list(results)
    x = np.arange(len(labels))
    fig, ax = plt.subplots(figsize=(max(6, 0.9 * len(labels) + 2), 3.6))
    ax.bar(x - 0.2, [r.success_rate for r in results.values()], 0.4, label="success rate")
    ax.bar(x + 0.2, [r.entropy or 0.0 for r in results.values()], 0.4, label="behaviour entropy")
    ax.set_xticks(x)
    ax.set_xticklabels(labels, rotation=30, ha="right", fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    return _save(fig, path)
