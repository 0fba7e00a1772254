"""The ``vfp`` command line: parses arguments and dispatches to the packages' functions."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _env_kwargs(pairs: list[str] | None) -> dict:
    """``key=value`` pairs -> kwargs; values parsed as JSON when they parse, else strings."""
    import json

    out = {}
    for pair in pairs or []:
        if "=" not in pair:
            raise SystemExit(f"--env-kwargs expects key=value pairs, got {pair!r}")
        key, value = pair.split("=", 1)
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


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
    )
    print(summary.format())
    return 0


def cmd_demos_plot(args: argparse.Namespace) -> int:
    from evaluation.plots import plot_dataset

    out = args.out or Path("runs") / "plots" / (args.dataset_id.replace("/", "_") + ".png")
    print(f"wrote {plot_dataset(args.dataset_id, out, args.max_episodes)}")
    return 0


def cmd_quickstart(args: argparse.Namespace) -> int:
    from evaluation.quickstart import quickstart

    quickstart(out=args.out)
    return 0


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
    g.add_argument("--dataset-id", default=None, help="default vfp/<task>/scripted-v0")
    g.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    g.add_argument("--workers", type=int, default=None, help="processes (default: auto)")
    g.set_defaults(func=cmd_demos_generate)
    pl = demos_sub.add_parser("plot", help="PNG of all demo trajectories over the task map")
    pl.add_argument("dataset_id")
    pl.add_argument("--out", type=Path, default=None)
    pl.add_argument("--max-episodes", type=int, default=None)
    pl.set_defaults(func=cmd_demos_plot)

    q = sub.add_parser("quickstart", help="the main job on vfp/Avoiding-v0, minutes on a laptop")
    q.add_argument("--out", type=Path, default=Path("runs/quickstart"))
    q.set_defaults(func=cmd_quickstart)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError, FileExistsError, KeyError) as err:
        print(f"vfp {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
