"""Two processes on this machine training one run (jax.distributed over gloo, one CPU device each):
one step equals the one-process step, and a two-process run killed after a checkpoint and resumed
ends where an uninterrupted two-process run ends."""
import os
import pathlib
import signal
import socket
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from egp_jax import config as config_lib
from egp_jax import presets
from egp_jax.env import synth
from egp_jax import parallel
from egp_jax.training import checkpoint, distributed, runs, tensorboard, train
from egp_jax.training import state as state_lib
from tests.test_parallel import assert_same_first_step, one_step, tiny
from tests.test_tensorboard import assert_board_is_the_log
from tests.test_train import leaves_equal

REPO = pathlib.Path(__file__).resolve().parents[1]
STEPS = 6
# The run of the kill-and-resume test, as `egp train` flags: evaluations at 3 and 6 (a best
# checkpoint), the latest checkpoints at 2, 4, 6.
RUN_FLAGS = [
    "--config", "tiny", "--iterations", str(STEPS),
    "--set", "eval_every=3", "--set", "log_every=2", "--set", "checkpoint_every=2", "--set", "max_checkpoints=2",
    "--set", "eval_batch_size=8", "--set", "data.max_eval_episodes=6",
]
LAUNCH_TIMEOUT = 480  # seconds for a launch of two processes (start-up, compiles, the runs)
KILL_AT = "save:checkpoints:2"  # EGP_FAULT_AT: SIGKILL after orbax committed step 4, before its record

# Process `pid` of two: joins the other, takes one train step of the tiny model on the first
# batch feeding only its own rows and saves what it saw and computed; then, through the command
# line (already joined, so without --distributed), trains the uninterrupted run, and, unless
# `killed` is "-", the run that is killed (EGP_FAULT_AT set from here on: each process SIGKILLs
# itself in its second save of the latest checkpoints). One launch, so that the compiles serve
# all three.
STEP_DRIVER = textwrap.dedent("""
    import os, sys
    import numpy as np
    from egp_jax import fileio
    from egp_jax.training import distributed
    pid, port, data_dir, out, whole, killed, kill_at = sys.argv[1:8]
    pid = int(pid)
    distributed.initialize(f"127.0.0.1:{port}", 2, pid)  # before anything touches a device

    import jax, optax
    from egp_jax import cli, xla_setup
    from egp_jax import parallel
    from egp_jax.training import train
    from egp_jax.training import state as state_lib
    from tests.test_distributed import step_config
    xla_setup.enable_default_compilation_cache()  # the session's folder, inherited (tests/conftest.py)
    assert (jax.process_count(), jax.device_count(), jax.local_device_count()) == (2, 2, 1), jax.devices()
    dataset = train.prepare_dataset(step_config(data_dir), progress=False)
    cfg = step_config(data_dir, dataset)
    mesh = parallel.make_mesh(0)
    state = state_lib.fresh_train_state(cfg, dataset, mesh)
    step = state_lib.make_train_step(state_lib.make_agent(cfg), cfg.rollout, cfg.optim, mesh)
    rows = parallel.process_rows(cfg.batch_size, mesh)
    own = dataset.splits["train"].batch(np.arange(cfg.batch_size)[rows])  # this process's rows only
    batch = parallel.shard_process_batch(own, mesh, cfg.batch_size)
    new, metrics = step(state, parallel.replicate(dataset.sim_params, mesh), batch)
    leaves = jax.tree.leaves(new.params)
    mu = jax.tree.leaves(optax.tree.get(new.opt_state, "mu"))
    np.savez(
        f"{out}.{pid}.npz",
        *[np.asarray(x) for x in jax.tree.leaves(state.params)], *[np.asarray(x) for x in leaves],
        *[np.asarray(x) for x in mu],
        loss=np.asarray(metrics.loss), grad_norm=np.asarray(metrics.grad_norm), rows=np.array([rows.start, rows.stop]),
        fed=np.asarray(own.index), global_index=np.asarray(jax.device_get(batch.index.addressable_data(0))),
        devices=np.array(sorted({len(x.sharding.device_set) for x in leaves})),
        replicated=np.array(all(x.sharding.is_fully_replicated for x in leaves)),
    )
    flags = [*sys.argv[8:], "--data", data_dir, "--devices", "0"]
    print("uninterrupted run:", cli.main(["train", *flags, "--run", whole]), flush=True)
    if killed == "-":
        sys.exit(0)
    os.environ[fileio.FAULT_ENV] = kill_at
    cli.main(["train", *flags, "--run", killed])
    print("the killed run was not killed", flush=True)
""")


def step_config(data_dir, dataset=None) -> config_lib.Config:
    """The tiny model of tests/test_parallel.py (batch 8) as the command line builds it (through
    `config.override`, so that the uninterrupted run after the step reuses its compiled programs)."""
    cfg = config_lib.override(presets.get("tiny"), [f"data.data_dir={data_dir}", "batch_size=8"])
    return cfg if dataset is None else state_lib.effective_config(cfg, dataset)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(argv_of, logs: pathlib.Path, name: str) -> list[subprocess.Popen]:
    """Starts the two processes (`argv_of(pid)` each), their output into `logs/<name>.<pid>.log`."""
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    env.pop("EGP_FAULT_AT", None)
    procs = []
    for pid in range(2):
        with open(logs / f"{name}.{pid}.log", "w") as out:
            procs.append(subprocess.Popen(argv_of(pid), env=env, cwd=REPO, stdout=out, stderr=subprocess.STDOUT))
    return procs


def finish(procs: list[subprocess.Popen], logs: pathlib.Path, name: str) -> list[int]:
    """Waits for both processes and returns their exit codes. A process still running after
    `LAUNCH_TIMEOUT` is killed (both are, by their ids) and the test fails."""
    try:
        for proc in procs:
            proc.wait(timeout=LAUNCH_TIMEOUT)
    except subprocess.TimeoutExpired:
        pytest.fail(f"{name}: the processes did not finish in {LAUNCH_TIMEOUT} s: {tail(logs, name)}")
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGKILL)
                proc.wait()
    return [proc.returncode for proc in procs]


def tail(logs: pathlib.Path, name: str) -> str:
    return "\n".join(f"--- process {pid}:\n" + (logs / f"{name}.{pid}.log").read_text()[-3000:] for pid in range(2))


def cli_argv(pid: int, port: int, data_dir: pathlib.Path, run_dir: pathlib.Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "egp_jax", "train", *RUN_FLAGS, "--data", str(data_dir), "--run", str(run_dir),
            "--distributed", "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(pid),
            *extra]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> pathlib.Path:
    out = tmp_path_factory.mktemp("data") / "synth_small"
    synth.generate(out, seed=0, size="small", progress=False)
    return out


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> pathlib.Path:
    return tmp_path_factory.mktemp("logs")


@pytest.fixture(scope="module")
def two_process(data_dir, logs, tmp_path_factory, request):
    """The driver's launch (the step, the uninterrupted run, and the killed run where the
    kill-and-resume test is selected) and, meanwhile, the one-process step here."""
    runs_dir = tmp_path_factory.mktemp("runs")
    out = tmp_path_factory.mktemp("step") / "step"
    port = free_port()
    kill = any(item.name == test_killed_two_process_run_resumes_to_the_uninterrupted_parameters.__name__
               for item in request.session.items)
    killed = str(runs_dir / "killed") if kill else "-"
    procs = start(lambda pid: [sys.executable, "-c", STEP_DRIVER, str(pid), str(port), str(data_dir), str(out),
                               str(runs_dir / "whole"), killed, KILL_AT, *RUN_FLAGS], logs, "driver")
    cfg = tiny(data_dir)
    dataset = train.prepare_dataset(cfg, progress=False)
    cfg = state_lib.effective_config(cfg, dataset)
    state, new, metrics = one_step(cfg, dataset, parallel.make_mesh(1))
    n = len(jax.tree.leaves(state.params))
    one = {
        "init": [np.asarray(x) for x in jax.tree.leaves(state.params)],
        "params": [np.asarray(x) for x in jax.tree.leaves(new.params)],
        "mu": [np.asarray(x) for x in jax.tree.leaves(optax.tree.get(new.opt_state, "mu"))],
        "loss": float(metrics.loss), "grad_norm": float(metrics.grad_norm), "optim": cfg.optim,
    }
    codes = finish(procs, logs, "driver")
    assert kill or codes == [0, 0], tail(logs, "driver")
    assert [(logs / f"driver.{pid}.log").read_text().count("uninterrupted run: 0") for pid in range(2)] == [1, 1], (
        tail(logs, "driver"))
    sides = []
    for pid in range(2):
        side = dict(np.load(f"{out}.{pid}.npz"))
        side["init"] = [side[f"arr_{i}"] for i in range(n)]
        side["params"] = [side[f"arr_{i}"] for i in range(n, 2 * n)]
        side["mu"] = [side[f"arr_{i}"] for i in range(2 * n, 3 * n)]
        sides.append(side)
    return {"one": one, "sides": sides, "run_dir": runs_dir / "whole", "killed": runs_dir / "killed", "codes": codes,
            "dataset": dataset}


def test_each_process_feeds_its_own_half_of_the_batch(two_process):
    first, second = two_process["sides"]
    assert first["rows"].tolist() == [0, 4] and second["rows"].tolist() == [4, 8]
    assert first["fed"].tolist() == [0, 1, 2, 3] and second["fed"].tolist() == [4, 5, 6, 7]
    # The global batch's shard on each process's device is what that process fed.
    assert first["global_index"].tolist() == [0, 1, 2, 3] and second["global_index"].tolist() == [4, 5, 6, 7]
    for side in (first, second):
        assert side["devices"].tolist() == [2] and bool(side["replicated"])


def test_two_process_step_equals_one_process_step(two_process):
    """As tests/test_parallel.py's eight-device step: the loss and the clipped gradient (from
    Adam's first moment) agree to float rounding, each side's parameters are Adam's first step
    from its gradient, and the two sides' parameters agree where the gradient is clearly
    non-zero. Both processes hold the same (replicated) result."""
    one = two_process["one"]
    first, second = two_process["sides"]
    for a, b in zip([*first["params"], *first["mu"]], [*second["params"], *second["mu"]]):
        np.testing.assert_array_equal(a, b)
    assert_same_first_step(one, first)


def run_config(data_dir: pathlib.Path, dataset) -> config_lib.Config:
    """The run's config as `egp train RUN_FLAGS` builds it."""
    sets = [RUN_FLAGS[i + 1] for i, flag in enumerate(RUN_FLAGS) if flag == "--set"]
    cfg = config_lib.override(presets.get("tiny"), [*sets, f"data.data_dir={data_dir}", f"num_iterations={STEPS}"])
    return state_lib.effective_config(cfg, dataset)


def final_state(run_dir: pathlib.Path, cfg, dataset):
    store = checkpoint.CheckpointStore(run_dir / checkpoint.LATEST_DIR, cfg.max_checkpoints)
    try:
        return store.restore(STEPS, state_lib.fresh_train_state(cfg, dataset, parallel.make_mesh(1))).tree
    finally:
        store.close()


def comparable(run_dir: pathlib.Path) -> list:
    keep = ("loss", "grad_norm", "target_accuracy", "eval")
    return [(e["event"], e["step"], {k: e[k] for k in keep if k in e}) for e in runs.read_events(run_dir)
            if e["event"] not in ("compile", "start")]


def test_the_uninterrupted_run_was_written_once_by_process_zero(two_process, logs):
    run_dir = two_process["run_dir"]
    events = runs.read_events(run_dir)
    keys = [(e["event"], e["step"]) for e in events]
    assert len(keys) == len(set(keys)), "an event logged twice"
    assert [s for kind, s in keys if kind == "train"] == [2, 4, 6]
    assert sorted(checkpoint.checkpoint_steps(run_dir)[checkpoint.LATEST_DIR]) == [4, 6]
    for step in (4, 6):
        assert checkpoint.verify(run_dir / checkpoint.LATEST_DIR / str(step))[0] is None
    assert_board_is_the_log(run_dir)
    assert (run_dir / runs.CURVES_FILE).is_file()
    first, second = ((logs / f"driver.{pid}.log").read_text() for pid in range(2))
    assert "random:val_unseen" in first and "random:val_unseen" not in second  # the final table: process 0's


# Slow (`make test-all`): the resume is a launch of its own, and process 1 compiles every
# program again there (JAX's persistent cache takes entries from process 0 only, whose keys
# differ), about two minutes on the 2-core hosts: more than `make test`'s budget leaves.
@pytest.mark.slow
def test_killed_two_process_run_resumes_to_the_uninterrupted_parameters(two_process, data_dir, logs):
    """Both processes SIGKILL themselves in the save of step 4 (orbax has committed it, its
    integrity record is not written: EGP_FAULT_AT, each process at its own second save);
    resumed with `egp train --distributed ... --resume` in each, both go on from step 2 and end
    with the parameters, the optimiser state and the log of the uninterrupted two-process run."""
    killed = two_process["killed"]
    # Process 1 is killed at its own fault point, or aborted by JAX when process 0 (the
    # coordinator) vanished a moment before it got there.
    assert two_process["codes"][0] == -signal.SIGKILL, tail(logs, "driver")
    assert two_process["codes"][1] in (-signal.SIGKILL, -signal.SIGABRT), tail(logs, "driver")
    assert all("the killed run was not killed" not in (logs / f"driver.{pid}.log").read_text() for pid in range(2))
    assert checkpoint.verify(killed / checkpoint.LATEST_DIR / "2")[0] is None
    assert checkpoint.verify(killed / checkpoint.LATEST_DIR / "4")[0] == (
        f"no {checkpoint.INTEGRITY_FILE} (the save did not finish)")
    assert max(e["step"] for e in runs.read_events(killed)) == 4  # the log ran past the intact checkpoint

    port = free_port()
    codes = finish(start(lambda pid: cli_argv(pid, port, data_dir, killed, "--resume"), logs, "resumed"), logs,
                   "resumed")
    assert codes == [0, 0], tail(logs, "resumed")
    assert "skipping a checkpoint that does not restore" in (logs / "resumed.0.log").read_text()
    dataset = two_process["dataset"]
    cfg = run_config(data_dir, dataset)
    leaves_equal(final_state(killed, cfg, dataset), final_state(two_process["run_dir"], cfg, dataset))
    assert comparable(killed) == comparable(two_process["run_dir"])
    starts = [e for e in runs.read_events(killed) if e["event"] == "start"]
    assert [(e["step"], e["resumed"]) for e in starts] == [(0, False), (2, True)]
    assert_board_is_the_log(killed)
    assert len(tensorboard.event_files(killed / tensorboard.TENSORBOARD_DIR)) == 1


def test_distributed_helpers_are_no_ops_on_one_process():
    assert distributed.process_count() == 1 and distributed.is_primary()
    distributed.barrier("nothing to wait for")
    assert distributed.primary_decides(True) is True and distributed.primary_decides(0) is False
    order = []
    with distributed.primary_first():
        order.append("ran")
    assert order == ["ran"]
    mesh = parallel.make_mesh(1)
    assert not parallel.is_multi_process(mesh) and parallel.local_mesh(mesh) is mesh
    assert parallel.process_rows(8, mesh) == slice(0, 8)
    tree = {"a": jnp.arange(8.0)}
    assert parallel.process_local(tree, mesh) is tree
    np.testing.assert_array_equal(parallel.shard_process_batch(tree, mesh, 8)["a"], tree["a"])
    with pytest.raises(ValueError, match="rows 0:8"):
        parallel.shard_process_batch({"a": jnp.arange(4.0)}, mesh, 8)


def test_host_flags_need_distributed(capsys):
    from egp_jax import cli

    assert cli.main(["train", "--config", "tiny", "--process-id", "1"]) == 2
    assert "--process-id without --distributed" in capsys.readouterr().err
