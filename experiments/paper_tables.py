"""Reproduce the paper's Table II (hover) and Table III (gate): train every method with --seeds seeds (vmapped) and
run the whole evaluation suite (`reforma_jax.evaluate`) on the same episodes for all of them.

    PYTHONUNBUFFERED=1 python experiments/paper_tables.py --task hover --out experiments/results
    PYTHONUNBUFFERED=1 python experiments/paper_tables.py --task gate --controller cascade --out experiments/results

Writes `table2_hover[_cascade].{json,md,png}` or `table3_gate[_cascade].{json,md,png}`: the paper's values side by
side, the exact command, every config, versions, device and wall times. `--steps` below what convergence needs is
stated in the markdown file's header.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

from reforma_jax import evaluate, train
from reforma_jax.config import build_config
from reforma_jax.runlog import versions

METHODS = ("ppo", "rarl", "rolah", "reforma", "reforma-n")
# The paper's Tables II and III (conditions named as in reforma_jax.evaluate; learned rows at its literal α).
_ROWS = ("none", "noiseX", "noiseY", "noiseZ", "randomX", "randomY", "randomZ", "learned@0.005", "learned@0.01",
         "learned@0.015", "noise", "random", "learned", "overall")
_PAPER_COLUMNS = ("ppo", "rarl", "rolah", "reforma")
_PAPER = {
    "hover": ((0.90, 0.85, 0.86, 0.88), (0.74, 0.75, 0.79, 0.77), (0.75, 0.75, 0.80, 0.82), (0.70, 0.76, 0.80, 0.78),
              (0.77, 0.78, 0.80, 0.77), (0.75, 0.77, 0.75, 0.81), (0.26, 0.43, 0.59, 0.65), (0.20, 0.36, 0.47, 0.52),
              (0.19, 0.30, 0.38, 0.51), (0.17, 0.24, 0.34, 0.45), (0.73, 0.75, 0.80, 0.79), (0.59, 0.66, 0.72, 0.74),
              (0.19, 0.30, 0.40, 0.49), (0.54, 0.60, 0.66, 0.70)),
    "gate": ((0.87, 0.88, 0.90, 0.88), (0.79, 0.81, 0.89, 0.86), (0.78, 0.88, 0.84, 0.84), (0.66, 0.50, 0.78, 0.75),
             (0.25, 0.71, 0.88, 0.83), (0.71, 0.82, 0.87, 0.82), (0.27, 0.39, 0.36, 0.45), (0.23, 0.27, 0.41, 0.50),
             (0.18, 0.20, 0.34, 0.41), (0.11, 0.15, 0.12, 0.25), (0.74, 0.73, 0.84, 0.82), (0.39, 0.64, 0.70, 0.70),
             (0.17, 0.21, 0.29, 0.39), (0.49, 0.56, 0.64, 0.66)),
}


def paper_values(task: str) -> dict[str, dict[str, float]]:
    """{method: {row: value}} of the paper's table for `task` (no REFORMA-n column in the paper)."""
    return {m: {r: vals[j] for r, vals in zip(_ROWS, _PAPER[task], strict=True)} for j, m in enumerate(_PAPER_COLUMNS)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", choices=("hover", "gate"), default="hover")
    ap.add_argument("--controller", default="parity")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--steps", type=float, default=3e7)
    ap.add_argument("--adapt-steps", type=float, default=1e7)
    ap.add_argument("--preset", default="gpu")
    ap.add_argument("--episodes", type=int, default=1024)
    ap.add_argument("--adv-seeds", type=int, default=evaluate.AttackBudget.seeds)
    ap.add_argument("--adv-iters", type=int, default=evaluate.AttackBudget.iterations)
    ap.add_argument("--adv-envs", type=int, default=evaluate.AttackBudget.envs)
    ap.add_argument("--runs", default="/tmp/paper_tables", help="where the trained runs go")
    ap.add_argument("--out", default="experiments/results")
    args = ap.parse_args()
    t0 = time.perf_counter()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    name = f"table{2 if args.task == 'hover' else 3}_{args.task}" + ("" if args.controller == "parity"
                                                                     else f"_{args.controller}")
    run_dirs, train_summaries = [], {}
    for method in args.methods.split(","):
        over = {"task": args.task, "method": method, "seeds": args.seeds, "total_steps": int(args.steps),
                "controller": args.controller}
        if method.startswith("reforma"):
            over["adapt_steps"] = int(args.adapt_steps)
        cfg = build_config(args.preset, over)
        d = Path(args.runs) / f"{name}_{method}"
        shutil.rmtree(d, ignore_errors=True)
        s = train.run(cfg, d, progress=False)
        train_summaries[method] = {k: v for k, v in s.items() if k not in ("phase1", "phase2")} | {
            "config": cfg.to_dict()}
        print(f"trained {method}: {s['normalized_return_mean']:.3f} ± {s['normalized_return_std']:.3f} "
              f"({s['wall_s']:.0f} s)", flush=True)
        run_dirs.append(d)
    budget = evaluate.AttackBudget(seeds=args.adv_seeds, iterations=args.adv_iters, envs=args.adv_envs)
    res = evaluate.evaluate_runs(run_dirs, episodes=args.episodes, budget=budget)
    res.update({"command": " ".join([Path(sys.executable).name, *sys.argv]), "versions": versions(),
                "training": train_summaries, "wall_s": time.perf_counter() - t0,
                "paper": paper_values(args.task)})
    (out / f"{name}.json").write_text(json.dumps(res, indent=2))
    head = (f"# {name}\n\n`{res['command']}` on {res['versions']['devices'][0]}; {args.seeds} seeds per method, "
            f"{int(args.steps):,} env steps per seed (REFORMA: + {int(args.adapt_steps):,} in phase 2); "
            f"{args.episodes} evaluation episodes; learned adversary: strongest of {budget.seeds} seeds, "
            f"{budget.env_steps:,} env steps each; wall {res['wall_s']:.0f} s. Rows marked (paper) are the "
            f"paper's values (its learned rows are at α = 0.005 / 0.01 / 0.015).\n\n")
    (out / f"{name}.md").write_text(head + evaluate.markdown(res, paper_values(args.task)))
    evaluate.plot_bars(res, out / f"{name}.png")
    print(head + evaluate.markdown(res, paper_values(args.task)))


if __name__ == "__main__":
    main()
