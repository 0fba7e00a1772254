"""Generate scripted demonstrations and write them, atomically, as a Minari dataset."""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import uuid
import warnings
from collections import Counter
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

import vfp_envs  # registers the vfp/ ids
from demos.experts import make_expert
from demos.rollout import Episode, run_expert_episode

#: Below this many episodes one process is faster than starting workers.
PARALLEL_MIN_EPISODES = 400


def default_dataset_id(env_id: str, env_kwargs: dict | None = None) -> str:
    """``vfp/Avoiding-v0`` -> ``vfp/avoiding/scripted-v0``; Sorting carries its number of
    boxes: ``vfp/Sorting-v0`` (``num_boxes=6``) -> ``vfp/sorting-6/scripted-v0`` (default 4),
    Meta-World its task: ``Meta-World/MT1`` or ``vfp/MetaWorld-v0`` (``env_name=hammer``) ->
    ``vfp/metaworld-hammer/scripted-v0``; CamelCase names are hyphenated:
    ``vfp/CupsNesting-v0`` -> ``vfp/cups-nesting/scripted-v0``."""
    env_id, env_kwargs = vfp_envs.resolve_env(env_id, env_kwargs)
    base = env_id.split("/")[-1].rsplit("-v", 1)[0]
    name = re.sub(r"(?<=[a-z])(?=[A-Z])", "-", base).lower()
    if name == "sorting":
        name += f"-{int(env_kwargs.get('num_boxes', 4))}"
    if env_id == vfp_envs.METAWORLD_ENV_ID:
        name = f"metaworld-{env_kwargs['env_name']}"
    return f"vfp/{name}/scripted-v0"


def datasets_root() -> Path:
    """Where Minari keeps datasets: ``MINARI_DATASETS_PATH`` or ``~/.minari/datasets``."""
    return Path(os.environ.get("MINARI_DATASETS_PATH", Path.home() / ".minari" / "datasets"))


def dataset_path(dataset_id: str) -> Path:
    return datasets_root() / dataset_id


@dataclass
class GenerationSummary:
    """What a generation run produced."""

    dataset_id: str
    path: Path
    kept: int
    dropped: int
    mode_counts: dict[int, int]
    mode_names: tuple[str, ...]
    min_clearance: float | None = None
    episode_lengths: list[int] = field(default_factory=list)

    def format(self) -> str:
        lines = [
            f"dataset {self.dataset_id}: {self.kept} episodes kept, {self.dropped} dropped "
            f"(failed expert episodes), {sum(self.episode_lengths)} steps",
            f"written to {self.path}",
        ]
        if self.min_clearance is not None:
            lines.append(f"minimum obstacle clearance over the dataset: {self.min_clearance:.4f} m")
        present = sum(1 for m, c in self.mode_counts.items() if m >= 0 and c > 0)
        if self.mode_names:
            lines.append(f"modes present: {present} of {len(self.mode_names)}")
        else:
            lines.append("modes: none defined for this task")
        for mode, count in sorted(self.mode_counts.items()):
            name = self.mode_names[mode] if 0 <= mode < len(self.mode_names) else "undetermined"
            lines.append(f"  mode {mode:3d} {name:24s} {count}")
        return "\n".join(lines)


def episode_seeds(seed: int, n: int, offset: int = 0) -> list[int]:
    """Per-episode seeds, independent of how episodes are split across workers."""
    return [int(s) for s in np.random.SeedSequence([seed, offset]).generate_state(n)]


def episode_modes(seed: int, n: int, num_modes: int) -> list[int]:
    """Uniform mode draw, stratified: every mode ``n // num_modes`` or one more times, shuffled.

    Each episode's mode is marginally uniform, and a dataset's histogram is flat by design
    (a plain i.i.d. draw leaves some of 24 modes at half their share in a few hundred demos).
    """
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x6D6F6465]))
    extra = rng.permutation(num_modes)[: n % num_modes]
    modes = np.concatenate([np.repeat(np.arange(num_modes), n // num_modes), extra])
    return rng.permutation(modes).tolist()


def _run_chunk(args: tuple[str, Sequence[int], Sequence[int], dict]) -> list[Episode]:
    env_id, seeds, modes, env_kwargs = args
    env = gym.make(env_id, **env_kwargs)
    expert = make_expert(env_id, env_kwargs)
    try:
        return [run_expert_episode(env, expert, s, m) for s, m in zip(seeds, modes, strict=True)]
    finally:
        env.close()


def collect_episodes(
    env_id: str,
    n_episodes: int,
    seed: int = 0,
    mode: int | None = None,
    workers: int | None = None,
    progress: bool = True,
    env_kwargs: dict | None = None,
) -> tuple[list[Episode], int]:
    """Roll out the expert until ``n_episodes`` succeeded; return (kept, dropped count)."""
    if n_episodes <= 0:
        raise ValueError(f"n_episodes must be a positive number of episodes, got {n_episodes}")
    env_id, env_kwargs = vfp_envs.resolve_env(env_id, env_kwargs)
    gym.make(env_id, **env_kwargs).close()  # bad arguments fail here, before any work
    expert = make_expert(env_id, env_kwargs)
    if mode is not None:
        if not (isinstance(mode, int) and 0 <= mode < expert.num_modes):
            raise ValueError(
                f"--mode {mode!r} is not valid for {env_id}; valid modes are "
                f"{expert.describe_modes()}"
            )
    if workers is None:
        workers = min(os.cpu_count() or 1, 2) if n_episodes >= PARALLEL_MIN_EPISODES else 1
    kept: list[Episode] = []
    dropped, offset = 0, 0
    bar = tqdm(total=n_episodes, desc=f"demos {env_id}", unit="ep", disable=not progress)
    while len(kept) < n_episodes:
        if offset > 3 * n_episodes + 10:
            raise RuntimeError(
                f"the {env_id} expert failed {dropped} of {offset} episodes; giving up"
            )
        n = n_episodes - len(kept)
        seeds = episode_seeds(seed, n, offset)
        modes = (
            [mode] * n if mode is not None else episode_modes(seed + offset, n, expert.num_modes)
        )
        for episodes in _map_chunks(env_id, seeds, modes, workers, env_kwargs):
            good = [ep for ep in episodes if ep.success]
            dropped += len(episodes) - len(good)
            kept.extend(good)
            bar.update(len(good))
        offset += n
    bar.close()
    return kept[:n_episodes], dropped


def _map_chunks(
    env_id: str, seeds: list[int], modes: list[int], workers: int, env_kwargs: dict
) -> Iterator[list[Episode]]:
    chunk = max(1, min(50, len(seeds) // max(1, workers * 4)))
    jobs = [
        (env_id, seeds[i : i + chunk], modes[i : i + chunk], env_kwargs)
        for i in range(0, len(seeds), chunk)
    ]
    if workers <= 1:
        yield from map(_run_chunk, jobs)
        return
    import multiprocessing as mp

    # spawn: the parent may hold torch/OpenMP threads, which fork would copy in a bad state.
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
        yield from pool.map(_run_chunk, jobs)  # ordered: deterministic whatever the split


@contextlib.contextmanager
def _minari_root(path: Path) -> Iterator[None]:
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(path)
    try:
        yield
    finally:
        if old is None:
            del os.environ["MINARI_DATASETS_PATH"]
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def write_dataset(
    dataset_id: str,
    env_id: str,
    episodes: Sequence[Episode],
    overwrite: bool = False,
    extra_files: dict[str, str] | None = None,
    env_kwargs: dict | None = None,
) -> Path:
    """Write ``episodes`` as Minari dataset ``dataset_id``, atomically.

    The dataset is built in a staging folder inside the datasets root and moved into place in
    one rename, so a crash or Ctrl-C leaves either no dataset or the previous one, never half.
    """
    import minari
    from minari.data_collector import EpisodeBuffer

    root = datasets_root()
    final = root / dataset_id
    if final.exists() and not overwrite:
        raise FileExistsError(
            f"dataset {dataset_id!r} already exists at {final}; pass --overwrite (overwrite=True) "
            f"to replace it, or choose another --dataset-id"
        )
    root.mkdir(parents=True, exist_ok=True)
    staging = root / f".staging-{uuid.uuid4().hex}"
    buffers = [
        EpisodeBuffer(
            id=i,
            seed=ep.seed,
            observations=ep.observations,
            actions=ep.actions,
            rewards=ep.rewards.tolist(),
            terminations=ep.terminations.tolist(),
            truncations=ep.truncations.tolist(),
            infos=dict(ep.infos),
        )
        for i, ep in enumerate(episodes)
    ]
    try:
        with _minari_root(staging), warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*(author_email|eval_env|code_permalink).*")
            minari.create_dataset_from_buffers(
                dataset_id=dataset_id,
                buffer=buffers,
                env=_env_spec(env_id, env_kwargs),
                algorithm_name=(
                    f"scripted expert ({make_expert(env_id, env_kwargs).__class__.__name__})"
                ),
                author="vfp-suite",
                description=(
                    f"Scripted demonstrations of {env_id} {env_kwargs or ''}; step infos carry the "
                    "env's 'mode' (-1 until determined) and the expert's 'demo_mode'."
                ),
            )
        for name, text in (extra_files or {}).items():
            (staging / dataset_id / name).write_text(text)
        _install_namespaces(staging, root, dataset_id)
        final.parent.mkdir(parents=True, exist_ok=True)
        if final.exists():
            trash = root / f".trash-{uuid.uuid4().hex}"
            os.rename(final, trash)
            os.rename(staging / dataset_id, final)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.rename(staging / dataset_id, final)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return final


def _env_spec(env_id: str, env_kwargs: dict | None):
    """The spec Minari records, with the env's arguments (``recover_environment`` rebuilds
    the same env, e.g. Sorting with 6 boxes)."""
    if not env_kwargs:
        return env_id
    env = gym.make(env_id, **env_kwargs)
    spec = env.spec
    env.close()
    return spec


def _check_dataset_id(dataset_id: str) -> None:
    from minari.dataset.minari_dataset import parse_dataset_id

    try:
        parse_dataset_id(dataset_id)
    except ValueError:
        raise ValueError(
            f"dataset id {dataset_id!r} is not a valid Minari id; expected "
            "(namespace/)name-v<version>, e.g. vfp/avoiding/scripted-v0"
        ) from None


def _install_namespaces(staging: Path, root: Path, dataset_id: str) -> None:
    # Minari records namespace metadata next to the datasets; keep any that exist already.
    parts = dataset_id.split("/")[:-1]
    for depth in range(1, len(parts) + 1):
        rel = Path(*parts[:depth]) / "namespace_metadata.json"
        if (staging / rel).exists() and not (root / rel).exists():
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(staging / rel, root / rel)


#: Env arguments demonstrations are recorded with, per env id, unless given otherwise
#: (``--env-kwargs`` overrides them; evaluation never uses them). Pushing: DART-style 4 mm
#: perturbations of the executed actions, the expert's clean actions recorded - on noise-free
#: demonstrations DP learned the path but not the pushing feedback (success 0.00 -> 0.23).
#: Sorting: the same perturbations (DP on Sorting-4 with them and the rod-relative observation
#: sorted 0.75 boxes per episode, 20 episodes; README: Sorting-4 results).
#: TubesPlacement: 2 mm on the hands' position deltas (DP, quickstart budget: 0.02 -> 0.59 on
#: 100 episodes from seed 10000; 1 mm: 0.60). CupsNesting: 1 mm (DP 0.60; 2 mm 0.47).
DEMO_ENV_KWARGS: dict[str, dict[str, Any]] = {
    "vfp/CupsNesting-v0": {"action_noise": 0.001},
    "vfp/Pushing-v0": {"action_noise": 0.004},
    "vfp/Sorting-v0": {"action_noise": 0.004},
    "vfp/TubesPlacement-v0": {"action_noise": 0.002},
}


def generate_dataset(
    env_id: str,
    n_episodes: int,
    seed: int = 0,
    mode: int | None = None,
    dataset_id: str | None = None,
    overwrite: bool = False,
    workers: int | None = None,
    progress: bool = True,
    env_kwargs: dict | None = None,
) -> GenerationSummary:
    """Roll out the scripted expert of ``env_id`` (made with ``env_kwargs``) and write a Minari
    dataset; see the CLI ``vfp demos generate``. Returns a summary (kept/dropped, mode
    histogram, location). ``Meta-World/MT1`` is resolved to ``vfp/MetaWorld-v0``."""
    env_id, env_kwargs = vfp_envs.resolve_env(env_id, env_kwargs)
    env_kwargs = {**DEMO_ENV_KWARGS.get(env_id, {}), **env_kwargs}
    dataset_id = dataset_id or default_dataset_id(env_id, env_kwargs)
    _check_dataset_id(dataset_id)
    if dataset_path(dataset_id).exists() and not overwrite:
        raise FileExistsError(
            f"dataset {dataset_id!r} already exists at {dataset_path(dataset_id)}; pass "
            "--overwrite (overwrite=True) to replace it, or choose another --dataset-id"
        )
    episodes, dropped = collect_episodes(
        env_id, n_episodes, seed, mode, workers, progress, env_kwargs
    )
    env = gym.make(env_id, **env_kwargs)
    names = tuple(env.unwrapped.mode_names)
    clearance = None
    if hasattr(env.unwrapped, "observation_clearance"):  # tasks with obstacles
        clearance = min(env.unwrapped.observation_clearance(ep.observations) for ep in episodes)
    env.close()
    counts = Counter(ep.final_mode for ep in episodes)
    summary = GenerationSummary(
        dataset_id=dataset_id,
        path=dataset_path(dataset_id),
        kept=len(episodes),
        dropped=dropped,
        mode_counts={m: counts.get(m, 0) for m in range(len(names))}
        | {m: c for m, c in counts.items() if m < 0},
        mode_names=names,
        min_clearance=clearance,
        episode_lengths=[len(ep) for ep in episodes],
    )
    record = json.dumps(
        {
            "env_id": env_id,
            "seed": seed,
            "env_kwargs": env_kwargs,
            "kept": summary.kept,
            "dropped": dropped,
            "mode_counts": {str(k): v for k, v in summary.mode_counts.items()},
            "min_clearance": clearance,
        },
        indent=2,
    )
    summary.path = write_dataset(
        dataset_id, env_id, episodes, overwrite, {"generation_summary.json": record}, env_kwargs
    )
    return summary
