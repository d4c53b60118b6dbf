"""Trained policies flown under both physics: the closed-form rigid body (`physics="rigid"`, the default) and
`mjx.step` (`physics="mjx"`, MuJoCo's general pipeline), on the same evaluation episodes.

Each run's policies are evaluated deterministically under each physics on the undisturbed and the random conditions
(evaluate.py's clean evaluation, common random numbers); per run and condition it reports the paired difference
mjx − rigid over policy seeds (mean, sample std, paired t-test) beside the spread across seeds of the returns
themselves, which is the noise a physics difference has to stay within. The units are kept in the result store like
the evaluation's (keyed by the env, its physics included), so a stopped check resumes.

    python experiments/physics_check.py experiments/results/policies/<run> [<run> ...] [--episodes 1024]
    python experiments/physics_check.py DIR/runs/* --store DIR/store --out DIR/tables/physics_check

Writes OUT.json and OUT.md (default: physics_check under $OUT or the working folder).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats as sps

from reforma_jax import evaluate, runlog
from reforma_jax.checkpoint import CheckpointError
from reforma_jax.stats import sample_std
from reforma_jax.store import Store

CONDITIONS = ("none", "randomX", "randomY", "randomZ")
PHYSICS = ("rigid", "mjx")


def paired(rigid: list[float], mjx: list[float]) -> dict[str, Any]:
    """mjx − rigid over policy seeds [S]: mean, sample std and the paired t-test's p (None with fewer than 2 seeds
    or no spread), beside the sample std of the rigid returns across seeds (the seed noise)."""
    r, m = np.asarray(rigid, np.float64), np.asarray(mjx, np.float64)
    d = m - r
    p = None
    if d.size > 1 and np.std(d) > 0:
        p = float(sps.ttest_rel(m, r).pvalue)
    return {"rigid": r.tolist(), "mjx": m.tolist(), "diff_mean": float(d.mean()), "diff_std": sample_std(d),
            "paired_p": p, "seed_std": sample_std(r), "max_abs_diff": float(np.abs(d).max())}


def check_run(run_dir: Path, *, episodes: int, seed: int, store: Store, log: Any = print) -> dict[str, Any]:
    """One run's policies under both physics on CONDITIONS: {"run", "task", "method", "controller", "seeds",
    "conditions": {name: `paired`}}."""
    cfg, policies = evaluate.load_run(run_dir)
    base = cfg.task_config()
    per = {}
    for physics in PHYSICS:
        tc = dataclasses.replace(base, sim=dataclasses.replace(base.sim, physics=physics))
        per[physics] = evaluate.evaluate_policies(tc, policies, episodes=episodes, seed=seed, fixed=CONDITIONS,
                                                  learned=None, store=store, log=log)
    out = {name: paired(per["rigid"][name], per["mjx"][name]) for name in CONDITIONS}
    return {"run": run_dir.name, "task": cfg.task, "method": cfg.method, "controller": cfg.controller,
            "trained_physics": cfg.physics, "seeds": evaluate.seed_count(policies), "conditions": out}


def markdown(res: dict[str, Any]) -> str:
    """One row per run and condition: means under each physics, the paired difference and the seed noise."""
    head = ("| run | condition | rigid | mjx | mjx − rigid (mean ± sample std) | paired p | seed std (rigid) |\n"
            "|---|---|---|---|---|---|---|")
    rows = []
    for r in res["runs"]:
        for name, c in r["conditions"].items():
            p = "–" if c["paired_p"] is None else f"{c['paired_p']:.2g}"
            rows.append(f"| {r['task']}/{r['method']}/{r['controller']} | {name} | {np.mean(c['rigid']):.4f} | "
                        f"{np.mean(c['mjx']):.4f} | {c['diff_mean']:+.4f} ± {c['diff_std']:.4f} | {p} | "
                        f"{c['seed_std']:.4f} |")
    return "\n".join([head, *rows]) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", help="run directories (or kept policy folders) to fly under both physics")
    ap.add_argument("--episodes", type=int, default=1024, help="evaluation episodes per condition (default 1024)")
    ap.add_argument("--seed", type=int, default=12345, help="the evaluation episodes' seed (the evaluation's)")
    ap.add_argument("--store", default=None, help="result store to keep and find units in (default: none)")
    ap.add_argument("--out", default=str(Path(os.environ.get("OUT", ".")) / "physics_check"),
                    help="output path without suffix: OUT.json and OUT.md (default: $OUT/physics_check)")
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error(f"--episodes must be >= 1, got {args.episodes}")
    store = Store(args.store)
    res: dict[str, Any] = {"artifact": "physics_check", "versions": runlog.versions(), "settings": vars(args),
                           "runs": []}
    for d in args.runs:
        try:
            res["runs"].append(check_run(Path(d), episodes=args.episodes, seed=args.seed, store=store))
        except (CheckpointError, ValueError, FileNotFoundError) as e:
            print(f"error: {d}: {e}", file=sys.stderr)
            return 2
        runlog.write_json(f"{args.out}.json", res)
    Path(f"{args.out}.md").write_text(markdown(res))
    print(markdown(res), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
