"""egp_jax: the Evolving Graphical Planner (Deng et al., NeurIPS 2020) in JAX/Flax."""
