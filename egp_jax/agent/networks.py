"""The co-grounding base agent (Ma et al. 2019, without the progress monitor) and EGP's embedders.

Everything here is a Flax linen module used through `Agent.apply(..., method=...)` by the
pure-function rollout (`egp_jax.agent.rollout`), so one parameter tree serves both the EGP agent and
the local baseline agent:

* `InstructionEncoder`: word embedding (256) + LSTM (512) over the instruction.
* `CoGroundingDecoder`: one step: textual attention and visual attention over the navigable
  candidates, both driven by the previous hidden state; LSTM cell input
  [text context, visual context, previous action feature]; local logits
  `(W [h_t; text]) . g(candidate)` rank the candidates (top-K expansion) and are the local
  agent's policy, with a learned STOP score.
* `NodeEmbedder`: the two separate networks of the paper: visited nodes from the location's
  observation, frontier nodes from the candidate's view and angle features.
* `EGPPlanner` (egp_jax.planning.planner) plans on the evolving graph with context [h_t; text].
"""
from __future__ import annotations

import dataclasses
import enum
from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import linen as nn
from flax import struct

from egp_jax.env.simulator import ANGLE_FEATURE_SIZE
from egp_jax.initializers import TORCH_RNN_INIT
from egp_jax.planning.masking import LARGE_NEGATIVE, masked_softmax
from egp_jax.planning.planner import EGPPlanner, PlannerConfig


__all__ = [
    "Params", "PolicyKind", "AgentConfig", "DecoderState", "DecoderOutput", "InstructionEncoder",
    "CoGroundingDecoder", "NodeEmbedder", "Agent",
]

# An `Agent`'s variables (`{"params": ...}` as flax's `init` returns them), as every layer passes them.
Params = Any


class PolicyKind(enum.Enum):
    EGP = "egp"  # plan over the evolving graph; any frontier node is an action (graph jump)
    LOCAL = "local"  # the base agent alone: the current viewpoint's candidates and STOP


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    """Sizes of the base agent (defaults: the original code's R2R settings)."""

    vocab_size: int = 991
    embed_dim: int = 256
    hidden_dim: int = 512
    visual_dim: int = 512  # g(candidate feature) size for attention and logits
    node_dim: int = 256  # node embedding size entering the planner
    edge_dim: int = ANGLE_FEATURE_SIZE  # edge features are the direction features
    dropout_rate: float = 0.0
    activation: Callable[[jax.Array], jax.Array] = nn.relu
    planner: PlannerConfig = PlannerConfig()
    policy: PolicyKind = PolicyKind.EGP


@struct.dataclass
class DecoderState:
    """The decoder's recurrent state (unbatched)."""

    h: jax.Array  # [H] float32
    c: jax.Array  # [H] float32
    prev_action: jax.Array  # [F + 128] float32 feature of the last hop taken (zeros at start)


@struct.dataclass
class DecoderOutput:
    h: jax.Array  # [H] float32 new hidden state
    text_context: jax.Array  # [H] float32 attended instruction
    visual_context: jax.Array  # [F + 128] float32 attended candidates
    local_logits: jax.Array  # [D] float32, very negative on padded candidates
    stop_logit: jax.Array  # [] float32 the local agent's STOP score
    text_attention: jax.Array  # [L] float32


class InstructionEncoder(nn.Module):
    """Embeds and encodes an instruction; returns per-token contexts and the decoder's init."""

    config: AgentConfig

    @nn.compact
    def __call__(self, tokens: jax.Array, token_mask: jax.Array):
        """tokens [L] int32, token_mask [L] bool -> (context [L, H], DecoderState)."""
        cfg = self.config
        x = nn.Embed(cfg.vocab_size, cfg.embed_dim, name="embed")(tokens)
        length = jnp.sum(token_mask.astype(jnp.int32))
        rnn = nn.RNN(nn.OptimizedLSTMCell(cfg.hidden_dim, recurrent_kernel_init=TORCH_RNN_INIT), return_carry=True, name="lstm")
        (c_last, h_last), context = rnn(x[None], seq_lengths=length[None])
        context = jnp.where(token_mask[:, None], context[0], 0.0)
        h0 = jnp.tanh(nn.Dense(cfg.hidden_dim, name="init_h")(h_last[0]))
        c0 = nn.Dense(cfg.hidden_dim, name="init_c")(c_last[0])
        return context, h0, c0


class CoGroundingDecoder(nn.Module):
    """One decoder step of the co-grounding agent."""

    config: AgentConfig

    @nn.compact
    def __call__(
        self,
        state: DecoderState,
        context: jax.Array,  # [L, H]
        context_mask: jax.Array,  # [L] bool
        candidate_inputs: jax.Array,  # [D, F + 128] view feature ++ direction feature
        candidate_mask: jax.Array,  # [D] bool
    ) -> tuple[DecoderState, DecoderOutput]:
        cfg = self.config
        act = cfg.activation
        g = nn.Dense(cfg.visual_dim, name="visual_proj")
        cand = act(g(candidate_inputs))  # [D, Dv]

        text_scores = context @ nn.Dense(cfg.hidden_dim, use_bias=False, name="text_query")(state.h)
        text_attn = masked_softmax(text_scores, context_mask)
        text = text_attn @ context  # [H]

        vis_scores = cand @ nn.Dense(cfg.visual_dim, use_bias=False, name="visual_query")(state.h)
        vis_attn = masked_softmax(vis_scores, candidate_mask)
        visual = vis_attn @ candidate_inputs  # [F + 128]

        cell_in = jnp.concatenate([text, visual, state.prev_action])
        (c, h), _ = nn.OptimizedLSTMCell(cfg.hidden_dim, recurrent_kernel_init=TORCH_RNN_INIT, name="cell")((state.c, state.h), cell_in)

        query = jnp.concatenate([h, text])
        logits = cand @ nn.Dense(cfg.visual_dim, use_bias=False, name="action_query")(query)
        logits = jnp.where(candidate_mask, logits, LARGE_NEGATIVE)
        stop_logit = nn.Dense(1, name="stop")(query)[0]
        new_state = DecoderState(h=h, c=c, prev_action=state.prev_action)
        return new_state, DecoderOutput(h, text, visual, logits, stop_logit, text_attn)


class NodeEmbedder(nn.Module):
    """The two node networks: visited locations and frontier candidates."""

    config: AgentConfig

    @nn.compact
    def __call__(self, location_inputs: jax.Array, candidate_inputs: jax.Array):
        """location_inputs [Dl] -> [Dn]; candidate_inputs [D, F + 128] -> [D, Dn]."""
        cfg = self.config
        loc = nn.Dense(cfg.node_dim, name="location")(location_inputs)
        cand = nn.Dense(cfg.node_dim, name="candidate")(candidate_inputs)
        return cfg.activation(loc), cfg.activation(cand)


class Agent(nn.Module):
    """The parameter container for the EGP and local agents (see module docstring).

    Methods are applied one at a time by the rollout: `encode`, `decode`, `embed_nodes`, `plan`.
    `__call__` touches every submodule once so that `init` creates all parameters.
    """

    config: AgentConfig

    def setup(self):
        self.encoder = InstructionEncoder(self.config)
        self.decoder = CoGroundingDecoder(self.config)
        self.embedder = NodeEmbedder(self.config)
        self.planner = EGPPlanner(self.config.planner)

    def encode(self, tokens, token_mask):
        return self.encoder(tokens, token_mask)

    def decode(self, state, context, context_mask, candidate_inputs, candidate_mask):
        return self.decoder(state, context, context_mask, candidate_inputs, candidate_mask)

    def embed_nodes(self, location_inputs, candidate_inputs):
        return self.embedder(location_inputs, candidate_inputs)

    def plan(self, graph, plan_context):
        return self.planner(graph, plan_context)

    def __call__(self, tokens, token_mask, candidate_inputs, candidate_mask, location_inputs, graph):
        context, h0, c0 = self.encode(tokens, token_mask)
        state = DecoderState(h=h0, c=c0, prev_action=jnp.zeros(candidate_inputs.shape[-1:], jnp.float32))
        state, out = self.decode(state, context, token_mask, candidate_inputs, candidate_mask)
        loc, cand = self.embed_nodes(location_inputs, candidate_inputs)
        plan = self.plan(graph, jnp.concatenate([out.h, out.text_context]))
        return out, loc, cand, plan
