"""The static settings of a rollout: what it computes (`RolloutConfig`: decisions, graph
capacity, top-K expansion, routes, supervision) and, apart, how it is computed
(`ExecutionConfig`: early exit, grouped capacity, batch compaction, rematerialisation), which
changes its cost and never its outputs. Run-level rules (what a resumed run may change, what a
result's fingerprint leaves out) read the split from here (`egp_jax.config.RUN_SETTINGS`).
"""
from __future__ import annotations

import dataclasses

from egp_jax.agent.networks import PolicyKind
from egp_jax.agent.supervision import Supervision
from egp_jax.planning import graph as graph_lib

__all__ = ["ExecutionConfig", "RolloutConfig"]


@dataclasses.dataclass(frozen=True)
class ExecutionConfig:
    """How a rollout is computed, never what: each setting gives the same actions, outputs and
    gradients (tested), at another cost in time or memory. A run may change these when it is
    resumed, and a result record's fingerprint leaves them out (`egp_jax.config.RUN_SETTINGS`).

    `early_exit` skips work no episode of the batch needs, with the same outputs. Greedy
    (`Mode.ARGMAX`) rollouts run the decisions and each jump's decoder updates as
    `lax.while_loop`s that stop once no episode needs another one. Sampled (training) rollouts
    must scan their decisions (reverse mode needs a fixed trip count) but run each decision's
    route updates in batch-level rounds, only as many as the batch needs, with a hand-written
    VJP (`_batch_route_updates`). Off, every slot is scanned. (Within a decision, the known
    routes and the nDTW target always stop after the longest route: integer work that no
    gradient passes through.)

    `capacity_chunks` > 1 scans a sampled rollout's decisions in that many groups, each with the
    graph in only as many slots as it can fill by then (`decision_chunks`): the early decisions'
    planner, routes and supervision run on a fraction of the slots. The outputs are padded back
    to `capacity` and equal the single-group rollout's (tested); each group compiles its own
    decision body.

    `compaction` runs training's rollout compacted: at each boundary of those groups where the
    batch has fewer episodes still running, they are gathered into fewer rows and the later
    groups run on those only, in one of a few compiled variants chosen from recent steps; a step
    whose running episodes do not fit runs again wider (`egp_jax.training.state.
    CompactingTrainStep`, `rollout.Compaction`). The same steps, outputs and gradients (tested):
    an execution setting, as `capacity_chunks`.

    `remat_decisions` rematerialises each sampled decision in the backward pass
    (`jax.checkpoint`): reverse mode then keeps a decision's inputs only, not its intermediates,
    and recomputes it, trading step time for memory where memory bounds the batch (a GPU);
    experiments/bench/README.md has the measured trade.
    """

    early_exit: bool = True
    remat_decisions: bool = False
    capacity_chunks: int = 1
    compaction: bool = False


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    """Static sizes and switches of a rollout.

    `max_nodes`/`max_edges` default to `graph.default_capacity(max_decisions, D, top_k)` for
    the world's largest degree D (`capacity`), which no episode can overflow; `max_route_hops`
    bounds a graph jump's hops (a route runs through visited nodes only, so `max_decisions + 1` hops always suffice: intermediates are distinct
    visited nodes). Along a jump the decoder is updated on every intermediate hop
    (`update_along_route`, as the paper) or, with `max_route_updates = u`, on the last u of them:
    a speed knob, since under vmap each possible update is computed for every episode.

    `max_jump_hops` (None: any) restricts the actions to nodes at most that many hops away on
    the known graph, plus STOP: 1 takes graph jumps away from a trained EGP agent at test time
    (a diagnostic of what its jumps are worth); training leaves it None.

    `ranker_loss` weighs a second cross-entropy, on the base agent's local logits, for an EGP
    agent: those logits rank the candidates of top-K expansion (`grow_graph`), and the planner's
    loss never reaches them. The target is the local baseline's: the same `supervision` rule,
    restricted to the current viewpoint's candidates and STOP (`ranker_record`). None (the
    default) trains the ranking exactly when it decides something, i.e. when `top_k` is below the
    world's largest degree (weight 1.0; 0.0 otherwise: with every candidate kept the ranking
    changes nothing). The local agent's loss already is this one; it never adds the term.

    `execution` holds how the rollout is computed (`ExecutionConfig`): settings that change
    its cost, never its outputs.
    """

    max_decisions: int = 10
    top_k: int = 16
    max_nodes: int | None = None
    max_edges: int | None = None
    max_route_hops: int | None = None
    update_along_route: bool = True
    max_route_updates: int | None = None
    supervision: Supervision = Supervision.GRAPH_NDTW
    max_jump_hops: int | None = None
    ranker_loss: float | None = None
    execution: ExecutionConfig = ExecutionConfig()

    def executed(self, **changes) -> "RolloutConfig":
        """This config with its `execution` settings changed (`ExecutionConfig` fields)."""
        return dataclasses.replace(self, execution=dataclasses.replace(self.execution, **changes))

    def ranker_weight(self, policy: PolicyKind, max_degree: int) -> float:
        """The weight of the top-K ranker's loss for `policy` in a world of degree `max_degree`
        (see `ranker_loss`); 0.0: the rollout records no `RankerRecord`."""
        if policy is not PolicyKind.EGP:
            return 0.0
        if self.ranker_loss is not None:
            if not self.ranker_loss >= 0.0:
                raise ValueError(f"rollout.ranker_loss must be >= 0 (or null: automatic), got {self.ranker_loss}")
            return float(self.ranker_loss)
        return 1.0 if self.top_k < max_degree else 0.0

    def decision_chunks(self, max_degree: int) -> list[tuple[int, int, int, int]]:
        """The sampled rollout's decisions in `execution.capacity_chunks` groups, each scanned with the
        graph in as many slots as it can fill by the group's last decision
        (`graph.capacity_at`): `[(first, end, max_nodes, max_edges)]`, earlier groups longer.
        One group is the whole rollout at `capacity`."""
        full = self.capacity(max_degree)
        count = max(1, min(self.execution.capacity_chunks, self.max_decisions))
        if count == 1:
            return [(0, self.max_decisions, *full)]
        sizes = [self.max_decisions // count + (i < self.max_decisions % count) for i in range(count)]
        out, first = [], 0
        for size in sizes:
            end = first + size
            nodes, edges = graph_lib.capacity_at(end - 1, max_degree, self.top_k)
            out.append((first, end, min(nodes, full[0]), min(edges, full[1])))
            first = end
        return out

    def capacity(self, max_degree: int) -> tuple[int, int]:
        """(max_nodes, max_edges) of the agent's graph in a world of largest degree
        `max_degree` (`SimParams.max_degree`: 13 on R2R, giving 134 and 266 at 10 decisions)."""
        nodes, edges = graph_lib.default_capacity(self.max_decisions, max_degree, self.top_k)
        return (self.max_nodes or nodes, self.max_edges or edges)

    @property
    def route_hops(self) -> int:
        return self.max_route_hops or self.max_decisions + 1

    @property
    def num_route_updates(self) -> int:
        """Decoder updates per graph jump: every intermediate hop, unless capped or turned off."""
        if not self.update_along_route:
            return 0
        full = self.route_hops - 1
        return full if self.max_route_updates is None else min(self.max_route_updates, full)

    @property
    def max_trajectory_len(self) -> int:
        return 1 + self.max_decisions * self.route_hops
