"""The whole paper as a plan of resumable units (`python -m reforma_jax.reproduce`; the settings per preset are
`reforma_jax.protocol`): `context` (the unit of work and what units share), `estimates` (`--dry-run`'s model of
device time), `units` (training runs, evaluation conditions, convergence curves and the budgets they set), `plan`,
`writers` (the tables, figures and report), `execute`."""
