"""Grids of independent train -> evaluate cells, run by an executor.

``vfp compare``, ``vfp compare --suite``, ``vfp ablate`` and ``vfp quickstart`` are grids: each
cell trains one policy with one seed (or loads a given checkpoint) and evaluates it on the
shared seeds. The cells go through one :class:`Executor`:

- ``local`` (the default): ``workers=1`` runs them one after the other in this process;
  ``workers > 1`` runs them on a pool of that many one-thread worker processes (stdlib);
- ``ray``: each cell is a Ray task (``num_cpus`` 1, ``num_gpus`` 1 when it trains on CUDA),
  on the cluster at ``address`` (or ``RAY_ADDRESS``; none: a local Ray), with the dataset
  root and ``MUJOCO_GL`` passed to the workers; a task whose worker dies is retried.

Every cell writes its checkpoint and then its result (``result.json`` and ``episodes.npz``,
``vfp compare`` puts them in ``<out>/cells/<key>/``) atomically. Rerunning an interrupted grid
into the same place reads back the cells whose result was written with the same specification
and runs only the others; a cell interrupted while training continues from its last training
checkpoint (the trainer's exact resume) when that run was started for the same specification
(``cell.json`` in the checkpoint directory records it). Training and evaluation are
deterministic on the CPU whatever the thread count, so the merged results equal a sequential
run's; only the measured times (latency, wall time) differ, and the driver re-measures every
policy's latency itself, one after the other, after the grid.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from evaluation.evaluate import EvalResult, check_int

__all__ = [
    "EXECUTORS",
    "Cell",
    "CellResult",
    "GridRun",
    "Executor",
    "LocalExecutor",
    "MissingExtra",
    "RayExecutor",
    "fingerprint",
    "load_result",
    "make_executor",
    "run_grid",
]

EXECUTORS = ("local", "ray")
#: Environment variables a Ray worker needs from the driver.
FORWARDED_ENV = ("MINARI_DATASETS_PATH", "MUJOCO_GL")


@dataclass(frozen=True)
class Cell:
    """One cell of a grid: train ``policy`` with ``seed`` into ``checkpoint`` (unless
    ``train_kwargs`` is None: the checkpoint as given), then evaluate it.

    Every field is plain data (the cell crosses process and machine boundaries) and together
    they are the cell's specification: a result is reused only if it was written with an
    identical one.
    """

    key: str
    """Unique name inside the grid."""
    result_dir: str
    """Where the cell writes its result (``result.json``, ``episodes.npz``)."""
    policy: str
    """Policy name (``dp``, ``fp``, ``vfp``, or ``"module:Class"``)."""
    seed: int
    """Training seed."""
    checkpoint: str
    """Where the trained checkpoint goes (or the given checkpoint to evaluate)."""
    env_id: str
    """Env every rollout runs on."""
    eval_kwargs: dict[str, Any]
    """Keyword arguments of :func:`evaluation.evaluate.evaluate` (episodes, seed, env_kwargs,
    rollouts per context, name)."""
    train_kwargs: dict[str, Any] | None = None
    """Keyword arguments of :func:`policies.train_policy` (dataset, steps, preset, protocol,
    device, overrides); None: evaluate ``checkpoint`` as it is."""
    fingerprint: str | None = None
    """For a given checkpoint, :func:`fingerprint` of its files: a result is not reused once
    the checkpoint was rewritten."""

    def spec(self) -> dict[str, Any]:
        """The cell as JSON data (what its result records)."""
        return json.loads(json.dumps(asdict(self), default=_jsonable))


def _jsonable(value: Any) -> Any:
    if hasattr(value, "__dataclass_fields__"):
        return asdict(value)
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} {value!r} is not JSON data")


def fingerprint(checkpoint: str | os.PathLike) -> str:
    """Size and modification time of a checkpoint's files (changes when it is rewritten)."""
    root = Path(checkpoint)
    files = sorted(p for p in root.rglob("*") if p.is_file()) if root.is_dir() else []
    stats = [(p.relative_to(root), p.stat()) for p in files]
    return ";".join(f"{name}:{st.st_size}:{st.st_mtime_ns}" for name, st in stats)


# ---- one cell ------------------------------------------------------------------------------


def run_cell(cell: Cell, progress: bool = False, threads: int | None = None) -> str:
    """Train (unless given) and evaluate one cell, write its result atomically into
    ``cell.result_dir``; returns that directory."""
    import torch

    from evaluation.evaluate import evaluate
    from policies import train_policy
    from policies.common.io import atomic_write_dir

    if threads is not None:
        torch.set_num_threads(threads)
    train_s = None
    if cell.train_kwargs is not None:
        trained, _ = train_policy(
            cell.policy, out=cell.checkpoint, seed=cell.seed, progress=progress,
            env_id=cell.env_id, resume=_prepare_training(cell), **cell.train_kwargs,
        )  # fmt: skip
        train_s = trained.train_seconds  # all of it, when the training was resumed
    t1 = time.perf_counter()
    result = evaluate(cell.checkpoint, cell.env_id, progress=progress, **cell.eval_kwargs)
    timings = {"train_s": train_s, "eval_s": time.perf_counter() - t1}
    atomic_write_dir(cell.result_dir, lambda tmp: _write_result(tmp, cell, result, timings))
    return cell.result_dir


CELL_RECORD = "cell.json"


def _prepare_training(cell: Cell) -> bool:
    """Whether the cell's training continues an interrupted run of the same specification
    (its checkpoint directory holds a training state and ``cell.json`` equal to the cell's);
    otherwise clear what another specification left there and record this one."""
    from policies.trainer import STATE_DIR

    ckpt = Path(cell.checkpoint)
    record = ckpt / CELL_RECORD
    if (ckpt / STATE_DIR / "state.json").is_file() and record.is_file():
        if json.loads(record.read_text()) == cell.spec():
            return True
    if ckpt.exists():
        shutil.rmtree(ckpt)
    ckpt.mkdir(parents=True)
    record.write_text(json.dumps(cell.spec(), indent=1) + "\n")
    return False


def _write_result(directory: Path, cell: Cell, result: EvalResult, timings: dict) -> None:
    record = {"cell": cell.spec(), "timings_s": timings, "result": result.to_dict()}
    arrays = {
        "episode_success": np.asarray(result.episode_success, dtype=bool),
        "episode_modes": np.asarray(result.episode_modes, dtype=np.int64),
    }
    for i, obs in enumerate(result.trajectories):
        arrays[f"trajectory_{i}"] = np.asarray(obs)
    for i, experts in enumerate(result.chosen_experts):
        arrays[f"experts_{i}"] = np.asarray(experts)
    np.savez(directory / "episodes.npz", **arrays)
    (directory / "result.json").write_text(json.dumps(record, indent=1) + "\n")


@dataclass
class CellResult:
    """A finished cell: its evaluation and how long its training and evaluation took."""

    result: EvalResult
    train_s: float | None
    eval_s: float


def load_result(directory: str | os.PathLike, cell: Cell | None = None) -> CellResult | None:
    """The result a cell wrote into ``directory``; None when there is none or (given
    ``cell``) it was written for another specification."""
    directory = Path(directory)
    path = directory / "result.json"
    if not path.is_file() or not (directory / "episodes.npz").is_file():
        return None
    record = json.loads(path.read_text())
    if cell is not None and record.get("cell") != cell.spec():
        return None
    fields = dict(record["result"])
    fields["success_ci"] = tuple(fields["success_ci"])
    with np.load(directory / "episodes.npz", allow_pickle=False) as arrays:

        def listed(prefix: str) -> list[np.ndarray]:
            n = sum(1 for k in arrays.files if k.startswith(prefix))
            return [arrays[f"{prefix}{i}"] for i in range(n)]

        fields["episode_success"] = arrays["episode_success"].tolist()
        fields["episode_modes"] = arrays["episode_modes"].tolist()
        fields["trajectories"] = listed("trajectory_")
        fields["chosen_experts"] = listed("experts_")
    timings = record.get("timings_s") or {}
    return CellResult(EvalResult(**fields), timings.get("train_s"), float(timings.get("eval_s", 0)))


# ---- executors -----------------------------------------------------------------------------


class Executor:
    """Runs cells; :meth:`map` yields each cell's index as its result lands on disk."""

    #: Show per-cell progress bars (only where cells run one at a time in this process).
    inline = False

    def map(self, cells: Sequence[Cell], progress: bool = True) -> Iterator[int]:
        raise NotImplementedError


@dataclass
class LocalExecutor(Executor):
    """``workers`` one-thread processes on this machine (``workers=1``: this process, one
    cell after another, at the default thread count). A cell whose worker process dies
    (killed, out of memory) is run again on a fresh pool, ``retries`` times at most."""

    workers: int = 1
    retries: int = 2

    def __post_init__(self) -> None:
        check_int("workers", self.workers, 1)
        self.inline = self.workers == 1

    def map(self, cells: Sequence[Cell], progress: bool = True) -> Iterator[int]:
        if self.workers == 1:
            for i, cell in enumerate(cells):
                run_cell(cell, progress=progress)
                yield i
            return
        import multiprocessing as mp

        pending = list(range(len(cells)))
        tries = dict.fromkeys(pending, 0)
        while pending:
            # spawn: the parent holds torch/OpenMP threads, which fork would copy in a bad state.
            pool = ProcessPoolExecutor(
                min(self.workers, len(pending)),
                mp_context=mp.get_context("spawn"),
                initializer=_one_thread,
            )
            futures = {pool.submit(run_cell, cells[i], False, 1): i for i in pending}
            broken: list[int] = []
            try:
                while futures:
                    done, _ = wait(futures, return_when=FIRST_COMPLETED)
                    for future in done:
                        i = futures.pop(future)
                        try:
                            future.result()
                        except BrokenProcessPool:
                            broken.append(i)
                            continue
                        yield i
            finally:
                pool.shutdown(wait=True, cancel_futures=True)
            for i in broken:
                tries[i] += 1
                if tries[i] > self.retries:
                    raise RuntimeError(
                        f"cell {cells[i].key!r}: its worker process died {tries[i]} times "
                        f"(killed or out of memory); rerun the grid to retry the missing cells"
                    )
            pending = broken


def _one_thread() -> None:
    os.environ["OMP_NUM_THREADS"] = "1"
    import torch

    torch.set_num_threads(1)


@dataclass
class RayExecutor(Executor):
    """Each cell a Ray task on the cluster at ``address`` (default ``RAY_ADDRESS``, else a
    Ray started on this machine): ``num_cpus`` 1 (one torch thread), ``num_gpus`` 1 for cells
    that train on CUDA, ``retries`` retries when a worker dies. The workers get the driver's
    ``MINARI_DATASETS_PATH`` and ``MUJOCO_GL`` (the datasets and checkpoints must be on storage
    every node sees) and must have this project installed."""

    address: str | None = None
    retries: int = 3

    def map(self, cells: Sequence[Cell], progress: bool = True) -> Iterator[int]:
        ray = import_ray()
        if not ray.is_initialized():
            ray.init(address=self.address, log_to_driver=False)
        env_vars = {k: os.environ[k] for k in FORWARDED_ENV if k in os.environ}
        if "MINARI_DATASETS_PATH" not in env_vars:
            from demos.writer import datasets_root

            env_vars["MINARI_DATASETS_PATH"] = str(datasets_root().resolve())
        env_vars["OMP_NUM_THREADS"] = "1"
        remote = ray.remote(run_cell)
        refs = {}
        for i, cell in enumerate(cells):
            # Workers need not share the driver's working directory: absolute paths.
            cell = replace(
                cell,
                checkpoint=str(Path(cell.checkpoint).resolve()),
                result_dir=str(Path(cell.result_dir).resolve()),
            )
            gpus = 1 if str((cell.train_kwargs or {}).get("device") or "").startswith("cuda") else 0
            ref = remote.options(
                num_cpus=1, num_gpus=gpus, max_retries=self.retries,
                runtime_env={"env_vars": env_vars},
            ).remote(cell, False, 1)  # fmt: skip
            refs[ref] = i
        while refs:
            done, _ = ray.wait(list(refs), num_returns=1)
            for ref in done:
                ray.get(ref)  # a cell's error surfaces here, with its traceback
                yield refs.pop(ref)


class MissingExtra(ImportError):
    """An optional dependency is not installed; the message names the extra that installs it."""


def import_ray():
    """The ``ray`` module, or :class:`MissingExtra` naming the extra that installs it."""
    try:
        import ray
    except ImportError:
        raise MissingExtra(
            '--executor ray needs Ray, which is an optional extra: pip install -e ".[ray]" '
            "(or pip install 'vfp-suite[ray]')"
        ) from None
    return ray


def make_executor(
    executor: str | Executor = "local", workers: int | None = None, address: str | None = None
) -> Executor:
    """An :class:`Executor` by name (``local`` with ``workers``, ``ray`` with ``address``)."""
    if isinstance(executor, Executor):
        return executor
    if executor == "local":
        if address is not None:
            raise ValueError("address is for --executor ray; the local executor takes workers")
        return LocalExecutor(1 if workers is None else workers)
    if executor == "ray":
        if workers is not None:
            raise ValueError("workers is for --executor local; Ray schedules on its cluster")
        import_ray()
        return RayExecutor(address)
    raise ValueError(f"unknown executor {executor!r}; expected one of {list(EXECUTORS)}")


# ---- the grid ------------------------------------------------------------------------------


@dataclass
class GridRun:
    """What :func:`run_grid` did: each cell's result, and which cells ran (others were read
    back from an earlier run)."""

    results: list[CellResult]
    ran: list[str] = field(default_factory=list)
    reused: list[str] = field(default_factory=list)


def run_grid(
    cells: Sequence[Cell],
    executor: Executor | None = None,
    progress: bool = True,
    on_result: Callable[[Cell, CellResult], None] | None = None,
    reuse: bool = True,
) -> GridRun:
    """Run the ``cells`` whose result is missing or was written for another specification
    (every cell when not ``reuse``), through ``executor`` (default: sequential, in this
    process); returns every cell's result in the order of ``cells``."""
    keys = [c.key for c in cells]
    if len(set(keys)) != len(keys):
        raise ValueError(f"grid cell keys must be unique, got {keys}")
    executor = executor or LocalExecutor()
    results: list[CellResult | None] = [
        load_result(c.result_dir, c) if reuse else None for c in cells
    ]
    todo = [i for i, r in enumerate(results) if r is None]
    run = GridRun(results=[], reused=[cells[i].key for i, r in enumerate(results) if r])
    if progress and run.reused:
        print(f"reusing {len(run.reused)} finished cell(s): {run.reused}")
    bar = tqdm(
        total=len(todo), desc="grid cells", unit="cell", disable=not progress or executor.inline
    )
    for j in executor.map([cells[i] for i in todo], progress):
        i = todo[j]
        result = load_result(cells[i].result_dir, cells[i])
        if result is None:
            raise RuntimeError(f"cell {cells[i].key!r} finished but wrote no result")
        results[i] = result
        run.ran.append(cells[i].key)
        bar.update(1)
        if on_result is not None:
            on_result(cells[i], result)
    bar.close()
    run.results = [r for r in results if r is not None]
    return run


def remeasure_latency(result: EvalResult, checkpoint: str) -> EvalResult:
    """``result`` with the latency of ``checkpoint`` measured now, in this process, on the
    first observation of its first rollout (cells measure theirs beside other cells)."""
    from evaluation.evaluate import _resolve, measure_latency

    policy, _ = _resolve(checkpoint)
    policy.eval()
    median, p95 = measure_latency(policy, result.trajectories[0][0])
    return replace(result, latency_ms_median=median, latency_ms_p95=p95)
