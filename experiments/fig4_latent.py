"""Fig. 4 (paper §IV-D3): the 8 components of ẑ_t = ρ(history) over one long gate episode whose α steps up every
200 steps, next to the privileged z_t = μ(e_t, …) and a linear read-out of α from each.

    PYTHONUNBUFFERED=1 python experiments/fig4_latent.py --task gate --seeds 1 --steps 2e7 --adapt-steps 5e6
    python experiments/fig4_latent.py --run runs/gate-reforma        # an existing REFORMA run (checkpoints_phase2/)
    python experiments/fig4_latent.py --preset tiny --out /tmp/fig4  # CPU smoke run (~1–2 min)

Without --run it first trains REFORMA on --task (--seeds seeds vmapped, phase 1 --steps, phase 2 --adapt-steps);
seed --seed-index is flown. The staircase is α = --levels × α_train (default 0, 0.25, …, 1.25 × α_train: the last
step lies beyond the training range [0, 1.2 α_train]), each held --every steps, --episode-steps in all (the episode
is lengthened to match). The deployed policy (policy.act: π with ẑ from ρ over the history) flies
--stair-episodes randomized drones through it (the longest-surviving one is plotted) and --calib-episodes drones
at constant α spread over [0, max level], on which the read-out α ≈ w·[ẑ, 1] is fitted (reforma_jax/latent.py).
The attacker is deterministic: --adversary fresh (default) = the strongest of --adv-seeds fresh adversaries trained
against the frozen deployed policy at α_train (rl/attack.py, --adv-iters × --adv-envs × 32 steps each); --adversary
herd = the run's strongest herd adversary at the end of phase 1 (what attacked in phase 2). Writes
`fig4_latent_<task>.{json,png}` to --out and prints a per-level table last.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from reforma_jax import latent, methods, tasks
from reforma_jax.config import ALPHA_TRAIN
from reforma_jax.runlog import versions

import common

# Knob defaults per preset (gpu: one H100 in a few minutes; tiny: a CPU smoke run).
DEFAULTS = {
    "gpu": dict(seeds=1, steps=2e7, adapt_steps=5e6, every=200, stair_episodes=16,
                calib_episodes=64, adv_seeds=3, adv_iters=40, adv_envs=2048, adv_unroll=32, adv_episodes=256),
    "cpu": dict(seeds=1, steps=8e6, adapt_steps=1e6, every=200, stair_episodes=8,
                calib_episodes=32, adv_seeds=2, adv_iters=20, adv_envs=256, adv_unroll=32, adv_episodes=64),
    "tiny": dict(seeds=1, steps=1024, adapt_steps=256, every=40, stair_episodes=4,
                 calib_episodes=8, adv_seeds=1, adv_iters=2, adv_envs=16, adv_unroll=8, adv_episodes=8),
}
LEVELS = (0.0, 0.25, 0.5, 0.75, 1.0, 1.25)  # × α_train


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="gate")
    ap.add_argument("--controller", default="parity")
    ap.add_argument("--method", default="reforma", choices=[m.name for m in methods.METHODS.values() if m.adaptation])
    ap.add_argument("--preset", default="gpu", choices=tuple(DEFAULTS), help="training preset and knob defaults")
    ap.add_argument("--run", default=None, help="an existing REFORMA run dir (skips training)")
    ap.add_argument("--work", default="/tmp/fig4_runs", help="where a trained run goes")
    ap.add_argument("--seeds", type=int, default=None)
    ap.add_argument("--seed-index", type=int, default=0, help="which seed of the run to fly")
    ap.add_argument("--steps", type=float, default=None, help="phase-1 env steps per seed")
    ap.add_argument("--adapt-steps", type=float, default=None, help="phase-2 env steps per seed")
    ap.add_argument("--levels", default=",".join(f"{x:g}" for x in LEVELS), help="staircase, multiples of α_train")
    ap.add_argument("--every", type=int, default=None, help="steps per staircase level")
    ap.add_argument("--episode-steps", type=int, default=None, help="steps of the episode (default levels × every)")
    ap.add_argument("--stair-episodes", type=int, default=None)
    ap.add_argument("--calib-episodes", type=int, default=None)
    ap.add_argument("--adversary", default="fresh", choices=("fresh", "herd"))
    ap.add_argument("--adv-seeds", type=int, default=None)
    ap.add_argument("--adv-iters", type=int, default=None)
    ap.add_argument("--adv-envs", type=int, default=None)
    ap.add_argument("--adv-episodes", type=int, default=None, help="episodes that pick the strongest adversary")
    ap.add_argument("--seed", type=int, default=0, help="seed of the adversaries and the evaluation episodes")
    ap.add_argument("--out", default="experiments/results/figures")
    return ap


def main(argv: list[str] | None = None) -> dict:
    ap = parser()
    args, out = common.parse(ap, argv, DEFAULTS)
    t0 = time.perf_counter()
    levels = [float(x) for x in args.levels.split(",")]
    T = args.episode_steps or len(levels) * args.every
    stairs = latent.staircase(np.float32(levels) * ALPHA_TRAIN, args.every)
    schedule = stairs[np.minimum(np.arange(T), len(stairs) - 1)]  # the last level holds past the staircase
    training = None
    if args.run is None:
        cfg = common.method_config(args.preset, args.task, args.method, seeds=args.seeds, steps=args.steps,
                                   adapt_steps=args.adapt_steps, controller=args.controller)
        run_dir = Path(args.work) / f"{args.task}_{args.method}"
        training = common.train_fresh(cfg, run_dir)
    else:
        run_dir = Path(args.run)
    cfg, carry = latent.load_phase2(run_dir)
    policy, prot, herd_adv = latent.seed_parts(cfg, carry, args.seed_index)
    adv_info: dict = {"kind": args.adversary}
    if args.adversary == "fresh":
        t1 = time.perf_counter()
        adversary, scores = latent.fresh_adversary(
            cfg.task_config(), policy, ALPHA_TRAIN, seeds=args.adv_seeds, iterations=args.adv_iters,
            envs=args.adv_envs, unroll=DEFAULTS[args.preset]["adv_unroll"], episodes=args.adv_episodes,
            minibatches=4 if args.preset != "tiny" else 2, seed=args.seed)
        adv_info.update({"alpha": ALPHA_TRAIN, "seeds": args.adv_seeds, "iterations": args.adv_iters,
                         "envs": args.adv_envs, "unroll": DEFAULTS[args.preset]["adv_unroll"],
                         "return_per_adv_seed_at_alpha_train": scores, "seconds": time.perf_counter() - t1})
        print(f"fresh adversaries at α_train = {ALPHA_TRAIN}: returns {np.round(scores, 3).tolist()}", flush=True)
    else:
        adversary = herd_adv
    env = tasks.Env(latent.long_task(cfg, T))
    t1 = time.perf_counter()
    data = latent.figure4_data(env, policy, adversary, schedule, prot=prot, stair_episodes=args.stair_episodes,
                               calib_episodes=args.calib_episodes, seed=args.seed)
    res = {"figure": "fig4", "command": common.command(argv, "fig4_latent.py"), "versions": versions(),
           "args": vars(args),
           "task": cfg.task, "method": cfg.method, "controller": cfg.controller, "run_dir": str(run_dir),
           "seed_index": args.seed_index, "alpha_train": ALPHA_TRAIN, "levels_x_alpha_train": levels,
           "every": args.every, "adversary": adv_info, "training": training, "trace_s": time.perf_counter() - t1,
           **data, "wall_s": time.perf_counter() - t0}
    name = f"fig4_latent_{cfg.task}"
    (out / f"{name}.json").write_text(json.dumps(res, allow_nan=True))
    latent.plot(res, out / f"{name}.png", title=title(res))
    print_table(res)
    return res


def title(res: dict) -> str:
    adv = res["adversary"]
    who = (f"fresh adversary trained at α_train = {adv['alpha']:g}" if adv["kind"] == "fresh"
           else "the run's strongest herd adversary")
    run = f"{res['task']} / {res['method']}" + (f" ({res['controller']})" if res.get("controller") != "parity" else "")
    return (f"{run}: ẑ_t under an α staircase ({who})" + ("; dashed: z_t = μ(e_t, …)" if res.get("has_z") else ""))


def print_table(res: dict) -> None:
    rz = res["readout_z_hat"]
    print(f"\n{res['task']} / {res['method']} ({res['run_dir']}, seed {res['seed_index']}); adversary "
          f"{res['adversary']['kind']}; {res['steps']} steps, α steps every {res['every']}; staircase returns "
          f"{np.mean(res['stair_returns']):.3f} over {res['stair_episodes']} drones; read-out from ẑ on held-out "
          f"calibration episodes: R² {rz['r2_heldout']:.2f}, Spearman {rz['spearman_heldout']:.2f}"
          + (f"; from z: R² {res['readout_z']['r2_heldout']:.2f}" if res.get("has_z") else ""))
    print("| α | α / α_train | mean α̂ (ẑ) | mean α̂ (z) | ‖Δ mean ẑ‖ vs previous level | drones alive |")
    print("|---|---|---|---|---|---|")
    prev = None
    for lv in res["per_level"]:
        m = None if lv.get("mean_z_hat") is None else np.asarray(lv["mean_z_hat"])
        d = "–" if prev is None or m is None else f"{np.linalg.norm(m - prev):.3f}"
        az = f"{lv['alpha_hat_z']:.3f}" if "alpha_hat_z" in lv else "–"
        print(f"| {lv['alpha']:.3f} | {lv['alpha'] / res['alpha_train']:.2f} | {lv['alpha_hat_z_hat']:.3f} | {az} | "
              f"{d} | {lv['alive_episodes']} |")
        prev = m if m is not None else prev


if __name__ == "__main__":
    main()
