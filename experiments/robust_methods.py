"""Train every method on one task (seeds vmapped) and compare them in one process.

For each method: normalized return (deterministic, no disturbance) per seed; the return under a fresh learned
adversary at α_train (rl/attack.py: the strongest of --adv-seeds adversaries, each trained for --adv-iters PPO
iterations × --adv-envs envs × 32 steps against the frozen deployed policy); wall, train and compile time and
training env steps/s. For REFORMA / REFORMA-n also: the phase-2 MSE(z, ẑ) on held-out episodes and how well ẑ
tracks α (Spearman correlation between α and a linear read-out of the episode-mean ẑ, fitted on half the episodes
and tested on the other half).

    PYTHONUNBUFFERED=1 python experiments/robust_methods.py --task hover --seeds 5 --out $OUT/hover

Writes `<out>/robust_<task>.json` (every number, config, versions), learning curves, and prints a table last.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path

import numpy as np

from reforma_jax import evaluate, methods, tasks, train
from reforma_jax.config import ALPHA_TRAIN
from reforma_jax.latent import latent_diagnostics
from reforma_jax.runlog import versions

import common


def learned_attack(task_cfg, run_dir: Path, alpha: float, args) -> tuple[np.ndarray, np.ndarray]:
    """[seeds, adv_seeds] mean return of each trained seed's deployed policy against each fresh adversary, and
    [seeds] its undisturbed return on the same evaluation episodes (a paired comparison): the suite's programs."""
    _, policies = evaluate.load_run(run_dir)
    budget = evaluate.AttackBudget(seeds=args.adv_seeds, iterations=args.adv_iters, envs=args.adv_envs)
    per = evaluate.evaluate_policies(task_cfg, policies, episodes=args.episodes, fixed=("none",),
                                     learned=[("learned", alpha)], budget=budget)
    return np.asarray(per["learned:per_adversary"]), np.asarray(per["none"])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="hover")
    ap.add_argument("--methods", default=",".join(methods.names()))
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--steps", type=float, default=3e7)
    ap.add_argument("--adapt-steps", type=float, default=1e7)
    ap.add_argument("--controller", default="parity")
    ap.add_argument("--preset", default="gpu")
    ap.add_argument("--adv-seeds", type=int, default=3)
    ap.add_argument("--adv-iters", type=int, default=60)
    ap.add_argument("--adv-envs", type=int, default=2048)
    ap.add_argument("--episodes", type=int, default=512)
    ap.add_argument("--budget-s", type=float, default=1e9, help="skip the remaining methods past this wall time")
    ap.add_argument("--out", default=os.environ.get("OUT", "robust_out"))
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    res = {"versions": versions(), "args": vars(args), "alpha_train": ALPHA_TRAIN, "runs": {}}
    task_cfg = tasks.task_config(args.task, controller=args.controller)
    for method in args.methods.split(","):
        if time.perf_counter() - t0 > args.budget_s:
            print(f"skipping {method}: past --budget-s", flush=True)
            continue
        cfg = common.method_config(args.preset, args.task, method, seeds=args.seeds, steps=args.steps,
                                   adapt_steps=args.adapt_steps, controller=args.controller)
        d = Path("/tmp/robust") / f"{args.task}_{method}"
        shutil.rmtree(d, ignore_errors=True)
        try:
            s = train.run(cfg, d, progress=False)
            for png in d.glob("learning_curve*.png"):
                shutil.copy(png, out / f"{args.task}_{method}_{png.name}")
            t1 = time.perf_counter()
            att, clean = learned_attack(task_cfg, d, ALPHA_TRAIN, args)
            s["undisturbed_same_episodes"] = {"per_seed": clean.tolist(), "mean": float(clean.mean()),
                                              "std": float(clean.std())}
            s["learned_alpha_train"] = {"per_seed_per_adv": att.round(4).tolist(),
                                        "strongest_per_seed": att.min(1).tolist(),
                                        "mean": float(att.min(1).mean()), "std": float(att.min(1).std()),
                                        "seconds": time.perf_counter() - t1}
            if cfg.has_adaptation:
                s["latent"] = latent_diagnostics(cfg, d)
            s["config"] = cfg.to_dict()
            res["runs"][method] = s
            lat = s.get("latent", {})
            print(f"{args.task}/{method}: {s['normalized_return_mean']:.3f} ± {s['normalized_return_std']:.3f} "
                  f"undisturbed, {s['learned_alpha_train']['mean']:.3f} learned α={ALPHA_TRAIN}; wall "
                  f"{s['wall_s']:.0f} s, train {s['train_s']:.0f} s; {lat}", flush=True)
        except Exception as e:  # one failed method keeps the other rows
            import traceback

            traceback.print_exc()
            print(f"{args.task}/{method} failed: {e}", flush=True)
        res["wall_s"] = time.perf_counter() - t0
        (out / f"robust_{args.task}.json").write_text(json.dumps(res, indent=2))
    table(res, args)


def table(res: dict, args) -> None:
    device = res.get("versions", {}).get("devices", ["?"])[0]  # the result's device, not this machine's
    print(f"\ndevice {device}; task {args.task} ({args.controller}); α_train = {ALPHA_TRAIN}; "
          f"{args.seeds} seeds; {int(args.steps):,} env steps/seed (REFORMA + {int(args.adapt_steps):,} in phase 2)")
    print("| method | no disturbance | same episodes as the attack | learned α_train (strongest) | wall s | train s | "
          "compile s | env steps/s | phase-2 MSE | Spearman(α, ẑ read-out) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for m, s in res["runs"].items():
        lat = s.get("latent")
        extra = (f"{lat['mse_mean']:.4f} (var z {lat['z_var_mean']:.3f}) | {lat['spearman_mean']:.2f}" if lat
                 else "– | –")
        la, cl = s["learned_alpha_train"], s["undisturbed_same_episodes"]
        print(f"| {m} | {s['normalized_return_mean']:.3f} ± {s['normalized_return_std']:.3f} | {cl['mean']:.3f} ± "
              f"{cl['std']:.3f} | {la['mean']:.3f} ± "
              f"{la['std']:.3f} | {s['wall_s']:.0f} | {s['train_s']:.0f} | {s['compile_s']:.0f} | "
              f"{s['env_steps_per_s']:.3g} | {extra} |")
    r = res["runs"]
    for a, b in (("rolah", "ppo"), ("reforma", "rolah"), ("rarl", "ppo")):
        if a in r and b in r:
            print(f"{a} / {b}: wall {r[a]['wall_s'] / r[b]['wall_s']:.2f}x, "
                  f"train {r[a]['train_s'] / r[b]['train_s']:.2f}x")


if __name__ == "__main__":
    main()
