"""`python -m egp_jax <command>`: the same CLI as the `egp` console script."""
import sys

from egp_jax.cli import main

sys.exit(main())
