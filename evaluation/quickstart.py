"""``vfp quickstart``: the product's main job on vfp/Avoiding-v0 with an embedded default."""

from __future__ import annotations

from pathlib import Path

from evaluation.compare import CompareConfig, CompareReport, compare

QUICKSTART_ENV = "vfp/Avoiding-v0"


def quickstart(
    out: str | Path = "runs/quickstart",
    train_steps: int | None = None,
    n_episodes: int | None = None,
    progress: bool = True,
) -> CompareReport:
    """Generate the Avoiding demos (if absent), plot them, train DP, FlowPolicy and VFP with
    the ``d3il`` preset on the quickstart budget, evaluate all on the same seeds and write
    ``results.json``, the demo plot and the trajectory plot into ``out``; returns the report
    (``print(report.format())`` shows the table)."""
    import demos
    from evaluation.plots import plot_dataset
    from policies import PROTOCOLS

    out = Path(out)
    protocol = PROTOCOLS["quickstart"]
    dataset_id = demos.ensure_dataset(QUICKSTART_ENV, protocol.n_demos, protocol.demo_seed)
    print(f"demo trajectories: {plot_dataset(dataset_id, out / 'demos.png')}")
    config = CompareConfig(
        env_id=QUICKSTART_ENV,
        policies=("dp", "fp", "vfp"),
        protocol=protocol.name,
        train_steps=train_steps,
        n_episodes=n_episodes,
        out=out,
        dataset_id=dataset_id,
        progress=progress,
    )
    return compare(config)
