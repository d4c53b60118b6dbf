"""reforma_jax: REFORMA (robust RL for quadrotors with an adaptive adversary herd) on MuJoCo MJX."""

__version__ = "0.1.0"
