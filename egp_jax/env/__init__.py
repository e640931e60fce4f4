"""The navigation world and its data: scans and their graphs (`world`), the pure simulator
(`simulator`, `trajectory`), R2R/R4R episodes and their tokenizer, image features, datasets,
R4R construction, statistics and the embedded benchmark's generator (`synth`).
"""

__all__ = [
    "dataset", "episodes", "features", "r4r", "simulator", "stats", "synth", "tokenizer", "trajectory",
    "world",
]
