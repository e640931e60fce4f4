"""`make bench`: speed, compile time, FLOP/s and memory scaling of egp_jax, measured side by side.

    python -m experiments.bench.run --out runs/bench [--quick] [--data ../shared/data]

Writes `<out>/results.json`, `<out>/scaling.png` and prints a table. Sections (see README.md
beside this file for what each number means):

* `machine`: CPU, cores, jax version, date, load average at start and end;
* `matmul`: FLOP/s of a large jitted float32 matmul, the roofline's reference;
* `flop_counting`: whether XLA's cost analysis counts a loop body once (it does here), which is
  why FLOPs are counted from the jaxpr instead (`count_flops`, scan bodies times their length);
* `rollout`: episodes/s of the jitted evaluation rollout against the host loop
  (`experiments.bench.host_loop`) at several batch sizes, their ratio, agreement of their outputs,
  compile times, FLOP/s;
* `train`: the jitted train step (`egp_jax.training.train`) at batch 64 and a full training iteration at
  batch 28 (batch assembly + step), compile time, FLOP/s;
* `breakdown`: the pieces of one decision (and of the train step) timed alone under jit + vmap;
* `scaling`: planner forward + backward time and compiled memory against graph capacity N,
  proxy planning against `full_graph` planning.

Every time is a median over repetitions run in this process; compared figures are measured
alternately in one loop so that load from other jobs affects both alike. Repetitions stop early
once a measurement has used its time budget (at least `min_reps` always run).
Not jittable (a benchmark driver).
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import faulthandler
import io
import json
import math
import os
import pathlib
import platform
import statistics
import sys
import threading
import time
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from egp_jax import presets as configs
from egp_jax.agent import rollout as rollout_lib
from egp_jax.agent import step as step_lib
from egp_jax.agent.networks import Agent
from egp_jax.agent.rollout import Mode
from egp_jax.config import Config
from egp_jax.env import simulator
from egp_jax.env.dataset import Dataset, load_dataset
from egp_jax.planning import graph as graph_lib
from egp_jax.planning.masking import masked_log_softmax
from egp_jax.planning.planner import EGPPlanner
from egp_jax.training import state as state_lib
from egp_jax.training import train as train_lib
from egp_jax.xla_setup import single_threaded_eigen
from experiments.bench import graphs, trace
from experiments.bench.host_loop import HostLoopRollout

# XLA's CPU runtime occasionally wedges here (jax 0.10.2): every thread idle, the computation
# never finishing, seen at the first call of a freshly compiled rollout in three of ~15 runs,
# with and without --xla_cpu_multi_thread_eigen=false. The watchdog restarts the benchmark,
# which resumes after the sections it had finished.
MAX_ATTEMPTS = 3
PARTIAL_FILE = "results.partial.json"
REPO = pathlib.Path(__file__).resolve().parents[2]
DEFAULT_DATA = pathlib.Path(os.environ.get("EGP_SHARED_DATA", REPO.parent / "shared" / "data"))
# One training iteration of the original PyTorch code at batch 28 (its own classes with the
# authors' R2R arguments, a stand-in simulator over the real graphs, 2048-d features), measured
# alternating with egp_jax's `r2r` step on the 2-core host class of this project on 2026-12-16:
# 19.05 s (rollout 5.56 s, backward and Adam 13.30 s). Ratios to it are only meaningful on
# that host class.
ORIGINAL_ITERATION_S = 19.05
RESULT_KEYS = ("settings", "machine", "matmul", "flop_counting", "rollout", "train", "breakdown", "scaling", "presets",
               "targets")


@dataclasses.dataclass(frozen=True)
class BenchSettings:
    """What `make bench` measures and how often.

    Attributes:
      name: "full" or "quick" (a resumed run only reuses sections of the same name).
      config: the run configuration whose sizes are measured (the `r2r` preset).
      feature_size: synthetic view-feature size F (candidate inputs are F + 128).
      split: the episodes rolled out (real R2R graphs).
      rollout_batches: batch sizes of the throughput comparison.
      rollout_min_episodes: smaller batch sizes run several batches of different episodes.
      rollout_min_batches: batches of different episodes per batch size, at least (the
        streamed rollout runs them all through one batch's worth of slots).
      train_batch: batch of the train-step measurement.
      iteration_batch: batch of the full-training-iteration measurement (the original's 28).
      breakdown_batch: batch at which the pieces of a decision are timed.
      breakdown_decisions: decisions rolled out to reach a mid-episode graph for the breakdown.
      scaling_sizes: graph capacities N (E = 2N) of the scaling curves.
      scaling_batch: graphs per planner call in the scaling curves.
      matmul_size: side of the square matmul of the roofline reference.
      min_reps / max_reps: repetitions per measurement.
      budget_s: seconds after which a measurement stops repeating (past min_reps).
      measure_forward: also time the train step's forward half alone (one more compile).
      breakdown_pieces: the breakdown's pieces to time (None: all; each piece is a compile).
      preset_pair: (EGP, local) presets whose train steps the `presets` section alternates,
        on their own data (`make train`'s `synth` and its local baseline).
      preset_data_dir: their data folder instead of the presets' own.
    """

    name: str
    config: Config
    feature_size: int = 2048
    split: str = "val_unseen"
    rollout_batches: tuple[int, ...] = (1, 16, 64)
    rollout_min_episodes: int = 8
    rollout_min_batches: int = 3
    train_batch: int = 64
    iteration_batch: int = 28
    breakdown_batch: int = 16
    breakdown_decisions: int = 5
    scaling_sizes: tuple[int, ...] = (64, 128, 256, 512, 1024)
    scaling_batch: int = 8
    matmul_size: int = 2048
    min_reps: int = 3
    max_reps: int = 7
    budget_s: float = 12.0
    measure_forward: bool = True
    breakdown_pieces: tuple[str, ...] | None = None
    preset_pair: tuple[str, str] = ("synth", "synth_local")
    preset_data_dir: str | None = None


def full_settings() -> BenchSettings:
    return BenchSettings(name="full", config=configs.get("r2r"))


def quick_settings() -> BenchSettings:
    """Tiny sizes, one repetition: seconds, for the test of the harness itself."""
    tiny = configs.get("tiny")
    cfg = dataclasses.replace(tiny, rollout=dataclasses.replace(tiny.rollout, max_decisions=3))
    return BenchSettings(
        name="quick", config=cfg, feature_size=16, rollout_batches=(2,), rollout_min_episodes=2, rollout_min_batches=2,
        train_batch=2,
        iteration_batch=2, breakdown_batch=2, breakdown_decisions=2, scaling_sizes=(16,), scaling_batch=2, matmul_size=128,
        min_reps=1, max_reps=1, budget_s=0.0, measure_forward=False,
        breakdown_pieces=("observe and embed", "score the actions (planner)"), preset_pair=("tiny", "tiny_local"),
    )


# ---------------------------------------------------------------------------------------------
# Timing and counting


class Watchdog:
    """Restarts the process (resuming, see `run`) when no measurement finishes for `timeout_s`:
    an XLA hang would otherwise wait forever. After `MAX_ATTEMPTS` it gives up (exit code 3)."""

    def __init__(self, timeout_s: float, restart_argv: list[str] | None, attempt: int):
        self.timeout_s, self.last = timeout_s, time.monotonic()
        self.restart_argv, self.attempt = restart_argv, attempt
        self._stopped = threading.Event()
        threading.Thread(target=self._watch, daemon=True).start()

    def tick(self) -> None:
        self.last = time.monotonic()

    def stop(self) -> None:
        """Ends the watch (when `main` returns: a caller such as a test suite runs on)."""
        self._stopped.set()

    def _watch(self) -> None:
        while not self._stopped.wait(min(10.0, self.timeout_s / 4)):
            if time.monotonic() - self.last > self.timeout_s:
                print(f"experiments/bench/run.py: no progress for {self.timeout_s:.0f} s (an XLA CPU hang?), "
                      f"attempt {self.attempt} of {MAX_ATTEMPTS}", file=sys.stderr, flush=True)
                faulthandler.dump_traceback(all_threads=True)
                sys.stdout.flush()
                if self.restart_argv is not None and self.attempt < MAX_ATTEMPTS:
                    argv = [sys.executable, "-m", "experiments.bench.run", *self.restart_argv,
                            "--resume", "--attempt", str(self.attempt + 1)]
                    os.execv(sys.executable, argv)
                os._exit(3)


_WATCHDOG: Watchdog | None = None


def _tick() -> None:
    if _WATCHDOG is not None:
        _WATCHDOG.tick()


def repeat(fns: dict[str, Callable[[], Any]], settings: BenchSettings, min_reps: int | None = None) -> dict[str, dict]:
    """Times each blocking callable, alternately, `min_reps`..`max_reps` times.

    Each callable first runs once untimed (first-call allocations), unless that call already
    took over a second: then it counts as the first repetition. Repetitions stop once
    `budget_s` is spent and `min_reps` (default `settings.min_reps`) are done.

    Returns:
      {name: {"median_s", "min_s", "times_s", "reps"}}.
    """
    min_reps = settings.min_reps if min_reps is None else min_reps
    times: dict[str, list[float]] = {k: [] for k in fns}
    spent = 0.0
    for name, fn in fns.items():
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        dt = time.perf_counter() - t0
        _tick()
        if dt > 1.0:
            times[name].append(dt)
            spent += dt
    while True:
        done = min(len(v) for v in times.values())
        if done >= settings.max_reps or (done >= min_reps and spent >= settings.budget_s):
            break
        for name, fn in fns.items():
            if len(times[name]) > done:
                continue
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            dt = time.perf_counter() - t0
            _tick()
            times[name].append(dt)
            spent += dt
    return {k: {"median_s": statistics.median(v), "min_s": min(v), "times_s": v, "reps": len(v)}
            for k, v in times.items()}


def compile_timed(fn: Callable, *args) -> tuple[Any, dict[str, float]]:
    """`jax.jit(fn).lower(*args).compile()` with its trace+lower and compile seconds."""
    jitted = fn if hasattr(fn, "lower") else jax.jit(fn)
    t0 = time.perf_counter()
    lowered = jitted.lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    _tick()
    return compiled, {"lower_s": t1 - t0, "compile_s": t2 - t1, "total_s": t2 - t0}


def xla_cost(compiled) -> dict[str, float]:
    """XLA's cost analysis (a dict in this jax version; a one-element list in older ones)."""
    cost = compiled.cost_analysis()
    if isinstance(cost, (list, tuple)):
        cost = cost[0] if cost else {}
    return {k: float(cost.get(k, 0.0)) for k in ("flops", "transcendentals", "bytes accessed")}


def memory_bytes(compiled) -> dict[str, int]:
    """XLA's compiled memory analysis: temp, argument and output bytes and their sum."""
    m = compiled.memory_analysis()
    out = {"temp": int(m.temp_size_in_bytes), "argument": int(m.argument_size_in_bytes),
           "output": int(m.output_size_in_bytes), "alias": int(m.alias_size_in_bytes)}
    out["total"] = out["temp"] + out["argument"] + out["output"]
    return out


_ELEMENTWISE = frozenset(
    "add sub mul div rem max min neg abs sign floor ceil round exp exp2 log log1p expm1 tanh logistic "
    "sin cos tan atan2 asin acos atan sinh cosh asinh acosh atanh sqrt rsqrt cbrt pow integer_pow "
    "square erf erfc erf_inv lgamma digamma is_finite nextafter select_n clamp eq ne lt le gt ge and or "
    "not xor shift_left shift_right_logical shift_right_arithmetic population_count".split()
)
_REDUCTIONS = frozenset(
    "reduce_sum reduce_max reduce_min reduce_prod reduce_and reduce_or argmax argmin cumsum cummax "
    "cummin cumprod cumlogsumexp reduce_precision".split()
)


def _size(aval) -> int:
    return int(np.prod(aval.shape)) if hasattr(aval, "shape") else 1


def _sub_jaxprs(value) -> list:
    if isinstance(value, jax.extend.core.ClosedJaxpr):
        return [value.jaxpr]
    if isinstance(value, jax.extend.core.Jaxpr):
        return [value]
    if isinstance(value, (tuple, list)):
        return [j for v in value for j in _sub_jaxprs(v)]
    return []


def _count(jaxpr, totals: dict[str, float], weight: float) -> None:
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "dot_general":
            (lc, _rc), (lb, _rb) = eqn.params["dimension_numbers"]
            lhs, rhs = (v.aval.shape for v in eqn.invars)
            batch = int(np.prod([lhs[i] for i in lb]))
            contract = int(np.prod([lhs[i] for i in lc]))
            lhs_free = int(np.prod(lhs)) // max(batch * contract, 1)
            rhs_free = int(np.prod(rhs)) // max(batch * contract, 1)
            totals["dot"] += weight * 2.0 * batch * contract * lhs_free * rhs_free
        elif name in _ELEMENTWISE:
            totals["elementwise"] += weight * sum(_size(v.aval) for v in eqn.outvars)
        elif name in _REDUCTIONS:
            totals["elementwise"] += weight * sum(_size(v.aval) for v in eqn.invars)
        if name == "scan":
            _count(eqn.params["jaxpr"].jaxpr, totals, weight * eqn.params["length"])
        elif name == "while":
            totals["while_loops"] += 1  # trip count unknown: `while_trips` (default once), flagged
            for key in ("cond_jaxpr", "body_jaxpr"):
                _count(eqn.params[key].jaxpr, totals, weight * totals["while_trips"])
        elif name == "cond":
            branch_totals = []
            for branch in eqn.params["branches"]:
                t = {"dot": 0.0, "elementwise": 0.0, "while_loops": 0, "while_trips": totals["while_trips"]}
                _count(branch.jaxpr, t, weight)
                branch_totals.append(t)
            worst = max(branch_totals, key=lambda t: t["dot"] + t["elementwise"])
            for k in ("dot", "elementwise", "while_loops"):
                totals[k] += worst[k]
        else:
            for value in eqn.params.values():
                for sub in _sub_jaxprs(value):
                    _count(sub, totals, weight)


def count_flops(fn: Callable, *args, while_trips: float = 1.0) -> dict[str, float]:
    """FLOPs of `fn(*args)` counted on its jaxpr, scan bodies times their trip count.

    A dot_general counts 2 * batch * contracted * free_lhs * free_rhs; elementwise ops one per
    output element, reductions one per input element (as XLA's HloCostAnalysis); data movement
    (gathers, scatters, slices, broadcasts) none. A `cond` counts its costliest branch; a
    `while` loop (trip count unknown to the jaxpr) counts its body `while_trips` times (the
    caller's measured mean; once by default) and is reported in `while_loops`.

    Returns:
      {"total", "dot", "elementwise", "while_loops", "while_trips"}.
    """
    closed = jax.make_jaxpr(fn)(*args)
    totals = {"dot": 0.0, "elementwise": 0.0, "while_loops": 0, "while_trips": while_trips}
    _count(closed.jaxpr, totals, 1.0)
    totals["total"] = totals["dot"] + totals["elementwise"]
    return totals


def check_flop_counting() -> dict[str, Any]:
    """Does XLA's cost analysis multiply a scan body by its trip count? And does `count_flops`
    agree with XLA on loop-free code? (A 64 x 64 matmul chain, scanned 1 and 10 times.)"""
    x = jnp.ones((64, 64), jnp.float32)

    def chain(length):
        def f(x):
            return jax.lax.scan(lambda c, _: (jnp.tanh(c @ x), None), x, None, length=length)[0]
        return f

    out = {}
    for length in (1, 10):
        compiled = jax.jit(chain(length)).lower(x).compile()
        out[f"scan{length}"] = {"xla_flops": xla_cost(compiled)["flops"],
                                "counted": count_flops(chain(length), x)["total"]}
    once = math.isclose(out["scan10"]["xla_flops"], out["scan1"]["xla_flops"], rel_tol=0.01)
    out["xla_counts_loop_body_once"] = bool(once)
    return out


# ---------------------------------------------------------------------------------------------
# Sections


# CPU features that change matmul speed several-fold; hosts of one name differ in them.
_CPU_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_tile", "amx_bf16")


def machine_info() -> dict[str, Any]:
    cpu, flags = "unknown", []
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and cpu == "unknown":
                cpu = line.split(":", 1)[1].strip()
            elif line.startswith("flags"):
                present = set(line.split(":", 1)[1].split())
                flags = [f for f in _CPU_FLAGS if f in present]
                break
    except OSError:
        pass
    return {
        "cpu": cpu, "cpu_flags": flags, "cores": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
        "jax": jax.__version__, "backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()],
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"), "load_start": os.getloadavg(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def measure_matmul(settings: BenchSettings) -> dict[str, Any]:
    n = settings.matmul_size
    a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
    b = jax.random.normal(jax.random.key(1), (n, n), jnp.float32)
    compiled, _ = compile_timed(jnp.matmul, a, b)
    t = repeat({"matmul": lambda: compiled(a, b)}, dataclasses.replace(settings, min_reps=max(settings.min_reps, 5),
                                                                         max_reps=max(settings.max_reps, 5)))["matmul"]
    flops = 2.0 * n ** 3
    return {"size": n, "flops": flops, **t, "flops_per_s": flops / t["median_s"]}


@dataclasses.dataclass
class Bench:
    """What the sections share: the data, the agent, its parameters."""

    settings: BenchSettings
    cfg: Config
    dataset: Dataset
    agent: Agent
    params: Any

    @property
    def episodes(self):
        return self.dataset.splits[self.settings.split]

    def batch(self, size: int, seed: int = 0):
        rng = np.random.default_rng(seed)
        return self.episodes.batch(np.sort(rng.choice(len(self.episodes), size=size, replace=False)))

    def train_state(self, optimizer) -> state_lib.TrainState:
        """A fresh train state at the bench's parameters (the same key every time)."""
        return state_lib.TrainState(step=jnp.zeros((), jnp.int32), params=self.params,
                                    opt_state=optimizer.init(self.params), key=jax.random.key(2))


def setup(settings: BenchSettings, data_dir: pathlib.Path) -> Bench:
    cfg = settings.config
    data = dataclasses.replace(cfg.data, data_dir=str(data_dir), features="synthetic",
                               feature_size=settings.feature_size, eval_splits=(settings.split,))
    dataset = load_dataset(data, [settings.split])
    cfg = dataclasses.replace(cfg, data=data, agent=dataclasses.replace(cfg.agent, vocab_size=len(dataset.vocab)))
    agent = Agent(cfg.agent)
    episode = jax.tree.map(lambda x: x[0], dataset.splits[settings.split].batch([0]))
    params = rollout_lib.init_params(agent, cfg.rollout, dataset.sim_params, episode, jax.random.key(cfg.seed))
    return Bench(settings, cfg, dataset, agent, params)


def _agreement(ref, host) -> dict[str, float]:
    """How far the host loop's outputs are from the jitted rollout's (should be identical)."""
    same_traj = []
    for b in range(ref.trajectory.mask.shape[0]):
        r = np.asarray(ref.trajectory.viewpoint[b])[np.asarray(ref.trajectory.mask[b])]
        h = host.trajectory.viewpoint[b][host.trajectory.mask[b]]
        same_traj.append(r.shape == h.shape and bool(np.all(r == h)))
    active = np.asarray(ref.active)
    same_actions = np.all(np.where(active, np.asarray(ref.action), 0) == np.where(active, host.action, 0), axis=1)
    both = np.asarray(ref.action_mask) & host.action_mask & same_actions[:, None, None] & active[..., None]
    diff = np.abs(np.asarray(ref.logits) - host.logits)[both]
    return {"same_trajectory": float(np.mean(same_traj)), "same_actions": float(np.mean(same_actions)),
            "max_logit_diff": float(diff.max()) if diff.size else 0.0}


def _worst_agreement(agreements: list[dict[str, float]]) -> dict[str, float]:
    """The least agreement over several batches: the lowest fractions, the largest difference."""
    return {k: max(a[k] for a in agreements) if k == "max_logit_diff" else min(a[k] for a in agreements)
            for k in agreements[0]}


def work_statistics(out, config) -> dict[str, float]:
    """How much of what the scanned rollout computes the episodes needed.

    Under vmap every episode runs `max_decisions` decisions and `num_route_updates` decoder
    updates per decision. A batch needs a decision while any episode is active, and a round of
    route updates while any episode's jump has that many intermediate hops.
    """
    active = np.asarray(out.active)
    hops = np.where(active, np.asarray(out.route_hops), 0)
    intermediate = np.minimum(np.maximum(hops - 1, 0), config.num_route_updates)
    return {
        "mean_decisions": float(active.sum(1).mean()),
        "mean_route_hops": float(hops[active].mean()) if active.any() else 0.0,
        "max_route_hops": int(hops.max()),
        "max_nodes": int(np.asarray(out.num_nodes)[active].max()) if active.any() else 0,
        "decisions_computed": int(config.max_decisions),
        "decisions_needed_by_batch": int(active.any(0).sum()),
        "route_updates_computed": int(config.max_decisions * config.num_route_updates),
        "route_updates_needed_by_batch": int(intermediate.max(0).sum()),
        "route_updates_needed_per_episode": float(intermediate.sum(1).mean()),
    }


def measure_rollout(bench: Bench) -> dict[str, Any]:
    """Jitted evaluation rollout against the host loop, per batch size.

    Each batch size B runs K = max(`rollout_min_batches`, ceil(`rollout_min_episodes` / B))
    batches of different episodes. The jitted rollout is timed three ways: batch after batch
    (`early_exit`: while-loops stop once no episode of the batch needs another decision or route
    update), batch after batch scanning every slot (`early_exit=False`, whose FLOPs are exact and
    give the roofline), and all K * B episodes streamed through B slots (`rollout_stream`, as
    `make eval` runs it: a slot starts the next episode as soon as its own ends). The host loop
    runs the K batches one after another, as the original code does.
    """
    cfg, agent, sp = bench.cfg, bench.agent, bench.dataset.sim_params
    key = jax.random.key(1)
    host = HostLoopRollout(agent, cfg.rollout, sp)
    scan_config = dataclasses.replace(cfg.rollout, early_exit=False)

    def jitted(params, sim_params, batch, key):
        return rollout_lib.rollout(agent, params, cfg.rollout, sim_params, batch, key, Mode.ARGMAX)

    def jitted_scan(params, sim_params, batch, key):
        return rollout_lib.rollout(agent, params, scan_config, sim_params, batch, key, Mode.ARGMAX)

    def split_stream(streamed, num_batches):  # [K * B] episodes -> K outputs of [B], as the batches
        return [jax.tree.map(lambda x: x.reshape(num_batches, -1, *x.shape[1:])[k], streamed) for k in range(num_batches)]

    out = {}
    s = bench.settings
    for size in s.rollout_batches:
        num_batches = max(s.rollout_min_batches, -(-s.rollout_min_episodes // size))
        batches = [bench.batch(size, seed=i) for i in range(num_batches)]
        everything = jax.tree.map(lambda *x: np.concatenate(x), *batches)

        def streamed(params, sim_params, batch, key, slots=size):  # as `make eval` runs a model
            return rollout_lib.rollout_stream(agent, params, cfg.rollout, sim_params, batch, key, slots)

        compiled, compile_time = compile_timed(jitted, bench.params, sp, batches[0], key)
        compiled_scan, scan_compile = compile_timed(jitted_scan, bench.params, sp, batches[0], key)
        compiled_stream, stream_compile = compile_timed(streamed, bench.params, sp, everything, key)
        refs = [jax.device_get(compiled(bench.params, sp, b, key)) for b in batches]
        scans = [jax.device_get(compiled_scan(bench.params, sp, b, key)) for b in batches]
        streams = split_stream(jax.device_get(compiled_stream(bench.params, sp, everything, key)), num_batches)
        t0 = time.perf_counter()
        firsts = [host(bench.params, b) for b in batches]
        host_first = time.perf_counter() - t0
        t = repeat({"jit": lambda: [compiled(bench.params, sp, b, key) for b in batches],
                    "jit_scan": lambda: [compiled_scan(bench.params, sp, b, key) for b in batches],
                    "jit_stream": lambda: compiled_stream(bench.params, sp, everything, key),
                    "host": lambda: [host(bench.params, b) for b in batches]}, s)
        flops = count_flops(jitted_scan, bench.params, sp, batches[0], key)
        episodes = size * len(batches)
        work = [work_statistics(r, cfg.rollout) for r in refs]
        out[str(size)] = {
            "batch": size, "num_batches": len(batches), "episodes": episodes,
            "jit": {**t["jit"], "episodes_per_s": episodes / t["jit"]["median_s"]},
            "jit_scan": {**t["jit_scan"], "episodes_per_s": episodes / t["jit_scan"]["median_s"]},
            "jit_stream": {**t["jit_stream"], "episodes_per_s": episodes / t["jit_stream"]["median_s"]},
            "host": {**t["host"], "episodes_per_s": episodes / t["host"]["median_s"],
                     "first_call_s": host_first},
            "speedup_jit_over_host": t["host"]["median_s"] / t["jit"]["median_s"],
            "speedup_stream_over_host": t["host"]["median_s"] / t["jit_stream"]["median_s"],
            "speedup_early_exit": t["jit_scan"]["median_s"] / t["jit"]["median_s"],
            "compile": compile_time, "compile_scan": scan_compile, "compile_stream": stream_compile,
            "memory": memory_bytes(compiled),
            "flops_scan": flops, "xla_cost_scan": xla_cost(compiled_scan),
            "flops_per_s_scan": flops["total"] * len(batches) / t["jit_scan"]["median_s"],
            "agreement": _worst_agreement([_agreement(r, h) for r, h in zip(refs, firsts)]),
            "agreement_scan": _worst_agreement([_agreement(r, x) for r, x in zip(refs, scans)]),
            "agreement_stream": _worst_agreement([_agreement(r, x) for r, x in zip(refs, streams)]),
            "work": {k: float(np.mean([w[k] for w in work])) for k in work[0]},
        }
    return out


def measure_train(bench: Bench) -> dict[str, Any]:
    """The jitted train step (`egp_jax.training.train`) at `train_batch`, its forward half alone, and full
    training iterations at `iteration_batch`."""
    cfg, agent, sp, s = bench.cfg, bench.agent, bench.dataset.sim_params, bench.settings
    optimizer = state_lib.make_optimizer(cfg.optim)
    step_fn = state_lib.make_train_step(agent, cfg.rollout, cfg.optim)

    def chained(compiled, next_batch):  # one step after another, as the training loop runs them
        holder = {"state": bench.train_state(optimizer), "step": 0}

        def call():
            holder["state"], metrics = compiled(holder["state"], sp, next_batch(holder["step"]))
            holder["step"] += 1
            return metrics
        return call

    # One jitted sampled rollout (one compile) whose outputs give the route-update rounds and the real work.
    sample = sampler(agent, cfg.rollout, sp)

    def update_rounds(rolled) -> float:
        """Mean route-update rounds per decision (the trip count of the sampled rollout's
        while loops, `_batch_route_updates`) of a sampled rollout's outputs."""
        hops = np.where(rolled.active, rolled.route_hops, 0)[:, :-1]  # the last decision updates nothing
        rounds = np.minimum(np.maximum(hops - 1, 0), cfg.rollout.num_route_updates).max(axis=0)
        return float(rounds.sum() / cfg.rollout.max_decisions)

    out: dict[str, Any] = {}
    batch = bench.batch(s.train_batch)
    compiled, compile_time = compile_timed(step_fn, bench.train_state(optimizer), sp, batch)
    t = repeat({"step": chained(compiled, lambda _: batch)}, s)["step"]
    rolled = sample(bench.params, batch, first_step_key(bench.train_state(optimizer)))
    flops = count_flops(step_fn, bench.train_state(optimizer), sp, batch, while_trips=update_rounds(rolled))
    out["step"] = {"batch": s.train_batch, **t, "compile": compile_time, "memory": memory_bytes(compiled),
                   "flops": flops, "xla_cost": xla_cost(compiled), "flops_per_s": flops["total"] / t["median_s"],
                   "real_work": real_work(cfg.rollout, sp.max_degree, rolled)}

    if s.measure_forward:
        # The student-forced rollout and the loss without the gradient: the step minus this is
        # the backward pass and the update.
        def forward(params, sim_params, batch, key):
            rolled = rollout_lib.rollout(agent, params, cfg.rollout, sim_params, batch, key, Mode.SAMPLE)
            return rollout_lib.imitation_loss(rolled)

        key = jax.random.key(4)
        fwd, fwd_compile = compile_timed(forward, bench.params, sp, batch, key)
        t = repeat({"forward": lambda: fwd(bench.params, sp, batch, key)}, s)["forward"]
        out["forward"] = {"batch": s.train_batch, **t, "compile": fwd_compile,
                          "flops": count_flops(forward, bench.params, sp, batch, key,
                                               while_trips=update_rounds(sample(bench.params, batch, key)))}

    # A full iteration as the training loop runs it: choose the episodes, assemble and transfer
    # the batch, run the step (the loop fetches the metrics only at log time).
    episodes = bench.episodes

    def iteration_batch(step):
        return episodes.batch(state_lib.batch_indices(cfg.seed, step, len(episodes), s.iteration_batch))

    if s.iteration_batch == s.train_batch:
        it_compiled, it_compile = compiled, compile_time  # the same program
    else:
        it_compiled, it_compile = compile_timed(step_fn, bench.train_state(optimizer), sp, iteration_batch(0))
    t = repeat({"iteration": chained(it_compiled, iteration_batch)}, s)["iteration"]
    out["iteration"] = {"batch": s.iteration_batch, **t, "compile": it_compile}
    return out


# ---------------------------------------------------------------------------------------------
# Breakdown: the pieces of a decision under jit + vmap


def _mid_episode(bench: Bench, batch):
    """Carries of `breakdown_decisions` decisions of the jitted rollout (a realistic graph)."""
    cfg = dataclasses.replace(bench.cfg.rollout, max_decisions=bench.settings.breakdown_decisions)
    cfg_full = bench.cfg.rollout
    # Same capacity as the full rollout, fewer decisions.
    agent, sp = bench.agent, bench.dataset.sim_params
    max_nodes, max_edges = cfg_full.capacity(sp.max_degree)
    cfg = dataclasses.replace(cfg, max_nodes=max_nodes, max_edges=max_edges, max_route_hops=cfg_full.route_hops)
    keys = jax.random.split(jax.random.key(3), batch.scan.shape[0])

    @jax.jit
    def run(params, sim_params, batch):
        def one(e, k):
            carry, _ = rollout_lib.rollout_episode(agent, params, cfg, sim_params, e, k, Mode.ARGMAX)
            # The episode ended at its decision budget; un-end it so the pieces see a live state.
            return carry._replace(sim_state=carry.sim_state.replace(ended=jnp.zeros((), bool)))

        return jax.vmap(one)(batch, keys)

    return run(bench.params, sp, batch)


def measure_breakdown(bench: Bench) -> dict[str, Any]:
    """Times each phase of the decision (`egp_jax.agent.step`: observe and embed, grow the graph,
    score the actions, known routes, supervision target, walk) and the whole `decision_step`
    alone, jitted and vmapped over `breakdown_batch` mid-episode states, with its compile time;
    plus the gradients of the decoder step and of the planner.

    The phases run at the rollout's capacity (N node slots), so their cost does not depend on
    how many slots the mid-episode graphs fill.
    """
    s, cfg, agent, sp, params = bench.settings, bench.cfg.rollout, bench.agent, bench.dataset.sim_params, bench.params
    batch = bench.batch(s.breakdown_batch, seed=1)
    carry = jax.block_until_ready(_mid_episode(bench, batch))
    decision = jnp.int32(s.breakdown_decisions)

    def context(p, e, text, config=cfg):
        return step_lib.Context(agent, p, config, sp, e, text, Mode.ARGMAX)

    def batched(fn):  # vmapped over the episodes; parameters (first argument) shared
        return lambda p, *args: jax.vmap(lambda *a: fn(p, *a))(*args)

    def encode(p, e):
        return agent.apply({"params": p}, e.tokens, e.token_mask, method=Agent.encode)

    def observe(p, c, text, e):
        return step_lib.observe_and_embed(context(p, e, text), c)

    def grow(p, c, text, e, seen):
        return step_lib.grow_graph(context(p, e, text), c.graph, c.sim_state, seen, decision)

    def score(p, g, text, e, seen):
        return step_lib.score_actions(context(p, e, text), g, seen)

    def routes(p, g, text, e, action_mask):
        ctx = context(p, e, text)
        return step_lib.known_routes(ctx, g, step_lib.routed_slots(ctx, g, action_mask))

    def target(p, c, g, text, e, action_mask, known):
        return step_lib.supervision_target(context(p, e, text), c, g, action_mask, known)

    def walk(p, c, text, e, hops, hop_mask):
        return step_lib.walk_route(context(p, e, text), c, hops, hop_mask)

    def walk_moves_only(p, c, text, e, hops, hop_mask):
        return step_lib.walk_route(context(p, e, text, dataclasses.replace(cfg, update_along_route=False)), c, hops, hop_mask)

    def whole(p, c, text, e):
        return step_lib.decision_step(context(p, e, text), c, decision)

    def decode(p, decoder, text, e, obs):
        return step_lib.decode(context(p, e, text), decoder, obs)

    def plan(p, g, r):
        return agent.apply({"params": p}, g, r, method=Agent.plan).logits

    def grad_decode(p, decoder, text, e, obs):
        h = lambda q: jnp.sum(batched(decode)(q, decoder, text, e, obs)[0].h)  # noqa: E731
        return jax.grad(h)(p)

    def grad_plan(p, g, r):
        first = jax.nn.one_hot(0, g.max_nodes)[None, :]
        return jax.grad(lambda q: jnp.sum(batched(plan)(q, g, r) * first))(p)

    # The inputs of each phase, produced by the phases before it.
    text, _, _ = jax.jit(batched(encode))(params, batch)
    seen = jax.jit(batched(observe))(params, carry, text, batch)
    graph = jax.jit(batched(grow))(params, carry, text, batch, seen)
    logits, action_mask = jax.jit(batched(score))(params, graph, text, batch, seen)
    known = jax.jit(batched(routes))(params, graph, text, batch, action_mask)
    plan_context = jnp.concatenate([seen.out.h, seen.out.text_context], axis=-1)
    action = jnp.argmax(logits, axis=-1).astype(jnp.int32)
    hops, hop_mask = jax.vmap(lambda g, a: graph_lib.route(g, g.current, a, cfg.route_hops))(graph, action)
    hop_mask = hop_mask & (action != graph.current)[:, None]
    moved = carry._replace(graph=graph)

    pieces = {
        "encode (once per episode)": (batched(encode), (params, batch)),
        "observe and embed": (batched(observe), (params, carry, text, batch)),
        "grow the graph": (batched(grow), (params, carry, text, batch, seen)),
        "score the actions (planner)": (batched(score), (params, graph, text, batch, seen)),
        "known routes to every slot": (batched(routes), (params, graph, text, batch, action_mask)),
        "supervision target (given routes)": (batched(target), (params, carry, graph, text, batch, action_mask,
                                                               known)),
        "walk, moves only": (batched(walk_moves_only), (params, moved, text, batch, hops, hop_mask)),
        "walk, moves + decoder updates": (batched(walk), (params, moved, text, batch, hops, hop_mask)),
        "decision_step (all of the above)": (batched(whole), (params, carry, text, batch)),
        "gradient of the decoder step": (grad_decode, (params, carry.decoder, text, batch, seen.obs)),
        "gradient of the planner": (grad_plan, (params, graph, plan_context)),
    }
    out = {"batch": s.breakdown_batch, "capacity": cfg.capacity(bench.dataset.sim_params.max_degree), "num_route_updates": cfg.num_route_updates,
           "mean_nodes": float(jnp.mean(graph.num_nodes)), "pieces": {}}
    piece_settings = dataclasses.replace(s, budget_s=min(s.budget_s, 2.0))
    for name, (fn, args) in pieces.items():
        if s.breakdown_pieces is not None and name not in s.breakdown_pieces:
            continue
        compiled, compile_time = compile_timed(fn, *args)
        t = repeat({name: lambda: compiled(*args)}, piece_settings)[name]
        flops = count_flops(fn, *args)
        out["pieces"][name] = {**t, "compile_s": compile_time["total_s"], "flops": flops["total"],
                               "flops_per_s": flops["total"] / t["median_s"]}
    return out


# ---------------------------------------------------------------------------------------------
# Scaling with graph capacity


def planner_parts(compiled, args) -> dict[str, float]:
    """One profiled call of a compiled planner step: the op time (both threads, ms) of GNN_L, of
    GNN_P and of the rest (pooling, unpooling, policy), from `experiments.bench.trace`."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp, contextlib.redirect_stdout(io.StringIO()):
        _, by_op = trace.trace_op_times(compiled, args, reps=1, out=pathlib.Path(tmp))
    parts = {"GNN_L": 0.0, "GNN_P": 0.0, "rest": 0.0}
    names = {"GNN_L (pooling GNN)": "GNN_L", "GNN_P (planning GNN)": "GNN_P"}
    for op_name, us in by_op.items():
        parts[names.get(trace.part(trace.label(op_name)), "rest")] += us / 1e3
    return parts


def measure_scaling(bench: Bench) -> dict[str, Any]:
    """Planner forward + backward (gradient of a cross-entropy on its logits) against N; for the
    proxy planner also the op time of its parts (one profiled call): GNN_L reads the whole graph,
    GNN_P plans on the N' proxies only."""
    s, agent_cfg = bench.settings, bench.cfg.agent
    context_dim = 2 * agent_cfg.hidden_dim
    out: dict[str, Any] = {"batch": s.scaling_batch, "edges_per_node": 2, "proxy": [], "full_graph": []}
    for mode in ("proxy", "full_graph"):
        planner = EGPPlanner(dataclasses.replace(agent_cfg.planner, full_graph=mode == "full_graph"))
        for n in s.scaling_sizes:
            e = 2 * n
            arrays = graphs.random_graph_arrays(s.scaling_batch, n, e, agent_cfg.node_dim, agent_cfg.edge_dim)
            context = np.random.default_rng(1).normal(size=(s.scaling_batch, context_dim)).astype(np.float32)
            params = jax.jit(planner.init)(jax.random.key(0), graphs.planner_graph(jax.tree.map(lambda x: x[0], arrays)),
                                           context[0])["params"]

            def loss(p, arrays, context):
                one = lambda a, r: planner.apply({"params": p}, graphs.planner_graph(a), r).logits  # noqa: E731
                logits = jax.vmap(one)(arrays, context)
                mask = arrays["node_mask"] & ~arrays["visited"]
                logp = masked_log_softmax(logits, mask)
                return -jnp.mean(logp[:, -1])

            fn = jax.value_and_grad(loss)
            compiled, compile_time = compile_timed(fn, params, arrays, context)
            # One repetition suffices for the slow points (full_graph at large N).
            t = repeat({"fb": lambda: compiled(params, arrays, context)}, s, min_reps=1)["fb"]
            out[mode].append({"nodes": n, "edges": e, **t, "compile_s": compile_time["total_s"],
                              "memory": memory_bytes(compiled),
                              "flops": count_flops(fn, params, arrays, context)["total"]})
            if mode == "proxy":
                parts = planner_parts(compiled, (params, arrays, context))
                total = sum(parts.values())
                # Each part's share of the op time, applied to the measured median (wall) time.
                out[mode][-1]["parts"] = {
                    "op_ms": parts, "est_ms": {k: v / total * t["median_s"] * 1e3 for k, v in parts.items()}}
    for mode in ("proxy", "full_graph"):
        rows = out[mode]
        if rows:
            base = rows[0]
            for r in rows:
                r["time_ratio_to_smallest"] = r["median_s"] / base["median_s"]
                r["memory_per_node_edge"] = r["memory"]["total"] / (r["nodes"] + r["edges"])
                if "parts" in r:
                    r["parts"]["op_ratio_to_smallest"] = {
                        k: v / base["parts"]["op_ms"][k] for k, v in r["parts"]["op_ms"].items()}
    return out


# ---------------------------------------------------------------------------------------------
# Report


def real_work(config: rollout_lib.RolloutConfig, max_degree: int, rolled) -> dict[str, float]:
    """How much of what a sampled rollout computes is real: the decisions of running episodes
    among all scanned, and the node slots holding real nodes of running episodes among all the
    planner reads, at full capacity (`real_node_slots`) and in the slots each decision's capacity
    group actually holds (`real_node_slots_scanned`, equal with one group)."""
    active = np.asarray(rolled.active, np.float64)  # [B, T]
    nodes = np.asarray(rolled.num_nodes, np.float64)
    real = float((active * nodes).sum())
    scanned = np.zeros(config.max_decisions)
    for first, end, max_nodes, _ in config.decision_chunks(max_degree):
        scanned[first:end] = max_nodes
    return {"active_decisions": float(active.mean()),
            "real_node_slots": real / (active.size * config.capacity(max_degree)[0]),
            "real_node_slots_scanned": real / (active.shape[0] * scanned.sum())}


def sampler(agent, config: rollout_lib.RolloutConfig, sim_params) -> Callable:
    """`agent`'s sampled rollout (`Mode.SAMPLE`, as training runs it), jitted once:
    (params, batch, key) -> its outputs on the host."""
    rollout = jax.jit(lambda params, batch, key: rollout_lib.rollout(
        agent, params, config, sim_params, batch, key, Mode.SAMPLE))
    return lambda params, batch, key: jax.device_get(rollout(params, batch, key))


def first_step_key(state) -> jax.Array:
    """The rollout key of the first train step from `state`, as `egp_jax.training.state.train_step`
    splits it."""
    return jax.random.split(state.key)[1]


class PresetStep(NamedTuple):
    """A preset's train step as `egp train --config NAME` runs it (see `preset_step`)."""
    cfg: Config
    agent: Any
    sim_params: Any
    state: Any
    step_fn: Callable
    batch: Callable[[int], Any]  # training step k -> its batch


def preset_step(name: str, data_dir: str | None = None) -> PresetStep:
    """Preset `name` on its own data (or `data_dir`; synth data is generated when missing),
    features and batch size: its config, world tables, untrained train state, jitted train step
    and the batch of each training step."""
    cfg = configs.get(name)
    if data_dir is not None:
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, data_dir=data_dir))
    dataset = train_lib.prepare_dataset(cfg, progress=False)
    cfg = state_lib.effective_config(cfg, dataset)
    split = dataset.splits[cfg.data.train_split]
    agent = state_lib.make_agent(cfg)
    return PresetStep(
        cfg, agent, dataset.sim_params, state_lib.fresh_train_state(cfg, dataset, None),
        state_lib.make_train_step(agent, cfg.rollout, cfg.optim),
        lambda k: split.batch(state_lib.batch_indices(cfg.seed, k, len(split), cfg.batch_size)))


def measure_presets(settings: BenchSettings) -> dict[str, Any]:
    """The train steps of an EGP preset and its local baseline (`settings.preset_pair`, by
    default `make train`'s `synth` and `synth_local`) on their own data, alternated in one
    process: median step time of each, their ratio, and their compile times."""
    steps, work = {}, {}
    for name in settings.preset_pair:
        p = preset_step(name, settings.preset_data_dir)
        cfg, batch = p.cfg, p.batch
        holder = {"state": p.state, "step": 0}
        compiled, compile_time = compile_timed(p.step_fn, holder["state"], p.sim_params, batch(0))

        def call(compiled=compiled, holder=holder, batch=batch, sim_params=p.sim_params):
            holder["state"], metrics = compiled(holder["state"], sim_params, batch(holder["step"]))
            holder["step"] += 1
            return metrics

        steps[name] = (call, compile_time, cfg.batch_size)
        # The first step's rollout, for the real-work fractions.
        rolled = sampler(p.agent, cfg.rollout, p.sim_params)(p.state.params, batch(0), first_step_key(p.state))
        work[name] = real_work(cfg.rollout, p.sim_params.max_degree, rolled)
    timed = repeat({name: call for name, (call, _, _) in steps.items()}, settings)
    egp, local = settings.preset_pair
    return {
        "rows": {name: {**timed[name], "compile": compile_time, "batch": b, "real_work": work[name]}
                 for name, (_, compile_time, b) in steps.items()},
        "egp_over_local": timed[egp]["median_s"] / timed[local]["median_s"],
    }


def targets(results: dict) -> dict[str, Any]:
    """The issue's targets, each with the measured value and whether it holds."""
    out = {}
    it = results["train"]["iteration"]["median_s"]
    out[f"iteration_b28_s <= {ORIGINAL_ITERATION_S / 10:.2f} (10x the original's {ORIGINAL_ITERATION_S} s)"] = {
        "value": it, "speedup_over_original": ORIGINAL_ITERATION_S / it, "holds": it <= ORIGINAL_ITERATION_S / 10}
    out[f"iteration_b28_s <= {ORIGINAL_ITERATION_S / 5:.2f} (5x, the first milestone)"] = {
        "value": it, "holds": it <= ORIGINAL_ITERATION_S / 5}
    frac = results["train"]["step"]["flops_per_s"] / results["matmul"]["flops_per_s"]
    out["train_step_fraction_of_matmul (reported)"] = {"value": frac, "holds": None}
    if "real_work" in results["train"]["step"]:
        out["train_step_real_work (reported)"] = {"value": results["train"]["step"]["real_work"], "holds": None}
    sizes = sorted(results["rollout"], key=int)
    ratios = [results["rollout"][k]["speedup_stream_over_host"] for k in sizes]
    out["streamed rollout >= 2x the host loop at every batch"] = {"value": ratios, "holds": all(r >= 2 for r in ratios)}
    if results.get("presets"):
        r = results["presets"]["egp_over_local"]
        out["EGP / local train step (synth) < 3"] = {"value": r, "holds": r < 3}
    c = results["train"]["step"]["compile"]["total_s"]
    out["train_step_compile_s < 30"] = {"value": c, "holds": c < 30}
    worst = max(results["rollout"][k][name]["total_s"] for k in sizes for name in ("compile", "compile_stream"))
    out["rollout_compile_s < 20 (worst batch)"] = {"value": worst, "holds": worst < 20}
    proxy = results["scaling"]["proxy"]
    if len(proxy) > 1:
        r = proxy[-1]["median_s"] / proxy[0]["median_s"]
        out[f"proxy_time_N{proxy[-1]['nodes']} / N{proxy[0]['nodes']} (reported)"] = {"value": r, "holds": None}
        if proxy[0].get("parts") and proxy[-1].get("parts"):
            flat = proxy[-1]["parts"]["op_ratio_to_smallest"]["GNN_P"]
            out["GNN_P op time N_max / N_min, flat (<= 1.5)"] = {"value": flat, "holds": flat <= 1.5}
        per = [p["memory_per_node_edge"] for p in proxy]
        out["proxy_memory_at_most_linear (bytes per N+E not growing)"] = {
            "value": per, "holds": per[-1] <= 1.1 * per[0]}
    return out


def format_table(results: dict) -> str:
    """The printed summary of `results` (see README.md for each number)."""
    gflops = lambda x: x / 1e9  # noqa: E731
    m, mm = results["machine"], results["matmul"]
    lines = [
        f"machine: {m['cpu']}, {m['cores']} cores, jax {m['jax']} ({m['backend']}), {m['date']}",
        f"load average at start {m['load_start']}, at end {m.get('load_end')}; XLA_FLAGS={m.get('xla_flags')!r}",
        f"matmul {mm['size']}^3 f32: {gflops(mm['flops_per_s']):.1f} GFLOP/s (median {mm['median_s'] * 1e3:.1f} ms)",
        "",
        "rollout (Mode.ARGMAX)  episodes  stream ep/s  jit ep/s  scan ep/s  host ep/s  stream/host  jit/host"
        "  compile s (jit, stream)  scan GFLOP/s  %matmul  same traj (jit, stream)",
    ]
    for k in sorted(results["rollout"], key=int):
        r = results["rollout"][k]
        lines.append(
            f"  batch {k:>4}           {r['episodes']:5d}  {r['jit_stream']['episodes_per_s']:11.2f}"
            f"  {r['jit']['episodes_per_s']:8.2f}   {r['jit_scan']['episodes_per_s']:8.2f}"
            f"   {r['host']['episodes_per_s']:8.2f}  {r['speedup_stream_over_host']:11.2f}"
            f"  {r['speedup_jit_over_host']:8.2f}  {r['compile']['total_s']:8.1f}, {r['compile_stream']['total_s']:5.1f}"
            f"          {gflops(r['flops_per_s_scan']):10.2f}  {100 * r['flops_per_s_scan'] / mm['flops_per_s']:6.1f}%"
            f"  {100 * r['agreement']['same_trajectory']:5.1f}%, {100 * r['agreement_stream']['same_trajectory']:5.1f}%")
    for k in sorted(results["rollout"], key=int):
        w = results["rollout"][k]["work"]
        lines.append(
            f"  batch {k:>4} work (mean over batches): decisions {w['decisions_needed_by_batch']:.1f}/"
            f"{w['decisions_computed']:.0f} needed, route updates {w['route_updates_needed_by_batch']:.1f}/"
            f"{w['route_updates_computed']:.0f} needed by the batch "
            f"({w['route_updates_needed_per_episode']:.2f} per episode); {w['mean_decisions']:.2f} decisions and "
            f"{w['mean_route_hops']:.2f} hops per decision on average")
    st, it = results["train"]["step"], results["train"]["iteration"]
    lines += [
        "",
        f"train step batch {st['batch']}: {st['median_s']:.3f} s, compile {st['compile']['total_s']:.1f} s, "
        f"{gflops(st['flops']['total']):.1f} GFLOP -> {gflops(st['flops_per_s']):.2f} GFLOP/s "
        f"({100 * st['flops_per_s'] / mm['flops_per_s']:.1f}% of matmul), "
        f"compiled memory {st['memory']['total'] / 2 ** 30:.2f} GiB",
    ]
    if "forward" in results["train"]:
        fw = results["train"]["forward"]
        lines.append(f"  of which forward (rollout SAMPLE + loss): {fw['median_s']:.3f} s, "
                     f"compile {fw['compile']['total_s']:.1f} s, {gflops(fw['flops']['total']):.1f} GFLOP")
    lines += [
        f"full training iteration batch {it['batch']}: {it['median_s']:.3f} s "
        f"(compile {it['compile']['total_s']:.1f} s); the original PyTorch code's {ORIGINAL_ITERATION_S} s on "
        f"this host class is {ORIGINAL_ITERATION_S / it['median_s']:.2f}x that",
    ]
    if "real_work" in st:
        rw = st["real_work"]
        lines.append(f"  real work: {100 * rw['active_decisions']:.1f}% of the scanned decisions belong to running "
                     f"episodes, {100 * rw.get('real_node_slots_scanned', rw['real_node_slots']):.1f}% of the "
                     f"planner's node slots hold their real nodes ({100 * rw['real_node_slots']:.1f}% at full capacity)")
    pr = results.get("presets")
    if pr:
        lines += ["", "presets (train steps alternated in one process)   median s   compile s   batch   real slots"]
        for name, r in pr["rows"].items():
            rw = r.get("real_work")
            slots = (f"{100 * rw['real_node_slots_scanned']:5.1f}% ({100 * rw['real_node_slots']:.1f}% at full capacity)"
                     if rw else "")
            lines.append(f"  {name:<46} {r['median_s']:8.3f}   {r['compile']['total_s']:8.1f}   {r['batch']:5d}   {slots}")
        lines.append(f"  EGP / local: {pr['egp_over_local']:.2f}x")
    bd = results["breakdown"]
    if bd:
        lines += ["", f"breakdown (batch {bd['batch']}, jit + vmap, capacity N, E = {tuple(bd['capacity'])}, "
                      f"{bd['num_route_updates']} route updates)   ms    compile s   GFLOP/s"]
        for name, p in bd["pieces"].items():
            lines.append(f"  {name:<40} {p['median_s'] * 1e3:9.2f}   {p['compile_s']:8.1f}   "
                         f"{gflops(p['flops_per_s']):7.2f}")
    sc = results["scaling"]
    lines += ["", f"scaling (planner fwd+bwd, batch {sc['batch']}, E = 2N)   N      ms     MiB   t/t(N0)"]
    for mode in ("proxy", "full_graph"):
        for r in sc[mode]:
            lines.append(f"  {mode:<42} {r['nodes']:5d} {r['median_s'] * 1e3:8.1f} "
                         f"{r['memory']['total'] / 2 ** 20:7.1f}   {r['time_ratio_to_smallest']:6.2f}")
    if sc["proxy"] and "parts" in sc["proxy"][0]:
        lines.append("  proxy planner's parts (share of op time x median ms; op time / at N0):  GNN_L  GNN_P  rest")
        for r in sc["proxy"]:
            est, ratio = r["parts"]["est_ms"], r["parts"]["op_ratio_to_smallest"]
            lines.append(f"    N = {r['nodes']:5d}   " + "  ".join(
                f"{k} {est[k]:7.1f} ms ({ratio[k]:4.2f}x)" for k in ("GNN_L", "GNN_P", "rest")))
    lines += ["", "targets"]
    for name, t in results["targets"].items():
        value = t["value"]
        if isinstance(value, dict):
            shown = ", ".join(f"{k} {v:.3g}" for k, v in value.items())
        else:
            shown = ", ".join(f"{x:.3g}" for x in value) if isinstance(value, list) else f"{value:.3g}"
        mark = "info" if t["holds"] is None else ("ok" if t["holds"] else "MISS")
        lines.append(f"  [{mark}] {name}: {shown}")
    return "\n".join(lines)


def plot_scaling(scaling: dict, path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_t, ax_m) = plt.subplots(1, 2, figsize=(10, 4))
    for mode, style, color in (("proxy", "o-", "C0"), ("full_graph", "s--", "C3")):
        rows = scaling[mode]
        if not rows:
            continue
        n = [r["nodes"] for r in rows]
        ax_t.plot(n, [r["median_s"] * 1e3 for r in rows], style, color=color, label=mode)
        ax_m.plot(n, [r["memory"]["total"] / 2 ** 20 for r in rows], style, color=color, label=mode)
        if all("parts" in r for r in rows):
            for part, part_style, part_color in (("GNN_L", "v:", "C1"), ("GNN_P", "^:", "C2")):
                ax_t.plot(n, [r["parts"]["est_ms"][part] for r in rows], part_style, color=part_color,
                          label=f"{mode}: its {part} (share of op time)")
    for ax, label in ((ax_t, "forward + backward (ms)"), (ax_m, "compiled memory (MiB)")):
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("graph capacity N (E = 2N)")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.suptitle(f"EGP planner scaling, batch {scaling['batch']}")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _jsonable(value):
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    return value


def run(settings: BenchSettings, out_dir: pathlib.Path, data_dir: pathlib.Path,
        sections: Sequence[str] = ("rollout", "train", "breakdown", "scaling", "presets"), resume: bool = False) -> dict:
    """Runs the benchmark and writes `results.json` and `scaling.png` into `out_dir` (not jittable).

    Each finished section is saved to `<out_dir>/results.partial.json`; with `resume`, the
    sections found there (from a run with the same settings) are kept instead of re-measured.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    partial_path = out_dir / PARTIAL_FILE
    t0 = time.perf_counter()
    results: dict[str, Any] = {"machine": machine_info()}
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
    _tick()
    results["flop_counting"] = check_flop_counting()
    bench = setup(settings, data_dir)
    _tick()
    print(f"[bench] setup done at {time.perf_counter() - t0:.0f} s", flush=True)
    results["settings"]["capacity"] = bench.cfg.rollout.capacity(bench.dataset.sim_params.max_degree)
    results["settings"]["candidate_input_size"] = bench.dataset.sim_params.feature_size + simulator.ANGLE_FEATURE_SIZE
    measure = {"rollout": measure_rollout, "train": measure_train, "breakdown": measure_breakdown,
               "scaling": measure_scaling, "presets": lambda _: measure_presets(settings)}
    for name in ("rollout", "train", "breakdown", "scaling", "presets"):
        if name in done:
            results[name] = done[name]
            continue
        results[name] = _jsonable(measure[name](bench)) if name in sections else {}
        partial["sections"][name] = results[name]
        partial_path.write_text(json.dumps(partial))
        print(f"[bench] {name} done at {time.perf_counter() - t0:.0f} s", flush=True)
    results["machine"]["load_end"] = os.getloadavg()
    results["machine"]["bench_wall_s"] = time.perf_counter() - t0
    results["targets"] = targets(results) if {"rollout", "train", "scaling"} <= set(sections) else {}
    results = _jsonable(results)
    (out_dir / "results.json").write_text(json.dumps(results, indent=2, sort_keys=True))
    partial_path.unlink(missing_ok=True)
    if results["scaling"]:
        plot_scaling(results["scaling"], out_dir / "scaling.png")
    return results


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="runs/bench", help="output folder (results.json, scaling.png)")
    parser.add_argument("--quick", action="store_true", help="tiny sizes, one repetition (tests the harness)")
    parser.add_argument("--data", default=str(DEFAULT_DATA), help="the real R2R data folder (connectivity/, R2R/)")
    parser.add_argument("--sections", default="rollout,train,breakdown,scaling,presets",
                        help="comma-separated subset of rollout,train,breakdown,scaling,presets")
    parser.add_argument("--hang-timeout", type=float, default=300.0,
                        help="seconds without a finished measurement before restarting (XLA hangs)")
    parser.add_argument("--resume", action="store_true", help=f"reuse the finished sections in <out>/{PARTIAL_FILE}")
    parser.add_argument("--presets", default=None, metavar="EGP,LOCAL",
                        help="the two presets whose train steps the presets section alternates (default synth,synth_local)")
    parser.add_argument("--attempt", type=int, default=1, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    global _WATCHDOG
    raw = list(sys.argv[1:] if argv is None else argv)
    # Restarting re-runs this module: only when it is the program (not when called from a test).
    restart = [a for a in raw if a not in ("--resume",)] if argv is None else None
    if restart is not None and "--attempt" in restart:
        i = restart.index("--attempt")
        del restart[i : i + 2]
    _WATCHDOG = Watchdog(args.hang_timeout, restart, args.attempt)
    settings = quick_settings() if args.quick else full_settings()
    if args.quick:  # the quick presets' data goes with the quick results, not into the repository
        settings = dataclasses.replace(settings, preset_data_dir=str(pathlib.Path(args.out) / "synth_small"))
    if args.presets is not None:
        pair = tuple(name for name in args.presets.split(",") if name)
        if len(pair) != 2:
            parser.error(f"--presets takes two presets (EGP,LOCAL), got {args.presets!r}")
        for name in pair:
            configs.get(name)  # an unknown name fails here, listing the valid ones
        settings = dataclasses.replace(settings, preset_pair=pair)
    sections = tuple(s for s in args.sections.split(",") if s)
    try:
        results = run(settings, pathlib.Path(args.out), pathlib.Path(args.data), sections, resume=args.resume)
    finally:
        _WATCHDOG.stop()
        _WATCHDOG = None
    print(format_table(results) if {"rollout", "train", "scaling"} <= set(sections) else json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    single_threaded_eigen()
    raise SystemExit(main())
