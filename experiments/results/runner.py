"""One seed of one row: train to convergence, evaluate the best checkpoint, and the
diagnostics that reuse its run folder (jumps off, step times side by side)."""
from __future__ import annotations

import dataclasses
import math
import os
import pathlib
import sys
import time

import numpy as np

from egp_jax import compiled, presets, viz
from egp_jax.agent.networks import PolicyKind
from egp_jax.config import Config
from egp_jax.evaluation import evaluate
from egp_jax.evaluation.evaluate import decision_summary
from egp_jax.training import runs, train
from egp_jax.provenance import machine, timestamp
from experiments.results.records import Records, row_config, row_fingerprint
from experiments.results.schema import Provenance, RowStepTime, SeedRecord, SplitResult, StepTimes
from experiments.results.tables import METRICS, SCORE_SPLIT, Budget, Row, Table
from experiments.steps import build_train_step

__all__ = [
    "CONVERGED_FRACTION", "JUMPS_OFF", "RETRAINED_DIR", "best_evaluation", "converged", "diagnose_jumps_off", "eval_curve",
    "evaluate_best", "last_quarter_mean", "measure_step_times", "next_budget", "run_reference_seed",
    "run_trained_seed", "train_to_convergence",
]

CONVERGED_FRACTION = 0.75  # the best evaluation must lie in this first fraction of the run


def eval_curve(events: list[dict]) -> list[dict]:
    """Every evaluation of a run: step, cumulative training seconds and each split's summary."""
    seconds = runs.training_seconds(events)
    logged = sorted(seconds)
    out = []
    for e in events:
        if e.get("event") != "eval":
            continue
        before = [s for s in logged if s <= e["step"]]
        out.append({"step": e["step"], "train_s": seconds[before[-1]] if before else 0.0,
                    "eval": {split: _metrics_of(summary) for split, summary in e["eval"].items()}})
    return out


def _metrics_of(summary: dict) -> dict[str, float]:
    return {key: float(summary[key]) for _, key, _ in METRICS if key in summary}


def best_evaluation(curve: list[dict], max_step: float = math.inf, split: str = SCORE_SPLIT,
                    metric: str = "spl") -> dict | None:
    """The evaluation with the highest `split` `metric` (a run's `select_metric`) among those at
    `step <= max_step` (ties: the earliest)."""
    best = None
    for point in curve:
        if point["step"] <= max_step and split in point["eval"]:
            if best is None or point["eval"][split][metric] > best["eval"][split][metric]:
                best = point
    return best


def converged(curve: list[dict], split: str = SCORE_SPLIT, metric: str = "spl") -> bool:
    """Whether the `split` `metric` stopped improving over the last quarter of the run: its best
    evaluation lies within the first `CONVERGED_FRACTION` of the steps trained."""
    best = best_evaluation(curve, split=split, metric=metric)
    return best is not None and best["step"] <= CONVERGED_FRACTION * curve[-1]["step"]


def last_quarter_mean(curve: list[dict], split: str, key: str) -> float | None:
    """Mean of `split` `key` over the evaluations after the first `CONVERGED_FRACTION` of the
    run: the converged plateau, with no checkpoint picked. The best of many noisy evaluations
    overstates a run, the more so the more evaluations it had (longer runs); this mean does not."""
    if not curve:
        return None
    values = [p["eval"][split].get(key) for p in curve
              if p["step"] > CONVERGED_FRACTION * curve[-1]["step"] and split in p["eval"]]
    if not values or any(v is None for v in values):
        return None
    return float(np.mean(values))


def next_budget(budget: Budget, trained: int, eval_every: int) -> int | None:
    """The grown iteration budget (a multiple of `eval_every`), or None at the cap."""
    if trained >= budget.max_iterations:
        return None
    grown = math.ceil(trained * budget.growth / eval_every) * eval_every
    return min(max(grown, trained + eval_every), budget.max_iterations)


def train_to_convergence(cfg: Config, run_dir: pathlib.Path, budget: Budget, progress: bool = True,
                         split: str = SCORE_SPLIT) -> dict:
    """Trains (or resumes) `cfg` in `run_dir`, growing the budget until `converged` on `split`."""
    iterations = budget.iterations
    if (run_dir / runs.CONFIG_FILE).is_file():  # an earlier, interrupted call may have grown the budget
        iterations = max(iterations, runs.read_run_config(run_dir).num_iterations)
    start = time.time()
    while True:
        cfg = dataclasses.replace(cfg, num_iterations=iterations)
        # A finished run (its latest checkpoint at `iterations`) returns at once: train() then
        # only re-evaluates, so skip it when the log already ends there.
        events = runs.read_events(run_dir)
        last_eval = max([e["step"] for e in events if e.get("event") == "eval"], default=0)
        if last_eval < iterations or not (run_dir / "eval").is_dir():
            train.train(cfg, run_dir=run_dir, resume=True, progress=progress)
            viz.plot_learning_curves(run_dir / runs.METRICS_FILE, run_dir / runs.CURVES_FILE)
        curve = eval_curve(runs.read_events(run_dir))
        if converged(curve, split, cfg.select_metric):
            return {"converged": True, "iterations": iterations, "seconds": time.time() - start}
        grown = next_budget(budget, iterations, cfg.eval_every)
        if grown is None:
            print(f"{run_dir}: not converged at the cap of {iterations} iterations", file=sys.stderr)
            return {"converged": False, "iterations": iterations, "seconds": time.time() - start}
        print(f"{run_dir}: best {split} {cfg.select_metric} in the last quarter; extending to {grown} iterations",
              file=sys.stderr)
        iterations = grown


def evaluate_best(run_dir: pathlib.Path, splits: tuple[str, ...], progress: bool = True,
                  rollout_overrides: dict | None = None, tag: str = "") -> dict:
    """Restores the run's best checkpoint and evaluates whole splits: summaries, decision
    statistics and success of episodes with and without a graph jump. `rollout_overrides`
    changes the rollout at test time (a diagnostic: e.g. `{"max_jump_hops": 1}`); `tag` names
    its result files."""
    # A record's "best" must be the best: no silent fall back to the latest checkpoint.
    run = runs.load_run(run_dir, list(splits), checkpoint="best", fallback_to_latest=False)
    cfg = run.config
    rollout_cfg = dataclasses.replace(cfg.rollout, **(rollout_overrides or {}))
    fn = evaluate.model_rollout_fn(run.agent, rollout_cfg, run.train_state.params,
                                   evaluate.stream_slots(cfg.eval_batch_size, run.mesh))
    key = runs.eval_key(cfg)
    out = {}
    for split in splits:
        result = evaluate.evaluate_split(fn, run.dataset, split, batch_size=cfg.eval_batch_size, key=key,
                                         max_episodes=cfg.data.max_eval_episodes, progress=progress, mesh=run.mesh)
        evaluate.write_result(result, run_dir / "eval", f"best_step{run.step}{tag}")
        out[split] = SplitResult(metrics=_metrics_of(result.summary), decisions=decision_summary(result),
                                 num_episodes=int(result.summary["num_episodes"]))
    return {"step": run.step, "splits": out}


def run_trained_seed(table: Table, row: Row, seed: int, out_dir: pathlib.Path, data_dir: str | None,
                     progress: bool = True) -> SeedRecord:
    cfg = row_config(table, row, seed, data_dir)
    run_dir = out_dir / row.name / f"seed{seed}"
    wall = time.time()
    status = train_to_convergence(cfg, run_dir, row.budget, progress=progress, split=table.score_split)
    events = runs.read_events(run_dir)
    curve = eval_curve(events)
    best = evaluate_best(run_dir, table.splits, progress=progress)
    compile_s = [e["compile_s"] for e in events if e.get("event") == "compile"]
    return SeedRecord(
        row=row.name, seed=seed, config=row.config, overrides=tuple(row.overrides + table.overrides),
        fingerprint=row_fingerprint(table, row, seed, data_dir), converged=status["converged"],
        iterations=status["iterations"], best_step=best["step"], train_seconds=curve[-1]["train_s"] if curve else None,
        compile_seconds=tuple(compile_s), wall_seconds_this_call=time.time() - wall, eval=best["splits"],
        curve=tuple(curve), finished=timestamp(), machine=machine(), provenance=Provenance.now(events))


JUMPS_OFF = {"max_jump_hops": 1}  # the diagnostic: the trained EGP agent, its jumps disabled at test time
RETRAINED_DIR = "retrained"  # under a table's run folder: seeds trained afresh for the diagnostic


def diagnose_jumps_off(table: Table, records: Records, out_dir: pathlib.Path, data_dir: str | None,
                       progress: bool = True, retrain: bool = False) -> int:
    """Evaluates every recorded EGP seed's best checkpoint again with its global actions cut
    to the current node's neighbours (`rollout.max_jump_hops=1`: frontier nodes one hop away and
    STOP), and adds the result to the seed's record as `jumps_off`. What the planner's jumps are
    worth to the trained agent; it needs the seed's run folder. A seed whose folder is gone is
    skipped, or with `retrain` trained afresh (resumable) in `<out>/<table>/retrained/<row>/seed<s>`
    with the record's config and budget: its record keeps its own numbers and gains the fresh
    checkpoint's, with jumps (`jumps_off_with`) and without, so the diagnostic's difference is
    always within one checkpoint. Returns the seeds evaluated."""
    done = 0
    for row in table.rows:
        if not row.trained or row.table is not None or presets.get(row.config).agent.policy is PolicyKind.LOCAL:
            continue
        done_before = done
        for seed in range(row.seeds):
            rec = records.get(row, seed, row_fingerprint(table, row, seed, data_dir))
            if rec is None or rec.jumps_off is not None:
                continue
            run_dir = out_dir / table.name / row.name / f"seed{seed}"
            fresh = None
            if not (run_dir / "checkpoints_best").is_dir():
                if not retrain:
                    print(f"[{table.name}] {row.name} seed {seed}: no run folder at {run_dir}, jumps-off diagnostic "
                          "skipped (--retrain trains it afresh)", file=sys.stderr)
                    continue
                print(f"[{table.name}] {row.name} seed {seed}: no run folder at {run_dir}, training it afresh "
                      "for the jumps-off diagnostic", file=sys.stderr)
                fresh = run_trained_seed(table, row, seed, out_dir / table.name / RETRAINED_DIR, data_dir, progress)
                run_dir = out_dir / table.name / RETRAINED_DIR / row.name / f"seed{seed}"
            print(f"[{table.name}] {row.name} seed {seed}: evaluating with jumps disabled", file=sys.stderr)
            best = evaluate_best(run_dir, table.splits, progress, rollout_overrides=JUMPS_OFF, tag="_jumps_off")
            expected = (rec if fresh is None else fresh).best_step
            if best["step"] != expected:
                whose = "the record's" if fresh is None else "its training's"
                raise RuntimeError(f"{run_dir}: best checkpoint is step {best['step']}, {whose} {expected}")
            extra = {} if fresh is None else dict(
                jumps_off_with=fresh.eval,
                jumps_off_retrained={"run": run_dir.relative_to(out_dir / table.name).as_posix(),
                                     "best_step": fresh.best_step, "iterations": fresh.iterations,
                                     "converged": fresh.converged})
            records.put(row, seed, rec.replace(jumps_off=best["splits"], updated=timestamp(), **extra,
                                               jumps_off_provenance=(Provenance.now() if fresh is None
                                                                     else fresh.provenance)))
            done += 1
        if done > done_before:
            compiled.release_compiled_programs()  # the next row is another model
    return done


def run_reference_seed(table: Table, row: Row, seed: int, data_dir: str | None) -> SeedRecord:
    import jax

    cfg = presets.resolve(next(r.config for r in table.rows if r.trained), table.overrides,
                          data_dir=data_dir or table.data_dir, seed=seed)
    dataset = train.prepare_dataset(cfg, progress=False)
    out = {}
    for split in table.splits:
        max_hops = evaluate.reference_scan_hops(dataset.splits[split])
        result = evaluate.evaluate_split(
            evaluate.reference_rollout_fn(row.reference, max_hops), dataset, split, batch_size=cfg.eval_batch_size,
            key=jax.random.fold_in(jax.random.key(seed), 1), max_episodes=cfg.data.max_eval_episodes, progress=False)
        out[split] = SplitResult(metrics=_metrics_of(result.summary), num_episodes=int(result.summary["num_episodes"]))
    return SeedRecord(row=row.name, seed=seed, reference=row.reference, fingerprint=f"reference-{row.reference}",
                      eval=out, finished=timestamp(), machine=machine(), provenance=Provenance.now())



# ---------------------------------------------------------------------------------------------
# Step times, side by side


def measure_step_times(rows: list[tuple[Table, Row, pathlib.Path]], data_dir: str | None, reference: str | None = None,
                       steps: int = 8, rounds: int = 3) -> StepTimes:
    """Median seconds per train step of each trained row (its table, the row, its seed-0 run
    folder), each row measured in one process side by side with the reference row (`reference`
    where it is among `rows`, else the first): `rounds` x `steps` steps of each, alternating the
    two, after a compile and a warm-up step. `ratio` is a row's median over the reference's in
    the same rounds, the number to compare across rows; a row's `median_s` comes from its own
    rounds. The parameters are those of the row's seed-0 run where it has a checkpoint (a
    trained agent's routes, which set the route-update rounds, differ from an untrained one's).

    Only the reference's and one other row's programs are alive at a time: a dozen compiled
    train steps side by side exceed the process's memory-map limit
    (`compiled.release_compiled_programs`)."""
    import jax

    def setup(table: Table, row: Row, run_dir: pathlib.Path):
        # Training's own step on the row's seed-0 run (its latest checkpoint, else fresh), on
        # training's mesh: no new compile when the row was trained in this process.
        built = build_train_step(row_config(table, row, 0, data_dir), run_dir=run_dir, on_mesh=True)
        batches = [built.batch(10_000 + i) for i in range(steps)]
        state, metrics = built.step_fn(built.state, built.sim_params, batches[0])
        jax.block_until_ready(metrics)
        return [built.step_fn, state, built.sim_params, batches]

    def timed(live: list) -> list[float]:
        step_fn, state, sim_params, batches = live
        out = []
        for batch in batches:
            t = time.perf_counter()
            state, metrics = step_fn(state, sim_params, batch)
            jax.block_until_ready(metrics)
            out.append(time.perf_counter() - t)
        live[1] = state
        return out

    names = [row.name for _, row, _ in rows]
    ref_name = reference if reference in names else names[0]
    ref = setup(*rows[names.index(ref_name)])
    times: dict[str, list[float]] = {ref_name: []}
    ratios: dict[str, float] = {ref_name: 1.0}
    others = [spec for spec in rows if spec[1].name != ref_name]
    if not others:
        for _ in range(rounds):
            times[ref_name] += timed(ref)
    for spec in others:
        live = setup(*spec)
        ref_t, row_t = [], []
        for _ in range(rounds):
            ref_t += timed(ref)
            row_t += timed(live)
        times[ref_name] += ref_t
        times[spec[1].name] = row_t
        ratios[spec[1].name] = float(np.median(row_t) / np.median(ref_t))
        del live
        compiled.release_compiled_programs(jax_caches=False)  # the reference's step stays referenced
    return StepTimes(
        rows={name: RowStepTime(median_s=float(np.median(times[name])), min_s=float(np.min(times[name])),
                                max_s=float(np.max(times[name])), ratio=ratios[name]) for name in names},
        reference=ref_name, steps_per_round=steps, rounds=rounds, measured=timestamp(), machine=machine(),
        load_average=tuple(os.getloadavg()), provenance=Provenance.now())
