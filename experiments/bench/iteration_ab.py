"""A/B of the `r2r` training iteration at batch 28 (the train section's iteration of `make
bench`: the batch chosen, assembled and transferred, the jitted step) between config variants,
one process per measurement, the variants alternated, every process's numbers written to one
JSON file with the provenance of the code that ran:

    python -m experiments.bench.iteration_ab --out docs/bench/ab_NAME.json \\
        --variant one= --variant three=rollout.execution.capacity_chunks=3 --rounds 2 --reps 5

A variant is `NAME=` followed by comma-separated `--set` overrides of the `r2r` preset (empty:
the preset). Each process compiles its variant (the persistent compilation cache in
`--cache`, so a variant's later processes load it) and times `--reps` iterations after the
compiling one. Pause other work on the machine while it runs. Not jittable.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import subprocess
import sys
import time

__all__ = ["main", "measure"]


def measure(overrides: list[str], reps: int, data_dir: str, history: int = 10) -> dict:
    """One process's measurement: the median iteration seconds of `reps` iterations (and each
    one's), process CPU seconds, the compile, the compiled memory and the last loss.

    With `rollout.execution.compaction` on, the iterations run as the training loop runs them
    (`state.CompactingTrainStep`, its variants chosen from the last `history` steps, a variant
    compiled where it scans 10% fewer node slots, one compacted variant at most so that no compile falls in a timed step): `history + 1` untimed steps first (the
    uncompacted variant, then the first compacted one compiling), and the step's counters
    (variants, re-runs, running decisions) with the times."""
    import jax
    import numpy as np

    from egp_jax import config as config_lib
    from egp_jax.training import state as state_lib
    from experiments.bench import workload
    from experiments.bench.harness import compile_timed, memory_bytes

    settings = workload.full_settings()
    # The bench gives the preset synthetic features (`workload.setup`); named here so that the
    # overrides validate.
    settings = dataclasses.replace(settings, config=config_lib.override(settings.config, ["data.features=synthetic", *overrides]))
    bench = workload.setup(settings, pathlib.Path(data_dir))
    cfg, sp, episodes = bench.cfg, bench.dataset.sim_params, bench.episodes
    optimizer = state_lib.make_optimizer(cfg.optim)
    step_fn = state_lib.make_train_step(bench.agent, cfg.rollout, cfg.optim)

    def batch_at(step: int):
        return episodes.batch(state_lib.batch_indices(cfg.seed, step, len(episodes), settings.iteration_batch))

    state, times, cpu, extra = bench.train_state(optimizer), [], [], {}
    if cfg.rollout.execution.compaction:
        compacting = state_lib.CompactingTrainStep(bench.agent, cfg.rollout, cfg.optim, window=history,
                                                   min_history=history, min_saving=0.1, max_variants=2)
        untimed, call = history + 1, compacting
        compile_time, memory = None, None
    else:
        compiled, compile_time = compile_timed(step_fn, bench.train_state(optimizer), sp, batch_at(0))
        untimed, call, memory = 1, compiled, memory_bytes(compiled)  # the first call allocates
    for i in range(untimed + reps):
        wall, proc = time.perf_counter(), time.process_time()
        state, metrics = call(state, sp, batch_at(i))
        jax.block_until_ready(state)
        if i >= untimed:
            times.append(time.perf_counter() - wall)
            cpu.append(time.process_time() - proc)
        if cfg.rollout.execution.compaction and i == untimed - 1:
            compacting.log_fields()  # the running-decisions window starts with the timed steps
    if cfg.rollout.execution.compaction:
        extra = {"compaction": compacting.log_fields(), "compile_s": compacting.compile_s,
                 "memory_per_variant": {",".join(map(str, c.rows)): memory_bytes(p)
                                        for c, p in compacting.programs.items()}}
    return {"overrides": overrides, "median_s": float(np.median(times)), "times_s": times,
            "cpu_median_s": float(np.median(cpu)), "compile": compile_time, "memory": memory,
            "loss": float(metrics.loss), "load": list(os.getloadavg()), **extra}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.bench.iteration_ab", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, help="the JSON file to write")
    parser.add_argument("--variant", action="append", required=True, metavar="NAME=SET,SET",
                        help="a variant: its name and comma-separated --set overrides of the r2r preset")
    parser.add_argument("--rounds", type=int, default=2, help="processes per variant, alternated")
    parser.add_argument("--reps", type=int, default=5, help="timed iterations per process")
    parser.add_argument("--data", default="../shared/data", help="the real R2R data folder")
    parser.add_argument("--cache", default="runs/xla_ab", help="the persistent compilation cache")
    parser.add_argument("--history", type=int, default=10,
                        help="with compaction on: the steps its variants are chosen from (untimed, before the timed ones)")
    parser.add_argument("--one", help=argparse.SUPPRESS)  # internal: measure one variant in this process
    args = parser.parse_args(argv)
    variants = {}
    for item in args.variant:
        name, _, sets = item.partition("=")
        variants[name] = [s for s in sets.split(",") if s]
    if args.one is not None:
        from egp_jax import xla_setup

        xla_setup.single_threaded_eigen()
        xla_setup.enable_compilation_cache(args.cache)
        print(json.dumps(measure(variants[args.one], args.reps, args.data, args.history)))
        return 0

    from egp_jax import fileio, provenance

    record = {"what": "the r2r training iteration at batch 28, per variant (experiments/bench/iteration_ab.py)",
              "command": " ".join(["python -m experiments.bench.iteration_ab", *(argv if argv is not None else sys.argv[1:])]),
              "provenance": provenance.provenance(), "runs": []}
    for round_ in range(args.rounds):
        for name in variants:
            done = subprocess.run([sys.executable, "-m", "experiments.bench.iteration_ab", "--one", name, *sum(
                (["--variant", v] for v in args.variant), []), "--reps", str(args.reps), "--history", str(args.history), "--data", args.data,
                "--cache", args.cache, "--out", args.out], capture_output=True, text=True)
            if done.returncode != 0:
                print(f"iteration_ab: error: variant {name} failed: {done.stderr.strip().splitlines()[-1:]}", file=sys.stderr)
                return 2
            run = {"variant": name, "round": round_, **json.loads(done.stdout.strip().splitlines()[-1])}
            record["runs"].append(run)
            compile_s = run["compile"]["total_s"] if run["compile"] else run["compile_s"]
            print(f"{name}: {run['median_s']:.3f} s (compile {compile_s:.0f} s)", file=sys.stderr)
            fileio.atomic_write_text(pathlib.Path(args.out), json.dumps(record, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
