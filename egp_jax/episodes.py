"""Navigation episodes: the R2R/R4R JSON reader and the padded `EpisodeBatch` pytree.

(The reader half of this module is being written; the `EpisodeBatch` contract below is fixed.)
"""
from __future__ import annotations

import jax
from flax import struct


@struct.dataclass
class EpisodeBatch:
    """One episode (unbatched; a batch carries a leading [B] axis on every field).

    P = max reference-path length, L = max instruction tokens. Viewpoints are local indices
    of `scan` in the World (see egp_jax.world).
    """

    scan: jax.Array  # [] int32 scan index in the World
    start: jax.Array  # [] int32 start viewpoint
    heading: jax.Array  # [] float32 start heading, radians (0 = +y, clockwise)
    goal: jax.Array  # [] int32 last viewpoint of the reference path (= start without one)
    path: jax.Array  # [P] int32 reference path, padded with its last viewpoint
    path_mask: jax.Array  # [P] bool
    tokens: jax.Array  # [L] int32 instruction token ids (0 = <PAD>)
    token_mask: jax.Array  # [L] bool
    index: jax.Array  # [] int32 row in the EpisodeSet (maps back to instr_id)
    has_reference: jax.Array  # [] bool False for test-split entries (start viewpoint only)
