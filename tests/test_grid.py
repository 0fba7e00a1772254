"""Grids of train -> evaluate cells: a pool of local workers and a Ray cluster give the
sequential run's results, and an interrupted grid resumes with only its missing cells."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from safetensors.numpy import load_file

from evaluation.cli import main
from evaluation.compare import CompareConfig, compare
from evaluation.grid import LocalExecutor, make_executor

#: What a run measures in seconds: the only fields allowed to differ between executors.
TIMED = {"latency_ms_median", "latency_ms_p95", "wall_time_s"}
POLICIES = ("dp", "vfp")


def _grid(dataset: str, out: Path, seeds: int = 2, **options) -> dict:
    # on the CPU, where a cell's training is bitwise reproducible in any process
    config = CompareConfig(
        env_id="vfp/Avoiding-v0", policies=POLICIES, train_steps=15, train_seeds=seeds,
        n_episodes=4, dataset_id=dataset, out=out, progress=False, device="cpu", **options,
    )  # fmt: skip
    return compare(config).record


def _metrics(record: dict) -> dict:
    """Every policy's results without the timed fields (per training seed too)."""

    def strip(result: dict) -> dict:
        return {k: v for k, v in result.items() if k not in TIMED and k != "per_seed"}

    return {
        name: {**strip(r), "per_seed": [strip(s) for s in r["per_seed"]]}
        for name, r in record["policies"].items()
    }


def _weights(out: Path) -> dict:
    return {
        f"{p}-seed{k}": load_file(out / "checkpoints" / f"{p}-seed{k}" / "model.safetensors")
        for p in POLICIES
        for k in range(2)
    }


def _same_weights(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(
        a[c].keys() == b[c].keys() and all((a[c][k] == b[c][k]).all() for k in a[c]) for c in a
    )


@pytest.fixture(scope="module")
def sequential(tmp_path_factory, avoiding_dataset):
    out = tmp_path_factory.mktemp("grid") / "sequential"
    return out, _grid(avoiding_dataset, out)


@pytest.fixture(scope="module")
def ray_cluster():
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.mark.slow
def test_local_workers_give_the_sequential_results(sequential, avoiding_dataset, tmp_path):
    seq_out, seq = sequential
    record = _grid(avoiding_dataset, tmp_path / "pool", workers=2)
    assert sorted(record["cells_run"]) == ["dp-seed0", "dp-seed1", "vfp-seed0", "vfp-seed1"]
    assert _metrics(record) == _metrics(seq)
    assert record["table"].splitlines()[0] == seq["table"].splitlines()[0]
    assert _same_weights(_weights(tmp_path / "pool"), _weights(seq_out))


@pytest.mark.slow
def test_ray_gives_the_sequential_results(sequential, avoiding_dataset, tmp_path, ray_cluster):
    seq_out, seq = sequential
    record = _grid(avoiding_dataset, tmp_path / "ray", executor="ray")
    assert record["executor"]["name"] == "ray" and len(record["cells_run"]) == 4
    assert _metrics(record) == _metrics(seq)
    assert _same_weights(_weights(tmp_path / "ray"), _weights(seq_out))


@pytest.mark.slow
def test_a_killed_driver_resumes_with_only_the_missing_cells(
    sequential, avoiding_dataset, tmp_path
):
    out = tmp_path / "killed"
    script = (
        "from pathlib import Path\n"
        "from tests.test_grid import _grid\n"
        f"_grid({avoiding_dataset!r}, Path({str(out)!r}))\n"
    )
    driver = subprocess.Popen([sys.executable, "-c", script], cwd=Path(__file__).parents[1])
    first = out / "cells" / "dp-seed0" / "result.json"
    deadline = time.monotonic() + 900  # generous: a loaded machine is slow
    while not first.exists() and driver.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    assert first.exists(), "the driver wrote no cell before the deadline"
    driver.send_signal(signal.SIGKILL)  # kill -9: no cleanup, mid-grid
    driver.wait()
    finished = sorted(p.name for p in (out / "cells").iterdir() if not p.name.startswith("."))
    assert "dp-seed0" in finished and len(finished) < 4

    record = _grid(avoiding_dataset, out)
    assert sorted(record["cells_reused"]) == finished
    assert sorted(record["cells_run"] + record["cells_reused"]) == [
        "dp-seed0", "dp-seed1", "vfp-seed0", "vfp-seed1",
    ]  # fmt: skip
    assert _metrics(record) == _metrics(sequential[1])

    again = _grid(avoiding_dataset, out)  # everything finished: nothing runs
    assert again["cells_run"] == [] and _metrics(again) == _metrics(sequential[1])


@pytest.mark.slow
def test_seeds_added_on_another_run_are_the_seeds_of_one_run(
    sequential, avoiding_dataset, tmp_path
):
    """Seed 1 trained alone (another machine, another day), then seed 0 alone as a one-seed
    run, then both seeds into the same output: nothing trains again, and the results are the
    one-run grid's."""
    out = tmp_path / "later"
    alone = _grid(avoiding_dataset, out, seeds=1, first_train_seed=1)
    assert sorted(alone["cells_run"]) == ["dp-seed1", "vfp-seed1"]
    zero = _grid(avoiding_dataset, out, seeds=1)
    assert sorted(zero["cells_run"]) == ["dp", "vfp"]
    both = _grid(avoiding_dataset, out)
    assert both["cells_run"] == []
    assert sorted(both["cells_reused"]) == ["dp", "dp-seed1", "vfp", "vfp-seed1"]
    assert _metrics(both) == _metrics(sequential[1])
    with pytest.raises(ValueError, match="first_train_seed=-1; expected an int >= 0"):
        CompareConfig(first_train_seed=-1)


@pytest.mark.slow
def test_a_killed_worker_process_is_rerun(sequential, avoiding_dataset, tmp_path):
    import multiprocessing as mp

    killed = []

    def kill_one_worker() -> None:
        deadline = time.monotonic() + 120
        while not killed and time.monotonic() < deadline:
            children = mp.active_children()
            if children:
                time.sleep(2.0)  # inside a cell's import or training
                os.kill(children[0].pid, signal.SIGKILL)
                killed.append(children[0].pid)
            time.sleep(0.1)

    killer = threading.Thread(target=kill_one_worker, daemon=True)
    killer.start()
    record = _grid(avoiding_dataset, tmp_path / "worker", workers=2)
    killer.join()
    assert killed, "no worker process was seen"
    assert len(record["cells_run"]) == 4
    assert _metrics(record) == _metrics(sequential[1])


def test_executor_bad_input(monkeypatch, capsys):
    with pytest.raises(ValueError, match="unknown executor 'dask'.*'local', 'ray'"):
        make_executor("dask")
    with pytest.raises(ValueError, match="workers=0; expected an int >= 1"):
        LocalExecutor(0)
    with pytest.raises(ValueError, match="address is for --executor ray"):
        make_executor("local", address="ray://head:10001")
    assert main(["compare", "--workers", "0", "--train-steps", "1"]) == 2
    assert "workers=0" in capsys.readouterr().err

    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    assert main(["compare", "--executor", "ray", "--train-steps", "1"]) == 2
    err = capsys.readouterr().err
    assert "needs Ray" in err and 'pip install -e ".[ray]"' in err


def test_a_cell_result_is_reused_only_for_its_own_specification(tmp_path, avoiding_dataset):
    from evaluation.grid import Cell, load_result, run_cell

    cell = Cell(
        "dp", str(tmp_path / "cells" / "dp"), "dp", 0, str(tmp_path / "ckpt"), "vfp/Avoiding-v0",
        {"n_episodes": 2, "seed": 10_000, "name": "dp"},
        {"dataset_id": avoiding_dataset, "steps": 3},
    )  # fmt: skip
    run_cell(cell)
    done = load_result(cell.result_dir, cell)
    assert done is not None and done.result.n_episodes == 2 and done.train_s > 0
    assert len(done.result.trajectories) == 2 and done.result.trajectories[0].ndim == 2
    other = Cell(**{**cell.__dict__, "train_kwargs": {"dataset_id": avoiding_dataset, "steps": 4}})
    assert load_result(cell.result_dir, other) is None  # another budget: not this result
    record = json.loads((Path(cell.result_dir) / "result.json").read_text())
    assert record["cell"]["train_kwargs"]["steps"] == 3


def _avoiding_cell(root: Path, dataset: str, steps: int):
    from evaluation.grid import Cell

    return Cell(
        "dp", str(root / "cells" / "dp"), "dp", 0, str(root / "ckpt"), "vfp/Avoiding-v0",
        {"n_episodes": 2, "seed": 10_000, "name": "dp"},
        {"dataset_id": dataset, "steps": steps, "device": "cpu"},
    )  # fmt: skip


@pytest.mark.slow
def test_a_cell_killed_while_training_continues_from_its_last_checkpoint(
    tmp_path, avoiding_dataset
):
    from evaluation.grid import _prepare_training, load_result, run_cell

    steps = 120
    whole = _avoiding_cell(tmp_path / "whole", avoiding_dataset, steps)
    run_cell(whole)
    cell = _avoiding_cell(tmp_path / "killed", avoiding_dataset, steps)
    script = (  # the same cell, saving its training state every 2 steps, killed mid-training
        "import functools\nimport policies.protocols as p\nfrom evaluation.grid import run_cell\n"
        "from tests.test_grid import _avoiding_cell\nfrom pathlib import Path\n"
        "p.TrainConfig = functools.partial(p.TrainConfig, checkpoint_every=2)\n"
        f"run_cell(_avoiding_cell(Path({str(tmp_path / 'killed')!r}), {avoiding_dataset!r}, "
        f"{steps}))\n"
    )
    worker = subprocess.Popen([sys.executable, "-c", script], cwd=Path(__file__).parents[1])
    state = Path(cell.checkpoint) / "train_state" / "state.json"
    deadline = time.monotonic() + 120
    step = 0
    while step < 20 and worker.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
        try:
            step = json.loads(state.read_text())["step"]
        except (FileNotFoundError, json.JSONDecodeError):
            pass
    worker.send_signal(signal.SIGKILL)
    worker.wait()
    step = json.loads(state.read_text())["step"]
    assert 0 < step < steps and not Path(cell.result_dir).exists()

    run_cell(cell)  # continues from `step` (checkpoint_every may change on resume)
    assert json.loads(state.read_text())["step"] == steps
    resumed, uninterrupted = load_result(cell.result_dir), load_result(whole.result_dir)
    assert resumed.result.episode_success == uninterrupted.result.episode_success
    assert resumed.train_s > 0  # both parts of the training
    weights = [load_file(Path(c.checkpoint) / "model.safetensors") for c in (cell, whole)]
    assert all((weights[0][k] == weights[1][k]).all() for k in weights[1])

    assert _prepare_training(cell)  # the same spec: a rerun would continue (here: no step left)
    other = _avoiding_cell(tmp_path / "killed", avoiding_dataset, steps + 1)
    assert not _prepare_training(other)  # another budget: the old run is cleared, not resumed
    assert not state.exists()
    assert json.loads((Path(cell.checkpoint) / "cell.json").read_text()) == other.spec()
