"""Simulator throughput, side by side in one process: the task env, its physics alone under both backends, the env
step's stages, and crazyflow (the JAX simulator of the gym-pybullet-drones lab) when it is importable.

    PYTHONUNBUFFERED=1 python experiments/bench_sim.py [--envs 65536,262144] [--steps 100] [--out DIR]

Rows (one env step = one 48 Hz policy step = 5 physics steps at 240 Hz; every row is one compiled program that
scans `--steps` env steps over all envs, timed as the median of `--repeats` calls after a compiling one):
- env (rigid | mjx): `jax.vmap(env.step)` of the hover task with the parity controller, Table I drones, the
  reward, the failure checks and the auto-reset, under each physics (SPEC §12);
- physics ×5 (mjx | rigid): the rotor wrench, drag and the integrator alone, RPMs held;
- with --stages: the rigid env without the auto-reset and the controller + physics alone (`Q.fly`), so the step
  splits into physics, controller, the rest of the step, and the auto-reset;
- crazyflow: `Sim(drone="cf2x_L250", dynamics="first_principles", control="state", freq=240, state_freq=48,
  attitude_freq=240)`, `state_control` then `step(5)` per env step, scanned in one program like ours.
Prints a table last; writes bench_sim.json (the rows, versions, device) to --out.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from reforma_jax import tasks
from reforma_jax.runlog import versions
from reforma_jax.sim import control as C
from reforma_jax.sim import params as P
from reforma_jax.sim import quadrotor as Q
from reforma_jax.sim import rigid

SUBSTEPS = 5


def _time(fn, *args, repeats: int) -> tuple[float, float]:
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), compile_s


def _row(what: str, n: int, steps: int, dt: float, compile_s: float) -> dict:
    return {"what": what, "envs": n, "env_steps_per_s": n * steps / dt, "seconds": dt, "compile_s": compile_s}


def _command(t: jax.Array) -> jax.Array:
    """A cheap time-varying action, so the controller and the attitude loop are exercised."""
    return jnp.stack([jnp.sin(0.1 * t), jnp.cos(0.07 * t), 0.5 * jnp.sin(0.05 * t), jnp.float32(1.0)])


def bench_env(n: int, steps: int, physics: str, repeats: int, auto_reset: bool = True) -> dict:
    env = tasks.make("hover", physics=physics)
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), n))

    @jax.jit
    def run(states):
        def body(s, t):
            return jax.vmap(lambda x: env.step(x, _command(t), auto_reset=auto_reset))(s), None

        return jax.lax.scan(body, states, jnp.arange(steps, dtype=jnp.float32))[0].obs

    what = f"env ({physics})" + ("" if auto_reset else ", no auto-reset")
    return _row(what, n, steps, *_time(run, states, repeats=repeats))


def _drones(n: int):
    prm = jax.vmap(lambda k: P.sample_params(k, P.Ranges()))(jax.random.split(jax.random.PRNGKey(1), n))
    bodies = jax.vmap(lambda _: rigid.at_rest(jnp.array([0.0, 0.0, 1.0])))(jnp.arange(n))
    return prm, bodies


def bench_fly(n: int, steps: int, repeats: int) -> dict:
    """The controller (parity) and the rigid physics: `Q.fly` alone, no task."""
    cfg = Q.SimConfig(physics="rigid")
    prm, bodies = _drones(n)
    ctrl = jax.vmap(lambda _: C.init_controller(jnp.zeros(3)))(jnp.arange(n))

    @jax.jit
    def run(bodies, ctrl):
        def body(carry, t):
            b, c = jax.vmap(lambda b, c, p: Q.fly(cfg, b, c, p, _command(t))[:2])(*carry, prm)
            return (b, c), None

        return jax.lax.scan(body, (bodies, ctrl), jnp.arange(steps, dtype=jnp.float32))[0][0].pos

    return _row("controller + physics (rigid)", n, steps, *_time(run, bodies, ctrl, repeats=repeats))


def bench_physics(n: int, steps: int, physics: str, repeats: int) -> dict:
    """The wrench, drag and integrator alone, each drone at its hover RPM: `steps` × 5 physics steps."""
    cfg = Q.SimConfig(physics=physics)
    prm, bodies = _drones(n)
    rpm = jnp.broadcast_to(jnp.sqrt(prm.mass * P.GRAVITY / (4 * P.KF))[:, None], (n, 4))

    @jax.jit
    def run(bodies):
        def one(b, p, r):
            to, step, back, _ = Q.stepper(cfg, p)
            return back(jax.lax.fori_loop(0, steps * SUBSTEPS, lambda i, x: step(x, r), to(b)))

        return jax.vmap(one)(bodies, prm, rpm).pos

    return _row(f"physics x{SUBSTEPS} ({physics})", n, steps, *_time(run, bodies, repeats=repeats))


def bench_crazyflow(n: int, steps: int, repeats: int) -> dict | None:
    try:
        from crazyflow.sim import Sim
        from crazyflow.sim import functional as F
    except Exception as e:  # not installed, or its dependencies missing: the row is left out, with the reason
        print(f"crazyflow: not importable ({type(e).__name__}: {e})", flush=True)
        return None
    sim = Sim(n_worlds=n, n_drones=1, drone="cf2x_L250", dynamics="first_principles", control="state", freq=240,
              state_freq=48, attitude_freq=240, device=jax.default_backend())
    step = sim.build_step_fn()

    @jax.jit
    def run(data):
        def body(d, t):
            cmd = jnp.zeros((n, 1, 16)).at[..., 3:6].set(0.25 * _command(t)[:3])  # a velocity command
            return step(F.state_control(d, cmd), SUBSTEPS), None

        return jax.lax.scan(body, data, jnp.arange(steps, dtype=jnp.float32))[0].states.pos

    from importlib.metadata import PackageNotFoundError, version

    try:
        cf_version = version("crazyflow")
    except PackageNotFoundError:  # on the path without its package metadata (unpacked wheels)
        cf_version = None
    return _row("crazyflow", n, steps, *_time(run, sim.data, repeats=repeats)) | {"version": cf_version}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--envs", default="65536,262144", help="comma-separated env counts")
    ap.add_argument("--steps", type=int, default=100, help="env steps per timed call")
    ap.add_argument("--repeats", type=int, default=5, help="timed calls per row (the median is reported)")
    ap.add_argument("--stages", action="store_true", help="also time the rigid env's stages (see the docstring)")
    ap.add_argument("--no-mjx", action="store_true", help="leave out the mjx rows (slow to compile on a CPU)")
    ap.add_argument("--out", default=os.environ.get("OUT", "."), help="folder for bench_sim.json")
    args = ap.parse_args()
    rows = []

    def add(row):
        if row is not None:
            rows.append(row)
            print({k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in row.items()}, flush=True)

    for n in (int(x) for x in args.envs.split(",")):
        add(bench_env(n, args.steps, "rigid", args.repeats))
        if not args.no_mjx:
            add(bench_env(n, args.steps, "mjx", args.repeats))
            add(bench_physics(n, args.steps, "mjx", args.repeats))
        add(bench_physics(n, args.steps, "rigid", args.repeats))
        if args.stages:
            add(bench_env(n, args.steps, "rigid", args.repeats, auto_reset=False))
            add(bench_fly(n, args.steps, args.repeats))
        add(bench_crazyflow(n, args.steps, args.repeats))
    device = jax.devices()[0].device_kind
    out = {"device": device, "versions": versions(), "cpu_count": os.cpu_count(), "steps": args.steps,
           "repeats": args.repeats, "date": time.strftime("%Y-%m-%d"), "rows": rows}
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "bench_sim.json").write_text(json.dumps(out, indent=2))
    print(f"\ndevice: {device}; jax {jax.__version__}; {time.strftime('%Y-%m-%d')}")
    print("| what | envs | env steps/s | vs env (rigid) | compile s |")
    print("|---|---|---|---|---|")
    base = {r["envs"]: r["env_steps_per_s"] for r in rows if r["what"] == "env (rigid)"}
    for r in rows:
        print(f"| {r['what']} | {r['envs']} | {r['env_steps_per_s']:.3g} | "
              f"{r['env_steps_per_s'] / base[r['envs']]:.2f} | {r['compile_s']:.1f} |")


if __name__ == "__main__":
    main()
