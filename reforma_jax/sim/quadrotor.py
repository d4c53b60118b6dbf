"""The quadrotor: MJCF loading, the rotor wrench (SPEC §2), drag (§4) and the policy-step substep loop.

One policy step = `substeps` physics steps (240 Hz) with the controller in the loop: ``parity`` computes the
RPMs once and holds them (zero-order hold, gym-pybullet-drones); ``cascade`` runs the attitude loop at every
physics step. The state between policy steps is the drone's free body (`rigid.BodyState`), whichever physics
steps it (SPEC §12):
- ``rigid`` (default): the free body integrated in closed form (sim/rigid.py);
- ``mjx``: `mjx.step` on an `mjx.Data` built from the body for the policy step, the per-env `DroneParams` in
  `body_mass` / `body_inertia` of the MJX model: the reference the closed form is tested against.
Either way a batch of envs flies a batch of different drones with one compiled program. The MJCF stays the one
source of the nominal drone and of the scene (gate, floor) that the renderer draws.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.resources
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from reforma_jax.sim import control as C
from reforma_jax.sim import params as P
from reforma_jax.sim import rigid
from reforma_jax.sim.rigid import BodyState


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
PHYSICS = ("rigid", "mjx")  # SPEC §12
# The simulator's version: part of every run config, result-store key and kept program, so that a result of one
# simulator is never found for another. Bump it whenever a change to sim/ or to the env step changes a number.
#   1: mjx.step, the env state carrying an mjx.Data;  2: the env state carries the free body; `physics` added.
SIM_VERSION = 2


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static simulator configuration (changing it compiles a new program)."""

    physics_hz: int = 240
    ctrl_hz: int = 48  # policy rate; 30 Hz (gym-pybullet-drones main) works too
    controller: str = "parity"  # "parity" | "cascade" (SPEC §3)
    physics: str = "rigid"  # "rigid" (closed form) | "mjx" (mjx.step, the reference) (SPEC §12)

    def __post_init__(self):
        if self.controller not in C.CONTROLLER_MODES:
            raise ValueError(f"unknown controller mode {self.controller!r}; valid: {', '.join(C.CONTROLLER_MODES)}")
        if self.physics not in PHYSICS:
            raise ValueError(f"unknown physics {self.physics!r}; valid: {', '.join(PHYSICS)}")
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
    """What the controller and the task read off the body (world frame)."""

    pos: jax.Array  # [3]
    quat: jax.Array  # [4] w, x, y, z
    R: jax.Array  # [3, 3] body → world
    rpy: jax.Array  # [3]
    vel: jax.Array  # [3]
    ang_vel: jax.Array  # [3] world frame


def kinematics(body: BodyState) -> Kinematics:
    """Pose and velocities of the free body (its angular velocity is held in the body frame)."""
    R = C.quat_to_rotmat(body.quat)
    return Kinematics(pos=body.pos, quat=body.quat, R=R, rpy=C.rotmat_to_rpy(R), vel=body.vel,
                      ang_vel=R @ body.ang_vel)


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


def mjx_data(mx: mjx.Model, body: BodyState) -> mjx.Data:
    """An `mjx.Data` of the MJCF holding `body` (nothing else of a contact-free free body's data carries over a
    step: `mjx.step` recomputes the rest from qpos and qvel)."""
    data = mjx.make_data(mx, device=mjx_device())
    return data.replace(qpos=body.qpos.astype(data.qpos.dtype), qvel=body.qvel.astype(data.qvel.dtype))


def body_of(data: mjx.Data) -> BodyState:
    return rigid.from_q(data.qpos, data.qvel)


def physics_step(mx: mjx.Model, data: mjx.Data, rpm: jax.Array, params: P.DroneParams) -> mjx.Data:
    """One 240 Hz MJX step with the rotor wrench and drag written to `xfrc_applied` (world frame, at the CoM)."""
    kin = kinematics(body_of(data))
    f_b, t_b = rotor_wrench(rpm, params.arm)
    force = kin.R @ f_b - params.drag * params.mass * kin.vel
    wrench = jnp.concatenate([force, kin.R @ t_b])
    data = data.replace(xfrc_applied=data.xfrc_applied.at[drone_body_id()].set(wrench))
    return mjx.step(mx, data)


def rigid_step(body: BodyState, rpm: jax.Array, params: P.DroneParams, h: float) -> BodyState:
    """One physics step of the free body in closed form under the rotor wrench and drag (SPEC §12)."""
    f_b, t_b = rotor_wrench(rpm, params.arm)
    return rigid.substep(body, C.quat_to_rotmat(body.quat), f_b, t_b, params, h)


class Stepper(NamedTuple):
    """How `cfg.physics` carries a policy step's substeps: `to(body)` makes its state from the body, `step(x, rpm)`
    advances it one physics step, `back(x)` reads the body again (the cascade's attitude loop reads it at every
    substep); `unroll` is the substep loop's (the closed form: unrolled, one straight-line program XLA fuses whole;
    mjx.step: a loop, as before the closed form existed)."""

    to: Callable[[BodyState], Any]
    step: Callable[[Any, jax.Array], Any]
    back: Callable[[Any], BodyState]
    unroll: int


def stepper(cfg: SimConfig, params: P.DroneParams) -> Stepper:
    """The `Stepper` of `cfg.physics` for the drone `params`."""
    if cfg.physics == "mjx":
        mx = with_params(load_mjx_model(cfg.physics_hz), params)
        return Stepper(lambda b: mjx_data(mx, b), lambda d, rpm: physics_step(mx, d, rpm, params), body_of, 1)
    ident = lambda b: b  # noqa: E731
    return Stepper(ident, lambda b, rpm: rigid_step(b, rpm, params, cfg.dt_phys), ident, cfg.substeps)


def fly(
    cfg: SimConfig, body: BodyState, ctrl: C.ControllerState, params: P.DroneParams, action: jax.Array,
) -> tuple[BodyState, C.ControllerState, jax.Array]:
    """One policy step: executed action ā → VEL target → controller → `substeps` physics steps.

    Returns (body, controller state, last RPMs [4]).
    """
    to, step, back, unroll = stepper(cfg, params)
    kin = kinematics(body)
    v_target = C.vel_target(action, P.speed_limit(params.max_speed_kmh))
    if cfg.controller == "parity":
        rpm, ctrl = C.dsl_pid(ctrl, kin.R, kin.vel, v_target, params.mass, cfg.dt_ctrl)
        state, _ = jax.lax.scan(lambda x, _: (step(x, rpm), None), to(body), None, length=cfg.substeps, unroll=unroll)
        return back(state), ctrl, rpm

    thrust_pwm, R_d, ctrl = C.position_stage(ctrl, kin.R, kin.vel, v_target, kin.rpy[2], params.mass, cfg.dt_ctrl)
    scale = C.torque_scale(params)

    def sub_cascade(carry, _):
        x, c, _ = carry
        R = C.quat_to_rotmat(back(x).quat)
        rpm, c = C.attitude_stage(c, thrust_pwm, R_d, R, cfg.dt_phys, gain_scale=scale, desaturate=True)
        return (step(x, rpm), c, rpm), None

    (state, ctrl, rpm), _ = jax.lax.scan(sub_cascade, (to(body), ctrl, jnp.zeros(4)), None, length=cfg.substeps,
                                         unroll=unroll)
    return back(state), ctrl, rpm
