"""Training: the jitted train step and loop, run folders, orbax checkpoints, data-parallel
sharding, several processes (hosts), TensorBoard event files.
"""

__all__ = [
    "checkpoint", "distributed", "run_evaluation", "runs", "state", "tensorboard", "train",
]
