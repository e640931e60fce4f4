"""Evaluation: jitted metrics, the offline scorer of submission files, reference agents and
the batched evaluation of whole splits.
"""

__all__ = ["evaluate", "metrics", "reference_agents", "scoring"]
