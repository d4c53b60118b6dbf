"""Multi-device scaling of training: env steps/s and wall time of the same training run on 1, 2, 4, 8
devices (the env batch sharded over them, reforma_jax/sharding.py). Counts above `jax.local_device_count()` are
skipped.

  weak:   envs per device fixed (--envs-per-device), so the global batch grows with the device count: the
          throughput a user gets by adding GPUs for more envs. Ideal: env steps/s × devices.
  strong: the global batch fixed (--num-envs): the same run, split over more devices. Ideal: train time / devices.

Every run trains --steps env steps per seed (whole chunks) with the given preset (default gpu); `train s` excludes
compilation and evaluation, `wall s` is the whole `train.run` (compile, final evaluation, checkpoint, export).

    PYTHONUNBUFFERED=1 python experiments/bench_scaling.py [--devices 1,2,4,8] [--mode weak|strong|both]
        [--method ppo] [--task hover] [--envs-per-device 8192] [--num-envs 8192] [--steps 1e8] [--out DIR]

Writes every run directory and bench_scaling.json under --out and prints a markdown table last.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path

import jax

from reforma_jax import sharding as shd
from reforma_jax.config import build_config, parse_value
from reforma_jax.train import run, versions


def valid_envs(n: int, *, k: int, env_shards: int, unroll: int, minibatches: int) -> int:
    """The largest env count ≤ n that the mesh and the config accept: a multiple of k × env shards (every attacker
    group split evenly over the env devices) with n × unroll divisible by the minibatch count."""
    step = max(k, 1) * env_shards
    n -= n % step
    while n > step and (n * unroll) % minibatches:
        n -= step
    if n < step:
        raise ValueError(f"no valid env count <= the requested one for k = {k}, {env_shards} env shards")
    return n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--devices", default="1,2,4,8", help="device counts to try (those above the local count skip)")
    ap.add_argument("--mode", default="weak", choices=("weak", "strong", "both"),
                    help="weak: envs per device fixed; strong: the global batch fixed; both (see above)")
    ap.add_argument("--method", default="ppo", help="the method every run trains")
    ap.add_argument("--task", default="hover", help="the task every run trains on")
    ap.add_argument("--seeds", type=int, default=1, help="vmapped seeds per run")
    ap.add_argument("--preset", default="gpu", help="training preset of every run (gpu, cpu, tiny)")
    ap.add_argument("--envs-per-device", type=int, default=8192, help="weak scaling: envs per device (per seed)")
    ap.add_argument("--num-envs", type=int, default=8192, help="strong scaling: global envs per seed")
    ap.add_argument("--steps", type=float, default=1e8, help="env steps per seed and run (REFORMA: phase 1)")
    ap.add_argument("--out", default=os.environ.get("OUT", "bench_out") + "/scaling",
                    help="folder of the run directories and bench_scaling.json (default: $OUT/scaling or "
                         "bench_out/scaling)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    extra = {k: parse_value(v) for k, v in (kv.split("=", 1) for kv in args.set)}
    local = jax.local_device_count()
    counts = [int(c) for c in args.devices.split(",") if c.strip()]
    skipped = [c for c in counts if c > local]
    counts = [c for c in counts if c <= local]
    if skipped:
        print(f"skipping device counts {skipped}: only {local} local device(s)", flush=True)
    modes = ("weak", "strong") if args.mode == "both" else (args.mode,)
    results = {"versions": versions(), "local_devices": local, "args": vars(args), "rows": []}

    for mode in modes:
        for d in counts:
            base = {"task": args.task, "method": args.method, "seeds": args.seeds, "total_steps": int(args.steps),
                    "eval_every": 0, "checkpoint_every": 10 ** 6, **extra}
            probe = build_config(args.preset, base)  # the preset's k, unroll and minibatches
            requested = args.envs_per_device * d if mode == "weak" else args.num_envs
            n = valid_envs(requested, k=probe.worst_k if probe.has_herd else 1,
                           env_shards=shd.mesh_shape(args.seeds, d)[1], unroll=probe.unroll,
                           minibatches=probe.ppo.num_minibatches)
            cfg = build_config(args.preset, {**base, "num_envs": n})
            run_dir = out / f"{mode}_{d}dev"
            shutil.rmtree(run_dir, ignore_errors=True)
            print(f"{mode}: {d} device(s), {n} envs/seed x {cfg.seeds} seed(s), {cfg.num_chunks} chunk(s) of "
                  f"{cfg.steps_per_iter * cfg.iters_per_chunk:,} env steps/seed ...", flush=True)
            t0 = time.perf_counter()
            s = run(cfg, run_dir, progress=False, devices=d)
            p1 = s["phase1"]
            row = {"mode": mode, "devices": d, "mesh": s["mesh"], "num_envs": n, "seeds": cfg.seeds,
                   "env_steps": p1["env_steps_per_seed"] * cfg.seeds, "env_steps_per_s": p1["env_steps_per_s"],
                   "train_s": p1["train_s"], "compile_s": p1["compile_s"], "wall_s": time.perf_counter() - t0,
                   "normalized_return_mean": s["normalized_return_mean"]}
            results["rows"].append(row)
            (out / "bench_scaling.json").write_text(json.dumps(results, indent=2))
            print({k: v for k, v in row.items() if k != "mesh"}, flush=True)

    print(f"\ndevice: {jax.devices()[0].device_kind} x {local}; jax {jax.__version__}; preset {args.preset}; "
          f"{args.task} / {args.method}; {int(args.steps):,} env steps/seed per run")
    print("| mode | devices | mesh (seeds x envs) | envs/seed | env steps/s | speed-up | efficiency | train s | "
          "compile s | wall s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for mode in modes:
        rows = [r for r in results["rows"] if r["mode"] == mode]
        base = next((r for r in rows if r["devices"] == 1), rows[0] if rows else None)
        for r in rows:
            speedup = r["env_steps_per_s"] / base["env_steps_per_s"]
            eff = speedup / (r["devices"] / base["devices"])
            m = r["mesh"]
            print(f"| {mode} | {r['devices']} | {m['seed_shards']} x {m['env_shards']} | {r['num_envs']} | "
                  f"{r['env_steps_per_s']:.3g} | {speedup:.2f} | {eff:.0%} | {r['train_s']:.1f} | "
                  f"{r['compile_s']:.1f} | {r['wall_s']:.1f} |")
    print(f"(speed-up: env steps/s over the {base['devices'] if base else 1}-device run of the same mode; "
          f"JSON: {out / 'bench_scaling.json'})")


if __name__ == "__main__":
    main()
