"""Herd benchmarks (issue 4): ROLAH vs PPO wall time for the same protagonist budget, and the normalized returns of
PPO, RARL and ROLAH without disturbance and under a fresh learned adversary at α_train (a quick check; the full
suite is issue 6).

    PYTHONUNBUFFERED=1 python experiments/bench_herd.py [--alpha-json alpha_calibration.json] [--tasks hover]

Prints a table last; writes bench_herd.json (and each run's curve) to --out.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from reforma_jax import tasks
from reforma_jax.config import ALPHA_TRAIN, build_config
from reforma_jax.policy import load_policy
from reforma_jax.rl import attack, herd, ppo
from reforma_jax.sim.params import PRIV_DIM
from reforma_jax.train import make_train, run, versions


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--alpha-json", default=None, help="calibration result; default: config.ALPHA_TRAIN")
    ap.add_argument("--steps", type=float, default=3e7)
    ap.add_argument("--tasks", default="hover")
    ap.add_argument("--methods", default="ppo,rolah,rarl")
    ap.add_argument("--adv-seeds", type=int, default=4)
    ap.add_argument("--adv-iters", type=int, default=100)
    ap.add_argument("--budget-s", type=float, default=1e9, help="skip remaining runs past this wall time")
    ap.add_argument("--out", default=os.environ.get("OUT", "bench_out"))
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    alpha = json.loads(Path(args.alpha_json).read_text())["alpha_train"] if args.alpha_json else ALPHA_TRAIN
    t0 = time.perf_counter()
    res = {"versions": versions(), "alpha_train": alpha, "runs": {}}
    for task in args.tasks.split(","):
        for method in args.methods.split(","):
            if time.perf_counter() - t0 > args.budget_s:
                print(f"skipping {task}/{method}: past --budget-s", flush=True)
                continue
            over = {"task": task, "method": method, "total_steps": int(args.steps), "seeds": 1}
            if method != "ppo":
                over["alpha"] = alpha
            try:
                res["runs"][f"{task}_{method}"] = one(task, method, over, alpha, args, out)
            except Exception as e:  # keep the other rows of a device session
                import traceback

                traceback.print_exc()
                print(f"{task}/{method} failed: {e}", flush=True)
            (out / "bench_herd.json").write_text(json.dumps(res, indent=2))
    _table(res, args, alpha)


def one(task, method, over, alpha, args, out) -> dict:
    cfg = build_config("gpu", over)
    d = Path("/tmp/bench_herd") / f"{task}_{method}"
    shutil.rmtree(d, ignore_errors=True)
    s = run(cfg, d, progress=False)
    shutil.copy(d / "learning_curve.png", out / f"{task}_{method}_curve.png")
    # a fresh learned adversary at α_train against the frozen trained protagonist (strongest of seeds)
    env = make_train(build_config("gpu", {"task": task})).env
    prot, _ = load_policy(d / "policy_seed0")
    fn = attack.make_attack(env, ppo.PPOConfig(num_minibatches=4), 2048, 32, args.adv_iters)
    fresh = herd.init_herd(jax.random.PRNGKey(8), args.adv_seeds, tasks.STATE_DIM, PRIV_DIM, tasks.ACT_DIM,
                           ppo.PPOConfig(num_minibatches=4))
    advs, _ = jax.jit(jax.vmap(fn, in_axes=(None, 0, 0, None)))(
        prot, fresh, jax.random.split(jax.random.PRNGKey(7), args.adv_seeds), jnp.float32(alpha))
    keys = jax.random.split(jax.random.PRNGKey(2027), 512)
    ev = jax.jit(jax.vmap(lambda a: attack.attacked_returns(env, prot, a, keys, jnp.float32(alpha))))
    attacked = np.asarray(ev(advs.params)).mean(axis=1)
    s["learned_alpha_train_per_adv_seed"] = attacked.tolist()
    s["learned_alpha_train"] = float(attacked.min())
    print(f"{task}/{method}: {s['normalized_return_mean']:.3f} undisturbed, {s['learned_alpha_train']:.3f} "
          f"learned α={alpha}; wall {s['wall_s']:.1f} s, train {s['train_s']:.1f} s, compile "
          f"{s['compile_s']:.1f} s, {s['env_steps_per_s']:.3g} env steps/s", flush=True)
    return s




def _table(res, args, alpha) -> None:
    print(f"\ndevice {jax.devices()[0].device_kind}; α_train = {alpha}; {int(args.steps):,} protagonist env steps")
    print("| task | method | no disturbance | learned α_train (strongest of seeds) | train s | compile s | "
          "env steps/s |")
    print("|---|---|---|---|---|---|---|")
    for s in res["runs"].values():
        print(f"| {s['task']} | {s['method']} | {s['normalized_return_mean']:.3f} | {s['learned_alpha_train']:.3f} | "
              f"{s['train_s']:.1f} | {s['compile_s']:.1f} | {s['env_steps_per_s']:.3g} |")
    for task in args.tasks.split(","):
        p, r = res["runs"].get(f"{task}_ppo"), res["runs"].get(f"{task}_rolah")
        if p and r:
            print(f"{task}: ROLAH / PPO wall {r['wall_s'] / p['wall_s']:.2f}x, "
                  f"train {r['train_s'] / p['train_s']:.2f}x")


if __name__ == "__main__":
    main()
