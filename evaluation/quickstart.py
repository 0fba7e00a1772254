"""``vfp quickstart``: the product's main job on vfp/Avoiding-v0 with an embedded default."""

from __future__ import annotations

from pathlib import Path

#: Demonstrations the quickstart trains on.
QUICKSTART_EPISODES = 200
QUICKSTART_ENV = "vfp/Avoiding-v0"


def quickstart(out: str | Path = "runs/quickstart") -> dict:
    """Generate the Avoiding demos (if absent) and write their trajectory plot."""
    import demos
    from evaluation.plots import plot_dataset

    out = Path(out)
    dataset_id = demos.default_dataset_id(QUICKSTART_ENV)
    if not demos.dataset_path(dataset_id).exists():
        print(demos.generate_dataset(QUICKSTART_ENV, QUICKSTART_EPISODES, seed=0).format())
    plot = plot_dataset(dataset_id, out / "demos.png")
    print(f"demo trajectories: {plot}")
    return {"dataset_id": dataset_id, "demo_plot": str(plot)}
