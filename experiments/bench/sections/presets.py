"""The `presets` section: the train steps of an EGP preset and its local baseline, each on its
own data as `egp train --config NAME` runs it, alternated in one process. Not jittable.
"""
from __future__ import annotations

from typing import Any

from egp_jax import config as config_lib
from egp_jax import presets
from experiments import steps
from experiments.bench.harness import compile_timed, repeat
from experiments.bench.sections.work import first_step_key, real_work, sampler
from experiments.bench.workload import BenchSettings

__all__ = ["measure_presets", "preset_step"]


def preset_step(name: str, data_dir: str | None = None) -> steps.TrainStep:
    """Preset `name` on its own data (or `data_dir`; synth data is generated when missing),
    features and batch size, untrained, on the default device (`steps.build_train_step`): its
    config, world tables, train state, jitted train step and the batch of each training step."""
    # A preset that needs image features is timed on seeded random ones of its feature size.
    needs = presets.get(name).data.features == config_lib.REQUIRED_FEATURES
    return steps.build_train_step(presets.resolve(name, ["data.features=synthetic"] if needs else [], data_dir=data_dir))


def measure_presets(settings: BenchSettings) -> dict[str, Any]:
    """The train steps of an EGP preset and its local baseline (`settings.preset_pair`, by
    default `make train`'s `synth` and `synth_local`) on their own data, alternated in one
    process: median step time of each, their ratio, and their compile times."""
    timers, work = {}, {}
    for name in settings.preset_pair:
        p = preset_step(name, settings.preset_data_dir)
        cfg, batch = p.cfg, p.batch
        holder = {"state": p.state, "step": 0}
        compiled, compile_time = compile_timed(p.step_fn, holder["state"], p.sim_params, batch(0))

        def call(compiled=compiled, holder=holder, batch=batch, sim_params=p.sim_params):
            holder["state"], metrics = compiled(holder["state"], sim_params, batch(holder["step"]))
            holder["step"] += 1
            return metrics

        timers[name] = (call, compile_time, cfg.batch_size)
        # The first step's rollout, for the real-work fractions.
        rolled = sampler(p.agent, cfg.rollout, p.sim_params)(p.state.params, batch(0), first_step_key(p.state))
        work[name] = real_work(cfg.rollout, p.sim_params.max_degree, rolled)
    timed = repeat({name: call for name, (call, _, _) in timers.items()}, settings)
    egp, local = settings.preset_pair
    return {
        "rows": {name: {**timed[name], "compile": compile_time, "batch": b, "real_work": work[name]}
                 for name, (_, compile_time, b) in timers.items()},
        "egp_over_local": timed[egp]["median_s"] / timed[local]["median_s"],
    }
