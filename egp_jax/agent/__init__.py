"""The agent: its networks (`networks`: encoder, co-grounding decoder, node embedders, planner),
imitation targets (`supervision`) and the rollout that drives the simulator and the graph.
"""

__all__ = ["networks", "rollout", "rollout_config", "step", "supervision"]
