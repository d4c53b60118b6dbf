"""The per-env history ring buffer that REFORMA's adaptation module ρ reads (paper §III-C, eq. 5).

Entry j is h_j = (s_j, ā_{j−1}, a^p_{j−1}) [HIST_DIM = 24]: the observation (s_j, ā_{j−1}) plus the protagonist's
own undisturbed action a^p_{j−1}. The env writes h_t at index t mod H whenever it produces an observation (reset:
t = 0, with zero actions), so an episode reset costs nothing: `window` masks entries older than the episode.
H = 0 (every method but REFORMA) gives a [0, 24] buffer and no work. Memory: H · 24 · 4 bytes per env.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

STATE_DIM, ACT_DIM = 16, 4
HIST_DIM = STATE_DIM + 2 * ACT_DIM


def entry(obs: jax.Array, last_ap: jax.Array) -> jax.Array:
    """h_t = (s_t, ā_{t−1}, a^p_{t−1}) [..., 24] from obs_t = (s_t, ā_{t−1}) and a^p_{t−1}."""
    return jnp.concatenate([obs, last_ap], axis=-1)


def write(history: jax.Array, t: jax.Array, h: jax.Array) -> jax.Array:
    """Write h_t [24] into the ring buffer [H, 24] at index t mod H (no-op when H = 0)."""
    H = history.shape[0]
    if H == 0:
        return history
    return jax.lax.dynamic_update_slice(history, h[None].astype(history.dtype), (t % H, jnp.int32(0)))


def window(history: jax.Array, t: jax.Array) -> jax.Array:
    """The last H entries oldest first [H, 24], zeros before the episode start (t = the episode's step count).

    A valid entry is never all zeros (its quaternion has unit norm), so zero rows mark padding."""
    H = history.shape[-2]
    pos = jnp.arange(H)
    ordered = history[(t + 1 + pos) % H]
    return jnp.where((H - 1 - pos <= t)[:, None], ordered, 0.0)


def bytes_per_env(history_len: int) -> int:
    """Memory of one env's ring buffer (float32)."""
    return history_len * HIST_DIM * 4
