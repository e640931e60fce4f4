"""Named run configurations: presets and the paper's Table 3 ablations as `replace` variants.

`get(name)` returns a preset; an unknown name raises and lists the valid ones. Presets:

* `tiny`: a few-second run for the tests (small dims, 4 decisions).
* `synth`: the embedded default (`make train`): the generated houses, sized to train in under
  20 minutes on a 2-core CPU (smaller dims than the paper; see README for the measured run).
* `r2r`: the original code's R2R hyper-parameters (hidden 512, planner 256, 3 channels, 6
  proxies, pooling dim 32, 3 message-passing steps, 10 decisions, batch 28, lr 1e-4) on the real
  graphs; it needs its image features named (`data.features`: a ResNet TSV, .npz or .h5 file,
  or `synthetic` / `none` said explicitly) and refuses to run until they are.
* `r4r`: as `r2r` with 20 decisions on the R4R files.
* `r2r_cpu`, `r4r_cpu` (and their `_local` baselines): the synth widths on the real graphs and
  instructions without image features, sized for the 2-core CPU (the real-data result tables);
  `r2r_cpu_mp0_channels1`, `r2r_cpu_channels1`, `r2r_cpu_sup_shortest`: the paper's planning and
  supervision ablations on them.
* ablations of the synth preset (and of `r2r`): `synth_local` (the base agent alone),
  `synth_mp0` (no message passing), `synth_mp0_channels1`, `synth_channels1`,
  `synth_graphdim_x3` (1 channel, planning dimension x3), `synth_topk3` / `4` / `5` / `10`, `synth_sup_shortest`,
  `synth_sup_furthest`, `synth_full_graph`, `synth_pool_proxies` (pooling softmax over proxies),
  `synth_no_route_updates`, `synth_no_vision`.
"""
from __future__ import annotations

from dataclasses import replace
from typing import Sequence

from egp_jax import config as config_lib

from egp_jax.agent.networks import AgentConfig, PolicyKind
from egp_jax.agent.rollout_config import ExecutionConfig, RolloutConfig
from egp_jax.agent.supervision import Supervision
from egp_jax.config import REQUIRED_FEATURES, Config, DataConfig, OptimConfig
from egp_jax.planning.planner import PlannerConfig, PoolNorm

__all__ = [
    "PRESETS", "R2R", "R2R_AGENT", "R2R_CPU", "R2R_CPU_ABLATIONS", "R4R", "R4R_CPU", "SYNTH", "SYNTH_AGENT", "TINY",
    "get", "names", "resolve",
]

R2R_AGENT = AgentConfig(
    embed_dim=256, hidden_dim=512, visual_dim=512, node_dim=256,
    planner=PlannerConfig(num_proxies=6, pool_dim=32, plan_dim=256, pool_steps=3, plan_steps=3, num_channels=3),
)

R2R = Config(
    name="r2r",
    # Image features must be named (`--set data.features=PATH`, or `synthetic` / `none` said
    # explicitly): training and evaluation refuse the preset until then (`Config.validate`).
    # `feature_size` is for `synthetic` (ResNet-152's 2048).
    data=DataConfig(data_dir="../shared/data", features=REQUIRED_FEATURES, feature_size=2048),
    agent=R2R_AGENT,
    rollout=RolloutConfig(max_decisions=10, top_k=16, supervision=Supervision.GRAPH_NDTW),
    optim=OptimConfig(learning_rate=1e-4),
    batch_size=28,  # the original code's batch size
    num_iterations=60_000,
    eval_every=1000,
    checkpoint_every=1000,
)

# R4R checkpoints are chosen by nDTW: its long, winding references are scored by how faithfully
# they are followed (a short cut to the goal has high SPL and low nDTW).
R4R = replace(
    R2R, name="r4r", data=replace(R2R.data, dataset="R4R"), rollout=replace(R2R.rollout, max_decisions=20),
    select_metric="ndtw",
)

# The embedded default is sized for a 2-core CPU (`make train` in under 20 minutes): every
# mechanism of the paper is on (graph-augmented supervision, multi-channel proxy
# planning, graph jumps with decoder updates), with smaller widths and fewer channels/steps than
# the r2r preset. The ablations below vary this preset one flag at a time.
SYNTH_AGENT = AgentConfig(
    embed_dim=64, hidden_dim=128, visual_dim=128, node_dim=64,
    planner=PlannerConfig(num_proxies=6, pool_dim=16, plan_dim=64, pool_steps=2, plan_steps=2, num_channels=2),
)

SYNTH = Config(
    name="synth",
    data=DataConfig(data_dir="data/synth", features="auto"),
    agent=SYNTH_AGENT,
    # Decisions in 3 groups of growing graph capacity: 1.3x per step for 2.6x the compile.
    rollout=RolloutConfig(max_decisions=10, top_k=16, execution=ExecutionConfig(capacity_chunks=3)),
    optim=OptimConfig(learning_rate=1e-3, grad_clip_norm=1.0),
    batch_size=16,
    eval_batch_size=128,
    num_iterations=800,
    eval_every=200,
    log_every=20,
    checkpoint_every=100,
)

# CPU-sized runs on the real data (the result tables of README "Results"): the synth preset's
# widths, optimisation and schedule on the 90 real Matterport3D graphs, the real R2R (or R4R)
# instructions and vocabulary, and no image features (angle features only), so a run fits the
# 2-core machine. They differ from `r2r` / `r4r` in the network widths (hidden 128 instead of
# 512, planner 64 instead of 256, 2 channels and 2 message-passing steps instead of 3), the
# batch (16 instead of 28), the learning rate (1e-3 instead of 1e-4) and the missing vision.
R2R_CPU = replace(
    SYNTH,
    name="r2r_cpu",
    data=DataConfig(data_dir="../shared/data", features="none"),
    eval_every=500,
    checkpoint_every=500,
    num_iterations=4000,
    log_every=50,
)

# R4R from real R2R (`egp r4r` into `data/r4r/R4R/`, the real graphs and vocabulary beside it),
# 20 decisions as the original code's R4R setting. The graph is held in 128 node / 256 edge
# slots instead of the never-overflowing bound (254 / 506, which assumes degree 13 everywhere):
# `python -m experiments.bench.capacity --config r4r_cpu` measured at most 100 nodes and 166
# edges for an explorer that visits, every decision, the frontier node revealing the most new
# nodes (700 starts over the scans; mean degree 4.1). An overflow is flagged and counted. Both
# agents' train steps are about 1.3x faster than at the bound (measured 2026-12-17).
R4R_CPU = replace(
    R2R_CPU,
    name="r4r_cpu",
    data=DataConfig(data_dir="data/r4r", connectivity_dir="../shared/data/connectivity",
                    vocab="../shared/data/vocab/train_vocab.txt", dataset="R4R", features="none"),
    rollout=replace(R2R_CPU.rollout, max_decisions=20, max_nodes=128, max_edges=256),
    select_metric="ndtw",
)

TINY = Config(
    name="tiny",
    data=DataConfig(data_dir="data/synth_small", features="auto", max_eval_episodes=16),
    agent=AgentConfig(
        embed_dim=16, hidden_dim=32, visual_dim=32, node_dim=16,
        planner=PlannerConfig(num_proxies=3, pool_dim=8, plan_dim=16, pool_steps=1, plan_steps=1, num_channels=2),
    ),
    rollout=RolloutConfig(max_decisions=4, top_k=16),
    optim=OptimConfig(learning_rate=3e-3),
    batch_size=8,
    eval_batch_size=16,
    num_iterations=20,
    eval_every=10,
    log_every=5,
    checkpoint_every=5,
    max_checkpoints=2,
)


def _planner(config: Config, **changes) -> Config:
    return replace(config, agent=replace(config.agent, planner=replace(config.agent.planner, **changes)))


def _ablations(base: Config) -> dict[str, Config]:
    p = base.agent.planner
    n = base.name
    return {
        f"{n}_local": replace(base, name=f"{n}_local", agent=replace(base.agent, policy=PolicyKind.LOCAL)),
        f"{n}_mp0": replace(_planner(base, pool_steps=0, plan_steps=0), name=f"{n}_mp0"),
        f"{n}_mp0_channels1": replace(_planner(base, pool_steps=0, plan_steps=0, num_channels=1),
                                      name=f"{n}_mp0_channels1"),
        f"{n}_channels1": replace(_planner(base, num_channels=1), name=f"{n}_channels1"),
        f"{n}_pool_proxies": replace(_planner(base, pool_norm=PoolNorm.PROXIES), name=f"{n}_pool_proxies"),
        # The paper's control for the channels' extra parameters: ONE channel with three times the
        # planning dimension (768 against 256 at 3 channels), not the default channels widened.
        f"{n}_graphdim_x3": replace(_planner(base, plan_dim=3 * p.plan_dim, num_channels=1), name=f"{n}_graphdim_x3"),
        f"{n}_full_graph": replace(_planner(base, full_graph=True), name=f"{n}_full_graph"),
        # Top-K below the degree: the local logits that rank candidates are trained (weight 1,
        # what `ranker_loss=None` picks there too; explicit, so that these runs' fingerprints
        # differ from the runs recorded before the ranker had a loss).
        **{f"{n}_topk{k}": replace(base, name=f"{n}_topk{k}", rollout=replace(base.rollout, top_k=k, ranker_loss=1.0))
           for k in (3, 4, 5, 10)},
        # The top-K rows' auxiliary loss alone: every candidate kept (K = 16), the local logits
        # trained all the same; it tells the ranker's loss apart from the smaller action space.
        f"{n}_ranker_loss": replace(base, name=f"{n}_ranker_loss", rollout=replace(base.rollout, ranker_loss=1.0)),
        f"{n}_sup_shortest": replace(
            base, name=f"{n}_sup_shortest", rollout=replace(base.rollout, supervision=Supervision.SHORTEST)
        ),
        f"{n}_sup_furthest": replace(
            base, name=f"{n}_sup_furthest", rollout=replace(base.rollout, supervision=Supervision.GRAPH_FURTHEST)
        ),
        f"{n}_no_route_updates": replace(
            base, name=f"{n}_no_route_updates", rollout=replace(base.rollout, update_along_route=False)
        ),
        f"{n}_no_vision": replace(base, name=f"{n}_no_vision", data=replace(base.data, features="none")),
    }


def _local(base: Config) -> dict[str, Config]:
    return {f"{base.name}_local": _ablations(base)[f"{base.name}_local"]}


# The paper's planning and supervision rows of Table 3 on the real-data runs (the r2r_novision
# table): no message passing on one channel, message passing on one channel, shortest-path
# supervision.
R2R_CPU_ABLATIONS = ("mp0_channels1", "channels1", "sup_shortest")


def _some(base: Config, kinds: tuple[str, ...]) -> dict[str, Config]:
    every = _ablations(base)
    return {f"{base.name}_{k}": every[f"{base.name}_{k}"] for k in kinds}


PRESETS: dict[str, Config] = {
    "tiny": TINY, "synth": SYNTH, "r2r": R2R, "r4r": R4R, "r2r_cpu": R2R_CPU, "r4r_cpu": R4R_CPU,
    **_ablations(SYNTH), **_ablations(R2R), **_local(R2R_CPU), **_some(R2R_CPU, R2R_CPU_ABLATIONS),
    **_local(R4R_CPU), **_local(TINY),
}


def get(name: str) -> Config:
    """The preset called `name`. Raises ValueError listing the valid names."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown config {name!r}; valid: {', '.join(sorted(PRESETS))}") from None


def names() -> list[str]:
    return sorted(PRESETS)


def resolve(name: str, overrides: Sequence[str] = (), *, data_dir: str | None = None, seed: int | None = None,
            iterations: int | None = None, devices: int | None = None) -> Config:
    """A run's config, the one way it is built: preset `name`, then the `field.path=value`
    `overrides` in order, then the data folder, seed, iteration count and devices where given;
    validated (`Config.validate`).

    Raises:
      ValueError: an unknown preset (listing the valid ones); `ConfigError` (a ValueError): an
        unknown field or a value of the wrong type or out of range, naming the field.
    """
    sets = list(overrides)
    for field, value in (("data.data_dir", data_dir), ("seed", seed), ("num_iterations", iterations),
                         ("devices", devices)):
        if value is not None:
            sets.append(f"{field}={value}")
    return config_lib.override(get(name), sets)

