"""α calibration (SPEC §6): learned-adversary attacks on a frozen, trained PPO hover policy over the
α grid; α_train = the smallest α at which the strongest of several fresh adversaries (fixed budget) lowers the
normalized return by at least a third (else 0.4).

    PYTHONUNBUFFERED=1 python experiments/calibrate_alpha.py [--run-dir RUN] [--out DIR]

Without --run-dir it first trains PPO on hover with the GPU preset (1 seed). Writes alpha_calibration.json and
alpha_calibration.png to --out and prints a table last.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from reforma_jax import prng, tasks
from reforma_jax.checkpoint import CheckpointError
from reforma_jax.config import build_config
from reforma_jax.policy import act_fn, load_policy
from reforma_jax.rl import attack, rollout
from reforma_jax.rundir import RunDir
from reforma_jax.runlog import write_json
from reforma_jax.train import run, versions
from reforma_jax.treeutil import stack

GRID = (0.01, 0.02, 0.05, 0.1, 0.2, 0.3, 0.4)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run-dir", default=None, help="a trained PPO hover run (default: train one now)")
    ap.add_argument("--preset", default="gpu", help="training preset of the PPO run trained without --run-dir")
    ap.add_argument("--adv-seeds", type=int, default=4, help="fresh adversaries per α (the strongest counts)")
    ap.add_argument("--adv-envs", type=int, default=2048, help="envs of each adversary's PPO iterations")
    ap.add_argument("--adv-iters", type=int, default=100, help="PPO iterations of 32 steps per adversary")
    ap.add_argument("--episodes", type=int, default=512, help="evaluation episodes (the same at every α)")
    ap.add_argument("--out", default=os.environ.get("OUT", "."),
                    help="folder of alpha_calibration.json|png (default: $OUT or .)")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    run_dir = Path(args.run_dir) if args.run_dir else Path("/tmp/calib_ppo_hover")
    if not args.run_dir:
        run(build_config(args.preset, {"task": "hover"}), run_dir, progress=False)
    try:  # the run's own env: its task, controller and physics (a cascade or mjx run is attacked as it trained)
        task_cfg = RunDir(run_dir).read_config().task_config()
        prot, _ = load_policy(RunDir(run_dir).policy(0))
    except CheckpointError as e:  # not a run directory, no exported policy, an invalid config
        ap.error(str(e))
    print(f"protagonist loaded from {run_dir} ({time.perf_counter() - t0:.0f} s): {task_cfg.name}, "
          f"{task_cfg.sim.controller} controller, {task_cfg.sim.physics} physics", flush=True)
    env = tasks.Env(task_cfg)
    budget = attack.AttackBudget(seeds=args.adv_seeds, iterations=args.adv_iters, envs=args.adv_envs, unroll=32)
    keys = jax.random.split(jax.random.PRNGKey(2026), args.episodes)
    base = float(jnp.mean(jax.jit(lambda k: rollout.episode_returns(env, act_fn(prot), k))(keys)))
    rows = []
    for alpha in GRID:
        t1 = time.perf_counter()
        key = prng.stream(jax.random.PRNGKey(2026), f"calibrate/alpha={alpha:g}")
        per_seed = np.asarray(attack.learned_attack(env, stack([prot]), alpha, budget, key[None], keys).returns[0])
        rows.append({"alpha": alpha, "return_per_adv_seed": per_seed.tolist(), "strongest": float(per_seed.min()),
                     "drop": float(1 - per_seed.min() / base), "seconds": time.perf_counter() - t1})
        print(rows[-1], flush=True)
    chosen = next((r["alpha"] for r in rows if r["drop"] >= 1 / 3), 0.4)
    res = {"undisturbed_return": base, "rows": rows, "alpha_train": chosen, "rule": "smallest α with drop >= 1/3",
           "adversary_budget": budget.as_dict(),
           "eval_episodes": args.episodes, "protagonist_run": str(run_dir),
           "task": dataclasses.asdict(task_cfg), "versions": versions(),
           "wall_s": time.perf_counter() - t0}
    write_json(out / "alpha_calibration.json", res)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot([r["alpha"] for r in rows], [r["strongest"] for r in rows], "o-", label="strongest learned adversary")
    ax.axhline(base, color="gray", ls="--", label="no disturbance")
    ax.axhline(2 / 3 * base, color="C3", ls=":", label="2/3 of undisturbed")
    ax.axvline(chosen, color="C2", lw=0.8, label=f"α_train = {chosen}")
    ax.set_xscale("log")
    ax.set_xlabel("α")
    ax.set_ylabel("normalized return (hover, trained PPO)")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "alpha_calibration.png", dpi=120)
    print(f"\ndevice {jax.devices()[0].device_kind}; undisturbed {base:.3f}")
    print("| α | strongest adversary return | drop |\n|---|---|---|")
    for r in rows:
        print(f"| {r['alpha']} | {r['strongest']:.3f} | {r['drop']:.1%} |")
    print(f"α_train = {chosen}")


if __name__ == "__main__":
    main()
