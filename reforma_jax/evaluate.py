"""Deterministic evaluation of trained runs: `python -m reforma_jax.evaluate RUN_DIR [RUN_DIR ...]`.

Every policy is evaluated on the same randomized episodes (drones, starts and disturbance noise are a function
of --seed only: common random numbers). This issue's scope: no disturbance by default, or one of the paper's
noise/random conditions with --disturbance (the learned-adversary suite comes with the adversary herd).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import jax
import numpy as np

from reforma_jax import checkpoint, tasks
from reforma_jax.config import TrainConfig
from reforma_jax.policy import act_fn, load_policy
from reforma_jax.rl import rollout


def policy_dirs(run_dir: Path) -> list[Path]:
    """The exported policies of a run (one per seed)."""
    if not (run_dir / "config.json").is_file():
        raise checkpoint.CheckpointError(f"{run_dir} is not a run directory (no config.json)")
    dirs = sorted(run_dir.glob("policy_seed*"), key=lambda p: int(p.name.removeprefix("policy_seed")))
    if not dirs:
        raise checkpoint.CheckpointError(f"{run_dir} holds no exported policy (policy_seed*/): has training finished?")
    return dirs


def evaluate_run(run_dir: str | Path, *, episodes: int = 1024, seed: int = 12345, disturbance: str = "none",
                 task: str | None = None) -> dict:
    """Normalized returns per seed of the run in `run_dir` (mean over `episodes` deterministic episodes)."""
    run_dir = Path(run_dir)
    dirs = policy_dirs(run_dir)
    try:
        cfg = TrainConfig.from_dict(json.loads((run_dir / "config.json").read_text()))
    except (ValueError, TypeError, KeyError) as e:
        raise checkpoint.CheckpointError(f"{run_dir / 'config.json'} is not a valid run config: {e}") from None
    policies = [load_policy(d)[0] for d in dirs]
    task_cfg = cfg.task_config() if task is None else tasks.task_config(task, controller=cfg.controller)
    env = tasks.Env(dataclasses.replace(task_cfg, history_len=policies[0].history_len))
    dist = tasks.Disturbance.parse(disturbance)
    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
    returns = jax.jit(lambda p, k: rollout.episode_returns(env, act_fn(p), k, dist))  # one compile, all seeds
    per_seed = [float(np.mean(returns(p, keys))) for p in policies]
    return {"run_dir": str(run_dir), "task": task_cfg.name, "method": cfg.method, "controller": cfg.controller,
            "disturbance": disturbance, "episodes": episodes, "eval_seed": seed, "per_seed": per_seed,
            "mean": float(np.mean(per_seed)), "std": float(np.std(per_seed))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m reforma_jax.evaluate", description=__doc__)
    ap.add_argument("run_dirs", nargs="+", metavar="RUN_DIR")
    ap.add_argument("--episodes", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=12345, help="seed of the evaluation episodes (shared by all runs)")
    ap.add_argument("--disturbance", default="none", help="none, noiseX/Y/Z, randomX/Y/Z")
    ap.add_argument("--task", default=None, help="evaluate on another task than the run's")
    ap.add_argument("--json", default=None, help="also write the results to this file")
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error(f"--episodes must be >= 1, got {args.episodes}")
    try:
        tasks.Disturbance.parse(args.disturbance)
        if args.task is not None:
            tasks.task_config(args.task)
    except ValueError as e:
        ap.error(str(e))
    results = []
    for rd in args.run_dirs:
        try:
            r = evaluate_run(rd, episodes=args.episodes, seed=args.seed, disturbance=args.disturbance,
                             task=args.task)
        except checkpoint.CheckpointError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        results.append(r)
        print(f"{rd}: {r['task']}/{r['method']}/{r['controller']}, disturbance {r['disturbance']}: normalized return "
              f"{r['mean']:.3f} ± {r['std']:.3f} over {len(r['per_seed'])} seed(s) x {r['episodes']} episodes",
              flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
