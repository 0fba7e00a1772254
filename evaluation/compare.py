"""``vfp compare``: train (or load) several policies, evaluate them on the same seeds, and
report the paper-style table, ``results.json``, trajectory and mode plots, and videos."""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from evaluation.evaluate import EvalResult, evaluate


@dataclass(frozen=True)
class Protocol:
    """A comparison budget: demos, training steps, seeds and evaluation rollouts."""

    name: str
    n_demos: int
    train_steps: int
    train_seeds: int
    n_eval_episodes: int
    batch_size: int = 256
    #: Peak learning rate. 2e-3, not the DP reference's 1e-4 (tuned for a 256-channel UNet):
    #: with the d3il residual MLP, DP on Avoiding reached 0.13 (1e-4, 6k steps), 0.38 (1e-3, 6k),
    #: 0.65 (1e-3, 12k) and 0.80 (2e-3, 12k) success, measured on the same 100 seeds.
    lr: float = 2e-3
    demo_seed: int = 0
    eval_seed: int = 10_000
    #: Per-policy training-step overrides (a method whose step costs more gets fewer steps).
    policy_steps: dict[str, int] = field(default_factory=dict)

    def steps_for(self, policy: str) -> int:
        return self.policy_steps.get(policy, self.train_steps)


PROTOCOLS = {
    # <= 15 min on 2 CPU cores, demos included (vfp quickstart).
    # Equal CPU time per policy (~4 min each on 2 cores): a step of FP (two velocity passes)
    # or VFP (all K experts + OT) costs ~1.7-2x a DP step (17 / 29 / 34 ms at batch 256).
    "quickstart": Protocol("quickstart", n_demos=200, train_steps=12000, train_seeds=1,
                           n_eval_episodes=100, policy_steps={"fp": 8000, "vfp": 7000}),
    # D3IL-like: more data, 3 training seeds, 480 evaluation rollouts; <= 60 min on 2 cores.
    # Measured end to end: 73.8 min on 2 cores for dp, fp, vfp and fm (README).
    "paper": Protocol("paper", n_demos=480, train_steps=16000, train_seeds=3,
                      n_eval_episodes=480, policy_steps={"fp": 10000, "vfp": 9000}),
    # Meta-World (DP3 / FlowPolicy: 10 expert demos per task, 20 evaluation episodes), with
    # half the quickstart's steps per policy (the same 12 : 8 : 7 split) so that a group of
    # tasks fits a CPU session. Not the papers' budget (3,000 epochs, 3 seeds, on a GPU).
    "metaworld": Protocol("metaworld", n_demos=10, train_steps=6000, train_seeds=1,
                          n_eval_episodes=20, policy_steps={"fp": 4000, "vfp": 3500}),
}  # fmt: skip

#: Rollouts per start context ``vfp compare`` uses by default, per task with random starts
#: (D3IL's context-conditional entropy; Avoiding's start is fixed).
CONTEXT_ROLLOUTS = {"vfp/Pushing-v0": 4, "vfp/Sorting-v0": 4}

#: Protocol ``vfp compare`` uses when none is given, per env id (else ``"quickstart"``).
DEFAULT_PROTOCOLS = {"vfp/MetaWorld-v0": "metaworld"}

POLICY_LABELS = {"dp": "DP", "fp": "FlowPolicy", "fm": "FM", "vfp": "VFP"}

#: Policy config defaults per task, for EVERY method alike (under explicit overrides), used by
#: ``train_policy`` when it knows the task (``vfp compare``, ``quickstart``, ``ablate``,
#: ``vfp train``). Avoiding executes 4 actions per plan instead of DP's usual 8: measured on
#: 480 held-out episodes (seeds from 50000) with checkpoints trained at 8, DP (quickstart
#: budget) 0.781 -> 0.821, VFP (quickstart budget) 0.902 -> 0.954 and VFP (paper protocol,
#: seeds 0 / 1 / 2) 0.923 / 0.835 / 0.919 -> 0.985 / 0.938 / 0.954 (README, paper-protocol
#: section). Pushing executes 2: the checkpoints of ``runs/pushing2`` (trained at 8), evaluated
#: at 8 / 2 on its 25 contexts x 4 rollouts, DP 0.14 / 0.60, FlowPolicy 0.00 / 0.19, VFP
#: 0.22 / 0.69; trained at 2 (``runs/pushing3``) DP 0.81, FlowPolicy 0.24, VFP 0.45 (README,
#: Pushing section). Sorting (the same rod and boxes) executes 2 as well: DP trained at 2 on
#: the Sorting-4 demos, 100 episodes from seed 10000, boxes sorted per episode at 2 / 8 actions
#: 1.17 / 0.86 (24,000 steps) and 0.65 / 0.54 (12,000 steps, state-feedback demos). The action
#: horizon is an evaluation setting shared by all methods, so a comparison never gives one
#: method more closed-loop control than another.
TASK_POLICY_DEFAULTS: dict[str, dict[str, Any]] = {
    "vfp/Avoiding-v0": {"n_action_steps": 4},
    "vfp/Pushing-v0": {"n_action_steps": 2},
    "vfp/Sorting-v0": {"n_action_steps": 2},
}


def ensure_dataset(
    env_id: str, dataset_id: str | None, protocol: Protocol, env_kwargs: dict | None = None
) -> str:
    """The dataset to train on; generated with the protocol's size and seed if absent.

    An explicit ``dataset_id`` is used as it is (generated with the protocol's budget if it
    does not exist). Without one, the default ``vfp/<task>/scripted-v0`` is used only when it
    holds exactly ``protocol.n_demos`` demos from ``protocol.demo_seed``; otherwise the
    protocol's own ``vfp/<task>/scripted-<n>-v0`` is used (so the 480-demo paper protocol
    never trains silently on the 200-demo quickstart set, whichever ran first).
    """
    import demos

    if dataset_id is None:
        dataset_id = demos.default_dataset_id(env_id, env_kwargs)
        if demos.dataset_path(dataset_id).exists() and not _matches(dataset_id, protocol):
            dataset_id = dataset_id.replace("-v0", f"-{protocol.n_demos}-v0")
    if not demos.dataset_path(dataset_id).exists():
        summary = demos.generate_dataset(
            env_id, protocol.n_demos, seed=protocol.demo_seed, dataset_id=dataset_id,
            env_kwargs=env_kwargs,
        )  # fmt: skip
        print(summary.format().split("\n  mode")[0])
    else:
        print(f"using dataset {dataset_id} ({demos.dataset_path(dataset_id)})")
    return dataset_id


def dataset_env_id(dataset_id: str) -> str | None:
    """The env id a Minari dataset was recorded on (None if it names none)."""
    import minari

    spec = minari.load_dataset(dataset_id).env_spec
    return None if spec is None else spec.id


def _matches(dataset_id: str, protocol: Protocol) -> bool:
    """Whether a generated dataset has the protocol's demo count and generator seed."""
    import demos

    summary = demos.dataset_path(dataset_id) / "generation_summary.json"
    if not summary.exists():
        return False
    record = json.loads(summary.read_text())
    return record.get("kept") == protocol.n_demos and record.get("seed") == protocol.demo_seed


def train_policy(
    name: str,
    dataset_id: str,
    out: str | Path,
    steps: int,
    seed: int = 0,
    preset: str = "d3il",
    batch_size: int = 256,
    lr: float = 1e-4,
    resume: bool = False,
    device: str | None = None,
    overrides: dict[str, Any] | None = None,
    progress: bool = True,
    dataset: Any = None,
    env_id: str | None = None,
):
    """Train policy ``name`` on a Minari dataset; the EMA policy ends up in ``out``.

    ``env_id`` (default: the dataset's own env) selects the task's ``TASK_POLICY_DEFAULTS``,
    which ``overrides`` take precedence over."""
    import demos
    import policies

    if env_id is None:
        env_id = dataset_env_id(dataset_id)
    overrides = {**TASK_POLICY_DEFAULTS.get(env_id, {}), **(overrides or {})}
    defaults = policies.make_policy(name, obs_dim=1, action_dim=1, preset=preset, **overrides)
    cfg = defaults.config
    windows = (cfg.n_obs_steps, cfg.horizon, cfg.n_action_steps)
    if dataset is None or (dataset.n_obs_steps, dataset.horizon, dataset.n_action_steps) != windows:
        dataset = demos.SequenceDataset(
            dataset_id, n_obs_steps=cfg.n_obs_steps, horizon=cfg.horizon,
            n_action_steps=cfg.n_action_steps,
        )  # fmt: skip
    import torch

    torch.manual_seed(seed)  # identical initial weights for the same seed
    policy = policies.make_policy(
        name, obs_dim=dataset.obs_dim, action_dim=dataset.action_dim, stats=dataset.stats,
        preset=preset, **overrides,
    )  # fmt: skip
    train_cfg = policies.TrainConfig(
        steps=steps, batch_size=batch_size, lr=lr, seed=seed, device=device, progress=progress
    )
    return policies.train(policy, dataset, train_cfg, out=out, resume=resume), dataset


def format_table(results: dict[str, EvalResult], return_label: str | None = None) -> str:
    """The paper-style markdown table (Tables II/III): method, NFE, success, entropy, speed;
    with a context-conditional entropy column when the rollouts repeated start contexts, and
    a mean-return column headed ``return_label`` when given (the env's ``return_label``, e.g.
    Kitchen's tasks completed per episode, the paper's Kitchen column)."""
    conditional = any(r.entropy_conditional is not None for r in results.values())
    columns = ["policy", "NFE", "success", *([return_label] if return_label else []), "entropy"]
    columns += [*(["cond. entropy"] if conditional else []), "modes", "latency ms (p95)"]
    columns.append("active params")
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for key, r in results.items():
        std = f" ± {r.success_std:.2f}" if r.success_std is not None else ""
        ent_std = f" ± {r.entropy_std:.2f}" if r.entropy_std is not None else ""
        ent = "n/a" if r.entropy is None else f"{r.entropy:.2f}{ent_std}"
        if conditional:
            c = r.entropy_conditional
            ent += " | n/a" if c is None else f" | {c:.2f}"
        nfe = (
            "-"
            if r.nfe is None
            else str(r.nfe) + (f" (+{r.prior_nfe} prior)" if r.prior_nfe else "")
        )
        lat = (
            "-"
            if r.latency_ms_median is None
            else f"{r.latency_ms_median:.2f} ({r.latency_ms_p95:.2f})"
        )
        params = "-" if r.active_parameters is None else f"{r.active_parameters / 1e6:.2f} M"
        modes = f"{sum(1 for c in r.mode_counts if c > 0)}/{len(r.mode_counts)}"
        if not r.mode_counts:
            modes = "-"  # the task defines no modes (Meta-World)
        lines.append(
            f"| {POLICY_LABELS.get(key, key)} | {nfe} | {r.success_rate:.2f}{std} | "
            + (f"{r.reward_mean:.2f} | " if return_label else "")
            + f"{ent} | "
            f"{modes} | {lat} | {params} |"
        )
    return "\n".join(lines)


def _return_label(env_id: str) -> str | None:
    """The env class's ``return_label`` (what an episode's summed reward counts), if any; read
    from the registered entry point, without building the env."""
    import gymnasium as gym
    from gymnasium.envs.registration import load_env_creator

    entry = gym.spec(env_id).entry_point
    creator = load_env_creator(entry) if isinstance(entry, str) else entry
    return getattr(creator, "return_label", None)


def write_plots(
    results: dict[str, EvalResult],
    env_id: str,
    out: Path,
    max_traj: int = 60,
    env_kwargs: dict[str, Any] | None = None,
):
    """Trajectory panels (2-D tasks) and the mode-histogram chart; returns written paths."""
    import gymnasium as gym

    from evaluation.plots import object_paths, plot_mode_histograms, plot_trajectory_panels

    env = gym.make(env_id, **(env_kwargs or {}))
    unwrapped = env.unwrapped
    names = tuple(getattr(unwrapped, "mode_names", ()))
    geometry = unwrapped.map_geometry() if hasattr(unwrapped, "map_geometry") else None
    env.close()
    paths = {}
    if geometry is not None:
        lo, hi = geometry["xy_slice"]
        panels = []
        for key, r in results.items():
            trajs = [t[:, lo:hi] for t in r.trajectories[:max_traj]]
            experts = r.chosen_experts[:max_traj]
            by_expert = (
                key == "vfp" and experts and max(int(e.max(initial=-1)) for e in experts) >= 0
            )
            if by_expert:
                colours = [np.concatenate([e, e[-1:]]) for e in experts]  # one per point
                count, label = max(int(e.max()) for e in experts) + 1, "colour: chosen expert"
            else:
                colours, count, label = r.episode_modes[:max_traj], len(names), "colour: mode"
            ent = "n/a" if r.entropy is None else f"{r.entropy:.2f}"
            panels.append({
                "title": f"{POLICY_LABELS.get(key, key)}: success {r.success_rate:.2f}, "
                         f"entropy {ent}",
                "trajectories": trajs,
                "colours_by": colours,
                "colour_count": count,
                "failed": [not s for s in r.episode_success[:max_traj]],
                "objects": object_paths(r.trajectories[:max_traj], geometry),
                "label": label + " (dotted: failed)",
            })  # fmt: skip
        paths["trajectories"] = plot_trajectory_panels(
            panels, geometry, out / "trajectories.png", len(names), suptitle=env_id
        )
    if names:
        paths["modes"] = plot_mode_histograms(
            {POLICY_LABELS.get(k, k): r.mode_counts for k, r in results.items()},
            names,
            out / "modes.png",
            f"{env_id}: modes of successful rollouts",
        )
    return paths


def compare(
    env_id: str = "vfp/Avoiding-v0",
    policies: Sequence[str] = ("dp", "fp", "vfp"),
    protocol: str | Protocol | None = None,
    train_seeds: int | None = None,
    train_steps: int | None = None,
    checkpoints: dict[str, list[str]] | None = None,
    video: bool = False,
    out: str | Path = "runs/compare",
    preset: str = "d3il",
    dataset_id: str | None = None,
    n_episodes: int | None = None,
    device: str | None = None,
    overrides: dict[str, dict[str, Any]] | None = None,
    progress: bool = True,
    env_kwargs: dict[str, Any] | None = None,
    rollouts_per_context: int | None = None,
) -> dict[str, EvalResult]:
    """Train each policy (or load ``checkpoints[policy]``), evaluate all on the same seeds,
    print the table, and write ``results.json``, checkpoints, plots (and videos) into ``out``.

    ``env_kwargs`` are the env's arguments (e.g. Sorting's ``num_boxes``), used for the demos
    and every rollout. ``rollouts_per_context`` > 1 repeats each start context so the
    context-conditional entropy is reported (D3IL's metric for tasks with random starts);
    by default it is the task's ``CONTEXT_ROLLOUTS`` (1 for Avoiding, whose start is fixed).
    ``Meta-World/MT1`` (``env_kwargs={"env_name": task}``) is resolved to ``vfp/MetaWorld-v0``;
    :func:`compare_suite` runs a whole Meta-World group."""
    import policies as policy_zoo
    import vfp_envs

    env_id, env_kwargs = vfp_envs.resolve_env(env_id, env_kwargs)
    if protocol is None:  # the task's own budget: "metaworld" for Meta-World, else quickstart
        protocol = DEFAULT_PROTOCOLS.get(env_id, "quickstart")
    if isinstance(protocol, str) and protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; expected one of {sorted(PROTOCOLS)}")
    proto = PROTOCOLS[protocol] if isinstance(protocol, str) else protocol
    valid = sorted(policy_zoo.POLICY_NAMES)
    for name in policies:
        if name not in valid:
            raise ValueError(f"unknown policy {name!r}; expected some of {valid}")
    proto = replace(
        proto,
        train_seeds=train_seeds or proto.train_seeds,
        n_eval_episodes=n_episodes or proto.n_eval_episodes,
    )
    if train_steps:
        proto = replace(proto, train_steps=train_steps, policy_steps={})
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    checkpoints = checkpoints or {}
    start = time.perf_counter()
    needs_data = any(name not in checkpoints for name in policies)
    if rollouts_per_context is None:
        rollouts_per_context = CONTEXT_ROLLOUTS.get(env_id, 1)
    if needs_data:
        dataset_id = ensure_dataset(env_id, dataset_id, proto, env_kwargs)
    results: dict[str, EvalResult] = {}
    timings: dict[str, float] = {}
    dataset = None
    for name in policies:
        t0 = time.perf_counter()
        if name in checkpoints:
            trained = list(checkpoints[name])
        else:
            trained = []
            for k in range(proto.train_seeds):
                suffix = f"-seed{k}" if proto.train_seeds > 1 else ""
                ckpt = out / "checkpoints" / f"{name}{suffix}"
                _, dataset = train_policy(
                    name, dataset_id, ckpt, proto.steps_for(name), seed=k, preset=preset,
                    batch_size=proto.batch_size, lr=proto.lr, device=device,
                    overrides=(overrides or {}).get(name), progress=progress, dataset=dataset,
                    env_id=env_id,
                )  # fmt: skip
                trained.append(str(ckpt))
        timings[f"{name}_train_s"] = time.perf_counter() - t0
        results[name] = evaluate(
            trained if len(trained) > 1 else trained[0], env_id,
            n_episodes=proto.n_eval_episodes, seed=proto.eval_seed, progress=progress, name=name,
            env_kwargs=env_kwargs, rollouts_per_context=rollouts_per_context,
        )  # fmt: skip
        print(results[name].summary())
    wall = time.perf_counter() - start
    table = format_table(results, _return_label(env_id))
    print()
    print(table)
    paths = write_plots(results, env_id, out, env_kwargs=env_kwargs)
    if video:
        import policies as zoo
        from evaluation.video import record_video

        for name in results:
            ckpt = checkpoints.get(name, [None])[0] or str(
                out / "checkpoints" / _first(name, proto)
            )
            agent = zoo.ActionChunkController(zoo.load_policy(ckpt), num_envs=1)
            paths[f"video_{name}"] = record_video(
                agent, env_id, out / f"video_{name}.mp4", seed=proto.eval_seed,
                env_kwargs=env_kwargs,
            )  # fmt: skip
    record = {
        "env_id": env_id,
        "protocol": proto.name,
        "dataset_id": dataset_id,
        "preset": preset,
        "train_steps": {n: proto.steps_for(n) for n in policies if n not in checkpoints},
        "train_seeds": proto.train_seeds,
        "eval_seed": proto.eval_seed,
        "env_kwargs": env_kwargs,
        "rollouts_per_context": rollouts_per_context,
        "wall_time_s": wall,
        "timings_s": timings,
        "policies": {name: r.to_dict() for name, r in results.items()},
        "table": table,
        "plots": {k: str(v) for k, v in paths.items()},
    }
    (out / "results.json").write_text(json.dumps(record, indent=2))
    print(f"\nwrote {out / 'results.json'}")
    for key, path in paths.items():
        print(f"{key}: {path}")
    print(f"wall time {wall / 60:.1f} min")
    return results


def _first(name: str, proto: Protocol) -> str:
    return f"{name}-seed0" if proto.train_seeds > 1 else name
