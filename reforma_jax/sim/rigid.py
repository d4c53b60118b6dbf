"""The drone's free body integrated in closed form, with MuJoCo's semantics for a free joint (SPEC §12).

The MJCF's drone is one contact-free free body whose centre of mass sits at the body origin, stepped by
MuJoCo's semi-implicit Euler (`integrator="Euler"`, `eulerdamp` off). Its mass matrix in free-joint coordinates is
then diag(m·I₃, J), so `mjx.step`'s kinematic tree, composite inertia, factorization and RNE reduce to the five
lines of `substep`. The state is MuJoCo's own: `qpos` = (pos, quat w-x-y-z), `qvel` = (linear velocity in the
world frame, angular velocity in the body frame), so `mjx.Data` / `MjData` are built from it in one line each
(`sim.quadrotor.mjx_data`, `render`). `physics="mjx"` keeps `mjx.step` as the reference (tests/test_rigid.py).
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from reforma_jax.sim import params as P

# NumPy, not jnp: importing the package must not start JAX's backend (`jax.distributed.initialize()` comes first).
GRAVITY = np.array([0.0, 0.0, -P.GRAVITY], np.float32)  # the MJCF's <option gravity>
_IDENTITY = (1.0, 0.0, 0.0, 0.0)


@flax.struct.dataclass
class BodyState:
    """The free body, in MuJoCo's free-joint coordinates (one drone; a leading axis when batched)."""

    pos: jax.Array  # [3] world
    quat: jax.Array  # [4] w, x, y, z (body → world)
    vel: jax.Array  # [3] linear velocity, world frame (qvel[0:3])
    ang_vel: jax.Array  # [3] angular velocity, BODY frame (qvel[3:6])

    @property
    def qpos(self) -> jax.Array:
        return jnp.concatenate([self.pos, self.quat], axis=-1)

    @property
    def qvel(self) -> jax.Array:
        return jnp.concatenate([self.vel, self.ang_vel], axis=-1)


def at_rest(pos: jax.Array, quat: jax.Array | None = None) -> BodyState:
    """The body at rest at `pos` (identity attitude unless `quat` is given)."""
    pos = jnp.asarray(pos, jnp.float32)
    quat = jnp.asarray(_IDENTITY if quat is None else quat, jnp.float32)
    z = jnp.zeros(3, jnp.float32)
    return BodyState(pos=pos, quat=quat, vel=z, ang_vel=z)


def from_q(qpos: jax.Array, qvel: jax.Array) -> BodyState:
    """The body of a free joint's qpos [7] and qvel [6] (as `mjx.Data` / `MjData` hold them)."""
    return BodyState(pos=qpos[..., :3], quat=qpos[..., 3:7], vel=qvel[..., :3], ang_vel=qvel[..., 3:6])


def quat_mul(u: jax.Array, v: jax.Array) -> jax.Array:
    """u ⊗ v for quaternions (w, x, y, z)."""
    return jnp.stack([
        u[0] * v[0] - u[1] * v[1] - u[2] * v[2] - u[3] * v[3],
        u[0] * v[1] + u[1] * v[0] + u[2] * v[3] - u[3] * v[2],
        u[0] * v[2] - u[1] * v[3] + u[2] * v[0] + u[3] * v[1],
        u[0] * v[3] + u[1] * v[2] - u[2] * v[1] + u[3] * v[0],
    ])


def _normalize(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    # MJX's normalize_with_norm: a zero vector stays zero (its axis is never used: the angle is 0 too). The norm is
    # never taken at 0 (double where), so its gradient stays finite at rest.
    sq = jnp.sum(x * x)
    n = jnp.where(sq > 0.0, jnp.sqrt(jnp.where(sq > 0.0, sq, 1.0)), 0.0)
    return x / (n + 1e-6 * (n == 0.0)), n


def quat_integrate(q: jax.Array, omega_b: jax.Array, h: float) -> jax.Array:
    """q ⊗ exp(h ω / 2), normalized: a body-frame rate multiplies on the right (mju_quatIntegrate)."""
    axis, norm = _normalize(omega_b)
    half = 0.5 * h * norm
    q = quat_mul(q, jnp.concatenate([jnp.cos(half)[None], axis * jnp.sin(half)]))
    return _normalize(q)[0]


def substep(body: BodyState, R: jax.Array, f_b: jax.Array, tau_b: jax.Array, params: P.DroneParams,
            h: float) -> BodyState:
    """One physics step of length h under the body-frame rotor wrench (f_b, τ_b) and world-frame drag.

    `R` is the body's rotation (body → world) at the start of the step, which the caller has already computed for
    the controller. Velocities first, then the pose with the new velocities (semi-implicit, as mj_Euler).
    """
    J = jnp.stack([params.ixx, params.ixx, params.izz])
    force = R @ f_b - params.drag * params.mass * body.vel
    vel = body.vel + h * (force / params.mass + GRAVITY)
    w = body.ang_vel
    ang_vel = w + h * (tau_b - jnp.cross(w, J * w)) / J
    return BodyState(pos=body.pos + h * vel, quat=quat_integrate(body.quat, ang_vel, h), vel=vel, ang_vel=ang_vel)
