"""``vfp compare --suite``: run ``vfp compare`` on every task of a Meta-World group and report
one table per group plus the group averages, as the paper's Table I does."""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from evaluation.compare import (
    POLICY_LABELS,
    CompareConfig,
    cell_reporter,
    finish_compare,
    plan_compare,
)
from evaluation.grid import GridRun, make_executor, run_grid
from evaluation.metrics import wilson_interval
from vfp_envs.metaworld import ENV_ID, TASK_GROUPS

#: Display names of the groups, with the paper's task counts.
GROUP_LABELS = {"easy": "Easy", "medium": "Medium", "hard": "Hard", "very-hard": "Very Hard"}
#: Suite name -> the groups it runs: ``metaworld-<group>`` for one group, ``metaworld`` for
#: all four (the 34 tasks of Table I).
SUITES: dict[str, tuple[str, ...]] = {f"metaworld-{g}": (g,) for g in TASK_GROUPS} | {
    "metaworld": tuple(TASK_GROUPS)
}


def suite_groups(suite: str) -> dict[str, tuple[str, ...]]:
    """The groups (name -> tasks) of ``suite``; ``ValueError`` listing the suites otherwise."""
    if suite not in SUITES:
        raise ValueError(f"unknown suite {suite!r}; expected one of {sorted(SUITES)}")
    return {g: TASK_GROUPS[g] for g in SUITES[suite]}


def compare_suite(
    suite: str,
    policies: Sequence[str] = ("dp", "fp", "vfp"),
    out: str | Path = "runs/suite",
    reuse: bool = True,
    progress: bool = True,
    executor: str = "local",
    workers: int | None = None,
    address: str | None = None,
    **compare_kwargs: Any,
) -> dict[str, Any]:
    """Run :func:`~evaluation.compare.compare` on every task of ``suite`` (each into
    ``out/<task>``), print a table per group (success per task and policy, and the group
    mean) and a summary (the paper's Table I layout), and write ``out/suite_results.json``.
    ``compare_kwargs`` go to every task's ``compare`` (``protocol``, ``train_steps``,
    ``train_seeds``, ``n_episodes``, ``preset``, ``device``); the default protocol is
    ``"metaworld"``. All tasks' cells form one grid (:mod:`evaluation.grid`), run by
    ``executor`` (``local`` with ``workers``, or ``ray`` at ``address``). With ``reuse``, a
    cell whose result was written with the same specification is read back instead of rerun,
    so an interrupted suite continues where it stopped.
    """
    groups = suite_groups(suite)
    for key in ("env_id", "env_kwargs", "checkpoints", "dataset_id"):
        if key in compare_kwargs:
            raise ValueError(f"{key} cannot be given with a suite: each task sets its own")
    out = Path(out)
    start = time.perf_counter()
    pool = make_executor(executor, workers, address)
    plans = {}
    for tasks in groups.values():
        for task in tasks:
            config = CompareConfig(
                env_id=ENV_ID, env_kwargs={"env_name": task}, policies=tuple(policies),
                out=out / task, progress=progress, executor=executor, workers=workers,
                address=address, **compare_kwargs,
            )  # fmt: skip
            plans[task] = plan_compare(config)
    cells = [replace(c, key=f"{task}/{c.key}") for task, p in plans.items() for c in p.cells]
    grid = run_grid(cells, pool, progress, cell_reporter(pool, progress), reuse=reuse)
    per_task: dict[str, dict[str, Any]] = {}
    done = iter(grid.results)
    for task, plan in plans.items():
        own = [next(done) for _ in plan.cells]
        keys = {f"{task}/{c.key}": c.key for c in plan.cells}
        part = GridRun(
            results=own,
            ran=[keys[k] for k in grid.ran if k in keys],
            reused=[keys[k] for k in grid.reused if k in keys],
        )
        per_task[task] = finish_compare(plan, part).record
    tables = {
        group: format_group_table(GROUP_LABELS[group], tasks, per_task, policies)
        for group, tasks in groups.items()
    }
    summary = summarise(groups, per_task, policies)
    summary_table = format_summary(summary, groups, policies)
    for table in tables.values():
        print()
        print(table)
    print()
    print(summary_table)
    record = {
        "suite": suite,
        "groups": {g: list(t) for g, t in groups.items()},
        "policies": list(policies),
        "compare_kwargs": {k: v for k, v in compare_kwargs.items() if _jsonable(v)},
        "executor": {"name": executor, "workers": workers, "address": address},
        "wall_time_s": time.perf_counter() - start,
        "tasks": per_task,
        "summary": summary,
        "tables": tables,
        "summary_table": summary_table,
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "suite_results.json").write_text(json.dumps(record, indent=2))
    print(f"\nwrote {out / 'suite_results.json'}")
    return record


def _jsonable(value: Any) -> bool:
    try:
        json.dumps(value)
    except TypeError:
        return False
    return True


def _seed_runs(result: dict[str, Any]) -> list[dict[str, Any]]:
    """One task's result per training seed (the result itself when it has one seed)."""
    return result.get("per_seed") or [result]


def _seed_rates(result: dict[str, Any]) -> list[float]:
    """Success rate of each training seed of one task's result."""
    return [s["success_rate"] for s in _seed_runs(result)]


def _episodes(result: dict[str, Any]) -> tuple[int, int]:
    """Successful and total evaluation episodes of one task's result, over its training seeds."""
    runs = [(r["success_rate"], int(r["n_episodes"])) for r in _seed_runs(result)]
    return sum(round(rate * n) for rate, n in runs), sum(n for _, n in runs)


def group_interval(tasks, per_task, name: str) -> tuple[float, float]:
    """95% Wilson interval of policy ``name``'s mean success over ``tasks``, on the episodes
    pooled over the tasks and training seeds (with equal episodes per task the pooled rate is
    the group mean)."""
    counts = [_episodes(per_task[t]["policies"][name]) for t in tasks]
    return wilson_interval(sum(k for k, _ in counts), sum(n for _, n in counts))


def summarise(groups, per_task, policies) -> dict[str, dict[str, Any]]:
    """Per policy: per group (and over every task run) the mean success over tasks, with the
    std over training seeds of that mean (the paper's mean ± std), the Wilson interval of the
    mean on the pooled episodes (``ci``), and NFE."""
    out: dict[str, dict[str, Any]] = {}
    every = [t for tasks in groups.values() for t in tasks]
    for name in policies:
        row: dict[str, Any] = {}
        all_rates = []
        for group, tasks in groups.items():
            rates = np.array([_seed_rates(per_task[t]["policies"][name]) for t in tasks])
            all_rates.append(rates)
            seed_means = rates.mean(axis=0)  # [seeds]: the group mean of each training seed
            row[group] = {
                "mean": float(seed_means.mean()),
                "std": float(seed_means.std()),
                "ci": list(group_interval(tasks, per_task, name)),
            }
        pooled = np.concatenate(all_rates).mean(axis=0)
        row["average"] = {
            "mean": float(pooled.mean()),
            "std": float(pooled.std()),
            "ci": list(group_interval(every, per_task, name)),
        }
        first = per_task[groups[next(iter(groups))][0]]["policies"][name]
        row["nfe"], row["prior_nfe"] = first.get("nfe"), first.get("prior_nfe")
        out[name] = row
    return out


def format_group_table(label: str, tasks, per_task, policies) -> str:
    """Success (%) per task (rows) and policy (columns), and the group's mean with its 95%
    interval (:func:`group_interval`)."""
    head = [f"{label} ({len(tasks)})", *(POLICY_LABELS.get(p, p) for p in policies)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for task in tasks:
        cells = [_pct(per_task[task]["policies"][p]) for p in policies]
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    means = [
        f"{100 * np.mean([per_task[t]['policies'][p]['success_rate'] for t in tasks]):.1f}"
        + _interval(group_interval(tasks, per_task, p))
        for p in policies
    ]
    lines.append("| **mean** (95% CI) | " + " | ".join(means) + " |")
    return "\n".join(lines)


def format_summary(summary, groups, policies) -> str:
    """The paper's Table I layout: method, NFE, success (%) per group, average over tasks;
    each with its 95% interval (:func:`group_interval`)."""
    head = ["policy", "NFE", *(f"{GROUP_LABELS[g]} ({len(t)})" for g, t in groups.items())]
    head.append(f"average ({sum(len(t) for t in groups.values())} tasks)")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name in policies:
        row = summary[name]
        nfe = "-" if row["nfe"] is None else str(row["nfe"])
        if row.get("prior_nfe"):
            nfe += f" (+{row['prior_nfe']} prior)"
        cells = [_mean_std(row[g]) for g in groups] + [_mean_std(row["average"])]
        lines.append(f"| {POLICY_LABELS.get(name, name)} | {nfe} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _pct(result: dict[str, Any]) -> str:
    std = result.get("success_std")
    return f"{100 * result['success_rate']:.0f}" + (f" ± {100 * std:.0f}" if std else "")


def _mean_std(cell: dict[str, Any]) -> str:
    text = f"{100 * cell['mean']:.1f}" + (f" ± {100 * cell['std']:.1f}" if cell["std"] else "")
    return text + _interval(cell["ci"])


def _interval(ci) -> str:
    return f" ({100 * ci[0]:.0f}-{100 * ci[1]:.0f})"
