"""``vfp quickstart``: the product's main job on vfp/Avoiding-v0 with an embedded default."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from evaluation.compare import CompareConfig, CompareReport, compare

QUICKSTART_ENV = "vfp/Avoiding-v0"
#: Worker processes of the local executor for the quickstart's three cells: side by side on
#: 2 cores they finish 1.6x sooner than one after another (docs/scaling.md).
QUICKSTART_WORKERS = 3


def quickstart(
    out: str | Path = "runs/quickstart",
    train_steps: int | None = None,
    n_episodes: int | None = None,
    budget_scale: float = 1.0,
    progress: bool = True,
    executor: str = "local",
    workers: int | None = None,
    address: str | None = None,
) -> CompareReport:
    """Generate the Avoiding demos (if absent), plot them, train DP, FlowPolicy and VFP with
    the ``d3il`` preset on the quickstart budget, evaluate all on the same seeds and write
    ``results.json``, the demo plot and the trajectory plot into ``out``; returns the report
    (``print(report.format())`` shows the table). ``budget_scale`` scales every policy's steps
    (``CompareConfig.budget_scale``). The three trainings run side by side on
    :data:`QUICKSTART_WORKERS` one-thread processes unless ``workers`` (or ``executor="ray"``)
    says otherwise; the table is the same either way."""
    import demos
    from evaluation.plots import plot_dataset
    from policies import PROTOCOLS

    out = Path(out)
    protocol = PROTOCOLS["quickstart"]
    config = CompareConfig(  # first: bad arguments fail before any demos are generated
        env_id=QUICKSTART_ENV,
        policies=("dp", "fp", "vfp"),
        protocol=protocol.name,
        train_steps=train_steps,
        budget_scale=budget_scale,
        n_episodes=n_episodes,
        out=out,
        progress=progress,
        executor=executor,
        workers=workers if workers is not None or executor != "local" else QUICKSTART_WORKERS,
        address=address,
    )
    dataset_id = demos.ensure_dataset(QUICKSTART_ENV, protocol.n_demos, protocol.demo_seed)
    print(f"demo trajectories: {plot_dataset(dataset_id, out / 'demos.png')}")
    config = replace(config, dataset_id=dataset_id)
    return compare(config)
