"""`python -m experiments.results`: see `experiments.results.cli`."""
from egp_jax.xla_setup import single_threaded_eigen
from experiments.results.cli import main

single_threaded_eigen()
main()
