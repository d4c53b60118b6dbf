"""What happens to the protagonist's action before it is flown: evaluation disturbances and NR-MDP mixing.

Order (SPEC §6): a^p → evaluation disturbance (noise / random on one axis) → NR-MDP mixing (paper eq. 2)
ā = (1 − α) a^p + α a^a → VEL map → controller. The executed ā is what the policy observes next step.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

NONE, NOISE, RANDOM = 0, 1, 2
KINDS = {"none": NONE, "noise": NOISE, "random": RANDOM}
AXES = {"x": 0, "y": 1, "z": 2}
NOISE_STD = 0.5  # SPEC §6: a^p[i] + N(0, 0.5²); fixed, not tuned to the paper's numbers


@flax.struct.dataclass
class Disturbance:
    """An evaluation disturbance as data (changing it does not recompile): kind, axis index, noise std."""

    kind: jax.Array  # int: NONE | NOISE | RANDOM
    axis: jax.Array  # int: 0, 1, 2 (x, y, z entry of the action)
    std: jax.Array  # float: noise standard deviation

    @classmethod
    def make(cls, kind: str = "none", axis: str | int = "x", std: float = NOISE_STD) -> Disturbance:
        """E.g. `Disturbance.make("noise", "x")`. Unknown names are a ValueError listing the valid ones."""
        if kind not in KINDS:
            raise ValueError(f"unknown disturbance kind {kind!r}; valid: {', '.join(KINDS)}")
        if isinstance(axis, str):
            if axis.lower() not in AXES:
                raise ValueError(f"unknown disturbance axis {axis!r}; valid: x, y, z")
            axis = AXES[axis.lower()]
        if axis not in (0, 1, 2):
            raise ValueError(f"disturbance axis must be 0, 1 or 2, got {axis}")
        if not std >= 0:
            raise ValueError(f"noise std must be >= 0, got {std}")
        return cls(jnp.int32(KINDS[kind]), jnp.int32(axis), jnp.float32(std))

    @classmethod
    def parse(cls, name: str) -> Disturbance:
        """'none', 'noiseX', 'randomZ', ... (the paper's condition names)."""
        n = name.lower()
        if n == "none":
            return cls.make("none")
        for kind in ("noise", "random"):
            if n.startswith(kind) and n[len(kind):] in AXES:
                return cls.make(kind, n[len(kind):])
        raise ValueError(f"unknown disturbance {name!r}; valid: none, noiseX/Y/Z, randomX/Y/Z")


def disturb(action: jax.Array, dist: Disturbance, key: jax.Array) -> jax.Array:
    """Apply an evaluation disturbance to the entry `dist.axis` of a^p [4]; other entries are untouched."""
    k1, k2 = jax.random.split(key)
    onehot = jnp.arange(action.shape[-1]) == dist.axis
    noisy = action + onehot * dist.std * jax.random.normal(k1, action.shape)
    rand = jnp.where(onehot, jax.random.uniform(k2, action.shape, minval=-1.0, maxval=1.0), action)
    return jnp.where(dist.kind == NOISE, noisy, jnp.where(dist.kind == RANDOM, rand, action))


def nr_mdp_mix(a_p: jax.Array, a_adv: jax.Array, alpha: jax.Array) -> jax.Array:
    """Paper eq. 2 (NR-MDP): ā = (1 − α) a^p + α a^a."""
    return (1.0 - alpha) * a_p + alpha * a_adv
