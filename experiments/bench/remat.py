"""Rematerialised decisions (`ExecutionConfig.remat_decisions`) against the plain train step.

    python -m experiments.bench.remat --batch 28 64 --reps 4 --out runs/bench/remat.json

For each batch size, the `r2r` train step (as `make bench` builds it: real R2R graphs, 2176-d
synthetic features) is compiled and run with and without rematerialisation, each variant in a
process of its own, in the order plain, remat, remat, plain (ABBA: the machine's drift cancels
in the pairs). Separate processes matter: two programs with very different temporaries
alternated in one process interfere through the allocator (first-touch page faults of the
larger one), which once showed remat 1.6x "faster" where separate processes show no
difference. Each process reports the compile seconds, XLA's compiled memory analysis and the
step times (one warm-up step, then `--reps` chained steps).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import statistics
import subprocess
import sys
import time
from collections.abc import Sequence

import jax

from egp_jax import fileio
from egp_jax.training import state as state_lib
from egp_jax.xla_setup import single_threaded_eigen
from experiments.bench import workload
from experiments.bench.harness import compile_timed, machine_info, memory_bytes

__all__ = ["VARIANTS", "main", "measure", "summarise"]

VARIANTS = ("plain", "remat")


def measure(variant: str, batch_size: int, reps: int, data_dir: pathlib.Path) -> dict:
    """One variant's train step at `batch_size`: compile, memory, step times (this process)."""
    bench = workload.setup(workload.full_settings(), data_dir)
    rollout = bench.cfg.rollout.executed(remat_decisions=variant == "remat")
    optimizer = state_lib.make_optimizer(bench.cfg.optim)
    step_fn = state_lib.make_train_step(bench.agent, rollout, bench.cfg.optim)
    state = bench.train_state(optimizer)
    sim_params, batch = bench.dataset.sim_params, bench.batch(batch_size)
    compiled, compile_time = compile_timed(step_fn, state, sim_params, batch)
    times = []
    for _ in range(reps + 1):
        t0 = time.perf_counter()
        state, metrics = compiled(state, sim_params, batch)
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - t0)
    steps = times[1:]
    return {"variant": variant, "batch": batch_size, "compile": compile_time,
            "memory": memory_bytes(compiled), "loss": float(metrics.loss),
            "warmup_s": times[0], "times_s": steps, "median_s": statistics.median(steps), "min_s": min(steps)}


def _child(variant: str, batch_size: int, reps: int, data_dir: str) -> dict:
    cmd = [sys.executable, "-m", "experiments.bench.remat", "--child", variant, "--batch", str(batch_size),
           "--reps", str(reps), "--data", data_dir]
    done = subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=workload.REPO)
    return json.loads(done.stdout.strip().splitlines()[-1])


def summarise(runs: list[dict]) -> dict:
    """Per batch size: each variant's medians over its processes, and remat / plain ratios."""
    out = {}
    for batch_size in sorted({r["batch"] for r in runs}):
        by = {v: [r for r in runs if r["batch"] == batch_size and r["variant"] == v] for v in VARIANTS}
        row = {v: {"step_median_s": statistics.median(t for r in rs for t in r["times_s"]),
                   "step_min_s": min(r["min_s"] for r in rs),
                   "compile_s": statistics.median(r["compile"]["compile_s"] for r in rs),
                   "temp_bytes": rs[0]["memory"]["temp"]} for v, rs in by.items()}
        row["ratio"] = {k: row["remat"][k] / row["plain"][k] for k in ("step_median_s", "compile_s", "temp_bytes")}
        out[str(batch_size)] = row
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch", type=int, nargs="+", default=[28, 64])
    parser.add_argument("--reps", type=int, default=4, help="timed steps per process, after a warm-up step")
    parser.add_argument("--out", default="runs/bench/remat.json")
    parser.add_argument("--data", default=str(workload.DEFAULT_DATA))
    parser.add_argument("--child", choices=VARIANTS, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(measure(args.child, args.batch[0], args.reps, pathlib.Path(args.data))))
        return 0
    machine, runs = machine_info(), []  # the date and load at the start
    for batch_size in args.batch:
        for variant in ("plain", "remat", "remat", "plain"):
            runs.append(_child(variant, batch_size, args.reps, args.data))
            r = runs[-1]
            print(f"batch {batch_size} {variant:5s}: compile {r['compile']['compile_s']:.1f} s, "
                  f"temp {r['memory']['temp'] / 2**30:.2f} GiB, step median {r['median_s']:.2f} s "
                  f"(min {r['min_s']:.2f}, loss {r['loss']:.4f})", flush=True)
    machine["load_end"] = machine_info()["load_start"]
    result = {"machine": machine, "reps": args.reps, "runs": runs, "summary": summarise(runs)}
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fileio.atomic_write_text(out, json.dumps(result, indent=1))
    for batch_size, row in result["summary"].items():
        ratio = row["ratio"]
        print(f"batch {batch_size}: remat/plain step {ratio['step_median_s']:.2f}x, compile {ratio['compile_s']:.2f}x, "
              f"temp {ratio['temp_bytes']:.2f}x")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    single_threaded_eigen()
    sys.exit(main())
