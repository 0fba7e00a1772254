"""Data-parallel training on the CPU (two gloo processes, as ``torchrun`` starts them): the
ranks stay identical, the checkpoint comes from rank 0, and ``resume`` continues exactly."""

from __future__ import annotations

import json
import os
import socket

import pytest
import torch
import torch.multiprocessing as mp
from safetensors.torch import load_file, save_file

import policies
from evaluation.cli import main
from tests.test_policies import FailingAfter, ToyDataset, quick, tiny


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rank(rank: int, world: int, port: int, out: str, crash_after: int | None, resume: bool):
    import torch.distributed as dist

    os.environ.update(
        MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
        LOCAL_RANK=str(rank),
    )  # fmt: skip
    torch.set_num_threads(1)
    policy = tiny("vfp")
    data = ToyDataset() if crash_after is None else FailingAfter(crash_after)
    try:
        policies.train(policy, data, quick(6, checkpoint_every=3), out=out, resume=resume)
        save_file(policy.state_dict(), f"{out}.rank{rank}.safetensors")
    finally:
        dist.destroy_process_group()


def _run(world: int, out, crash_after: int | None = None, resume: bool = False) -> None:
    args = (world, _free_port(), str(out), crash_after, resume)
    mp.spawn(_rank, args=args, nprocs=world, join=True)


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.slow
def test_two_processes_train_identical_weights_and_resume_exactly(tmp_path):
    full = tmp_path / "full"
    _run(2, full)
    ranks = [load_file(f"{full}.rank{r}.safetensors") for r in range(2)]
    assert _same(ranks[0], ranks[1])  # gradients averaged: one run on both ranks
    state = json.loads((full / "train_state" / "state.json").read_text())
    assert state["world_size"] == 2 and len(state["numpy_rng_ranks"]) == 1
    assert policies.load_policy(full).name == "vfp"  # rank 0's EMA checkpoint

    alone = policies.train(tiny("vfp"), ToyDataset(), quick(6))  # one process, same batch
    assert not _same(alone.state_dict(), policies.load_policy(full).state_dict())

    crashed = tmp_path / "crashed"
    with pytest.raises(Exception, match="simulated crash"):
        _run(2, crashed, crash_after=4)
    assert json.loads((crashed / "train_state" / "state.json").read_text())["step"] == 3
    _run(2, crashed, resume=True)
    for r in range(2):
        assert _same(load_file(f"{crashed}.rank{r}.safetensors"), ranks[r])
    assert _same(
        policies.load_policy(crashed).state_dict(), policies.load_policy(full).state_dict()
    )

    with pytest.raises(ValueError, match="trained by 2 process.*this run has 1.*--nproc 2"):
        policies.train(tiny("vfp"), ToyDataset(), quick(6), out=crashed, resume=True)


@pytest.mark.slow
def test_vfp_train_nproc_runs_torchrun(tmp_path, avoiding_dataset, capsys):
    out = tmp_path / "ddp"
    argv = ["train", "--policy", "fp", "--dataset", avoiding_dataset, "--steps", "4", "--out"]
    assert main([*argv, str(out), "--nproc", "2", "--device", "cpu"]) == 0
    state = json.loads((out / "train_state" / "state.json").read_text())
    assert state["world_size"] == 2 and state["step"] == 4
    assert policies.load_policy(out).name == "fp"
    assert main([*argv, str(tmp_path / "bad"), "--nproc", "0"]) == 2
    assert "--nproc 0; expected a process count >= 1" in capsys.readouterr().err
    gpus = torch.cuda.device_count() if torch.cuda.is_available() else 0
    more = str(max(2, gpus + 1))  # one process per GPU: one more is refused before the launch
    assert main([*argv, str(tmp_path / "bad"), "--nproc", more, "--device", "cuda"]) == 2
    err = capsys.readouterr().err
    named = f"{more} training processes on CUDA need {more} GPUs" if gpus else "sees 0 CUDA GPU"
    assert named in err and "--device cpu" in err
    assert not (tmp_path / "bad").exists()


def test_a_batch_that_does_not_split_over_the_processes_is_refused(monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "3")
    with pytest.raises(ValueError, match="batch_size=32 does not split over 3 processes"):
        policies.train(tiny("dp"), ToyDataset(), quick(2))
