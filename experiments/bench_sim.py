"""Simulator throughput: the task env (controller + Table I randomization + auto-reset in the loop) at 1k, 16k and
65k envs, the raw MJX free body (same MJCF, constant hover wrench, no controller) for the overhead ratio, and the
same MJCF stepped by native MuJoCo on the CPU (`mujoco.rollout`, all cores) as the side-by-side peer.

    PYTHONUNBUFFERED=1 python experiments/bench_sim.py [--envs 1024,16384,65536] [--steps 100] [--out DIR]

Prints a table last; writes bench_sim.json to --out. Numbers are medians of --repeats timed calls after one
compiling call. Physics steps = env steps × substeps (5 at 240/48 Hz).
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
import mujoco
import numpy as np
from mujoco import mjx
from mujoco import rollout as mj_rollout

from reforma_jax import tasks
from reforma_jax.sim import params as P
from reforma_jax.sim import quadrotor as Q
from reforma_jax.train import versions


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


def bench_env(n: int, steps: int, controller: str, repeats: int) -> dict:
    env = tasks.make("hover", controller=controller)
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), n))

    @jax.jit
    def run(states):
        def body(s, t):
            # A cheap time-varying command so the controller and attitude loop are exercised.
            a = jnp.stack([jnp.sin(0.1 * t), jnp.cos(0.07 * t), 0.5 * jnp.sin(0.05 * t), jnp.float32(1.0)])
            return jax.vmap(env.step, in_axes=(0, None))(s, a), None

        return jax.lax.scan(body, states, jnp.arange(steps, dtype=jnp.float32))[0].obs

    dt, c = _time(run, states, repeats=repeats)
    sub = env.cfg.sim.substeps
    return {"what": f"env ({controller})", "envs": n, "env_steps_per_s": n * steps / dt,
            "physics_steps_per_s": n * steps * sub / dt, "compile_s": c}


def bench_raw_mjx(n: int, steps: int, repeats: int) -> dict:
    mx = Q.load_mjx_model()
    p = P.nominal_params()
    wrench = jnp.zeros((mx.nbody, 6)).at[Q.drone_body_id(), 2].set(P.MASS0 * P.GRAVITY)
    d0 = Q.init_data(mx, jnp.array([0.0, 0.0, 1.0])).replace(xfrc_applied=wrench)
    data = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), d0)
    m = Q.with_params(mx, p)

    @jax.jit
    def run(data):
        return jax.lax.scan(lambda d, _: (jax.vmap(lambda x: mjx.step(m, x))(d), None), data, None,
                            length=steps * 5)[0].qpos

    dt, c = _time(run, data, repeats=repeats)
    return {"what": "raw MJX free body", "envs": n, "env_steps_per_s": n * steps / dt,
            "physics_steps_per_s": n * steps * 5 / dt, "compile_s": c}


def bench_native(n: int, steps: int, repeats: int) -> dict:
    m = Q.load_mj_model()
    nthread = os.cpu_count() or 1
    datas = [mujoco.MjData(m) for _ in range(nthread)]
    d = mujoco.MjData(m)
    d.qpos[:3] = [0.0, 0.0, 1.0]
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state0 = np.zeros(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, state0, spec)
    xfrc = np.zeros((m.nbody, 6))
    xfrc[Q.drone_body_id(), 2] = P.MASS0 * P.GRAVITY
    nphys = steps * 5
    control = np.tile(xfrc.reshape(1, 1, -1), (n, nphys, 1))
    initial = np.tile(state0, (n, 1))
    state = np.zeros((n, nphys, state0.size))
    sens = np.zeros((n, nphys, max(m.nsensordata, 1)))
    ts = []
    for i in range(repeats + 1):
        t0 = time.perf_counter()
        mj_rollout.rollout(m, datas, initial, control, control_spec=mujoco.mjtState.mjSTATE_XFRC_APPLIED,
                           state=state, sensordata=sens[..., : m.nsensordata] if m.nsensordata else None,
                           persistent_pool=True)
        if i:
            ts.append(time.perf_counter() - t0)
    dt = statistics.median(ts)
    return {"what": f"native MuJoCo rollout ({nthread} CPU threads)", "envs": n, "env_steps_per_s": n * steps / dt,
            "physics_steps_per_s": n * nphys / dt, "compile_s": 0.0}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--envs", default="1024,16384,65536")
    ap.add_argument("--steps", type=int, default=100, help="policy steps per timed call")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--native-envs", type=int, default=1024)
    ap.add_argument("--out", default=os.environ.get("OUT", "."))
    args = ap.parse_args()
    envs = [int(x) for x in args.envs.split(",")]
    rows = []
    for n in envs:
        for ctrl in ("parity", "cascade"):
            rows.append(bench_env(n, args.steps, ctrl, args.repeats))
            print(rows[-1], flush=True)
        rows.append(bench_raw_mjx(n, args.steps, args.repeats))
        print(rows[-1], flush=True)
    rows.append(bench_native(args.native_envs, args.steps, args.repeats))
    print(rows[-1], flush=True)
    native = rows[-1]["physics_steps_per_s"]
    out = {"versions": versions(), "cpu_count": os.cpu_count(), "rows": rows}
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "bench_sim.json").write_text(json.dumps(out, indent=2))
    print(f"\ndevice: {jax.devices()[0].device_kind}; jax {jax.__version__}; mujoco {mujoco.__version__}")
    print("| what | envs | env steps/s | physics steps/s | vs raw MJX | vs native CPU | compile s |")
    print("|---|---|---|---|---|---|---|")
    raw = {r["envs"]: r["physics_steps_per_s"] for r in rows if r["what"] == "raw MJX free body"}
    for r in rows:
        rr = raw.get(r["envs"])
        vs_raw = f"{r['physics_steps_per_s'] / rr:.2f}" if rr and not r["what"].startswith("native") else "-"
        print(f"| {r['what']} | {r['envs']} | {r['env_steps_per_s']:.3g} | {r['physics_steps_per_s']:.3g} | "
              f"{vs_raw} | {r['physics_steps_per_s'] / native:.1f}x | {r['compile_s']:.1f} |")


if __name__ == "__main__":
    main()
