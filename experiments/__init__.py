"""Scripts reproducing the paper's evaluation in the simulated benchmark (see ``experiments/README.md``)."""
