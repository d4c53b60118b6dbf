"""The evaluation suite (paper §IV-B, Tables II–III; DESIGN §6 and §8): `python -m reforma_jax.evaluate RUN_DIR…`.

Every exported policy (one per training seed) is evaluated deterministically on the same randomized episodes —
drones, starts and disturbance noise are a function of --seed only (common random numbers) — under:

- no disturbance; noise X/Y/Z (a^p[i] + N(0, 0.5²)); random X/Y/Z (a^p[i] ~ U(−1, 1));
- a learned adversary at α ∈ {0.5, 1, 1.5} × α_train, and the paper's literal α ∈ {0.005, 0.01, 0.015} as extra
  rows: for every policy seed and α, --adv-seeds fresh adversaries are trained by the shared PPO core against the
  frozen policy (--adv-iters PPO iterations × --adv-envs envs × 32 steps each), and the strongest counts.

Output: per run and condition the mean normalized return per seed; per category (noise, random, learned) and
overall the mean ± std across seeds; a markdown table in the paper's layout, a JSON file with every number and
PNG bar charts.

    python -m reforma_jax.evaluate runs/hover-ppo runs/hover-reforma --json eval.json --md eval.md --png eval.png
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from reforma_jax import checkpoint, prng, rundir, tasks
from reforma_jax.config import ALPHA_TRAIN, TrainConfig
from reforma_jax.policy import Policy, act_fn, load_policy
from reforma_jax.rl import attack, rollout
from reforma_jax.rl.attack import AttackBudget
from reforma_jax.runlog import check_writable, write_json
from reforma_jax.treeutil import stack

DEFAULT_BUDGET = AttackBudget()
FIXED = ("none", "noiseX", "noiseY", "noiseZ", "randomX", "randomY", "randomZ")
LEARNED_MULTIPLES = (0.5, 1.0, 1.5)  # × α_train (DESIGN §6)
PAPER_ALPHAS = (0.005, 0.01, 0.015)  # the paper's literal values: extra rows
CATEGORIES = {"noise": ("noiseX", "noiseY", "noiseZ"), "random": ("randomX", "randomY", "randomZ")}


def learned_conditions(alpha_train: float = ALPHA_TRAIN, literal: bool = True) -> list[tuple[str, float]]:
    """[(name, α)]: 'learned0.5x' … at multiples of α_train, then 'learned@0.005' … (the paper's literal α)."""
    out = [(f"learned{m:g}x", round(m * alpha_train, 6)) for m in LEARNED_MULTIPLES]
    return out + ([(f"learned@{a:g}", a) for a in PAPER_ALPHAS] if literal else [])


def load_run(run_dir: str | Path) -> tuple[TrainConfig, Policy]:
    """A run's config and its policies stacked over seeds."""
    rd, cfg = rundir.open_run(run_dir)
    return cfg, stack([load_policy(f)[0] for f in rd.require_policies()])


@functools.lru_cache(maxsize=16)
def _programs(task_cfg: tasks.TaskConfig, history_len: int, episodes: int, seed: int):
    """The evaluation env, its common episodes and the jitted, seed-vmapped clean evaluation (memoized: every run of
    a table reuses them, and the disturbance is data, so no condition recompiles)."""
    env = tasks.Env(dataclasses.replace(task_cfg, alpha_range=(0.0, 0.0), alpha_norm=1.0, history_len=history_len))
    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)  # common random numbers for every method
    clean = jax.jit(jax.vmap(lambda p, d: jnp.mean(rollout.episode_returns(env, act_fn(p), keys, d)),
                             in_axes=(0, None)))
    return env, keys, clean


def seed_count(policies: Policy) -> int:
    """How many seeds a stacked `Policy` holds (its leading axis)."""
    return jax.tree.leaves(policies)[0].shape[0]


def evaluate_policies(task_cfg: tasks.TaskConfig, policies: Policy, *, episodes: int = 1024, seed: int = 12345,
                      fixed: tuple[str, ...] = FIXED, learned: list[tuple[str, float]] | None = None,
                      budget: AttackBudget = DEFAULT_BUDGET, log=print,
                      out: dict[str, list[float]] | None = None,
                      on_condition: Callable[[], None] | None = None) -> dict[str, list[float]]:
    """{condition: mean normalized return per policy seed} for stacked `policies` [S].

    The env is the task with α from each condition (not a training range) and the history the policy reads;
    neither changes the episodes' draws, so every method sees the same drones, starts and noise. Results go into
    `out` as each condition finishes (pass a dict to keep them if the evaluation is interrupted), and
    `on_condition()` is called then (to write them to disk: a process killed while the GPU is busy never sees
    its SIGTERM, so what is kept must already be saved). Conditions already in `out` are not evaluated again (a
    resumed evaluation); the adversaries of a learned condition are a named stream of its name and `seed`, so a
    condition's numbers do not depend on which others are evaluated with it."""
    done = on_condition or (lambda: None)
    env, keys, clean = _programs(task_cfg, policies.history_len, episodes, seed)
    out = {} if out is None else out
    for name in fixed:
        if name not in out:
            out[name] = np.asarray(clean(policies, tasks.Disturbance.parse(name))).tolist()
            done()
    for name, alpha in learned or ():
        if name in out:
            continue
        t0 = time.perf_counter()
        res = attack.learned_attack(env, policies, alpha, budget, prng.stream(jax.random.PRNGKey(seed), name), keys)
        per_adv = np.asarray(res.returns)
        out[name] = np.asarray(res.strongest_return).tolist()  # the strongest adversary seed counts
        out[name + ":per_adversary"] = per_adv.tolist()
        done()
        log(f"  {name} (α = {alpha:g}): {np.mean(out[name]):.3f} ({time.perf_counter() - t0:.0f} s)")
    return out


def summarize(per_cond: dict[str, list[float]], learned_main: list[str]) -> dict[str, Any]:
    """Per condition mean ± std across seeds; categories noise / random / learned (the α_train multiples) and the
    overall average (no disturbance + the three categories' nine conditions), each mean ± std across seeds."""
    conds = {k: v for k, v in per_cond.items() if not k.endswith(":per_adversary")}
    table = {k: {"per_seed": v, "mean": float(np.mean(v)), "std": float(np.std(v))} for k, v in conds.items()}
    cats = dict(CATEGORIES, learned=tuple(learned_main))
    summary: dict[str, Any] = {}
    members: list[str] = ["none"] if "none" in conds else []
    for cat, names in cats.items():
        names = [n for n in names if n in conds]
        if names:
            per_seed = np.mean([conds[n] for n in names], axis=0)
            summary[cat] = {"per_seed": per_seed.tolist(), "mean": float(per_seed.mean()), "std": float(per_seed.std())}
            members += names
    if members:
        per_seed = np.mean([conds[n] for n in members], axis=0)
        summary["overall"] = {"per_seed": per_seed.tolist(), "mean": float(per_seed.mean()),
                              "std": float(per_seed.std()), "conditions": members}
    return {"conditions": table, "categories": summary}


def evaluate_runs(run_dirs: list[str | Path], *, episodes: int = 1024, seed: int = 12345, task: str | None = None,
                  learned: bool = True, literal: bool = True, budget: AttackBudget = DEFAULT_BUDGET,
                  alpha_train: float = ALPHA_TRAIN, log=print,
                  previous: list[dict[str, Any]] = (),
                  save: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Evaluate several runs (e.g. one per method) on the same episodes → the suite's result dict.

    `previous`: earlier results of this function (e.g. an interrupted evaluation) made with the same episodes,
    seed, α_train and budget; the conditions they hold for a run (matched by the run directory's name) are kept
    and only the others are evaluated. `save(result so far)` is called after every condition, so a caller can keep
    it on disk: it is marked interrupted, holds every condition finished or kept so far, and is a valid
    `previous`. The final result is returned, not saved."""
    loaded = [(Path(d), *load_run(d)) for d in run_dirs]
    task_names = {task or c.task for _, c, _ in loaded}
    controllers = {c.controller for _, c, _ in loaded}
    if len(task_names) > 1 or len(controllers) > 1:
        raise ValueError(f"runs of different tasks/controllers cannot share a table: tasks {sorted(task_names)}, "
                         f"controllers {sorted(controllers)} (pass --task to evaluate all on one task)")
    conds = learned_conditions(alpha_train, literal) if learned else []
    learned_main = [n for n, _ in conds[:len(LEARNED_MULTIPLES)]]
    out: dict[str, Any] = {"task": task_names.pop(), "controller": controllers.pop(), "episodes": episodes,
                           "eval_seed": seed, "alpha_train": alpha_train, "learned_alphas": dict(conds),
                           "attack_budget": budget.as_dict(),
                           "runs": []}
    kept = previous_conditions(previous, out)
    for d, _, p in loaded:  # before anything is saved: a kept entry of another seed count must not be written
        n = seed_count(p)
        if any(len(v) != n for v in kept.get(d.name, {}).values()):
            raise ValueError(f"the earlier evaluation of {d.name} has another seed count than its {n}")
    names = {Path(d).name for d, _, _ in loaded}
    # where the kept conditions came from (an earlier part may itself have been resumed)
    out["resumed_from"] = [rec for e in previous if any(Path(r["run_dir"]).name in names for r in e["runs"])
                           for rec in (*e.get("resumed_from", []),
                                       {"command": e.get("command"), "wall_s": e.get("wall_s"),
                                        "devices": e.get("versions", {}).get("devices"),
                                        "runs": sorted(Path(r["run_dir"]).name for r in e["runs"])})]
    # α_train first, then the other multiples, then the paper's literal α: an interrupted run keeps the main rows
    order = [conds[i] for i in (1, 0, 2) if i < len(conds)] + conds[3:]
    rank = {n: i for i, n in enumerate([*FIXED, *(n for n, _ in conds)])}  # the table's order, not the run's

    def record(run_dir: Path, cfg: TrainConfig, policies: Policy, per: dict[str, list[Any]], seconds: float,
               complete: bool) -> dict[str, Any]:
        ordered = dict(sorted(per.items(), key=lambda kv: (rank.get(kv[0].split(":")[0], len(rank)), kv[0])))
        return {"run_dir": str(run_dir), "method": cfg.method, "seeds": seed_count(policies),
                **summarize(ordered, learned_main),
                "per_adversary": {k: v for k, v in ordered.items() if k.endswith(":per_adversary")},
                "seconds": seconds, "complete": complete,
                "kept_conditions": len([k for k in kept.get(run_dir.name, {}) if ":" not in k])}

    def untouched(rest: list[tuple[Path, TrainConfig, Policy]]) -> list[dict[str, Any]]:
        """Runs not evaluated (yet): what earlier results hold for them (complete if that is every condition)."""
        return [record(d, c, p, dict(kept[d.name]), 0.0, set(rank) <= set(kept[d.name]))
                for d, c, p in rest if kept.get(d.name)]

    def snapshot(i: int, per: dict[str, list[Any]], t0: float) -> None:  # the result so far, kept ones included
        if save is not None:
            now = record(*loaded[i], per, time.perf_counter() - t0, False)
            save(out | {"runs": [*out["runs"], now, *untouched(loaded[i + 1:])], "interrupted": True})

    for i, (run_dir, cfg, policies) in enumerate(loaded):
        t0 = time.perf_counter()
        task_cfg = cfg.task_config() if task is None else tasks.task_config(task, controller=cfg.controller)
        n_seeds = seed_count(policies)
        log(f"{run_dir}: {cfg.method}, {n_seeds} seed(s)")
        per: dict[str, list[Any]] = dict(kept.get(run_dir.name, {}))
        n_kept = len([k for k in per if ":" not in k])
        if n_kept:
            log(f"  resuming: {n_kept} condition(s) kept from an earlier evaluation")
        try:
            evaluate_policies(task_cfg, policies, episodes=episodes, seed=seed, learned=order, budget=budget,
                              log=log, out=per, on_condition=functools.partial(snapshot, i, per, t0))
        except KeyboardInterrupt:  # keep the conditions that finished; say so
            out["interrupted"] = True
            log(f"interrupted: {run_dir} keeps {len([k for k in per if ':' not in k])} condition(s)")
        if per:
            out["runs"].append(record(run_dir, cfg, policies, per, time.perf_counter() - t0,
                                      not out.get("interrupted")))
        if out.get("interrupted"):
            out["runs"] += untouched(loaded[i + 1:])
            break
    return out


def read_result(path: str | Path) -> dict[str, Any]:
    """An earlier evaluation's JSON (ValueError naming the file if it is not one)."""
    try:
        res = json.loads(Path(path).read_text())
        if not isinstance(res, dict) or not isinstance(res.get("runs"), list):
            raise ValueError("no 'runs' list")
        return res
    except (OSError, ValueError) as e:
        raise ValueError(f"{path} is not an evaluation result: {e}") from None


SHARED_KEYS = ("task", "controller", "episodes", "eval_seed", "alpha_train", "attack_budget")


def previous_conditions(earlier: list[dict[str, Any]], now: dict[str, Any]) -> dict[str, dict[str, list]]:
    """{run directory name: {condition: per-seed values, '…:per_adversary': …}} from earlier results of
    `evaluate_runs` (later ones win). ValueError unless each was made with the same task, episodes, evaluation
    seed, α_train and attack budget as `now`: otherwise its numbers would not share common random numbers with the
    new ones."""
    out: dict[str, dict[str, list]] = {}
    for e in earlier:
        diff = [k for k in SHARED_KEYS if e.get(k) != now.get(k)]
        if diff:
            raise ValueError(f"an earlier evaluation differs in {diff} ({[e.get(k) for k in diff]} against "
                             f"{[now.get(k) for k in diff]}); it cannot be resumed")
        for r in e["runs"]:
            cond = {k: c["per_seed"] for k, c in r["conditions"].items()} | dict(r.get("per_adversary", {}))
            out.setdefault(Path(r["run_dir"]).name, {}).update(cond)
    return out


def markdown(res: dict[str, Any], paper: dict[str, dict[str, float]] | None = None) -> str:
    """The paper's layout: a row per method; per-condition means, category mean ± std across seeds, overall."""
    have = set().union(*(r["conditions"] for r in res["runs"]))
    names = [n for n in ("none", *CATEGORIES["noise"], *CATEGORIES["random"]) if n in have]
    learned = [n for n in res["learned_alphas"] if n in have]
    keys = [*names, *learned, "noise", "random", "learned", "overall"]
    head = ["method", *names, *[f"{n} (α={res['learned_alphas'][n]:g})" for n in learned], "noise", "random",
            "learned", "overall"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in res["runs"]:
        c, cat = r["conditions"], r["categories"]
        cells = [r["method"]] + [f"{c[n]['mean']:.3f}" if n in c else "–" for n in names + learned]
        cells += [f"{cat[k]['mean']:.3f} ± {cat[k]['std']:.3f}" if k in cat else "–"
                  for k in ("noise", "random", "learned", "overall")]
        lines.append("| " + " | ".join(cells) + " |")
    for method, p in (paper or {}).items():  # the paper's values (its learned category is at its literal α)
        lines.append("| " + " | ".join([f"{method} (paper)"] + [f"{p[k]:.2f}" if k in p else "–" for k in keys]) + " |")
    return "\n".join(lines) + "\n"


def plot_bars(res: dict[str, Any], path: str | Path) -> None:
    """Grouped bars: a group per condition, a bar per method (mean across seeds, std as error bars)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    have = set().union(*(r["conditions"] for r in res["runs"]))
    conds = [n for n in (*FIXED, *res["learned_alphas"]) if n in have]
    fig, ax = plt.subplots(figsize=(max(8, 0.9 * len(conds) * max(1, len(res["runs"])) / 2), 4))
    width = 0.8 / len(res["runs"])
    for i, r in enumerate(res["runs"]):
        x = np.arange(len(conds)) + i * width
        c = r["conditions"]
        ax.bar(x, [c[n]["mean"] if n in c else np.nan for n in conds], width,
               yerr=[c[n]["std"] if n in c else 0.0 for n in conds], label=r["method"], capsize=2)
    ax.set_xticks(np.arange(len(conds)) + 0.4 - width / 2, conds, rotation=45, ha="right")
    ax.set_ylabel("normalized return")
    ax.set_ylim(0, 1)
    ax.set_title(f"{res['task']} ({res['controller']}): {res['episodes']} episodes per seed, common random numbers")
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m reforma_jax.evaluate", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dirs", nargs="+", metavar="RUN_DIR")
    ap.add_argument("--episodes", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=12345, help="seed of the evaluation episodes (shared by all runs)")
    ap.add_argument("--task", default=None, help="evaluate on another task than the runs'")
    ap.add_argument("--no-learned", action="store_true", help="skip the learned-adversary conditions")
    ap.add_argument("--no-literal", action="store_true", help="skip the paper's literal α rows")
    ap.add_argument("--adv-seeds", type=int, default=AttackBudget.seeds)
    ap.add_argument("--adv-iters", type=int, default=AttackBudget.iterations)
    ap.add_argument("--adv-envs", type=int, default=AttackBudget.envs)
    ap.add_argument("--resume", nargs="+", default=[], metavar="JSON",
                    help="earlier --json output(s) of the same settings: keep their conditions, evaluate the rest")
    ap.add_argument("--json", default=None, help="write every number to this file")
    ap.add_argument("--md", default=None, help="write the markdown table to this file")
    ap.add_argument("--png", default=None, help="write the bar chart to this file")
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error(f"--episodes must be >= 1, got {args.episodes}")
    try:
        budget = AttackBudget(seeds=args.adv_seeds, iterations=args.adv_iters, envs=args.adv_envs)
        if args.task is not None:
            tasks.task_config(args.task)
    except ValueError as e:
        ap.error(str(e))
    try:
        for out in (args.json, args.md, args.png):
            if out:
                check_writable(out)
        previous = [read_result(f) for f in args.resume]
        res = evaluate_runs(args.run_dirs, episodes=args.episodes, seed=args.seed, task=args.task,
                            learned=not args.no_learned, literal=not args.no_literal, budget=budget,
                            previous=previous, save=(lambda r: write_json(args.json, r)) if args.json else None)
    except (checkpoint.CheckpointError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    table = markdown(res)
    print(table, flush=True)
    if args.json:
        write_json(args.json, res)
    if args.md:
        Path(args.md).write_text(table)
    if args.png:
        plot_bars(res, args.png)
    return 0


if __name__ == "__main__":
    sys.exit(main())
