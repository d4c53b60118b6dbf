"""Fig. 4 (paper §IV-D3) for one trained REFORMA run: the 8 components of ẑ_t = ρ(history) over one long episode
whose α steps up every --every steps, next to the privileged z_t = μ(e_t, …) and a linear read-out of α from each.
(`python -m reforma_jax.reproduce` makes the paper's Fig. 4 on the gate task; this script draws it for any run.)

    python experiments/fig4_latent.py --run RUN --out experiments/results/figures
    python experiments/fig4_latent.py --run RUN --preset tiny --out /tmp/fig4   # CPU smoke run

RUN is a run directory of a method with a phase 2 (REFORMA, REFORMA-n); seed --seed-index is flown. The staircase
is α = --levels × α_train (default 0, 0.25, …, 1.25 × α_train: the last step lies beyond the training range
[0, 1.2 α_train]). The deployed policy flies --stair-episodes randomized drones through it (the longest-surviving
one is plotted) and --calib-episodes drones at constant α spread over [0, max level], on which the read-out
α ≈ w·[ẑ, 1] is fitted (reforma_jax/latent.py). The attacker is deterministic: --adversary fresh (default) = the
strongest of --adv-seeds fresh adversaries trained against the frozen deployed policy at α_train (rl/attack.py);
--adversary herd = the run's strongest herd adversary at the end of phase 1 (what attacked in phase 2). Writes
`fig4_latent_<task>.{json,png}` to --out and prints a per-level table.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from reforma_jax import latent, tasks
from reforma_jax.config import ALPHA_TRAIN
from reforma_jax.rl import attack
from reforma_jax.runlog import versions, write_json

# Knob defaults per preset (gpu: one H100 in a few minutes; tiny: a CPU smoke run).
DEFAULTS = {
    "gpu": dict(every=200, stair_episodes=16, calib_episodes=64, adv_seeds=3, adv_iters=40, adv_envs=2048,
                adv_unroll=32, adv_minibatches=4, adv_episodes=256),
    "tiny": dict(every=40, stair_episodes=4, calib_episodes=8, adv_seeds=1, adv_iters=2, adv_envs=16, adv_unroll=8,
                 adv_minibatches=2, adv_episodes=8),
}
LEVELS = (0.0, 0.25, 0.5, 0.75, 1.0, 1.25)  # × α_train


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, help="a run directory of REFORMA or REFORMA-n (its phase-2 checkpoint)")
    ap.add_argument("--preset", default="gpu", choices=tuple(DEFAULTS), help="knob defaults")
    ap.add_argument("--seed-index", type=int, default=0, help="which seed of the run to fly")
    ap.add_argument("--levels", default=",".join(f"{x:g}" for x in LEVELS), help="staircase, multiples of α_train")
    ap.add_argument("--every", type=int, default=None, help="steps per staircase level")
    ap.add_argument("--episode-steps", type=int, default=None, help="steps of the episode (default levels × every)")
    ap.add_argument("--stair-episodes", type=int, default=None,
                    help="drones flown through the staircase (default: the preset's)")
    ap.add_argument("--calib-episodes", type=int, default=None,
                    help="drones at constant α that fit the read-out (default: the preset's)")
    ap.add_argument("--adversary", default="fresh", choices=("fresh", "herd"),
                    help="fresh: the strongest of --adv-seeds trained now; herd: the run's strongest herd adversary")
    ap.add_argument("--adv-seeds", type=int, default=None, help="fresh adversaries (default: the preset's)")
    ap.add_argument("--adv-iters", type=int, default=None,
                    help="PPO iterations per fresh adversary (default: the preset's)")
    ap.add_argument("--adv-envs", type=int, default=None,
                    help="envs of each fresh adversary's PPO iterations (default: the preset's)")
    ap.add_argument("--adv-episodes", type=int, default=None, help="episodes that pick the strongest adversary")
    ap.add_argument("--seed", type=int, default=0, help="seed of the adversaries and the evaluation episodes")
    ap.add_argument("--out", default="experiments/results/figures", help="folder of fig4_latent_<task>.json|png")
    return ap


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = parser()
    args = ap.parse_args(argv)
    knobs = DEFAULTS[args.preset]
    for k, v in knobs.items():
        if getattr(args, k, None) is None:
            setattr(args, k, v)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    levels = [float(x) for x in args.levels.split(",")]
    T = args.episode_steps or len(levels) * args.every
    stairs = latent.staircase(np.float32(levels) * ALPHA_TRAIN, args.every)
    schedule = stairs[np.minimum(np.arange(T), len(stairs) - 1)]  # the last level holds past the staircase
    cfg, carry = latent.load_phase2(args.run)
    policy, prot, herd_adv = latent.seed_parts(cfg, carry, args.seed_index)
    adv_info: dict[str, Any] = {"kind": args.adversary}
    if args.adversary == "fresh":
        t1 = time.perf_counter()
        adversary, scores = latent.fresh_adversary(
            cfg.task_config(), policy, ALPHA_TRAIN,
            attack.AttackBudget(seeds=args.adv_seeds, iterations=args.adv_iters, envs=args.adv_envs,
                                unroll=knobs["adv_unroll"], minibatches=knobs["adv_minibatches"]),
            episodes=args.adv_episodes, seed=args.seed)
        adv_info.update({"alpha": ALPHA_TRAIN, "seeds": args.adv_seeds, "iterations": args.adv_iters,
                         "envs": args.adv_envs, "unroll": knobs["adv_unroll"],
                         "return_per_adv_seed_at_alpha_train": scores, "seconds": time.perf_counter() - t1})
        print(f"fresh adversaries at α_train = {ALPHA_TRAIN}: returns {np.round(scores, 3).tolist()}", flush=True)
    else:
        adversary = herd_adv
    env = tasks.Env(latent.long_task(cfg, T))
    t1 = time.perf_counter()
    data = latent.figure4_data(env, policy, adversary, schedule, prot=prot, stair_episodes=args.stair_episodes,
                               calib_episodes=args.calib_episodes, seed=args.seed)
    res = {"figure": "fig4", "command": " ".join(["python", "experiments/fig4_latent.py", *(argv or sys.argv[1:])]),
           "versions": versions(), "args": vars(args), "task": cfg.task, "method": cfg.method,
           "controller": cfg.controller, "physics": cfg.physics, "run_dir": str(args.run),
           "seed_index": args.seed_index,
           "alpha_train": ALPHA_TRAIN, "levels_x_alpha_train": levels, "every": args.every, "adversary": adv_info,
           "trace_s": time.perf_counter() - t1, **data, "wall_s": time.perf_counter() - t0}
    name = f"fig4_latent_{cfg.task}"
    write_json(out / f"{name}.json", res)
    latent.plot(res, out / f"{name}.png", title=latent.title(res))
    print(latent.table(res))
    return res


if __name__ == "__main__":
    main()
