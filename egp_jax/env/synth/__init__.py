"""The embedded benchmark: procedurally generated buildings, paths and instructions.

The real Matterport3D / R2R data cannot be shipped, so egp_jax generates its own navigation
benchmark in exactly the real file formats (connectivity JSON, R2R JSON, features npz / TSV), and
the same readers serve both. `generate(out_dir, seed=..., size=...)` writes a data directory;
see `egp_jax.env.synth.dataset` for the layout and the modules below for how each part is made:

  dataset       the splits and the files (`generate`, `SIZES`)
  houses        floor plans, viewpoints, the navigation graph
  objects       object types, their frequencies by room type, placement
  features      the 36 view features per viewpoint, decided by geometry
  paths         shortest paths between sampled endpoints
  instructions  the instruction grammar
"""
from egp_jax.env.synth.dataset import GENERATOR_VERSION, SIZES, SizePreset, generate, size_preset

__all__ = ["GENERATOR_VERSION", "SIZES", "SizePreset", "generate", "size_preset"]
