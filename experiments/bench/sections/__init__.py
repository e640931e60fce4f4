"""The benchmark's measurements, a module each; each `measure_<section>` returns its section of
`results.json` (README.md beside the package says what every number means):

* `matmul`: FLOP/s of a large jitted float32 matmul, the roofline's reference;
* `rollout`: the jitted evaluation rollout (three ways) against the host loop, per batch size;
* `train`: the train step, its forward half, and a full training iteration;
* `breakdown`: the phases of one decision (and two gradients) timed alone under jit + vmap;
* `scaling`: planner forward + backward time and memory against graph capacity;
* `presets`: the train steps of an EGP preset and its local baseline, alternated;

and `work`, what the train and presets sections share: a sampled rollout's real work.
"""

__all__ = ["breakdown", "matmul", "presets", "rollout", "scaling", "train", "work"]
