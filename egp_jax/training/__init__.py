"""Training: the jitted train step and loop, run folders, orbax checkpoints and data-parallel
sharding.
"""
