"""The ``vfp`` command line: parses arguments and dispatches to the packages' functions.

Built on argparse: the options of ``vfp compare`` fill a ``CompareConfig``; those with a value
by default read it from the dataclass, the others leave its ``None`` (the protocol's or the
task's value), so the defaults have one source.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from evaluation.compare import CompareConfig
from evaluation.grid import EXECUTORS, MissingExtra
from evaluation.quickstart import QUICKSTART_WORKERS


def _env_kwargs(pairs: list[str] | None) -> dict:
    """``key=value`` pairs -> kwargs; values parsed as JSON when they parse, else strings."""
    out = {}
    for pair in pairs or []:
        if "=" not in pair:
            raise SystemExit(f"--env-kwargs expects key=value pairs, got {pair!r}")
        key, value = pair.split("=", 1)
        out[key] = _value(value)
    return out


def _value(text: str):
    """A command-line value: its JSON reading when it parses, else the string itself."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def cmd_demos_generate(args: argparse.Namespace) -> int:
    import demos

    summary = demos.generate_dataset(
        args.env_id,
        n_episodes=args.episodes,
        seed=args.seed,
        mode=args.mode,
        dataset_id=args.dataset_id,
        overwrite=args.overwrite,
        workers=args.workers,
        env_kwargs=_env_kwargs(args.env_kwargs),
    )
    print(summary.format())
    return 0


def cmd_demos_plot(args: argparse.Namespace) -> int:
    from evaluation.plots import plot_dataset

    out = args.out or Path("runs") / "plots" / (args.dataset_id.replace("/", "_") + ".png")
    print(f"wrote {plot_dataset(args.dataset_id, out, args.max_episodes)}")
    return 0


def cmd_demos_ambiguity(args: argparse.Namespace) -> int:
    import demos

    given = {
        "k": args.k, "horizon": args.horizon, "n_obs_steps": args.n_obs_steps,
        "threshold": args.threshold, "range_eps": args.range_eps,
    }  # fmt: skip
    if args.max_states is not None:
        given["max_states"] = args.max_states or None
    report = demos.ambiguity(
        args.dataset_id,
        actions="absolute" if args.absolute_actions else "delta",
        **{key: value for key, value in given.items() if value is not None},
    )
    print(report.format())
    if args.json is not None:
        print(f"wrote {report.save_json(args.json)}")
    if args.plot is not None:
        print(f"wrote {demos.plot_ambiguity(report, args.plot)}")
    return 0


def cmd_demos_video(args: argparse.Namespace) -> int:
    from evaluation.evaluate import ExpertAgent
    from evaluation.video import record_video

    env_kwargs = _env_kwargs(args.env_kwargs)
    agent = ExpertAgent(
        args.env_id, 1, args.seed, env_kwargs, mode=args.mode, seed_per_episode=True
    )
    if args.episodes < 1:
        raise ValueError(f"--episodes must be a positive number of episodes, got {args.episodes}")
    name = args.env_id.replace("/", "_") + ".mp4"
    out = args.out or Path("runs") / "videos" / name
    path = record_video(
        agent,
        args.env_id,
        out,
        n_episodes=args.episodes,
        seed=args.seed,
        env_kwargs=env_kwargs,
        frame_every=args.frame_every,
        size=args.size,
    )
    print(f"wrote {path} ({args.episodes} expert episodes of {args.env_id})")
    return 0


def _overrides(pairs: list[str] | None) -> dict:
    return _env_kwargs(pairs)


def _policy_overrides(pairs: list[str] | None, policy_names: list[str]) -> dict:
    """``POLICY.FIELD=VALUE`` pairs -> ``{policy: {field: value}}`` (values as in ``--set``)."""
    out: dict[str, dict] = {}
    for pair in pairs or []:
        key, eq, value = pair.partition("=")
        if not eq or "." not in key:
            raise ValueError(
                f"--set expects POLICY.FIELD=VALUE (e.g. vfp.mlp_width=192), got {pair!r}"
            )
        name, field = key.split(".", 1)
        if name not in policy_names:
            raise ValueError(
                f"--set {pair!r} names policy {name!r}, not one of --policies {policy_names}"
            )
        out.setdefault(name, {})[field] = _value(value)
    return out


def _train_dataset(args: argparse.Namespace) -> str:
    """``--dataset``, or the default dataset of ``--env`` (+ ``--env-kwargs``)."""
    import demos

    if args.dataset is not None:
        if args.env is not None:
            raise ValueError("give --dataset or --env (its default dataset), not both")
        return args.dataset
    if args.env is None:
        raise ValueError("give --dataset <Minari id>, or --env <env id> [--env-kwargs ...]")
    dataset_id = demos.default_dataset_id(args.env, _env_kwargs(args.env_kwargs))
    if not demos.dataset_path(dataset_id).exists():
        kwargs = " ".join(args.env_kwargs or [])
        raise FileNotFoundError(
            f"{args.env}'s default dataset {dataset_id!r} does not exist under "
            f"{demos.datasets_root()}; create it with `vfp demos generate {args.env}"
            + (f" --env-kwargs {kwargs}" if kwargs else "")
            + "`"
        )
    return dataset_id


def cmd_train(args: argparse.Namespace) -> int:
    import os

    from policies import train_policy
    from policies.trainer import check_processes_fit

    if args.nproc is not None and args.nproc < 1:
        raise ValueError(f"--nproc {args.nproc}; expected a process count >= 1")
    if (args.nproc or 1) > 1 and "WORLD_SIZE" not in os.environ:
        check_processes_fit(args.nproc, args.device)
        return _torchrun(args.nproc, args.argv)
    train_policy(
        args.policy,
        _train_dataset(args),
        args.out,
        steps=args.steps,
        seed=args.seed,
        preset=args.preset,
        protocol=args.protocol,
        batch_size=args.batch_size,
        lr=args.lr,
        resume=args.resume,
        device=args.device,
        overrides=_overrides(args.set),
    )
    if os.environ.get("RANK", "0") == "0":
        print(f"trained {args.policy} -> {args.out} (load with policies.load_policy)")
    return 0


def _torchrun(nproc: int, argv: list[str]) -> int:
    """Run this ``vfp train`` command again under ``torchrun`` with ``nproc`` processes on this
    machine (``torch.distributed.run --standalone``); returns its exit status."""
    import subprocess

    rest, skip = [], False
    for arg in argv:
        if skip:
            skip = False
        elif arg == "--nproc":
            skip = True
        elif not arg.startswith("--nproc="):
            rest.append(arg)
    command = [
        sys.executable, "-m", "torch.distributed.run", "--standalone",
        f"--nproc-per-node={nproc}", "-m", "evaluation.cli", *rest,
    ]  # fmt: skip
    return subprocess.call(command)


N_ACT_HELP = "actions executed per plan (default: the checkpoint's)"
INFER_HELP = (
    "inference fields of the checkpoint's config, e.g. num_inference_steps=100 (DP) or "
    "prior_temperature=0.25 (VFP); the weights stay the checkpoint's"
)


def cmd_eval(args: argparse.Namespace) -> int:
    from evaluation.evaluate import evaluate

    ckpts = args.checkpoint
    loaded = [_load_for_eval(c, args.n_action_steps, args.set) for c in ckpts]
    result = evaluate(
        loaded if len(loaded) > 1 else loaded[0],
        args.env,
        n_episodes=args.episodes,
        seed=args.seed,
        num_envs=args.num_envs,
        env_kwargs=_env_kwargs(args.env_kwargs),
        rollouts_per_context=args.rollouts_per_context,
        reset_options=_env_kwargs(args.reset_options),
        success_steps=args.success_steps,
    )
    print(result.summary())
    out = args.out or Path(ckpts[0]) / "eval.json"
    print(f"wrote {result.save_json(out)}")
    return 0


def _load_for_eval(checkpoint: str, n_action_steps: int | None, sets: list[str] | None = None):
    """The checkpoint directory, or (``--n-action-steps``, ``--set``) its policy with those
    inference fields changed (the weights, and so the chunk it predicts, are unchanged)."""
    inference = _overrides(sets)
    if n_action_steps is not None:
        inference["n_action_steps"] = n_action_steps
    if not inference:
        return checkpoint
    import policies

    policy = policies.load_policy(checkpoint, **inference)
    changed = ", ".join(f"{k}={v}" for k, v in inference.items())
    policy.name = f"{Path(checkpoint).name} ({changed})"
    return policy


def cmd_probe(args: argparse.Namespace) -> int:
    from evaluation.probe import format_probe, probe

    report = probe(
        _load_for_eval(args.checkpoint, args.n_action_steps, args.set),
        args.env,
        handovers=tuple(args.handover),
        n_episodes=args.episodes,
        seed=args.seed,
        env_kwargs=_env_kwargs(args.env_kwargs),
        dataset_id=args.dataset,
        max_episode_steps=args.max_steps,
    )
    print(format_probe(report))
    out = args.out or Path(args.checkpoint) / "probe.json"
    out.write_text(json.dumps(report, indent=2))
    print(f"wrote {out}")
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from evaluation.compare import compare

    policy_names = [p.strip() for p in args.policies.split(",") if p.strip()]
    if args.suite is not None:
        return _compare_suite(args, policy_names)
    checkpoints = {}
    for item in args.checkpoints or []:
        if "=" not in item:
            raise ValueError(f"--checkpoints expects policy=DIR[,DIR...], got {item!r}")
        name, dirs = item.split("=", 1)
        checkpoints[name] = dirs.split(",")
    config = CompareConfig(
        env_id=args.env or CompareConfig.env_id,
        policies=tuple(policy_names),
        protocol=args.protocol,
        train_seeds=args.train_seeds,
        first_train_seed=args.first_train_seed,
        train_steps=args.train_steps,
        budget_scale=args.budget_scale,
        checkpoints=checkpoints,
        video=args.video,
        out=args.out,
        preset=args.preset,
        dataset_id=args.dataset,
        n_episodes=args.episodes,
        device=args.device,
        env_kwargs=_env_kwargs(args.env_kwargs),
        rollouts_per_context=args.rollouts_per_context,
        success_steps=args.success_steps,
        overrides=_policy_overrides(args.set, policy_names),
        **_executor_args(args),
    )
    print(compare(config).format())
    return 0


def _executor_args(args: argparse.Namespace) -> dict:
    return {"executor": args.executor, "workers": args.workers, "address": args.address}


def _compare_suite(args: argparse.Namespace, policy_names: list[str]) -> int:
    from evaluation.suite import compare_suite

    for flag, value in (
        ("--env", args.env), ("--env-kwargs", args.env_kwargs), ("--dataset", args.dataset),
        ("--checkpoints", args.checkpoints), ("--video", args.video or None),
        ("--success-steps", args.success_steps), ("--set", args.set),
    ):  # fmt: skip
        if value is not None:
            raise ValueError(f"{flag} cannot be given with --suite: each task sets its own")
    out = args.out if args.out != Path(CompareConfig.out) else Path("runs") / args.suite
    compare_suite(
        args.suite, policies=policy_names, out=out, protocol=args.protocol,
        train_seeds=args.train_seeds, first_train_seed=args.first_train_seed,
        train_steps=args.train_steps, budget_scale=args.budget_scale, preset=args.preset,
        n_episodes=args.episodes, device=args.device,
        rollouts_per_context=args.rollouts_per_context, **_executor_args(args),
    )  # fmt: skip
    return 0


def cmd_diagnose(args: argparse.Namespace) -> int:
    from evaluation.diagnose import diagnose, format_report
    from policies import dataset_env_id

    env_id = args.env or dataset_env_id(args.dataset)
    report = diagnose(args.checkpoint, args.dataset, n_windows=args.windows, env_id=env_id)
    text = format_report(report)
    print(text)
    out = args.out or Path(args.checkpoint) / "diagnose.json"
    out.write_text(text)
    print(f"wrote {out}")
    return 0


def cmd_ablate(args: argparse.Namespace) -> int:
    from evaluation.ablate import ablate

    ablate(
        args.env, out=args.out, train_steps=args.train_steps, n_episodes=args.episodes,
        env_kwargs=_env_kwargs(args.env_kwargs), **_executor_args(args),
    )  # fmt: skip
    return 0


def cmd_quickstart(args: argparse.Namespace) -> int:
    from evaluation.quickstart import quickstart

    report = quickstart(
        out=args.out, train_steps=args.train_steps, n_episodes=args.episodes,
        budget_scale=args.budget_scale, **_executor_args(args),
    )  # fmt: skip
    print(report.format())
    return 0


POLICY_HELP = "dp | fp | fm | vfp, or module:Class of a policy of your own package"
BUDGET_HELP = (
    "every policy's training steps times this, their split (equal CPU time) kept: 0.5 runs in "
    "about half the time and learns less (default 1)"
)
ENV_KWARGS_HELP = (
    "the env's arguments, e.g. num_boxes=6 (Sorting) or env_name=hammer (Meta-World/MT1 or "
    "vfp/MetaWorld-v0); values are read as JSON when they parse"
)


def _add_executor(parser: argparse.ArgumentParser, default_workers: str = "1") -> None:
    g = parser.add_argument_group("executor (how the train -> evaluate cells run)")
    g.add_argument(
        "--executor",
        choices=EXECUTORS,
        default="local",
        help="local: a pool of --workers processes; ray: a Ray cluster (extra: ray)",
    )
    g.add_argument(
        "--workers",
        type=int,
        default=None,
        help=f"local: one-thread worker processes (default {default_workers}; "
        "1: one cell after another in this process)",
    )
    g.add_argument(
        "--address",
        default=None,
        help="ray: the cluster address (default: RAY_ADDRESS, else a local Ray)",
    )


def _add_env_kwargs(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--env-kwargs", nargs="*", metavar="KEY=VALUE", help=ENV_KWARGS_HELP)


CONTEXT_HELP = (
    "rollouts per start context (> 1: also D3IL's context-conditional entropy; "
    "default 1, or the task's own for vfp compare)"
)
SUCCESS_STEPS_HELP = (
    "an episode succeeds when the env's success flag is on in at least N steps (DP3's Adroit "
    "rule: 21 for the pen, 26 for door, hammer, relocate); default: the flag at its last step"
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vfp",
        description="vfp-suite: multi-modal imitation-learning benchmark (envs, demos, DP/FP/VFP)",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p_demos = sub.add_parser("demos", help="generate, plot or film scripted demonstrations")
    demos_sub = p_demos.add_subparsers(dest="demos_command", required=True)
    g = demos_sub.add_parser("generate", help="write a Minari dataset of scripted demos")
    g.add_argument("env_id", help="e.g. vfp/Avoiding-v0")
    g.add_argument("--episodes", type=int, default=200, help="successful episodes to keep")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--mode", type=int, default=None, help="demonstrate only this mode id")
    g.add_argument("--dataset-id", default=None, help="default: the task's <ns>/<task>/scripted-vN")
    g.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    g.add_argument("--workers", type=int, default=None, help="processes (default: auto)")
    _add_env_kwargs(g)
    g.set_defaults(func=cmd_demos_generate)
    pl = demos_sub.add_parser("plot", help="PNG of all demo trajectories over the task map")
    pl.add_argument("dataset_id")
    pl.add_argument("--out", type=Path, default=None)
    pl.add_argument("--max-episodes", type=int, default=None)
    pl.set_defaults(func=cmd_demos_plot)
    am = demos_sub.add_parser(
        "ambiguity", help="how multi-modal a dataset is, and where: the averaging gap per state"
    )
    am.add_argument("dataset_id", help="Minari dataset id (flat Box observations and actions)")
    am.add_argument(
        "--json", type=Path, default=None, metavar="PATH", help="write the per-dataset numbers here"
    )
    am.add_argument(
        "--plot", type=Path, default=None, metavar="PNG", help="PNG of the gap per state"
    )
    am.add_argument("--k", type=int, default=None, help="neighbour demos per state (default 8)")
    am.add_argument(
        "--horizon", type=int, default=None, metavar="H", help="chunk length (default 16)"
    )
    am.add_argument(
        "--n-obs-steps", type=int, default=None, metavar="N", help="observations (default 2)"
    )
    am.add_argument(
        "--threshold", type=float, default=None,
        help="gap / chunk motion above which a state counts as ambiguous (default 0.25)",
    )  # fmt: skip
    am.add_argument(
        "--absolute-actions", action="store_true",
        help="the actions are target positions, not displacements (sets the motion measure)",
    )  # fmt: skip
    am.add_argument(
        "--max-states", type=int, default=None, metavar="N",
        help="analyse N states drawn uniformly (default 20000; 0: every state)",
    )  # fmt: skip
    am.add_argument(
        "--range-eps", type=float, default=None,
        help="the normaliser's range epsilon (default 1e-6, the policies' default)",
    )  # fmt: skip
    am.set_defaults(func=cmd_demos_ambiguity)
    v = demos_sub.add_parser("video", help="mp4 of scripted demo episodes of any env")
    v.add_argument("env_id", help="e.g. vfp/Kitchen-v0")
    v.add_argument("--episodes", type=int, default=3, help="episodes, one after the other")
    v.add_argument("--seed", type=int, default=0, help="episode j uses seed + j")
    v.add_argument("--mode", type=int, default=None, help="demonstrate only this mode id")
    v.add_argument("--out", type=Path, default=None, help="default runs/videos/<env>.mp4")
    v.add_argument("--size", type=int, default=320, help="frame width and height, pixels")
    v.add_argument("--frame-every", type=int, default=2, help="keep every n-th frame")
    _add_env_kwargs(v)
    v.set_defaults(func=cmd_demos_video)

    t = sub.add_parser("train", help="train one policy on a Minari dataset")
    t.add_argument("--policy", required=True, help=POLICY_HELP)
    t.add_argument("--dataset", default=None, help="Minari dataset id")
    t.add_argument("--env", default=None, help="instead of --dataset: the env's default dataset")
    _add_env_kwargs(t)
    t.add_argument("--preset", default="d3il", help="d3il | paper")
    t.add_argument(
        "--protocol", default=None, help="budget the defaults come from (default: standard)"
    )
    t.add_argument("--steps", type=int, default=None, help="default: the protocol's")
    t.add_argument("--batch-size", type=int, default=None, help="default: the protocol's")
    t.add_argument("--lr", type=float, default=None, help="peak AdamW lr; default: protocol's")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--out", type=Path, required=True, help="checkpoint directory")
    t.add_argument("--resume", action="store_true", help="continue from --out's train state")
    t.add_argument("--device", default=None, help="cuda | cpu (default: cuda if available)")
    t.add_argument("--set", nargs="*", metavar="FIELD=VALUE", help="config overrides")
    t.add_argument("--nproc", type=int, default=None,
                   help="data-parallel processes on this machine (runs torchrun; the global "
                   "batch is kept; CUDA: one GPU each)")  # fmt: skip
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("eval", help="evaluate checkpoint(s) on an env")
    e.add_argument("--checkpoint", nargs="+", required=True, help="one dir, or one per seed")
    e.add_argument("--env", required=True, help="any registered Gymnasium id with Box spaces")
    e.add_argument("--episodes", type=int, default=100)
    e.add_argument("--seed", type=int, default=10_000, help="evaluation seed (shared)")
    e.add_argument("--num-envs", type=int, default=None)
    _add_env_kwargs(e)
    e.add_argument("--rollouts-per-context", type=int, default=1, help=CONTEXT_HELP)
    e.add_argument("--out", type=Path, default=None, help="JSON path (default CKPT/eval.json)")
    e.add_argument("--n-action-steps", type=int, default=None, help=N_ACT_HELP)
    e.add_argument("--set", nargs="*", metavar="FIELD=VALUE", help=INFER_HELP)
    e.add_argument("--reset-options", nargs="*", metavar="KEY=VALUE",
                   help="options of every reset, e.g. perturb=1.0 (Kitchen)")  # fmt: skip
    e.add_argument("--success-steps", type=int, default=None, help=SUCCESS_STEPS_HELP)
    e.set_defaults(func=cmd_eval)

    pr = sub.add_parser("probe", help="where long-horizon rollouts fail (expert hand-overs)")
    pr.add_argument("--checkpoint", required=True)
    pr.add_argument("--env", required=True)
    pr.add_argument("--handover", type=int, nargs="+", default=[0, 1, 2, 3],
                    help="the expert acts until the return reaches each of these")  # fmt: skip
    pr.add_argument("--episodes", type=int, default=50)
    pr.add_argument("--seed", type=int, default=10_000)
    pr.add_argument("--dataset", default=None, help="Minari id: also off-support distances")
    pr.add_argument("--n-action-steps", type=int, default=None, help=N_ACT_HELP)
    pr.add_argument("--set", nargs="*", metavar="FIELD=VALUE", help=INFER_HELP)
    pr.add_argument("--max-steps", type=int, default=None, help="time limit (default: the env's)")
    _add_env_kwargs(pr)
    pr.add_argument("--out", type=Path, default=None, help="JSON path (default CKPT/probe.json)")
    pr.set_defaults(func=cmd_probe)

    c = sub.add_parser("compare", help="train and compare policies on the same seeds")
    c.add_argument("--env", default=None, help=f"default {CompareConfig.env_id}")
    c.add_argument(
        "--suite", default=None,
        help="instead of --env: every task of a Meta-World group, one table per group "
        "(metaworld-easy | metaworld-medium | metaworld-hard | metaworld-very-hard | metaworld)",
    )  # fmt: skip
    c.add_argument(
        "--policies",
        default=",".join(CompareConfig.policies),
        help="comma-separated; " + POLICY_HELP,
    )
    c.add_argument(
        "--protocol", default=None,
        help="quickstart | paper | metaworld | kitchen | kitchen-long | sorting-4 (default: the "
        "task's: kitchen for vfp/Kitchen-v1, kitchen-long for -v2, metaworld for Meta-World)",
    )  # fmt: skip
    c.add_argument("--train-seeds", type=int, default=None)
    c.add_argument("--first-train-seed", type=int, default=0,
                   help="train seeds S, S+1, ... (add seeds to an earlier run)")  # fmt: skip
    c.add_argument("--train-steps", type=int, default=None)
    c.add_argument("--budget-scale", type=float, default=1.0, help=BUDGET_HELP)
    c.add_argument("--checkpoints", nargs="*", metavar="POLICY=DIR[,DIR]")
    c.add_argument("--video", action="store_true", help="write a short mp4 per policy")
    c.add_argument("--out", type=Path, default=Path(CompareConfig.out), help="(suite: runs/SUITE)")
    c.add_argument("--preset", default=CompareConfig.preset)
    c.add_argument("--dataset", default=None, help="default: the task's <ns>/<task>/scripted-vN")
    c.add_argument("--episodes", type=int, default=None, help="evaluation rollouts")
    c.add_argument("--device", default=None)
    _add_env_kwargs(c)
    c.add_argument("--rollouts-per-context", type=int, default=None, help=CONTEXT_HELP)
    c.add_argument("--success-steps", type=int, default=None, help=SUCCESS_STEPS_HELP)
    c.add_argument(
        "--set", nargs="*", metavar="POLICY.FIELD=VALUE",
        help="one policy's config overrides, e.g. vfp.mlp_width=192 (over the task's settings)",
    )  # fmt: skip
    _add_executor(c)
    c.set_defaults(func=cmd_compare)

    d = sub.add_parser("diagnose", help="why a VFP works or not (latents, gate, modes)")
    d.add_argument("checkpoint", type=Path)
    d.add_argument("--dataset", required=True, help="Minari dataset id it was trained on")
    d.add_argument("--env", default=None, help="env id (default: the dataset's)")
    d.add_argument("--windows", type=int, default=1024)
    d.add_argument("--out", type=Path, default=None)
    d.set_defaults(func=cmd_diagnose)

    a = sub.add_parser("ablate", help="VFP ablations: OT, MoE, K, OT weight (paper Fig. 5)")
    a.add_argument("--env", default="vfp/Avoiding-v0")
    _add_env_kwargs(a)
    a.add_argument("--out", type=Path, default=Path("runs/ablate"))
    a.add_argument("--train-steps", type=int, default=None)
    a.add_argument("--episodes", type=int, default=None)
    _add_executor(a)
    a.set_defaults(func=cmd_ablate)

    q = sub.add_parser("quickstart", help="the main job on vfp/Avoiding-v0, minutes on a laptop")
    q.add_argument("--out", type=Path, default=Path("runs/quickstart"))
    q.add_argument("--train-steps", type=int, default=None, help="override (for smoke runs)")
    q.add_argument("--budget-scale", type=float, default=1.0, help=BUDGET_HELP)
    q.add_argument("--episodes", type=int, default=None, help="override evaluation rollouts")
    _add_executor(q, default_workers=str(QUICKSTART_WORKERS))
    q.set_defaults(func=cmd_quickstart)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    args.argv = argv
    from gymnasium.error import Error as GymError

    try:
        return int(args.func(args) or 0)
    except (
        ValueError, FileNotFoundError, FileExistsError, KeyError, GymError, MissingExtra,
    ) as err:  # fmt: skip
        print(f"vfp {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
