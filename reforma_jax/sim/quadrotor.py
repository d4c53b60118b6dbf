"""The MJX quadrotor: MJCF loading, the rotor wrench (SPEC §2), drag (§4) and the policy-step substep loop.

One policy step = `substeps` MJX physics steps (240 Hz) with the controller in the loop:
``parity`` computes the RPMs once and holds them (zero-order hold, gym-pybullet-drones); ``cascade`` runs the
attitude loop at every physics step. The per-env `DroneParams` enter through `body_mass` / `body_inertia` of
the MJX model and through the wrench (arm, drag), so a batch of envs flies a batch of different drones with
one compiled program.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.resources
import math
from pathlib import Path

import flax.struct
import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from reforma_jax.sim import control as C
from reforma_jax.sim import params as P


def _asset(name: str) -> Path:
    """The repository's top-level assets/ is the package reforma_jax.assets (pyproject.toml), in a wheel and an
    editable install alike. A source checkout on PYTHONPATH, not installed, has no such package: there the file is
    read from the checkout's assets/ itself, which is the same file."""
    try:
        return Path(str(importlib.resources.files("reforma_jax.assets").joinpath(name)))
    except ModuleNotFoundError:
        src = Path(__file__).resolve().parents[2] / "assets" / name
        if src.is_file():
            return src
        raise FileNotFoundError(f"{name}: reforma_jax is neither installed with its assets (pip install .) nor run "
                                f"from a source checkout (no {src})") from None


ASSET = _asset("quadrotor.xml")
DRONE_BODY = "drone"


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static simulator configuration (changing it compiles a new program)."""

    physics_hz: int = 240
    ctrl_hz: int = 48  # policy rate; 30 Hz (gym-pybullet-drones main) works too
    controller: str = "parity"  # "parity" | "cascade" (SPEC §3)

    def __post_init__(self):
        if self.controller not in C.CONTROLLER_MODES:
            raise ValueError(f"unknown controller mode {self.controller!r}; valid: {', '.join(C.CONTROLLER_MODES)}")
        if self.physics_hz <= 0 or self.ctrl_hz <= 0:
            raise ValueError(f"physics_hz and ctrl_hz must be positive, got {self.physics_hz}, {self.ctrl_hz}")
        if self.physics_hz % self.ctrl_hz:
            raise ValueError(f"physics_hz ({self.physics_hz}) must be a multiple of ctrl_hz ({self.ctrl_hz})")

    @property
    def substeps(self) -> int:
        return self.physics_hz // self.ctrl_hz

    @property
    def dt_ctrl(self) -> float:
        return 1.0 / self.ctrl_hz

    @property
    def dt_phys(self) -> float:
        return 1.0 / self.physics_hz


@functools.cache
def load_mj_model(physics_hz: int = 240) -> mujoco.MjModel:
    """The MJCF as a native MuJoCo model with the physics timestep set (gravity, Euler, contacts off in the file)."""
    m = mujoco.MjModel.from_xml_path(str(ASSET))
    m.opt.timestep = 1.0 / physics_hz
    return m


def mjx_device() -> jax.Device | None:
    """Where MJX puts models and data: its default (None: `jax.devices()[0]`) with one process; with several
    (`jax.distributed`) this process's first device, since `jax.devices()[0]` belongs to process 0."""
    return None if jax.process_count() == 1 else jax.local_devices()[0]


@functools.cache
def load_mjx_model(physics_hz: int = 240) -> mjx.Model:
    """The MJX model (cached). Built eagerly even when first asked for inside a trace, so the cache holds
    concrete arrays, never tracers."""
    with jax.ensure_compile_time_eval():
        return mjx.put_model(load_mj_model(physics_hz), device=mjx_device())


def drone_body_id() -> int:
    return mujoco.mj_name2id(load_mj_model(), mujoco.mjtObj.mjOBJ_BODY, DRONE_BODY)


@flax.struct.dataclass
class Kinematics:
    """What the controller and the task read off the MJX state (world frame)."""

    pos: jax.Array  # [3]
    quat: jax.Array  # [4] w, x, y, z
    R: jax.Array  # [3, 3] body → world
    rpy: jax.Array  # [3]
    vel: jax.Array  # [3]
    ang_vel: jax.Array  # [3] world frame


def kinematics(data: mjx.Data) -> Kinematics:
    """Read pose and velocities of the free body (qvel's angular part is in the body frame)."""
    quat = data.qpos[3:7]
    R = C.quat_to_rotmat(quat)
    return Kinematics(pos=data.qpos[:3], quat=quat, R=R, rpy=C.rotmat_to_rpy(R), vel=data.qvel[:3],
                      ang_vel=R @ data.qvel[3:6])


def with_params(mx: mjx.Model, params: P.DroneParams) -> mjx.Model:
    """The MJX model flying `params`: mass and inertia of the drone body (vmap-friendly, no recompile)."""
    b = drone_body_id()
    inertia = jnp.stack([params.ixx, params.ixx, params.izz])
    return mx.tree_replace({
        "body_mass": mx.body_mass.at[b].set(params.mass),
        "body_inertia": mx.body_inertia.at[b].set(inertia),
    })


def rotor_wrench(rpm: jax.Array, arm: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Body-frame force and torque of the four rotors (CF2X X layout, gym-pybullet-drones main motor order)."""
    # Pairwise sums before differences: equal RPMs give exactly zero torque even when XLA fuses
    # multiply-adds differently per term (otherwise float32 noise seeds the parity loop's oscillation).
    sq = rpm**2
    lever = arm / math.sqrt(2.0)
    force = jnp.stack([0.0 * sq[0], 0.0 * sq[0], P.KF * ((sq[0] + sq[1]) + (sq[2] + sq[3]))])
    torque = jnp.stack([
        P.KF * lever * ((sq[2] + sq[3]) - (sq[0] + sq[1])),  # (-f0 - f1 + f2 + f3) L/sqrt(2)
        P.KF * lever * ((sq[1] + sq[2]) - (sq[0] + sq[3])),  # (-f0 + f1 + f2 - f3) L/sqrt(2)
        P.KM * ((sq[1] + sq[3]) - (sq[0] + sq[2])),  # -t0 + t1 - t2 + t3
    ])
    return force, torque


def physics_step(mx: mjx.Model, data: mjx.Data, rpm: jax.Array, params: P.DroneParams) -> mjx.Data:
    """One 240 Hz MJX step with the rotor wrench and drag written to `xfrc_applied` (world frame, at the CoM)."""
    kin = kinematics(data)
    f_b, t_b = rotor_wrench(rpm, params.arm)
    force = kin.R @ f_b - params.drag * params.mass * kin.vel
    wrench = jnp.concatenate([force, kin.R @ t_b])
    data = data.replace(xfrc_applied=data.xfrc_applied.at[drone_body_id()].set(wrench))
    return mjx.step(mx, data)


def fly(
    cfg: SimConfig, mx: mjx.Model, data: mjx.Data, ctrl: C.ControllerState, params: P.DroneParams,
    action: jax.Array,
) -> tuple[mjx.Data, C.ControllerState, jax.Array]:
    """One policy step: executed action ā → VEL target → controller → `substeps` physics steps.

    `mx` must already carry `params` (see `with_params`). Returns (data, controller state, last RPMs [4]).
    """
    kin = kinematics(data)
    v_target = C.vel_target(action, P.speed_limit(params.max_speed_kmh))
    if cfg.controller == "parity":
        rpm, ctrl = C.dsl_pid(ctrl, kin.R, kin.vel, v_target, params.mass, cfg.dt_ctrl)

        def sub(d, _):
            return physics_step(mx, d, rpm, params), None

        data, _ = jax.lax.scan(sub, data, None, length=cfg.substeps)
        return data, ctrl, rpm

    thrust_pwm, R_d, ctrl = C.position_stage(ctrl, kin.R, kin.vel, v_target, kin.rpy[2], params.mass, cfg.dt_ctrl)
    scale = C.torque_scale(params)

    def sub_cascade(carry, _):
        d, c, _ = carry
        R = kinematics(d).R
        rpm, c = C.attitude_stage(c, thrust_pwm, R_d, R, cfg.dt_phys, gain_scale=scale, desaturate=True)
        return (physics_step(mx, d, rpm, params), c, rpm), None

    (data, ctrl, rpm), _ = jax.lax.scan(sub_cascade, (data, ctrl, jnp.zeros(4)), None, length=cfg.substeps)
    return data, ctrl, rpm


def init_data(mx: mjx.Model, pos: jax.Array, quat: jax.Array | None = None) -> mjx.Data:
    """MJX data at rest at `pos` (identity attitude unless `quat` is given)."""
    quat = jnp.array([1.0, 0.0, 0.0, 0.0]) if quat is None else quat
    data = mjx.make_data(mx, device=mjx_device())
    return data.replace(qpos=jnp.concatenate([pos, quat]).astype(data.qpos.dtype),
                        qvel=jnp.zeros_like(data.qvel))
