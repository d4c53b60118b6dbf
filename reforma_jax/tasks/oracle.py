"""The oracle return R* of an episode (SPEC §8): what an ideal flight of that episode's drone earns.

The ideal drone flies straight from its start to the target (gate: through the centre of the opening) at its VEL
speed limit v from t = 0, then holds the target exactly. After policy step t it is d(t) = max(0, d_0 − v·t/f)
from the target along its path of length d_0, and earns r_t = max(0, 1 − d(t)) (the distance reward, SPEC §5),
so R* = (1/T) Σ_{t=1..T} r_t over the T steps of the episode at f Hz. The sum is closed form (piecewise linear in
t), exact in float64 on the host.

The oracle-relative return of a policy over a set of episodes is Σ R / Σ R*: it reads the gate's return, whose
raw level is bounded near 0.4–0.8 by the speed limit, on the same scale as hover's.
"""

from __future__ import annotations

import jax
import numpy as np

from reforma_jax.sim import params as P
from reforma_jax.tasks.base import Env
from reforma_jax.tasks.gate import gate_geometry


def path_length(start: np.ndarray, target: np.ndarray, via: np.ndarray | None = None) -> np.ndarray:
    """d_0 [n]: the straight path from each start [n, 3] to the target [3], through `via` [3] if given."""
    if via is None:
        return np.linalg.norm(target - start, axis=-1)
    return np.linalg.norm(via - start, axis=-1) + np.linalg.norm(target - via)


def oracle_return(d0: np.ndarray, speed: np.ndarray, steps: int, hz: float) -> np.ndarray:
    """R* [n] for path lengths d0 [n] (m) and speed limits [n] (m/s) over `steps` policy steps at `hz`.

    With a = v/f the distance flown per step, r_t = 0 while a·t ≤ d_0 − 1 (the first n_0 steps), r_t = 1 − d_0 + a·t
    while a·t ≤ d_0 (up to step n_1), and 1 after: R* = [(n_1 − n_0)(1 − d_0) + a(n_1(n_1+1) − n_0(n_0+1))/2
    + (T − n_1)] / T."""
    d0, a = np.asarray(d0, np.float64), np.asarray(speed, np.float64) / hz
    if np.any(a <= 0):
        raise ValueError("oracle_return needs speed limits > 0")
    n0 = np.clip(np.floor((d0 - 1.0) / a), 0, steps)
    n1 = np.clip(np.floor(d0 / a), n0, steps)
    partial = (n1 - n0) * (1.0 - d0) + a * (n1 * (n1 + 1) - n0 * (n0 + 1)) / 2.0
    return (partial + (steps - n1)) / steps


def episode_oracle(env: Env, keys: jax.Array) -> np.ndarray:
    """R* [n] of the episodes `env.reset(keys[i])` starts: their drones' speed limits and start positions."""
    cfg = env.cfg
    if cfg.reward != "distance":
        raise ValueError(f"the oracle return is defined for the distance reward, not {cfg.reward!r}")
    s = jax.jit(jax.vmap(env.reset))(keys)
    start = np.asarray(s.sim.body.pos, np.float64)
    speed = np.asarray(P.speed_limit(s.params.max_speed_kmh), np.float64)
    target = np.asarray(cfg.target, np.float64)
    via = None
    if cfg.gate:
        g = gate_geometry()
        via = (np.asarray(g.opening_lo, np.float64) + np.asarray(g.opening_hi, np.float64)) / 2.0
    return oracle_return(path_length(start, target, via), speed, cfg.max_steps, cfg.sim.ctrl_hz)
