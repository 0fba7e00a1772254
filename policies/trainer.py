"""One trainer for every policy: AdamW, warm-up + cosine LR, EMA, exact checkpoint/resume.

``train(policy, dataset, TrainConfig(...), out="runs/x")`` samples batches with a numpy
Generator seeded from ``config.seed`` (vectorised ``dataset.get_batch``, no DataLoader workers),
so the same seed and initial weights give identical weights on CPU. ``out/`` is a loadable
checkpoint of the EMA policy (``load_policy(out)``) plus ``out/train_state/`` holding model,
optimiser, EMA, scheduler and RNG states (safetensors + JSON, no pickle); ``resume=True``
continues exactly: resuming at step N and training to N + M gives the weights of an
uninterrupted N + M run, bit for bit on CPU.

Started by ``torchrun`` (``WORLD_SIZE`` > 1; ``vfp train --nproc N`` launches it), the same
``train`` is data-parallel: every rank samples ``batch_size / world_size`` windows from its
own generator (seeded by ``seed`` and the rank), the gradients are averaged over the ranks by
one all-reduce per step (gloo on the CPU, NCCL on CUDA), so the global batch and every rank's
weights stay those of one run; the EMA, the logs, the progress bar and the checkpoints live on
rank 0 (the others wait at a barrier while it saves), and a checkpoint holds every rank's RNG
state, so ``resume=True`` with the same number of processes continues exactly.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import logging
import math
import os
import time
import warnings
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from safetensors.torch import save_file
from tqdm.auto import tqdm

from policies.base import Policy
from policies.common.io import atomic_write_dir, cpu_state_dict, read_safetensors

__all__ = ["Ranks", "TrainConfig", "TrainDataset", "make_optimizer", "train"]

logger = logging.getLogger(__name__)
STATE_DIR = "train_state"


class TrainDataset(Protocol):
    """What the trainer needs from a dataset (``demos.SequenceDataset`` provides it)."""

    stats: dict[str, dict[str, np.ndarray]]

    def __len__(self) -> int: ...

    def get_batch(self, indices: np.ndarray) -> dict[str, np.ndarray]: ...


@dataclasses.dataclass
class TrainConfig:
    """Trainer settings: AdamW, warm-up + cosine schedule and EMA as in the Diffusion Policy
    reference, with a peak learning rate for this suite's ~0.6 M-parameter networks."""

    steps: int = 10_000
    """Optimiser steps in total (a resumed run continues up to this many)."""
    batch_size: int = 256
    """Windows per step, sampled uniformly with replacement."""
    lr: float = 2e-3
    """Peak AdamW learning rate (the DP reference's 1e-4 suits its 256-channel UNet; the
    ``d3il`` preset's networks learn far faster at 2e-3, see docs/experiment-record.md)."""
    betas: tuple[float, float] = (0.95, 0.999)
    """AdamW betas."""
    weight_decay: float = 1e-6
    """AdamW weight decay."""
    warmup_steps: int = 500
    """Linear warm-up steps, capped at steps // 10 so short runs are not all warm-up."""
    ema_power: float = 0.75
    """EMA decay 1 - (1 + step / ema_inv_gamma) ** -ema_power (DP's EMAModel)."""
    ema_max: float = 0.9999
    """Upper clip of the EMA decay."""
    ema_inv_gamma: float = 1.0
    """EMA warm-up scale."""
    checkpoint_every: int | None = 1000
    """Write ``out/`` every this many steps (and always at the end); None: only at the end."""
    seed: int = 0
    """Seeds batch sampling and the torch RNG (noise, time steps) at the start of training."""
    device: str | None = None
    """Torch device; None picks "cuda" when available, else "cpu"."""
    log_every: int = 100
    """Average the losses over this many steps into one history entry."""
    progress: bool = True
    """Show a tqdm bar with the running loss."""

    def __post_init__(self) -> None:
        self.betas = tuple(float(b) for b in self.betas)  # type: ignore[assignment]
        if self.steps < 1 or self.batch_size < 1 or self.log_every < 1:
            raise ValueError("steps, batch_size and log_every must be >= 1")
        if self.checkpoint_every is not None and self.checkpoint_every < 1:
            raise ValueError(f"checkpoint_every must be >= 1 or None, got {self.checkpoint_every}")

    @property
    def effective_warmup(self) -> int:
        """Warm-up steps actually used: ``warmup_steps`` capped at ``steps // 10``."""
        return min(self.warmup_steps, self.steps // 10)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["betas"] = list(self.betas)
        return d


# Fields that may change between an interrupted run and its resumption.
_RESUMABLE_CHANGES = {"steps", "checkpoint_every", "log_every", "progress", "device"}


def lr_factor(step: int, warmup: int, total: int) -> float:
    """Linear warm-up then cosine decay to 0 (diffusers' ``get_scheduler("cosine")``)."""
    if step < warmup:
        return step / max(1, warmup)
    progress = (step - warmup) / max(1, total - warmup)
    return max(0.0, 0.5 * (1.0 + math.cos(math.pi * progress)))


def ema_decay(update: int, config: TrainConfig) -> float:
    """DP's EMAModel decay for its ``update``-th update (0-based; 0 for the first two)."""
    step = update - 1
    if step <= 0:
        return 0.0
    value = 1.0 - (1.0 + step / config.ema_inv_gamma) ** -config.ema_power
    return max(0.0, min(value, config.ema_max))


def make_optimizer(params: list[torch.nn.Parameter], config: TrainConfig) -> torch.optim.AdamW:
    """The trainer's AdamW for ``params`` at ``config``'s peak learning rate, betas and decay."""
    # fused: Adam's whole update as one vectorised kernel per parameter instead of a chain of
    # elementwise passes (torch's CPU default loops over the parameters pass by pass); its
    # times and thread-count determinism are on the speed page (docs/results/speed.md).
    return torch.optim.AdamW(
        params, lr=config.lr, betas=config.betas, weight_decay=config.weight_decay, fused=True
    )


def resolve_device(device: str | torch.device | None, here: bool = True) -> torch.device:
    """``device`` as a ``torch.device``; None: "cuda" when available, else "cpu". ``ValueError``
    for a name torch does not know and, with ``here`` (the device is for this machine, not for a
    cluster's workers), for CUDA where torch sees no (or not that) GPU."""
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        resolved = torch.device(device)
    except RuntimeError:
        raise ValueError(
            f"device {device!r} is not a torch device; expected 'cpu', 'cuda' or 'cuda:N'"
        ) from None
    if here and resolved.type == "cuda":
        gpus = torch.cuda.device_count()  # 0 on a CPU build of torch or without a GPU
        if (resolved.index or 0) >= gpus:
            raise ValueError(
                f"device {device!r}, but torch sees {gpus} CUDA GPU(s) on this machine (torch "
                f"{torch.__version__}); expected 'cpu' (--device cpu) or a GPU it has"
            )
    return resolved


def check_processes_fit(nproc: int, device: str | torch.device | None) -> None:
    """``ValueError`` unless ``nproc`` training processes on this machine fit ``device``: on
    CUDA each needs a GPU of its own (``LOCAL_RANK``); on the CPU any count does."""
    gpus = torch.cuda.device_count()
    if resolve_device(device).type == "cuda" and nproc > gpus:
        raise ValueError(
            f"{nproc} training processes on CUDA need {nproc} GPUs, but this machine has "
            f"{gpus}; expected at most one process per GPU (start fewer, or train on the CPU: "
            "device='cpu', --device cpu)"
        )


def train(
    policy: Policy,
    dataset: TrainDataset,
    config: TrainConfig | None = None,
    out: str | os.PathLike | None = None,
    resume: bool = False,
) -> Policy:
    """Train ``policy`` on ``dataset`` and return its EMA copy in eval mode.

    The returned policy carries ``train_seconds`` (the optimisation loop's wall time, summed
    over a resumed run's parts) and ``train_history``: one dict per log point with ``step``, ``lr``,
    ``loss`` and the policy's loss terms (window means, over every rank). In a multi-process
    run (see the module docstring) ranks other than 0 return the trained, not the EMA, weights.
    Seeds ``torch`` globally from ``config.seed`` at the start of a fresh run (seed before
    ``make_policy`` too, for identical initial weights).
    """
    config = config or TrainConfig()
    _check_dataset(policy, dataset)
    if resume and out is None:
        raise ValueError("resume=True needs out= (the directory of the run to continue)")
    device = resolve_device(config.device)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and config.batch_size % world:
        raise ValueError(
            f"batch_size={config.batch_size} does not split over {world} processes; "
            "expected a multiple of the process count (the global batch is kept)"
        )
    ranks = Ranks.from_env(device)
    device = ranks.device
    if not bool(policy.normalizer.fitted):
        policy.normalizer.fit(dataset.stats)
    elif not _same_stats(policy.normalizer.stats(), dataset.stats):
        warnings.warn(
            "the policy's normaliser was fitted on different stats than this dataset's; "
            "keeping the policy's (build it with stats=dataset.stats to use the dataset's)",
            stacklevel=2,
        )
    if device.type == "cpu":
        # Denormal floats slow CPU training steps many-fold once weights and gradients grow
        # small; flushing them to zero is harmless.
        torch.set_flush_denormal(True)
    policy.to(device).train()
    ranks.broadcast(policy)  # every rank starts from rank 0's weights
    ema = copy.deepcopy(policy).eval().requires_grad_(False)
    params = list(policy.parameters())
    ema_params = list(ema.parameters())
    optimizer = make_optimizer(params, config)
    warmup = config.effective_warmup
    rng = np.random.default_rng(ranks.seed(config.seed))
    per_rank = config.batch_size // ranks.world
    step, history, seconds_before = 0, [], 0.0
    if resume:
        step, history, seconds_before = _load_state(
            Path(out), policy, ema, optimizer, rng, config, ranks
        )
    else:
        torch.manual_seed(ranks.seed(config.seed))

    bar = tqdm(
        total=config.steps,
        initial=step,
        disable=not config.progress or not ranks.main,
        desc=f"train {policy.name}" + (f" ({ranks.world} processes)" if ranks.world > 1 else ""),
        dynamic_ncols=True,
    )
    window: torch.Tensor | None = None
    window_len, keys = 0, ["loss"]
    started = time.perf_counter()
    while step < config.steps:
        idx = rng.integers(0, len(dataset), size=per_rank)
        batch = {
            k: torch.from_numpy(np.ascontiguousarray(v, dtype=np.float32)).to(device)
            for k, v in dataset.get_batch(idx).items()
        }
        lr = config.lr * lr_factor(step, warmup, config.steps)
        for group in optimizer.param_groups:
            group["lr"] = lr
        policy.train_progress = step / config.steps
        loss, info = policy(batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        ranks.average_gradients(params)
        optimizer.step()
        if ranks.main:
            with torch.no_grad():  # ema <- ema + (1 - decay) * (params - ema), one pass
                torch._foreach_lerp_(ema_params, params, 1.0 - ema_decay(step, config))
        step += 1
        bar.update(1)

        # Losses stay on the device until a log point: no host sync per step.
        terms = torch.stack([loss.detach(), *info.values()])
        window = terms if window is None else window + terms
        window_len += 1
        keys = ["loss", *info]
        checkpoint = out is not None and (
            step == config.steps
            or (config.checkpoint_every is not None and step % config.checkpoint_every == 0)
        )
        if step % config.log_every == 0 or checkpoint or step == config.steps:
            means = ranks.mean(window / window_len).tolist()
            entry = {"step": step, "lr": lr, **dict(zip(keys, means, strict=True))}
            history.append(entry)
            bar.set_postfix(loss=f"{entry['loss']:.4f}")
            logger.info("step %d %s", step, {k: round(v, 5) for k, v in entry.items()})
            window, window_len = None, 0
        if checkpoint:
            ranks.check_same_weights(params, step)
            rank_rngs = ranks.gather_rng(rng)
            if ranks.main:
                seconds = seconds_before + time.perf_counter() - started
                _save_state(
                    Path(out), policy, ema, optimizer, rng, config, step, history, rank_rngs,
                    seconds,
                )  # fmt: skip
            ranks.barrier()
    bar.close()
    if not ranks.main:  # the EMA lives on rank 0; the others return the trained weights
        ema.load_state_dict(policy.state_dict())
    ema.train_history = history
    ema.train_seconds = seconds_before + time.perf_counter() - started
    return ema


@dataclasses.dataclass
class Ranks:
    """This process's place in a ``torchrun`` job (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``);
    the defaults are one process. The collective operations are no-ops for one process."""

    rank: int = 0
    world: int = 1
    device: torch.device = dataclasses.field(default_factory=lambda: torch.device("cpu"))

    @classmethod
    def from_env(cls, device: torch.device) -> Ranks:
        """One process unless ``WORLD_SIZE`` > 1; then joins (or reuses) the process group:
        gloo on the CPU, NCCL on CUDA, each rank on GPU ``LOCAL_RANK``."""
        import torch.distributed as dist

        world = int(os.environ.get("WORLD_SIZE", "1"))
        if world <= 1:
            return cls(device=device)
        if device.type == "cuda":
            local = int(os.environ.get("LOCAL_RANK", "0"))
            check_processes_fit(local + 1, device)
            device = torch.device("cuda", local)
            torch.cuda.set_device(device)
        if not dist.is_initialized():
            dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
        return cls(rank=dist.get_rank(), world=dist.get_world_size(), device=device)

    @property
    def main(self) -> bool:
        """Rank 0: the one that logs, keeps the EMA and writes checkpoints."""
        return self.rank == 0

    def seed(self, seed: int) -> int:
        """The seed of this rank's generators (one process: ``seed`` itself)."""
        if self.world == 1:
            return seed
        return int(np.random.SeedSequence([seed, self.rank]).generate_state(1)[0])

    def broadcast(self, module: torch.nn.Module) -> None:
        if self.world > 1:
            import torch.distributed as dist

            for tensor in module.state_dict().values():
                dist.broadcast(tensor, 0)

    def average_gradients(self, params: list[torch.nn.Parameter]) -> None:
        """Mean of every gradient over the ranks, in one all-reduce (a parameter a rank's
        batch did not reach counts as a zero gradient there)."""
        if self.world == 1:
            return
        import torch.distributed as dist

        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
        flat = torch.cat([g.reshape(-1) for g in grads])
        dist.all_reduce(flat)
        flat /= self.world
        offset = 0
        for p, g in zip(params, grads, strict=True):
            n = g.numel()
            p.grad = flat[offset : offset + n].view_as(p).clone()
            offset += n

    def mean(self, values: torch.Tensor) -> torch.Tensor:
        """``values`` averaged over the ranks (the logged losses)."""
        if self.world == 1:
            return values
        import torch.distributed as dist

        values = values.clone()
        dist.all_reduce(values)
        return values / self.world

    def check_same_weights(self, params: list[torch.nn.Parameter], step: int) -> None:
        """``RuntimeError`` unless every rank holds the same weights (their exact sums)."""
        if self.world == 1:
            return
        import torch.distributed as dist

        with torch.no_grad():
            local = torch.stack([p.detach().double().sum() for p in params]).cpu()
        sums = [torch.empty_like(local) for _ in range(self.world)]
        dist.all_gather(sums, local.to(self.device))
        if any(not torch.equal(sums[0].cpu(), other.cpu()) for other in sums[1:]):
            raise RuntimeError(f"the ranks' weights differ at step {step}; the run is corrupt")

    def gather_rng(self, rng: np.random.Generator) -> list[dict[str, Any]] | None:
        """Every rank's generator states, on rank 0 (None for one process)."""
        if self.world == 1:
            return None
        import torch.distributed as dist

        mine = {"numpy": rng.bit_generator.state, "torch_cpu": torch.get_rng_state()}
        every: list[Any] = [None] * self.world
        dist.all_gather_object(every, mine)
        return every

    def barrier(self) -> None:
        if self.world > 1:
            import torch.distributed as dist

            dist.barrier()


def _check_dataset(policy: Policy, dataset: TrainDataset) -> None:
    cfg = policy.config
    if len(dataset) == 0:
        raise ValueError("the dataset has no training windows")
    probe = dataset.get_batch(np.array([0]))
    want = {
        "obs": (cfg.n_obs_steps, cfg.obs_dim),
        "action": (cfg.horizon, cfg.action_dim),
    }
    names = {"obs": "[n_obs_steps, obs_dim]", "action": "[horizon, action_dim]"}
    for key, shape in want.items():
        got = tuple(np.shape(probe[key])[1:])
        if got != shape:
            raise ValueError(
                f"dataset windows have {key} shape {got} but the {policy.name} policy expects "
                f"{names[key]} = {shape}; build the dataset with the policy's n_obs_steps / "
                "horizon, or the policy with the dataset's obs_dim / action_dim"
            )
    policy.check_training_data(dataset)


def _same_stats(a: dict, b: dict) -> bool:
    try:
        return all(
            np.allclose(np.asarray(a[k][m], np.float32), np.asarray(b[k][m], np.float32))
            for k in ("obs", "action")
            for m in ("min", "max")
        )
    except (KeyError, ValueError):
        return False


def _save_state(
    out: Path,
    policy: Policy,
    ema: Policy,
    optimizer: torch.optim.Optimizer,
    rng: np.random.Generator,
    config: TrainConfig,
    step: int,
    history: list[dict[str, float]],
    rank_rngs: list[dict[str, Any]] | None = None,
    seconds: float = 0.0,
) -> None:
    """Write the EMA checkpoint and the full training state as one atomic directory swap
    (``rank_rngs``: the other ranks' generator states of a multi-process run; ``seconds``: the
    training time so far)."""
    opt = optimizer.state_dict()
    opt_tensors = {
        f"{i}.{name}": value.detach().cpu().contiguous()
        for i, entry in opt["state"].items()
        for name, value in entry.items()
    }
    groups = [
        {k: (list(v) if isinstance(v, tuple) else v) for k, v in g.items()}
        for g in opt["param_groups"]
    ]
    rng_tensors = {"torch_cpu": torch.get_rng_state()}
    for r, entry in enumerate(rank_rngs or []):
        if r > 0:
            rng_tensors[f"torch_cpu_rank{r}"] = entry["torch_cpu"]
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        rng_tensors["torch_cuda"] = torch.stack(torch.cuda.get_rng_state_all())
    state = {
        "step": step,
        "policy_type": policy.name,
        "policy_config": policy.config.to_dict(),
        "train_config": config.to_dict(),
        "scheduler": {
            "name": "linear_warmup_cosine",
            "warmup_steps": config.effective_warmup,
            "total_steps": config.steps,
            "last_step": step,
        },
        "optimizer_param_groups": groups,
        "numpy_rng": rng.bit_generator.state,
        "world_size": len(rank_rngs) if rank_rngs else 1,
        "numpy_rng_ranks": [e["numpy"] for e in rank_rngs[1:]] if rank_rngs else [],
        "history": history,
        "train_seconds": seconds,
    }

    def write(tmp: Path) -> None:
        ema.write_pretrained(tmp)
        (tmp / "history.json").write_text(json.dumps(history, indent=1) + "\n")
        sd = tmp / STATE_DIR
        sd.mkdir()
        save_file(cpu_state_dict(policy), sd / "model.safetensors")
        save_file(cpu_state_dict(ema), sd / "ema.safetensors")
        save_file(opt_tensors, sd / "optimizer.safetensors")
        save_file(rng_tensors, sd / "rng.safetensors")
        (sd / "state.json").write_text(json.dumps(state, indent=1) + "\n")

    atomic_write_dir(out, write)


def _load_state(
    out: Path,
    policy: Policy,
    ema: Policy,
    optimizer: torch.optim.Optimizer,
    rng: np.random.Generator,
    config: TrainConfig,
    ranks: Ranks | None = None,
) -> tuple[int, list[dict[str, float]], float]:
    ranks = ranks or Ranks()
    sd = out / STATE_DIR
    state_path = sd / "state.json"
    if not state_path.is_file():
        raise FileNotFoundError(
            f"cannot resume: {state_path} is missing (no checkpoint of a run in {out}); "
            "train without resume=True to start fresh"
        )
    try:
        state = json.loads(state_path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{state_path} is not valid JSON ({exc}); the file is corrupted") from exc
    if (
        state.get("policy_type") != policy.name
        or state.get("policy_config") != policy.config.to_dict()
    ):
        raise ValueError(
            f"{out} holds a {state.get('policy_type')!r} run with config "
            f"{state.get('policy_config')}; it cannot resume into this {policy.name!r} policy with "
            f"config {policy.config.to_dict()}"
        )
    saved_world = int(state.get("world_size", 1))
    if saved_world != ranks.world:
        raise ValueError(
            f"cannot resume {out}: it was trained by {saved_world} process(es), this run has "
            f"{ranks.world}; resume with the same number of processes (--nproc {saved_world})"
        )
    saved = state["train_config"]
    now = config.to_dict()
    changed = sorted(k for k in now if k not in _RESUMABLE_CHANGES and saved.get(k) != now[k])
    if changed:
        raise ValueError(
            f"cannot resume {out}: TrainConfig field(s) {changed} differ from the saved run "
            f"({ {k: saved.get(k) for k in changed} } vs { {k: now[k] for k in changed} })"
        )
    if saved.get("steps") != config.steps:
        warnings.warn(
            f"resuming with steps={config.steps} instead of {saved.get('steps')}: the cosine "
            "schedule is stretched, so the result differs from an uninterrupted run",
            stacklevel=3,
        )
    policy.load_state_dict(read_safetensors(sd / "model.safetensors", "training weights"))
    ema.load_state_dict(read_safetensors(sd / "ema.safetensors", "EMA weights"))
    opt_tensors = read_safetensors(sd / "optimizer.safetensors", "optimizer state")
    opt_state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in opt_tensors.items():
        index, name = key.split(".", 1)
        opt_state.setdefault(int(index), {})[name] = value
    groups = state["optimizer_param_groups"]
    for group in groups:
        group["betas"] = tuple(group["betas"])
    optimizer.load_state_dict({"state": opt_state, "param_groups": groups})
    rng_state = read_safetensors(sd / "rng.safetensors", "RNG state")
    if ranks.rank == 0:
        torch.set_rng_state(rng_state["torch_cpu"])
        rng.bit_generator.state = state["numpy_rng"]
    else:
        torch.set_rng_state(rng_state[f"torch_cpu_rank{ranks.rank}"])
        rng.bit_generator.state = state["numpy_rng_ranks"][ranks.rank - 1]
    if "torch_cuda" in rng_state and torch.cuda.is_available() and ranks.world == 1:
        torch.cuda.set_rng_state_all(list(rng_state["torch_cuda"]))
    return int(state["step"]), list(state["history"]), float(state.get("train_seconds", 0.0))
