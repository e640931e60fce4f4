"""The `egp` / `python -m egp_jax` command line: parse flags, call one library function.

Commands:
  data synth    generate the embedded benchmark        data stats   dataset statistics
  score         score a submission file                r4r          build R4R from R2R
  agent         roll out a reference agent             train        train a model
  eval          evaluate a checkpoint                  viz          draw evolving graphs
  teacher       score a preset's supervision itself (the imitation ceiling)
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys

from egp_jax import xla_setup

__all__ = ["build_parser", "main"]


def _cmd_data_synth(args):
    from egp_jax.env import synth

    manifest = synth.generate(
        args.out, seed=args.seed, size=args.size, feature_size=args.feature_size, write_tsv=args.tsv,
        progress=not args.quiet,
    )
    print(json.dumps(manifest.get("counts", manifest), indent=2, sort_keys=True))


def _cmd_data_stats(args):
    from egp_jax.env import stats as data_stats

    stats = data_stats.compute_stats(args.dir)
    other = data_stats.compute_stats(args.compare) if args.compare else None
    if args.json:
        print(json.dumps({"stats": stats, "compare": other}, indent=2, sort_keys=True, default=float))
    else:
        print(data_stats.format_stats(stats, other))


def _cmd_score(args):
    from egp_jax.evaluation import scoring

    summary = scoring.score_cli(args.connectivity, args.episodes, args.trajectories, args.per_episode,
                                all_instructions=args.all_instructions)
    print(json.dumps(summary, sort_keys=True))


def _cmd_r4r(args):
    from egp_jax.env import r4r

    print(json.dumps(r4r.r4r_cli(args.connectivity, args.r2r, args.out), sort_keys=True))


def _cmd_agent(args):
    from egp_jax.evaluation import evaluate

    summary = evaluate.run_reference_agent(
        args.kind, data_dir=args.data, split=args.split, out=args.out, seed=args.seed,
        batch_size=args.batch_size, dataset=args.dataset, connectivity_dir=args.connectivity,
        num_hops=args.num_hops, max_episodes=args.max_episodes,
    )
    print(json.dumps(summary, sort_keys=True))


def _cmd_train(args):
    from egp_jax import presets
    from egp_jax.training import distributed, train

    hosts = {"--coordinator": args.coordinator, "--num-processes": args.num_processes, "--process-id": args.process_id}
    if not args.distributed and any(v is not None for v in hosts.values()):
        given = ", ".join(k for k, v in hosts.items() if v is not None)
        raise ValueError(f"{given} without --distributed (they say how the processes of a --distributed run meet)")
    # The config first: a mistake costs one line before anything starts or is written.
    devices = args.devices if args.devices is not None else (0 if args.distributed else None)  # 0: every device
    cfg = presets.resolve(args.config, args.set or [], data_dir=args.data, iterations=args.iterations,
                          devices=devices)
    if args.distributed:  # before anything touches a device (docs/distributed.md)
        distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    xla_setup.enable_default_compilation_cache()
    out = train.train(cfg, run_dir=args.run, resume=args.resume, restart=args.restart,
                      generate_data=not args.no_generate)
    if not distributed.is_primary():
        return  # process 0 draws
    from egp_jax import viz  # the caller draws: the library's train() imports no pictures
    from egp_jax.training import runs

    viz.plot_learning_curves(pathlib.Path(out["run_dir"]) / runs.METRICS_FILE,
                             pathlib.Path(out["run_dir"]) / runs.CURVES_FILE)


def _cmd_eval(args):
    from egp_jax.training import run_evaluation

    xla_setup.enable_default_compilation_cache()

    run_evaluation.evaluate_run(
        args.run, splits=args.split, checkpoint=args.checkpoint, out_dir=args.out, devices=args.devices,
    )


def _cmd_teacher(args):
    from egp_jax import presets
    from egp_jax.env.dataset import load_dataset
    from egp_jax.evaluation import evaluate
    from egp_jax.training import run_evaluation
    from egp_jax.training import state as state_lib

    cfg = presets.resolve(args.config, args.set or [], data_dir=args.data)
    xla_setup.enable_default_compilation_cache()
    splits = args.split or list(cfg.data.eval_splits)
    dataset = load_dataset(cfg.data, splits, progress=not args.quiet)
    cfg = state_lib.effective_config(cfg, dataset)
    summaries = run_evaluation.evaluate_teacher(cfg, dataset, splits, max_episodes=args.max_episodes, out_dir=args.out,
                                          progress=not args.quiet)
    print(f"teacher of {cfg.name} (policy {cfg.agent.policy.value}, supervision {cfg.rollout.supervision.value})")
    print(evaluate.format_table(summaries))
    print(json.dumps({split: s["decisions"] for split, s in summaries.items()}, indent=2, sort_keys=True))


def _cmd_viz(args):
    from egp_jax import viz

    xla_setup.enable_default_compilation_cache()

    paths = viz.visualize_run(args.run, split=args.split, num_episodes=args.episodes, out_dir=args.out)
    for p in paths:
        print(p)


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _count(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="egp", description="The Evolving Graphical Planner in JAX.")
    sub = parser.add_subparsers(dest="command", required=True)

    data = sub.add_parser("data", help="generate or describe navigation data").add_subparsers(dest="data_command", required=True)
    p = data.add_parser("synth", help="generate the embedded procedural benchmark")
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=_count, default=0)
    p.add_argument("--size", default="default", help="small | default | large")
    p.add_argument("--feature-size", type=_positive_int, default=None)
    p.add_argument("--tsv", action="store_true", help="also write features in the ResNet TSV format")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(fn=_cmd_data_synth)
    p = data.add_parser("stats", help="statistics of a data directory (real or generated)")
    p.add_argument("dir")
    p.add_argument("--compare", default=None, help="a second data directory shown side by side")
    p.add_argument("--json", action="store_true")
    p.set_defaults(fn=_cmd_data_stats)

    p = sub.add_parser("score", help="score a submission file as the official R2R evaluation")
    p.add_argument("--connectivity", required=True)
    p.add_argument("--episodes", required=True)
    p.add_argument("--trajectories", required=True)
    p.add_argument("--per-episode", default=None)
    p.add_argument("--all-instructions", action="store_true",
                   help="score every instruction of the file, not only what the official evaluation scores")
    p.set_defaults(fn=_cmd_score)

    p = sub.add_parser("r4r", help="build R4R paths from an R2R split")
    p.add_argument("--connectivity", required=True)
    p.add_argument("--r2r", required=True)
    p.add_argument("--out", required=True)
    p.set_defaults(fn=_cmd_r4r)

    p = sub.add_parser("agent", help="roll out a reference agent and write a submission")
    p.add_argument("--kind", required=True, choices=["stop", "random", "shortest", "blind"])
    p.add_argument("--split", default="val_unseen")
    p.add_argument("--data", default="data/synth", help="data dir with connectivity/ and R2R/")
    p.add_argument("--connectivity", default=None, help="default: <data>/connectivity")
    p.add_argument("--dataset", default="R2R", help="R2R or R4R file prefix")
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=_count, default=0)
    p.add_argument("--batch-size", type=_positive_int, default=256)
    p.add_argument("--num-hops", type=_positive_int, default=5, help="hops of the random and blind walks (default: 5, as in R2R)")
    p.add_argument("--max-episodes", type=_positive_int, default=None, help="the split's first N episodes only (file order)")
    p.set_defaults(fn=_cmd_agent)

    p = sub.add_parser("train", help="train a model")
    p.add_argument("--config", default="synth")
    p.add_argument("--data", default=None, help="override data.data_dir")
    p.add_argument("--run", default=None, help="run folder (default runs/<config name>)")
    how = p.add_mutually_exclusive_group()
    how.add_argument("--resume", action="store_true", help="continue from the run's newest intact checkpoint")
    how.add_argument("--restart", action="store_true",
                     help="move the run folder's previous run aside (into restarted/<time>/) and start over")
    p.add_argument("--iterations", type=_positive_int, default=None)
    p.add_argument("--devices", type=_count, default=None,
                   help="data-parallel devices (0 = all; with --distributed all of every process, the default)")
    p.add_argument("--no-generate", action="store_true", help="fail instead of generating missing synth data")
    p.add_argument("--set", action="append", metavar="FIELD=VALUE", help="override any config field")
    p.add_argument("--distributed", action="store_true",
                   help="one of several processes (hosts) training one run: joins them (jax.distributed.initialize) "
                        "first; run the same command in every process (docs/distributed.md)")
    p.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="with --distributed: process 0's address (default: detected, e.g. SLURM, Open MPI, "
                        "or JAX_COORDINATOR_ADDRESS)")
    p.add_argument("--num-processes", type=_positive_int, default=None, help="with --distributed (default: detected)")
    p.add_argument("--process-id", type=_count, default=None, help="with --distributed (default: detected)")
    p.set_defaults(fn=_cmd_train)

    p = sub.add_parser("eval", help="evaluate a run's checkpoint on whole splits")
    p.add_argument("--run", required=True)
    p.add_argument("--split", action="append", default=None, help="repeatable; default val_seen and val_unseen")
    p.add_argument("--checkpoint", default="best", help="best | latest | a step number")
    p.add_argument("--out", default=None)
    p.add_argument("--devices", type=_count, default=None)
    p.set_defaults(fn=_cmd_eval)

    p = sub.add_parser("teacher", help="roll out a preset's supervision targets as actions and score them")
    p.add_argument("--config", default="synth")
    p.add_argument("--data", default=None, help="override data.data_dir")
    p.add_argument("--split", action="append", default=None, help="repeatable; default the preset's evaluation splits")
    p.add_argument("--max-episodes", type=_positive_int, default=None, help="each split's first N episodes only (file order)")
    p.add_argument("--out", default=None, help="write the submissions and metrics here")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--set", action="append", metavar="FIELD=VALUE", help="override any config field")
    p.set_defaults(fn=_cmd_teacher)

    p = sub.add_parser("viz", help="draw how the graph evolved in a few episodes")
    p.add_argument("--run", required=True)
    p.add_argument("--split", default="val_unseen")
    p.add_argument("--episodes", type=_positive_int, default=4)
    p.add_argument("--out", default=None)
    p.set_defaults(fn=_cmd_viz)
    return parser


def main(argv: list[str] | None = None) -> int:
    from egp_jax.errors import DataError
    from egp_jax.xla_setup import single_threaded_eigen

    single_threaded_eigen()

    args = build_parser().parse_args(argv)
    name = " ".join(filter(None, [args.command, getattr(args, "data_command", None)]))
    try:
        args.fn(args)
    except (DataError, ValueError, OSError) as err:  # bad input, a run folder's state, a full disk
        print(f"egp {name}: error: {_one_line(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"egp {name}: interrupted", file=sys.stderr)
        return 130
    return 0


def _one_line(err: BaseException) -> str:
    """An exception as one line: its message's lines joined (an OSError with its file name)."""
    if isinstance(err, OSError) and not isinstance(err, FileNotFoundError) and err.strerror:
        text = f"{err.strerror}" + (f": {err.filename}" if err.filename else "")
    else:
        text = str(err) or type(err).__name__
    return " ".join(part.strip() for part in text.splitlines() if part.strip())
