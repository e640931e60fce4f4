"""`make bench`: speed, compile time, FLOP/s and memory scaling of egp_jax, measured side by side.

    python -m experiments.bench.run --out runs/bench [--quick] [--data ../shared/data]

Writes `<out>/results.json`, `<out>/scaling.png` and prints a table. Sections (see README.md
beside this file for what each number means):

* `machine`: CPU, cores, jax version, date, load average at start and end; `provenance`: the
  commit (and whether the tree was dirty) and the library versions (`egp_jax.provenance`);
* `matmul`: FLOP/s of a large jitted float32 matmul, the roofline's reference;
* `flop_counting`: whether XLA's cost analysis counts a loop body once (it does here), which is
  why FLOPs are counted from the jaxpr instead (`experiments.bench.flops`);
* `rollout`: episodes/s of the jitted evaluation rollout against the host loop
  (`experiments.bench.host_loop`) at several batch sizes, their ratio, agreement of their outputs,
  compile times, FLOP/s;
* `train`: the jitted train step (`egp_jax.training.state`) at batch 64 and a full training iteration at
  batch 28 (batch assembly + step), compile time, FLOP/s;
* `breakdown`: the pieces of one decision (and of the train step) timed alone under jit + vmap;
* `scaling`: planner forward + backward time and compiled memory against graph capacity N,
  proxy planning against `full_graph` planning;
* `presets`: the train steps of an EGP preset and its local baseline on their own data.

Every time is a median over repetitions run in this process; compared figures are measured
alternately in one loop so that load from other jobs affects both alike. Repetitions stop early
once a measurement has used its time budget (at least `min_reps` always run).

This module is the command line and `run`, which strings the parts together: the workload and
settings (`workload`), the timing harness and watchdog (`harness`), FLOP counting (`flops`), one
module per section (`sections`), the targets and the table (`report`) and the plot (`plots`).
Not jittable (a benchmark driver).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import sys
import time
from typing import Any, Callable, Sequence

import numpy as np

from egp_jax import fileio, presets, provenance
from egp_jax.env import simulator
from egp_jax.xla_setup import single_threaded_eigen
from experiments.bench import harness
from experiments.bench.flops import check_flop_counting
from experiments.bench.plots import plot_scaling
from experiments.bench.report import format_table, targets
from experiments.bench.sections.breakdown import measure_breakdown
from experiments.bench.sections.matmul import measure_matmul
from experiments.bench.sections.presets import measure_presets
from experiments.bench.sections.rollout import measure_rollout
from experiments.bench.sections.scaling import measure_scaling
from experiments.bench.sections.train import measure_train
from experiments.bench.workload import DEFAULT_DATA, Bench, BenchSettings, full_settings, quick_settings, setup

__all__ = ["PARTIAL_FILE", "RESULT_KEYS", "SECTIONS", "main", "run"]

PARTIAL_FILE = "results.partial.json"
RESULT_KEYS = ("settings", "machine", "provenance", "matmul", "flop_counting", "rollout", "train", "breakdown",
               "scaling", "presets", "targets")
# The sections `--sections` chooses from, in the order they run, and what measures each.
SECTIONS = ("rollout", "train", "breakdown", "scaling", "presets")
MEASURE: dict[str, Callable[[Bench], dict[str, Any]]] = {
    "rollout": measure_rollout, "train": measure_train, "breakdown": measure_breakdown, "scaling": measure_scaling,
    "presets": lambda bench: measure_presets(bench.settings),
}


def _jsonable(value):
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    return value


def run(settings: BenchSettings, out_dir: pathlib.Path, data_dir: pathlib.Path,
        sections: Sequence[str] = SECTIONS, resume: bool = False) -> dict:
    """Runs the benchmark and writes `results.json` and `scaling.png` into `out_dir` (not jittable).

    Each finished section is saved to `<out_dir>/results.partial.json`; with `resume`, the
    sections found there (from a run with the same settings) are kept instead of re-measured.
    Every file is written atomically (`egp_jax.fileio`): a kill leaves the old file or the new one.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    partial_path = out_dir / PARTIAL_FILE
    t0 = time.perf_counter()
    results: dict[str, Any] = {"machine": harness.machine_info(), "provenance": provenance.provenance()}
    done: dict[str, Any] = {}
    if resume and partial_path.is_file():
        saved = json.loads(partial_path.read_text())
        if saved.get("settings") == settings.name:
            done = saved.get("sections", {})
            results["machine"]["resumed_sections"] = sorted(done)
            results["machine"]["load_start"] = saved.get("load_start", results["machine"]["load_start"])
    partial = {"settings": settings.name, "load_start": results["machine"]["load_start"], "sections": dict(done)}
    results["settings"] = {
        "name": settings.name, "config": settings.config.name, "feature_size": settings.feature_size,
        "split": settings.split,
        "rollout_batches": settings.rollout_batches, "train_batch": settings.train_batch,
        "iteration_batch": settings.iteration_batch, "breakdown_batch": settings.breakdown_batch,
        "scaling_sizes": settings.scaling_sizes, "scaling_batch": settings.scaling_batch,
        "min_reps": settings.min_reps, "max_reps": settings.max_reps, "budget_s": settings.budget_s,
        "data_dir": str(data_dir),
    }
    results["matmul"] = measure_matmul(settings)
    harness.tick()
    results["flop_counting"] = check_flop_counting()
    bench = setup(settings, data_dir)
    harness.tick()
    print(f"[bench] setup done at {time.perf_counter() - t0:.0f} s", flush=True)
    results["settings"]["capacity"] = bench.cfg.rollout.capacity(bench.dataset.sim_params.max_degree)
    results["settings"]["candidate_input_size"] = bench.dataset.sim_params.feature_size + simulator.ANGLE_FEATURE_SIZE
    for name in SECTIONS:
        if name in done:
            results[name] = done[name]
            continue
        results[name] = _jsonable(MEASURE[name](bench)) if name in sections else {}
        partial["sections"][name] = results[name]
        fileio.atomic_write_text(partial_path, json.dumps(partial))
        print(f"[bench] {name} done at {time.perf_counter() - t0:.0f} s", flush=True)
    results["machine"]["load_end"] = os.getloadavg()
    results["machine"]["bench_wall_s"] = time.perf_counter() - t0
    results["targets"] = targets(results) if {"rollout", "train", "scaling"} <= set(sections) else {}
    results = _jsonable(results)
    fileio.atomic_write_text(out_dir / "results.json", json.dumps(results, indent=2, sort_keys=True))
    partial_path.unlink(missing_ok=True)
    if results["scaling"]:
        plot_scaling(results["scaling"], out_dir / "scaling.png")
    return results


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="runs/bench", help="output folder (results.json, scaling.png)")
    parser.add_argument("--quick", action="store_true", help="tiny sizes, one repetition (tests the harness)")
    parser.add_argument("--data", default=str(DEFAULT_DATA), help="the real R2R data folder (connectivity/, R2R/)")
    parser.add_argument("--sections", default=",".join(SECTIONS),
                        help=f"comma-separated subset of {','.join(SECTIONS)}")
    parser.add_argument("--hang-timeout", type=float, default=300.0,
                        help="seconds without a finished measurement before restarting (XLA hangs)")
    parser.add_argument("--resume", action="store_true", help=f"reuse the finished sections in <out>/{PARTIAL_FILE}")
    parser.add_argument("--presets", default=None, metavar="EGP,LOCAL",
                        help="the two presets whose train steps the presets section alternates (default synth,synth_local)")
    parser.add_argument("--attempt", type=int, default=1, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    raw = list(sys.argv[1:] if argv is None else argv)
    # Restarting re-runs this module: only when it is the program (not when called from a test).
    restart = [a for a in raw if a not in ("--resume",)] if argv is None else None
    if restart is not None and "--attempt" in restart:
        i = restart.index("--attempt")
        del restart[i : i + 2]
    settings = quick_settings() if args.quick else full_settings()
    if args.quick:  # the quick presets' data goes with the quick results, not into the repository
        settings = dataclasses.replace(settings, preset_data_dir=str(pathlib.Path(args.out) / "synth_small"))
    if args.presets is not None:
        pair = tuple(name for name in args.presets.split(",") if name)
        if len(pair) != 2:
            parser.error(f"--presets takes two presets (EGP,LOCAL), got {args.presets!r}")
        for name in pair:
            presets.get(name)  # an unknown name fails here, listing the valid ones
        settings = dataclasses.replace(settings, preset_pair=pair)
    sections = tuple(s for s in args.sections.split(",") if s)
    with harness.watching(args.hang_timeout, restart, args.attempt, module="experiments.bench.run"):
        results = run(settings, pathlib.Path(args.out), pathlib.Path(args.data), sections, resume=args.resume)
    print(format_table(results) if {"rollout", "train", "scaling"} <= set(sections) else json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    single_threaded_eigen()
    raise SystemExit(main())
