"""Grids and data-parallel training on this machine: wall time of a small grid on two local
workers against the same grid one cell after another, and training steps per second of two
gloo processes against one process (both ratios printed at the end; on 2 cores the second is
expected near or below 1: one process already uses both cores)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

import demos
from evaluation.compare import CompareConfig, compare
from tests.benchmarks.conftest import ratio, record, record_value

DATASET = "bench/avoiding/grid-v0"


@pytest.fixture(scope="module")
def dataset():
    if not demos.dataset_path(DATASET).exists():
        demos.generate_dataset("vfp/Avoiding-v0", 48, seed=3, dataset_id=DATASET, progress=False)
    return DATASET


@pytest.mark.parametrize("workers", [1, 2], ids=["sequential", "workers2"])
def test_grid_wall_time(benchmark, dataset, tmp_path, workers):
    """Four cells (DP and VFP, two seeds, 400 steps, 8 episodes) into a fresh ``out``."""
    runs = iter(range(100))

    def run():
        compare(
            CompareConfig(
                env_id="vfp/Avoiding-v0", policies=("dp", "vfp"), train_steps=400,
                train_seeds=2, n_episodes=8, dataset_id=dataset, progress=False,
                out=tmp_path / f"run{next(runs)}", workers=workers,
            )
        )  # fmt: skip

    benchmark.pedantic(run, rounds=2, iterations=1, warmup_rounds=0)
    record(benchmark, f"grid:{workers}")
    if workers == 2:
        ratio("grid wall time: 2 local workers / sequential", "grid:2", "grid:1")


def _train(nproc: int, steps: int, out: Path, dataset: str) -> float:
    command = [
        sys.executable, "-m", "evaluation.cli", "train", "--policy", "dp", "--dataset", dataset,
        "--steps", str(steps), "--out", str(out), "--nproc", str(nproc),
    ]  # fmt: skip
    start = time.perf_counter()
    subprocess.run(command, check=True, capture_output=True, env=os.environ.copy())
    return time.perf_counter() - start


@pytest.mark.parametrize("nproc", [1, 2], ids=["one_process", "two_processes"])
def test_data_parallel_training_steps(benchmark, dataset, tmp_path, nproc):
    """500 DP steps (batch 256) timed as the difference of a 600- and a 100-step run, so
    process and rendezvous start-up cancel out; the faster of two rounds is kept."""

    timed = []

    def run():
        long = _train(nproc, 600, tmp_path / "long", dataset)
        timed.append(long - _train(nproc, 100, tmp_path / "short", dataset))

    benchmark.pedantic(run, rounds=2, iterations=1, warmup_rounds=0)
    record_value(f"ddp:{nproc}", min(timed))  # the least disturbed of the rounds
    if nproc == 2:
        ratio("training steps/s: 2 gloo processes / 1 process", "ddp:1", "ddp:2")
