"""``vfp quickstart``: the product's main job on vfp/Avoiding-v0 with an embedded default."""

from __future__ import annotations

from pathlib import Path

QUICKSTART_ENV = "vfp/Avoiding-v0"


def quickstart(
    out: str | Path = "runs/quickstart",
    train_steps: int | None = None,
    n_episodes: int | None = None,
    progress: bool = True,
):
    """Generate the Avoiding demos (if absent), plot them, train DP, FlowPolicy and VFP with
    the ``d3il`` preset on the quickstart budget, evaluate all on the same seeds, print the
    table and write ``results.json`` and the trajectory plot into ``out``."""
    from evaluation.compare import PROTOCOLS, compare, ensure_dataset
    from evaluation.plots import plot_dataset

    out = Path(out)
    dataset_id = ensure_dataset(QUICKSTART_ENV, None, PROTOCOLS["quickstart"])
    print(f"demo trajectories: {plot_dataset(dataset_id, out / 'demos.png')}")
    return compare(
        QUICKSTART_ENV,
        ("dp", "fp", "vfp"),
        protocol="quickstart",
        train_steps=train_steps,
        n_episodes=n_episodes,
        out=out,
        dataset_id=dataset_id,
        progress=progress,
    )
