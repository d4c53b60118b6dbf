"""Training, by the paper's Fig. 1: phase 1, the base policy training of the protagonist, μ and the adversary herd
(`phase1`); phase 2, the adaptation module ρ (`phase2`); and the host side that compiles, runs, checkpoints and
exports them (`driver`). `python -m reforma_jax.train` is the command."""
