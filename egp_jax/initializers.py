"""Parameter initialisers shared by the recurrent cells.

Flax's recurrent cells default to an orthogonal recurrent kernel, computed by a QR factorisation
at init. On XLA:CPU (jaxlib 0.10.2) the batched LAPACK QR (`nn.vmap`-ed channels, or several
cells initialised in one jitted `init`) runs `ParallelBatchMap` on the intra-op pool and can wait
on that same pool forever: on a 2-core machine the process hangs with every thread idle. The
original PyTorch code initialises its LSTMs uniformly in [-1/sqrt(H), 1/sqrt(H)], which needs
no factorisation, so that is what the cells use here.
"""
from flax import linen as nn

__all__ = ["TORCH_RNN_INIT"]

# U(-1/sqrt(fan_in), 1/sqrt(fan_in)): variance_scaling's uniform limit is sqrt(3 * scale / fan_in).
TORCH_RNN_INIT = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")
