"""Training: the jitted train step and loop, run folders, orbax checkpoints, data-parallel
sharding, several processes (hosts), TensorBoard event files.
"""
