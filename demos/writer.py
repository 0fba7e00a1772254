"""Generate scripted demonstrations and write them, atomically, as a Minari dataset."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import uuid
import warnings
from collections import Counter
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

import vfp_envs  # registers the vfp/ ids
from demos.experts import make_expert
from demos.io import swap_into_place
from demos.rollout import Episode, run_expert_episode

#: Below this many episodes one process is faster than starting workers.
PARALLEL_MIN_EPISODES = 400


def default_dataset_id(env_id: str, env_kwargs: dict | None = None) -> str:
    """The task's default dataset (``TaskSpec.dataset_id``): ``vfp/Avoiding-v0`` ->
    ``vfp/avoiding/scripted-v0``, ``vfp/Sorting-v0`` with ``num_boxes=6`` ->
    ``vfp/sorting-6/scripted-v0``, ``Meta-World/MT1`` with ``env_name=hammer`` ->
    ``vfp/metaworld-hammer/scripted-v0``."""
    env_id, env_kwargs = vfp_envs.resolve_env(env_id, env_kwargs)
    return vfp_envs.task_spec(env_id).dataset_id(env_id, env_kwargs)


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
        mode = expert.check_mode(mode)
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
        previous = swap_into_place(staging / dataset_id, final)
        if previous is not None:
            shutil.rmtree(previous, ignore_errors=True)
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
    env_kwargs = vfp_envs.task_spec(env_id).demo_kwargs(env_kwargs)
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
    if isinstance(env.unwrapped, vfp_envs.MultiModalTask):
        clearances = [env.unwrapped.observation_clearance(ep.observations) for ep in episodes]
        clearance = None if None in clearances else min(clearances, default=None)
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
            "mode": mode,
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


def ensure_dataset(
    env_id: str,
    n_demos: int,
    seed: int = 0,
    dataset_id: str | None = None,
    env_kwargs: dict | None = None,
    progress: bool = True,
) -> str:
    """The id of a dataset of ``n_demos`` demos of ``env_id`` from generator ``seed``, generated
    if absent.

    An explicit ``dataset_id`` is used as it is (generated with ``n_demos`` / ``seed`` if it does
    not exist). Without one, the task's default dataset is used only when it was generated with
    exactly these demos, seed and env arguments, in every mode; otherwise
    ``<ns>/<task>/scripted-<n>-vN`` is, on the same condition (so a 480-demo budget never trains
    silently on the 200-demo default set, whichever was made first); ``ValueError`` when both
    exist and neither matches.
    """
    if dataset_id is None:
        env_id, env_kwargs = vfp_envs.resolve_env(env_id, env_kwargs)
        default = default_dataset_id(env_id, env_kwargs)
        stem, _, version = default.rpartition("-v")
        candidates = (default, f"{stem}-{n_demos}-v{version}")
        wanted = vfp_envs.task_spec(env_id).demo_kwargs(env_kwargs)
        usable = [
            c for c in candidates
            if not dataset_path(c).exists() or _generated_with(c, n_demos, seed, wanted)
        ]  # fmt: skip
        if not usable:
            raise ValueError(
                f"the datasets {list(candidates)} exist but were not generated with {n_demos} "
                f"demos, seed {seed} and env arguments {wanted}; pass a dataset id of your own"
            )
        dataset_id = usable[0]
    if not dataset_path(dataset_id).exists():
        summary = generate_dataset(
            env_id, n_demos, seed=seed, dataset_id=dataset_id, env_kwargs=env_kwargs,
            progress=progress,
        )  # fmt: skip
        print(summary.format().split("\n  mode")[0])
    else:
        print(f"using dataset {dataset_id} ({dataset_path(dataset_id)})")
    return dataset_id


def _generated_with(dataset_id: str, n_demos: int, seed: int, env_kwargs: dict) -> bool:
    """Whether a generated dataset holds ``n_demos`` demos of every mode from generator ``seed``,
    recorded with ``env_kwargs``."""
    summary = dataset_path(dataset_id) / "generation_summary.json"
    if not summary.exists():
        return False
    record = json.loads(summary.read_text())
    return (
        record.get("kept") == n_demos
        and record.get("seed") == seed
        and record.get("mode") is None
        and record.get("env_kwargs") == json.loads(json.dumps(env_kwargs))
    )
