"""Tasks: `make(name, **overrides) → Env`. Names: hover, gate, hover-takeoff (SPEC §5)."""

from __future__ import annotations

import dataclasses

from reforma_jax.fields import coerce
from reforma_jax.sim.params import Ranges
from reforma_jax.sim.quadrotor import SimConfig
from reforma_jax.tasks.base import ACT_DIM, OBS_DIM, STATE_DIM, Env, EnvState, TaskConfig, alpha_at
from reforma_jax.tasks.disturbances import Disturbance

TASKS: dict[str, TaskConfig] = {
    # Reach p* = (0, 0, 1) from a nearby start and stabilize there (10 s).
    "hover": TaskConfig(name="hover", target=(0.0, 0.0, 1.0), start_center=(0.0, 0.0, 1.0), start_halfwidth=0.3),
    # Fly from (0, 0, 0.3) through the gate at y = −0.5 to p* = (0, −1, 0.3) (10 s).
    "gate": TaskConfig(name="gate", target=(0.0, -1.0, 0.3), start_center=(0.0, 0.0, 0.3), start_halfwidth=0.05,
                       gate=True),
    # gym-pybullet-drones' own hover: take off from 0.1125 m, r = max(0, 2 − d⁴)/2, 5 s (not the default).
    "hover-takeoff": TaskConfig(name="hover-takeoff", target=(0.0, 0.0, 1.0), start_center=(0.0, 0.0, 0.1125),
                                start_halfwidth=0.0, episode_s=5.0, reward="takeoff"),
}

_SIM_FIELDS = {f.name for f in dataclasses.fields(SimConfig)}
_TASK_FIELDS = {f.name for f in dataclasses.fields(TaskConfig)} - {"name"}


def task_config(name: str, **overrides) -> TaskConfig:
    """The named task's config with overrides; SimConfig fields (controller, ctrl_hz, physics_hz) go to `sim`,
    a dict for `ranges` is merged into the Table I ranges."""
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; valid: {', '.join(TASKS)}")
    cfg = TASKS[name]
    unknown = set(overrides) - _SIM_FIELDS - _TASK_FIELDS
    if unknown:
        raise ValueError(f"unknown task option(s) {sorted(unknown)}; valid: {sorted(_SIM_FIELDS | _TASK_FIELDS)}")
    overrides = {k: coerce(f"task.{k}", v, getattr(cfg.sim if k in _SIM_FIELDS else cfg, k))
                 for k, v in overrides.items()}
    sim = {k: overrides.pop(k) for k in list(overrides) if k in _SIM_FIELDS}
    if sim:
        overrides["sim"] = dataclasses.replace(cfg.sim, **sim)
    if isinstance(overrides.get("ranges"), dict):
        overrides["ranges"] = dataclasses.replace(cfg.ranges, **overrides["ranges"])
    return dataclasses.replace(cfg, **overrides)


def make(name: str, **overrides) -> Env:
    """The env of a named task, e.g. `make("gate", controller="cascade")`."""
    return Env(task_config(name, **overrides))


__all__ = ["ACT_DIM", "OBS_DIM", "STATE_DIM", "TASKS", "Disturbance", "Env", "EnvState", "Ranges", "SimConfig",
           "TaskConfig", "alpha_at", "make", "task_config"]
