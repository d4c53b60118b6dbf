"""Trained policies flown under both physics: the closed-form rigid body (`physics="rigid"`, the default) and
`mjx.step` (`physics="mjx"`, MuJoCo's general pipeline), on the same evaluation episodes: the physics stage of
`python -m reforma_jax.reproduce` (SPEC §12) for any runs, outside a reproduction.

Each run's policies are evaluated deterministically under their own physics and the other on the undisturbed and the
random conditions (evaluate.py's clean evaluation, common random numbers); per run and condition it reports the
paired difference other − own over policy seeds (mean, sample std, paired t-test) beside the spread across seeds of
the returns themselves, which is the noise a physics difference has to stay within (`paper.physics_rows`, the
stage's). The units are kept in the result store like the evaluation's (keyed by the env, its physics included), so
a stopped check resumes, and a reproduction's store already holds the stage's.

    python experiments/physics_check.py experiments/results/policies/<run> [<run> ...] [--episodes 1024]
    python experiments/physics_check.py DIR/runs/* --store DIR/store --out physics_check_runs

Writes OUT.json and OUT.md (default: physics_check under $OUT or the working folder).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

from reforma_jax import evaluate, paper, runlog
from reforma_jax.checkpoint import CheckpointError
from reforma_jax.reproduction.units import physics_configs, physics_returns
from reforma_jax.store import Store


def check_run(run_dir: Path, *, episodes: int, seed: int, store: Store) -> dict[str, Any]:
    """One run's policies under both physics on `paper.PHYSICS_CHECK`: {"run", "task", "method", "controller",
    "own_physics", "other_physics", "seeds", "rows": `paper.physics_rows`}."""
    cfg, policies = evaluate.load_run(run_dir)
    own, other = physics_returns(cfg, policies, episodes=episodes, seed=seed, store=store)
    label = f"{cfg.task}/{cfg.method}/{cfg.controller}"
    return {"run": run_dir.name, "task": cfg.task, "method": cfg.method, "controller": cfg.controller,
            "own_physics": cfg.physics, "other_physics": physics_configs(cfg)[1].physics,
            "seeds": evaluate.seed_count(policies), "rows": paper.physics_rows(label, own, other)}


def markdown(res: dict[str, Any]) -> str:
    """`paper.physics_check_md` over every run's rows (labelled task/method/controller)."""
    runs = res["runs"]
    one = lambda k: ", ".join(sorted({r[k] for r in runs}))  # noqa: E731
    return paper.physics_check_md({"controller": one("controller"), "task": one("task"), "own_physics": one(
        "own_physics"), "other_physics": one("other_physics"), "episodes": res["settings"]["episodes"],
        "eval_seed": res["settings"]["seed"], "rows": [row for r in runs for row in r["rows"]]})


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
    trained = sorted({r["own_physics"] for r in res["runs"]})
    if len(trained) > 1:
        print(f"error: the runs were trained on different physics ({', '.join(trained)}): check each physics' runs "
              "in a command of their own", file=sys.stderr)
        return 2
    runlog.write_atomic(f"{args.out}.md", markdown(res))
    print(markdown(res), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
