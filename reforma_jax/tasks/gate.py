"""The fly-through-gate task's geometry and failure test (SPEC §5), read from the MJCF.

The gate is the body "gate" of `assets/quadrotor.xml`: the site "gate_opening" is the opening (its y half
size is half the frame thickness), every box geom of the body is frame. The drone counts as a sphere of radius
arm + 0.023 m (arm plus propeller). Failure: crossing the gate plane with the centre outside the opening, or
the sphere touching any frame box.
"""

from __future__ import annotations

import functools

import flax.struct
import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from reforma_jax.sim import quadrotor as Q

PROP_RADIUS = 0.023  # m, added to the arm length for the drone's collision sphere


@flax.struct.dataclass
class GateGeometry:
    plane_y: jax.Array  # scalar, world y of the gate plane
    opening_lo: jax.Array  # [3] world min corner of the opening box
    opening_hi: jax.Array  # [3] world max corner
    frame_lo: jax.Array  # [n, 3] world min corners of the frame boxes
    frame_hi: jax.Array  # [n, 3]


@functools.cache
def gate_geometry() -> GateGeometry:
    """Read the gate from the MJCF (axis-aligned boxes only: anything else is a clear error); cached, and built
    eagerly even inside a trace (e.g. `jax.eval_shape` of a trainer's init), so the cache never holds tracers."""
    m = Q.load_mj_model()
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "gate")
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "gate_opening")
    if body < 0 or site < 0:
        raise ValueError(f"{Q.ASSET} has no body 'gate' or no site 'gate_opening'")
    eye = np.eye(3)
    if not np.allclose(d.site_xmat[site].reshape(3, 3), eye):
        raise ValueError("the gate opening must be axis-aligned")
    c, h = d.site_xpos[site], m.site_size[site]
    lo, hi = [], []
    for g in np.flatnonzero(m.geom_bodyid == body):
        if m.geom_type[g] != mujoco.mjtGeom.mjGEOM_BOX or not np.allclose(d.geom_xmat[g].reshape(3, 3), eye):
            raise ValueError(f"gate geom {g} must be an axis-aligned box")
        lo.append(d.geom_xpos[g] - m.geom_size[g])
        hi.append(d.geom_xpos[g] + m.geom_size[g])
    f = lambda x: jnp.asarray(np.asarray(x), jnp.float32)  # noqa: E731
    with jax.ensure_compile_time_eval():  # concrete even when first asked for inside a trace: the cache keeps it
        return GateGeometry(plane_y=f(c[1]), opening_lo=f(c - h), opening_hi=f(c + h), frame_lo=f(lo),
                            frame_hi=f(hi))


def sphere_hits_boxes(p: jax.Array, radius: jax.Array, lo: jax.Array, hi: jax.Array) -> jax.Array:
    """Does the sphere (p, radius) intersect any of the axis-aligned boxes [lo, hi] ([n, 3])?"""
    closest = jnp.clip(p, lo, hi)
    return jnp.any(jnp.sum((p - closest) ** 2, axis=-1) <= radius**2)


def gate_failure(prev_pos: jax.Array, pos: jax.Array, arm: jax.Array, geo: GateGeometry) -> jax.Array:
    """True when this step crossed the gate plane outside the opening or touched the frame."""
    crossed = (prev_pos[1] - geo.plane_y) * (pos[1] - geo.plane_y) <= 0.0
    crossed &= prev_pos[1] != pos[1]
    # Where the segment prev → pos meets the plane (exact for straight motion within one step).
    w = jnp.clip((prev_pos[1] - geo.plane_y) / jnp.where(crossed, prev_pos[1] - pos[1], 1.0), 0.0, 1.0)
    x = prev_pos + w * (pos - prev_pos)
    inside = (x[0] >= geo.opening_lo[0]) & (x[0] <= geo.opening_hi[0])
    inside &= (x[2] >= geo.opening_lo[2]) & (x[2] <= geo.opening_hi[2])
    touch = sphere_hits_boxes(pos, arm + PROP_RADIUS, geo.frame_lo, geo.frame_hi)
    return (crossed & ~inside) | touch
