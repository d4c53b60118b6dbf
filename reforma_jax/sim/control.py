"""The VEL action map and gym-pybullet-drones' `DSLPIDControl`, ported to pure JAX (SPEC §3).

Two modes (SPEC §3):
- ``parity``: the whole cascade runs once per policy step with the reference's fixed gains and per-motor
  PWM clipping, exactly like gym-pybullet-drones (the paper's environment).
- ``cascade``: the velocity loop runs at the policy rate, the attitude loop at the physics rate, with the
  torque gains and clip scheduled to the airframe and a mixer that keeps collective thrust when it saturates.

All functions act on one drone; vmap for a batch.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from reforma_jax.sim import params as P

CONTROLLER_MODES = ("parity", "cascade")

# DSLPIDControl constants (identical in gym-pybullet-drones paper/master/main). NumPy, not jnp: importing the package
# must not start JAX's backend, since `jax.distributed.initialize()` has to come first.
P_FOR = np.array([0.4, 0.4, 1.25], np.float32)
I_FOR = np.array([0.05, 0.05, 0.05], np.float32)
D_FOR = np.array([0.2, 0.2, 0.5], np.float32)
P_TOR = np.array([70000.0, 70000.0, 60000.0], np.float32)
I_TOR = np.array([0.0, 0.0, 500.0], np.float32)
D_TOR = np.array([20000.0, 20000.0, 12000.0], np.float32)
PWM2RPM_SCALE = 0.2685
PWM2RPM_CONST = 4070.3
MIN_PWM = 20000.0
MAX_PWM = 65535.0
TORQUE_CLIP = 3200.0
MIXER = np.array([[-0.5, -0.5, -1.0], [-0.5, 0.5, 1.0], [0.5, 0.5, -1.0], [0.5, -0.5, 1.0]], np.float32)  # CF2X, main
MIN_RPM = PWM2RPM_SCALE * MIN_PWM + PWM2RPM_CONST  # 9440.3
MAX_CTRL_RPM = PWM2RPM_SCALE * MAX_PWM + PWM2RPM_CONST  # 21666.45

_EPS = 1e-12


@flax.struct.dataclass
class ControllerState:
    """What DSLPIDControl carries between calls; reset with every episode."""

    i_pos: jax.Array  # [3] integral of the position error (stays 0 in VEL mode: target = current position)
    i_rpy: jax.Array  # [3] integral of the attitude error
    last_rpy: jax.Array  # [3] Euler angles at the previous attitude-loop call (finite-difference rates)


def init_controller(rpy: jax.Array) -> ControllerState:
    """Fresh controller state for an episode starting at attitude `rpy`."""
    z = jnp.zeros(3, jnp.float32)
    return ControllerState(i_pos=z, i_rpy=z, last_rpy=jnp.asarray(rpy, jnp.float32))


# --- rotations --------------------------------------------------------------------------------------------
def quat_to_rotmat(q: jax.Array) -> jax.Array:
    """Rotation matrix (body → world) of a unit quaternion q = (w, x, y, z)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def rotmat_to_rpy(R: jax.Array) -> jax.Array:
    """Roll, pitch, yaw with R = Rz(yaw) Ry(pitch) Rx(roll) (extrinsic XYZ, as PyBullet's getEulerFromQuaternion)."""
    roll = jnp.arctan2(R[2, 1], R[2, 2])
    pitch = jnp.arcsin(jnp.clip(-R[2, 0], -1.0, 1.0))
    yaw = jnp.arctan2(R[1, 0], R[0, 0])
    return jnp.stack([roll, pitch, yaw])


def _safe_norm(x: jax.Array) -> jax.Array:
    # sqrt(max(|x|^2, eps)) keeps the gradient finite at x = 0.
    return jnp.sqrt(jnp.maximum(jnp.sum(x * x), _EPS))


# --- VEL action map (gym-pybullet-drones ActionType.VEL) ---------------------------------------------------
def vel_target(action: jax.Array, speed_limit: jax.Array) -> jax.Array:
    """v* = SPEED_LIMIT · |a[3]| · a[0:3]/‖a[0:3]‖, and v* = 0 when ‖a[0:3]‖ = 0 (NaN-free under jit and grad)."""
    d = action[:3]
    sq = jnp.sum(d * d)
    nonzero = sq > 0.0
    # Double-where: the norm is never evaluated at 0, so neither the value nor its gradient is NaN.
    u = jnp.where(nonzero, d / jnp.sqrt(jnp.where(nonzero, sq, 1.0)), 0.0)
    return speed_limit * jnp.abs(action[3]) * u


# --- DSLPIDControl stages ----------------------------------------------------------------------------------
def position_stage(
    ctrl: ControllerState, R: jax.Array, vel: jax.Array, v_target: jax.Array, yaw: jax.Array,
    mass: jax.Array, dt: float,
) -> tuple[jax.Array, jax.Array, ControllerState]:
    """Velocity/position loop → (thrust PWM, desired rotation R_d, new state).

    Target position = current position (VEL mode), so e_p = 0; the gravity feed-forward uses the episode's
    true mass (SPEC §3: a flight controller is calibrated to its airframe).
    """
    e_p = jnp.zeros(3)
    e_v = v_target - vel
    i_pos = jnp.clip(ctrl.i_pos + e_p * dt, -2.0, 2.0)
    i_pos = i_pos.at[2].set(jnp.clip(i_pos[2], -0.15, 0.15))
    F = P_FOR * e_p + I_FOR * i_pos + D_FOR * e_v + jnp.array([0.0, 0.0, 1.0]) * mass * P.GRAVITY
    T = jnp.maximum(0.0, jnp.dot(F, R[:, 2]))
    thrust_pwm = (jnp.sqrt(jnp.maximum(T, _EPS) / (4 * P.KF)) - PWM2RPM_CONST) / PWM2RPM_SCALE
    z_d = F / _safe_norm(F)
    x_c = jnp.stack([jnp.cos(yaw), jnp.sin(yaw), 0.0 * yaw])
    y_d = jnp.cross(z_d, x_c)
    y_d = y_d / _safe_norm(y_d)
    x_d = jnp.cross(y_d, z_d)
    R_d = jnp.stack([x_d, y_d, z_d], axis=1)
    return thrust_pwm, R_d, ctrl.replace(i_pos=i_pos)


def torque_scale(params: P.DroneParams) -> jax.Array:
    """Per-axis gain schedule of `cascade` mode: J/J0, L0/L (roll, pitch), sqrt(m0/m) (PWM-to-thrust slope)."""
    s_m = jnp.sqrt(P.MASS0 / params.mass)
    s_xy = params.ixx / P.IXX0 * (P.ARM0 / params.arm) * s_m
    return jnp.stack([s_xy, s_xy, params.izz / P.IZZ0 * s_m])


def _desaturate(thrust_pwm: jax.Array, d: jax.Array) -> jax.Array:
    """PWM = t + s·d with the largest s ∈ [0, 1] that keeps every motor in [MIN_PWM, MAX_PWM].

    The mixer's columns sum to zero, so the collective PWM (hence collective thrust, to first order) is kept.
    """
    t = jnp.clip(thrust_pwm, MIN_PWM, MAX_PWM)
    pos, neg = d > 1e-9, d < -1e-9
    safe_d = jnp.where(pos | neg, d, 1.0)
    s_i = jnp.where(pos, (MAX_PWM - t) / safe_d, jnp.where(neg, (MIN_PWM - t) / safe_d, 1.0))
    s = jnp.clip(jnp.min(s_i), 0.0, 1.0)
    return t + s * d


def attitude_stage(
    ctrl: ControllerState, thrust_pwm: jax.Array, R_d: jax.Array, R: jax.Array, dt: float,
    gain_scale: jax.Array | None = None, desaturate: bool = False,
) -> tuple[jax.Array, ControllerState]:
    """Attitude loop → (motor RPMs [4], new state). `gain_scale` None = the reference's fixed gains."""
    rpy = rotmat_to_rpy(R)
    E = R_d.T @ R - R.T @ R_d
    e_R = jnp.stack([E[2, 1], E[0, 2], E[1, 0]])  # vee, no 1/2 (as the reference and the CF firmware)
    e_w = -(rpy - ctrl.last_rpy) / dt  # finite-difference Euler rates; target rates are 0
    i_rpy = jnp.clip(ctrl.i_rpy - e_R * dt, -1500.0, 1500.0)
    i_rpy = i_rpy.at[:2].set(jnp.clip(i_rpy[:2], -1.0, 1.0))
    s = jnp.ones(3) if gain_scale is None else gain_scale
    tau = s * (-P_TOR * e_R + D_TOR * e_w + I_TOR * i_rpy)
    tau = jnp.clip(tau, -TORQUE_CLIP * s, TORQUE_CLIP * s)
    d = MIXER @ tau
    pwm = _desaturate(thrust_pwm, d) if desaturate else jnp.clip(thrust_pwm + d, MIN_PWM, MAX_PWM)
    rpm = PWM2RPM_SCALE * pwm + PWM2RPM_CONST
    return rpm, ctrl.replace(i_rpy=i_rpy, last_rpy=rpy)


def dsl_pid(
    ctrl: ControllerState, R: jax.Array, vel: jax.Array, v_target: jax.Array, mass: jax.Array, dt: float,
) -> tuple[jax.Array, ControllerState]:
    """The reference's `computeControl` in VEL mode (both stages at one rate, fixed gains) → (rpm [4], state)."""
    yaw = rotmat_to_rpy(R)[2]
    thrust_pwm, R_d, ctrl = position_stage(ctrl, R, vel, v_target, yaw, mass, dt)
    return attitude_stage(ctrl, thrust_pwm, R_d, R, dt)
