"""End-to-end PPO benchmarks, one script so they share one process and its compiled programs:

  A. hover, 1 seed, GPU preset, deterministic evaluation after every chunk: wall time (compile included) until
     the normalized return reaches 0.88 without disturbance, with Table I randomization, parity environment.
  B. hover, 10 vmapped seeds, same per-seed budget: cost of 10 seeds vs 1 (train time ratio), final returns.
  C. gate, 10 vmapped seeds: final returns and learning curve.

    PYTHONUNBUFFERED=1 python experiments/bench_train.py [--steps 3e7] [--out DIR]
    python experiments/bench_train.py --only-a --cache /tmp/xla     # twice: cold, then warm compilation cache
    python experiments/bench_train.py --warm-start [--preset cpu --steps 5e5]   # both, side by side (below)

--warm-start runs A in fresh processes, one after another: with the traced programs kept beside the compilation
cache (the default) and without them (REFORMA_JAX_KEEP_TRACED=0: the XLA cache alone), each into its own fresh cache
folder, one cold process and two warm ones each; it writes DIR/bench_warm_start.json and prints a table.

Writes every run directory (metrics.jsonl, evals.json, learning_curve.png, summary.json) under --out and prints a
markdown table last.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import jax

from reforma_jax.config import build_config, parse_value
from reforma_jax.rundir import RunDir
from reforma_jax.train import run, versions


def first_reaching(evals: list[dict], level: float = 0.88) -> dict | None:
    """The first evaluation (evals.json's rows) where seed 0's normalized return reaches `level`; None if none does."""
    return next((e for e in evals if e["return_per_seed"][0] >= level), None)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=float, default=3e7, help="env steps per seed")
    ap.add_argument("--preset", default="gpu", help="training preset of every run (gpu, cpu, tiny)")
    ap.add_argument("--seeds", type=int, default=10, help="vmapped seeds of B and C")
    ap.add_argument("--tasks", default="hover,gate", help="C runs where this names gate")
    ap.add_argument("--out", default=os.environ.get("OUT", "bench_out"),
                    help="folder of the run directories (default: $OUT or bench_out)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a config override for every run, e.g. --set lr=1e-3")
    ap.add_argument("--rolah", action="store_true", help="also ROLAH on hover, 1 seed, same budget")
    ap.add_argument("--only-a", action="store_true", help="run A only (the time to 0.88)")
    ap.add_argument("--warm-start", action="store_true", help="A in fresh processes: cold, warm, warm; with and "
                    "without the kept traced programs (see above)")
    ap.add_argument("--cache", default=None, metavar="DIR",
                    help="persistent XLA compilation cache in DIR (run twice: the second run is the warm-cache time)")
    args = ap.parse_args()
    if args.warm_start:
        return warm_start(args)
    if args.cache:
        from reforma_jax.xla_cache import enable

        enable(args.cache)
    out = Path(args.out)
    extra = {k: parse_value(v) for k, v in (kv.split("=", 1) for kv in args.set)}
    results = {"versions": versions(), "runs": {}}

    def go(name, **over):
        cfg = build_config(args.preset, {"total_steps": int(args.steps), **extra, **over})
        d = out / name
        shutil.rmtree(d, ignore_errors=True)
        s = run(cfg, d, progress=False)
        evals = json.loads(RunDir(d).phase("phase1").evals.read_text())
        s["evals"] = evals
        results["runs"][name] = s
        (out / "bench_train.json").write_text(json.dumps(results, indent=2))
        print(name, {k: v for k, v in s.items() if k not in ("evals", "normalized_return_per_seed")}, flush=True)
        return s

    a = go("hover_1seed_eval", task="hover", seeds=1, eval_every=1)
    hit = first_reaching(a["evals"])
    if args.only_a:
        reached = (f"0.88 after {hit['env_steps']:,} env steps: {hit['train_s']:.1f} s of compile + training" if hit
                   else "0.88 not reached")
        print(f"compile {a['compile_s']:.1f} s; {reached} (cache: {args.cache or 'off'})")
        return
    b = go(f"hover_{args.seeds}seeds", task="hover", seeds=args.seeds)
    c = go(f"gate_{args.seeds}seeds", task="gate", seeds=args.seeds) if "gate" in args.tasks else None
    r = go("hover_rolah_1seed", task="hover", seeds=1, method="rolah", eval_every=1) if args.rolah else None

    print(f"\ndevice: {jax.devices()[0].device_kind}; jax {jax.__version__}; preset {args.preset}; "
          f"{int(args.steps):,} env steps/seed")
    print("| run | seeds | env steps/s (all seeds) | train s | compile s | wall s | normalized return |")
    print("|---|---|---|---|---|---|---|")
    for name, s in results["runs"].items():
        print(f"| {name} | {s['seeds']} | {s['env_steps_per_s']:.3g} | {s['train_s']:.1f} | {s['compile_s']:.1f} | "
              f"{s['wall_s']:.1f} | {s['normalized_return_mean']:.3f} ± {s['normalized_return_std']:.3f} |")
    if hit:
        print(f"hover reaches 0.88 (deterministic eval, {a['eval_episodes']} episodes) after {hit['env_steps']:,} "
              f"env steps: {hit['train_s']:.1f} s of compile + training ({hit['wall_s']:.1f} s wall incl. evals)")
    else:
        print("hover did not reach 0.88 within the budget; evals:", [round(e["return_per_seed"][0], 3)
                                                                      for e in a["evals"]])
    ratio = b["train_s"] / a["train_s"]
    print(f"{args.seeds} seeds vs 1 seed, same per-seed steps: train time ratio {ratio:.2f} (evals excluded)")
    if c:
        print(f"gate: {c['normalized_return_mean']:.3f} ± {c['normalized_return_std']:.3f}")
    if r:
        print(f"ROLAH vs PPO (hover, 1 seed, same protagonist budget): train time ratio "
              f"{r['train_s'] / a['train_s']:.2f}, wall ratio {r['wall_s'] / a['wall_s']:.2f}")


def warm_start(args: argparse.Namespace) -> None:
    out = Path(args.out)
    shutil.rmtree(out / "warm_start", ignore_errors=True)
    res: dict = {"versions": versions(), "settings": vars(args), "runs": []}
    for keep in ("1", "0"):
        cache = out / "warm_start" / f"cache_keep{keep}"
        for i, start in enumerate(("cold", "warm", "warm")):
            d = out / "warm_start" / f"keep{keep}_{i}"
            cmd = [sys.executable, __file__, "--only-a", "--cache", str(cache), "--out", str(d), "--preset",
                   args.preset, "--steps", str(args.steps), *[f"--set={kv}" for kv in args.set]]
            t0 = time.perf_counter()
            subprocess.run(cmd, check=True, env={**os.environ, "REFORMA_JAX_KEEP_TRACED": keep})
            wall = time.perf_counter() - t0
            a = json.loads((d / "bench_train.json").read_text())["runs"]["hover_1seed_eval"]
            hit = first_reaching(a["evals"])
            res["runs"].append({"traced_programs_kept": keep == "1", "cache": start, "process_wall_s": wall,
                                "compile_s": a["compile_s"], "train_s": a["train_s"], "run_wall_s": a["wall_s"],
                                "to_0.88_s": hit["train_s"] if hit else None,
                                "return": a["normalized_return_per_seed"][0]})
            (out / "bench_warm_start.json").write_text(json.dumps(res, indent=2))
    print(f"\ndevice: {jax.devices()[0].device_kind}; jax {jax.__version__}; preset {args.preset}; "
          f"{int(args.steps):,} env steps")
    print("| traced programs kept | cache | compile s | compile + training to 0.88 s | run wall s | process wall s | "
          "return |")
    print("|---|---|---|---|---|---|---|")
    for r in res["runs"]:
        to = f"{r['to_0.88_s']:.1f}" if r["to_0.88_s"] is not None else "not reached"
        print(f"| {'yes' if r['traced_programs_kept'] else 'no'} | {r['cache']} | {r['compile_s']:.2f} | {to} | "
              f"{r['run_wall_s']:.1f} | {r['process_wall_s']:.1f} | {r['return']!r} |")


if __name__ == "__main__":
    main()
