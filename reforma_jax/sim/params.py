"""CF2X constants, the per-env drone parameter pytree, and domain randomization (paper Table I, SPEC §2, §4).

Everything a single env may fly differently lives in `DroneParams` (one scalar per field per env, batched by
vmap). Everything shared by every drone (motor constants, controller gains) is a module constant: changing a
`DroneParams` value never recompiles anything.
"""

from __future__ import annotations

import dataclasses
import math

import flax.struct
import jax
import jax.numpy as jnp

# --- CF2X facts (gym-pybullet-drones assets/cf2x.urdf, SPEC §2) -----------------------------------------
MASS0 = 0.027  # kg
ARM0 = 0.0397  # m; lever arm about x and y is ARM / sqrt(2)
IXX0 = 1.4e-5  # kg m^2 (= Iyy)
IZZ0 = 2.17e-5  # kg m^2
KF = 3.16e-10  # N / RPM^2
KM = 7.94e-12  # N m / RPM^2
GRAVITY = 9.8  # m/s^2 (gym-pybullet-drones uses 9.8, not 9.81)
THRUST2WEIGHT = 2.25
MAX_SPEED_KMH0 = 30.0
HOVER_RPM = math.sqrt(MASS0 * GRAVITY / (4 * KF))  # 14468.429...
MAX_RPM = math.sqrt(THRUST2WEIGHT * MASS0 * GRAVITY / (4 * KF))  # 21702.64...


def speed_limit(max_speed_kmh: jax.Array | float) -> jax.Array | float:
    """gym-pybullet-drones `ActionType.VEL` speed limit: 3 % of the max speed, in m/s (30 km/h → 0.25 m/s)."""
    return 0.03 * max_speed_kmh / 3.6


@flax.struct.dataclass
class DroneParams:
    """Physical parameters of one drone (scalars; a leading batch axis when batched)."""

    mass: jax.Array  # kg
    arm: jax.Array  # m, centre-to-motor distance
    ixx: jax.Array  # kg m^2, Ixx = Iyy
    izz: jax.Array  # kg m^2
    max_speed_kmh: jax.Array  # km/h, sets the VEL speed limit
    drag: jax.Array  # 1/s, world-frame drag F = -drag * mass * v


def nominal_params() -> DroneParams:
    """The nominal CF2X, no drag."""
    f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return DroneParams(f(MASS0), f(ARM0), f(IXX0), f(IZZ0), f(MAX_SPEED_KMH0), f(0.0))


# --- Table I ranges -----------------------------------------------------------------------------------------
# (lo, hi, log-uniform?) per DroneParams field. The inertias span 2+ decades, so they are drawn log-uniformly.
PARAM_NAMES = ("mass", "arm", "ixx", "izz", "max_speed_kmh", "drag")


@dataclasses.dataclass(frozen=True)
class Ranges:
    """Domain-randomization ranges (paper Table I). Configuration, validated on construction."""

    mass: tuple[float, float] = (0.020, 0.060)  # kg, uniform
    arm: tuple[float, float] = (0.025, 0.075)  # m, uniform
    ixx: tuple[float, float] = (1.40e-5, 3.22e-3)  # kg m^2, log-uniform (Ixx = Iyy)
    izz: tuple[float, float] = (2.17e-5, 9.77e-4)  # kg m^2, log-uniform
    max_speed_kmh: tuple[float, float] = (10.0, 30.0)  # km/h, uniform
    drag: tuple[float, float] = (0.0, 0.64)  # 1/s, uniform

    LOG_UNIFORM = ("ixx", "izz")

    def __post_init__(self):
        for name in PARAM_NAMES:
            rng = getattr(self, name)
            if not (isinstance(rng, (tuple, list)) and len(rng) == 2):
                raise ValueError(f"randomization range '{name}' must be a pair (min, max), got {rng!r}")
            lo, hi = (float(v) for v in rng)
            if math.isnan(lo) or math.isnan(hi) or math.isinf(lo) or math.isinf(hi):
                raise ValueError(f"randomization range '{name}' has a non-finite bound: ({lo}, {hi})")
            if lo < 0 or hi < 0:
                raise ValueError(f"randomization range '{name}' has a negative bound: ({lo}, {hi})")
            if lo > hi:
                raise ValueError(f"randomization range '{name}' has min > max: ({lo}, {hi})")
            if name in ("mass", "arm", "ixx", "izz", "max_speed_kmh") and lo == 0:
                raise ValueError(f"randomization range '{name}' must be strictly positive: ({lo}, {hi})")
            object.__setattr__(self, name, (lo, hi))

    @classmethod
    def nominal(cls) -> Ranges:
        """Degenerate ranges: every draw is the nominal CF2X (no drag)."""
        return cls(mass=(MASS0, MASS0), arm=(ARM0, ARM0), ixx=(IXX0, IXX0), izz=(IZZ0, IZZ0),
                   max_speed_kmh=(MAX_SPEED_KMH0, MAX_SPEED_KMH0), drag=(0.0, 0.0))


def _to_unit(name: str, x: jax.Array, ranges: Ranges) -> jax.Array:
    """Map a parameter to [0, 1] within its range (in log space for log-uniform ones); 0.5 if degenerate."""
    lo, hi = getattr(ranges, name)
    if name in Ranges.LOG_UNIFORM:
        x, lo, hi = jnp.log(x), math.log(lo), math.log(hi)
    return jnp.where(hi > lo, (x - lo) / max(hi - lo, 1e-30), 0.5)


def _from_unit(name: str, u: jax.Array, ranges: Ranges) -> jax.Array:
    lo, hi = getattr(ranges, name)
    if name in Ranges.LOG_UNIFORM:
        return jnp.exp(math.log(lo) + u * (math.log(hi) - math.log(lo)))
    return lo + u * (hi - lo)


def sample_params(key: jax.Array, ranges: Ranges) -> DroneParams:
    """Draw one drone from `ranges` (uniform, log-uniform for the inertias); vmap the key for a batch."""
    u = jax.random.uniform(key, (len(PARAM_NAMES),), jnp.float32)
    return DroneParams(**{n: _from_unit(n, u[i], ranges).astype(jnp.float32) for i, n in enumerate(PARAM_NAMES)})


def privileged_vector(params: DroneParams, alpha: jax.Array, ranges: Ranges, alpha_max: float) -> jax.Array:
    """e_t of the paper: the randomized parameters normalized to [-1, 1] by their ranges, then α. Shape [..., 7]."""
    e = [2.0 * _to_unit(n, getattr(params, n), ranges) - 1.0 for n in PARAM_NAMES]
    a = 2.0 * alpha / alpha_max - 1.0 if alpha_max > 0 else jnp.zeros_like(alpha)
    return jnp.stack([*e, a], axis=-1).astype(jnp.float32)


PRIV_DIM = len(PARAM_NAMES) + 1
