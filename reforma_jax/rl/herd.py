"""The adversary herd of ROLAH (paper eq. 3): m adversaries as one stacked learner, worst-k selection.

The herd is a `ppo.TrainState` whose every leaf has a leading axis m; acting, updating and scoring are vmapped
over that axis (no Python loop over adversaries). Each iteration the current worst-k adversaries (lowest
protagonist return R(θ, φ_i)) attack; after their updates all m are re-scored on common deterministic episodes
and the worst k re-selected (authors' `percent_worst` procedure).
"""

from __future__ import annotations

import math
import re

import jax
import jax.numpy as jnp

from reforma_jax.rl import ppo
from reforma_jax.treeutil import stack


def init_herd(key: jax.Array, m: int, obs_dim: int, priv_dim: int, act_dim: int, cfg: ppo.PPOConfig) -> ppo.TrainState:
    """m fresh adversaries stacked on a leading axis.

    Initialized one by one (one compiled init, called m times), then stacked: a jitted `vmap` of the flax init over
    ≥ 10 learners was seen to deadlock XLA:CPU (jax 0.10.2, 2 cores), and initialization runs once.
    """
    members = [ppo.init_train_state_jit(k, obs_dim, priv_dim, act_dim, cfg) for k in jax.random.split(key, m)]
    return stack(members)


def worst_k(scores: jax.Array, k: int) -> jax.Array:
    """Indices [k] of the k lowest protagonist returns in `scores` [m] (ties: lower index first)."""
    return jnp.argsort(scores, stable=True)[:k]


def gather(herd: ppo.TrainState, idx: jax.Array) -> ppo.TrainState:
    """The adversaries `idx` [k] as a stacked [k] learner."""
    return jax.tree.map(lambda x: x[idx], herd)


def scatter(herd: ppo.TrainState, idx: jax.Array, sub: ppo.TrainState) -> ppo.TrainState:
    """Write the updated adversaries `sub` [k] back into the herd at `idx` (indices are distinct)."""
    return jax.tree.map(lambda x, y: x.at[idx].set(y), herd, sub)


def parse_worst_k(value: int | str, m: int) -> int:
    """--worst-k: an integer or a percentage of the herd ('30%' of 10 → 3; rounded, at least 1)."""
    if isinstance(value, str):
        text = value.strip()
        match = re.fullmatch(r"(\d+(?:\.\d+)?)\s*%", text)
        if match:
            return max(1, int(math.floor(float(match.group(1)) / 100.0 * m + 0.5)))
        if not re.fullmatch(r"-?\d+", text):
            raise ValueError(f"worst-k must be an integer or a percentage like '30%', got {value!r}")
        value = int(text)
    return int(value)
