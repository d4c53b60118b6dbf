"""Rewards of the hover tasks (SPEC §5). Every reward is in [0, 1] per step."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def distance_reward(pos: jax.Array, target: jax.Array) -> jax.Array:
    """r = max(0, 1 − ‖p* − p‖ / 1 m): the normalized return reads as 1 − mean distance to the target."""
    return jnp.maximum(0.0, 1.0 - jnp.linalg.norm(target - pos))


def takeoff_reward(pos: jax.Array, target: jax.Array) -> jax.Array:
    """gym-pybullet-drones HoverAviary: r = max(0, 2 − ‖p* − p‖⁴) / 2."""
    return jnp.maximum(0.0, 2.0 - jnp.sum((target - pos) ** 2) ** 2) / 2.0


REWARDS = {"distance": distance_reward, "takeoff": takeoff_reward}
