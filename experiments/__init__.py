"""The project's experiments: the benchmark (`bench`) and the results tables (`results`)."""

__all__ = ["bench", "compose_planner", "results", "steps"]
