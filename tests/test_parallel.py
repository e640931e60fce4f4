"""Data parallelism: mesh helpers, and one train step on 8 (host) devices equals the 1-device step."""
import dataclasses
import os
import pathlib
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from egp_jax import presets
from egp_jax.env import synth
from egp_jax import parallel
from egp_jax.training import train
from egp_jax.training import state as state_lib

REPO = pathlib.Path(__file__).resolve().parents[1]


def test_resolve_num_devices():
    n = jax.device_count()
    assert parallel.resolve_num_devices(0) == n
    assert parallel.resolve_num_devices(n) == n
    with pytest.raises(ValueError, match="only"):
        parallel.resolve_num_devices(n + 1)
    with pytest.raises(ValueError, match=">= 0"):
        parallel.resolve_num_devices(-1)


def test_mesh_and_placements():
    mesh = parallel.make_mesh(1)
    assert mesh.axis_names == (parallel.DATA_AXIS,) and mesh.devices.size == 1
    tree = {"a": jnp.arange(6.0).reshape(2, 3), "b": jnp.zeros((2,), jnp.int32)}
    sharded = parallel.shard_batch(tree, mesh)
    assert sharded["a"].sharding == parallel.batch_sharding(mesh)
    replicated = parallel.replicate(tree, mesh)
    assert replicated["b"].sharding.is_fully_replicated
    np.testing.assert_array_equal(sharded["a"], tree["a"])


def tiny(data_dir):
    cfg = presets.get("tiny")
    return dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, data_dir=str(data_dir)), batch_size=8)


def one_step(cfg, dataset, mesh):
    """(initial state, state after one step, metrics) of the tiny model on the first batch."""
    state = state_lib.fresh_train_state(cfg, dataset, mesh)
    step = state_lib.make_train_step(state_lib.make_agent(cfg), cfg.rollout, cfg.optim, mesh)
    batch = dataset.splits["train"].batch(np.arange(cfg.batch_size))
    new, metrics = step(state, parallel.replicate(dataset.sim_params, mesh), parallel.shard_batch(batch, mesh))
    return state, new, metrics


# The 8-device side runs in a subprocess (the device count is fixed at start-up); the 1-device
# side runs here, sharing its compile with the other tests of the session.
DRIVER = textwrap.dedent("""
    import sys
    import jax, numpy as np, optax
    from egp_jax import parallel
    from egp_jax.training import train
    from egp_jax.training import state as state_lib
    from tests.test_parallel import one_step, tiny

    from egp_jax import xla_setup
    xla_setup.enable_default_compilation_cache()  # the session's folder, inherited (tests/conftest.py)
    assert jax.device_count() == 8, jax.devices()
    cfg = tiny(sys.argv[1])
    dataset = train.prepare_dataset(cfg, progress=False)
    cfg = state_lib.effective_config(cfg, dataset)
    mesh = parallel.make_mesh(0)
    state, new, metrics = one_step(cfg, dataset, mesh)
    leaves = jax.tree.leaves(new.params)
    try:
        parallel.check_batch_size(12, mesh)
        error = ""
    except ValueError as err:
        error = str(err)
    mu = jax.tree.leaves(optax.tree.get(new.opt_state, "mu"))
    np.savez(
        sys.argv[2],
        *[np.asarray(x) for x in jax.tree.leaves(state.params)], *[np.asarray(x) for x in leaves],
        *[np.asarray(x) for x in mu],
        loss=np.asarray(metrics.loss), grad_norm=np.asarray(metrics.grad_norm),
        devices=np.array(sorted({len(x.sharding.device_set) for x in leaves})),
        replicated=np.array(all(x.sharding.is_fully_replicated for x in leaves)), error=np.array(error),
    )
""")


@pytest.fixture(scope="module")
def steps(tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("data") / "synth_small"
    synth.generate(data_dir, size="small", progress=False)
    out = tmp_path_factory.mktemp("eight") / "eight.npz"
    # The parent's XLA flags (the suite's compile settings, conftest.py) plus the device count.
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=8".strip()
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu",
               PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen([sys.executable, "-c", DRIVER, str(data_dir), str(out)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    cfg = tiny(data_dir)
    dataset = train.prepare_dataset(cfg, progress=False)
    cfg = state_lib.effective_config(cfg, dataset)
    state, new, metrics = one_step(cfg, dataset, parallel.make_mesh(1))
    _, stderr = proc.communicate(timeout=500)
    assert proc.returncode == 0, stderr[-3000:]
    eight = dict(np.load(out))
    n = len(jax.tree.leaves(state.params))
    one = {
        "init": [np.asarray(x) for x in jax.tree.leaves(state.params)],
        "params": [np.asarray(x) for x in jax.tree.leaves(new.params)],
        "mu": [np.asarray(x) for x in jax.tree.leaves(optax.tree.get(new.opt_state, "mu"))],
        "loss": float(metrics.loss), "grad_norm": float(metrics.grad_norm), "optim": cfg.optim,
    }
    eight["init"] = [eight[f"arr_{i}"] for i in range(n)]
    eight["params"] = [eight[f"arr_{i}"] for i in range(n, 2 * n)]
    eight["mu"] = [eight[f"arr_{i}"] for i in range(2 * n, 3 * n)]
    return one, eight


ADAM_B1, ADAM_EPS = 0.9, 1e-8  # optax.adam's defaults, which `state_lib.make_optimizer` keeps


def clipped_gradient(mu: list[np.ndarray]) -> list[np.ndarray]:
    """The (clipped) gradient of a first step, from the first moment Adam kept: mu = (1 - b1) g."""
    return [m.astype(np.float64) / (1 - ADAM_B1) for m in mu]


def adam_first_step(init: np.ndarray, g: np.ndarray, optim) -> np.ndarray:
    """The parameters after Adam's first step, by hand in float64: bias-corrected moments g and
    g ** 2, so the step is -lr * g / (|g| + eps) per entry (AdamW adds -lr * wd * init)."""
    return init - optim.learning_rate * (g / (np.abs(g) + ADAM_EPS) + optim.weight_decay * init)


def test_eight_device_step_equals_one_device_step(steps):
    """The loss and the (clipped) gradient, read from Adam's first moment, agree to float
    rounding, and each side's parameters are Adam's first step from that gradient, clipped to
    the global norm `grad_clip_norm`, computed here by hand. Adam's first update is
    lr * g / (|g| + eps) per entry: where g is near zero, a rounding difference between the two
    sides' gradients moves that entry by up to 2 lr, so the two sides' parameters are compared
    exactly only where the gradient is clearly non-zero (each against its own hand-computed step
    everywhere)."""
    one, eight = steps
    assert eight["devices"].tolist() == [8] and bool(eight["replicated"])
    assert_same_first_step(one, eight)


def assert_same_first_step(one: dict, other: dict) -> None:
    """One-device step `one` against `other` (another placement of the same step): the loss and
    the clipped gradient (Adam's first moment) to float rounding, each side's parameters Adam's
    first step from its own gradient, and the two sides' parameters where the gradient is
    clearly non-zero (see `test_eight_device_step_equals_one_device_step`)."""
    for a, b in zip(one["init"], other["init"]):
        np.testing.assert_array_equal(a, b)
    assert float(other["loss"]) == pytest.approx(one["loss"], rel=1e-5)
    assert float(other["grad_norm"]) == pytest.approx(one["grad_norm"], rel=1e-5)
    scale = max(float(np.max(np.abs(m))) for m in one["mu"])
    for a, b in zip(one["mu"], other["mu"]):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5 * scale)
    optim = one["optim"]
    assert optim.grad_clip_norm > 0
    for side in (one, other):
        grads = clipped_gradient(side["mu"])
        # Clipping by the global norm: the gradient Adam saw has norm min(|raw gradient|, clip)
        # (the raw norm was 1.25 here on 2026-12-21, so the clip of 1.0 acts).
        norm = float(np.sqrt(sum(np.sum(g ** 2) for g in grads)))
        assert norm == pytest.approx(min(float(side["grad_norm"]), optim.grad_clip_norm), rel=1e-5)
        for p, init, g in zip(side["params"], side["init"], grads):
            # float32 parameters: their rounding, and optax's float32 arithmetic (its bias
            # correction 1 - 0.999 is 1.3e-5 off in float32: 7e-6 of a step).
            np.testing.assert_allclose(p, adam_first_step(init, g, optim), rtol=2e-7,
                                       atol=2e-5 * optim.learning_rate)
    for p1, p_other, m in zip(one["params"], other["params"], one["mu"]):
        clear = np.abs(m) > 1e-3 * scale
        np.testing.assert_allclose(p_other[clear], p1[clear], rtol=0, atol=1e-6)
    # The update moved the parameters, so the comparison above is not of two copies of init.
    moved = max(float(np.max(np.abs(p - i))) for p, i in zip(one["params"], one["init"]))
    assert moved > 1e-4


def test_batch_that_does_not_split_is_refused(steps):
    assert "batch_size=12 is not divisible by the 8" in str(steps[1]["error"])
