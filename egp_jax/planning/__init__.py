"""The evolving graph and the planner: the padded graph and its updates (`graph`), typed
message passing (`gnn`), proxy pooling and planning (`planner`), masked softmax (`masking`).
"""

__all__ = ["gnn", "graph", "masking", "planner"]
