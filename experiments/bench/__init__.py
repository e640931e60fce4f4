"""The project's experiments: the benchmark (`bench`) and the results tables (`results`)."""

__all__ = [
    "capacity", "flops", "graphs", "harness", "host_loop", "performance_doc", "plots", "profile",
    "remat", "report", "run", "sections", "trace", "workload",
]
