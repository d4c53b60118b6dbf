"""How long must a fresh adversary train before the attacked return stops falling? (SPEC §8)

Trains fresh adversaries far past the evaluation budget against frozen trained policies (the first --policy-seeds
seeds of each run given, every method and task), at α_train and 1.5 α_train, and records the attacked return of
each adversary on fixed episodes every --every PPO iterations (`reforma_jax.convergence.curves`). Each run is one
method's curve: the mean over its policy seeds of the strongest adversary's return. SPEC §8's rule reads each
method's own budget off its own curve: the smallest number of adversary env steps B such that the last quarter of
training, from 0.75 B to B, lowers it by less than --tolerance (0.005), at B and at every later point of the curve.
The budget of a (task, controller, α) is the largest of its methods' own budgets, and where a method's curve has not
converged within what was trained (or was measured on fewer than --policy-seeds seeds) it is the longest attack
(`convergence.budgets_from_curves`). `python -m reforma_jax.reproduce` runs the same study on its own runs (its
budgets stage).

    python experiments/attack_convergence.py --runs DIR/runs/parity-* --out experiments/results/figures
    python experiments/attack_convergence.py --runs DIR/runs/parity-hover-* --max-env-steps 100000000  # to the rule
    python experiments/attack_convergence.py --runs RUN --preset tiny --out /tmp/conv     # CPU smoke run

Without --max-env-steps every curve has --segments points; with it, each α's curve runs until the rule has held from
its budget B to --confirm x B (default 2), or to that many env steps per adversary (the cap, and then the longest
attack): a curve is trained segment by segment with its adversaries kept, never restarted.

Writes `attack_convergence.{json,png}` to --out (every curve, each policy seed × adversary seed, and per α each
method's own budget and each (task, controller)'s) and prints them. Every α of a run trains in one program. The JSON
is written after each run, and the same command continues a stopped study: runs already in --out's JSON (same
settings) are kept, not redone, and each run records the command, date and devices that made it.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from reforma_jax import convergence, evaluate
from reforma_jax.config import ALPHA_TRAIN
from reforma_jax.rl import attack
from reforma_jax.runlog import versions, write_json
from reforma_jax.treeutil import index

# Knob defaults per preset (gpu: the tables' attack settings, 10 points of 20 iterations; tiny: a CPU smoke run).
DEFAULTS = {"gpu": dict(envs=2048, unroll=32, minibatches=4, every=20, segments=10, adv_seeds=3, episodes=256),
            "tiny": dict(envs=16, unroll=8, minibatches=2, every=1, segments=4, adv_seeds=2, episodes=8)}


def attack_knobs(k: dict[str, Any]) -> attack.AttackBudget:
    """The study's adversaries as an `AttackBudget` (its seeds, envs, unroll and minibatches)."""
    return attack.AttackBudget(seeds=k["adv_seeds"], envs=k["envs"], unroll=k["unroll"], minibatches=k["minibatches"])


def curves(env: Any, policies: Any, alphas: list[float], k: dict[str, Any], seed: int,
           tolerance: float = convergence.TOLERANCE) -> dict[str, Any]:
    """Per α: the attacked return of each policy seed × adversary seed after every segment of training
    (`convergence.curves`; with k["max_env_steps"], until the rule has held from its budget to k["confirm"] x it)."""
    budget = attack_knobs(k)
    cap = k.get("max_env_steps")
    points = k["segments"] if cap is None else cap // (k["every"] * k["envs"] * k["unroll"])
    stop = None if cap is None else (tolerance, k["confirm"])
    return convergence.curves(env, policies, alphas, budget, every=k["every"], points=points, episodes=k["episodes"],
                              seed=seed, stop=stop, log=lambda line: print(line, flush=True))


def _group(label: str) -> str:
    """A run's label task/method/controller → its (task, controller) as "task/controller" (else the label)."""
    parts = label.split("/")
    return f"{parts[0]}/{parts[2]}" if len(parts) == 3 else label


def summarize(res: dict[str, Any], tolerance: float) -> dict[str, Any]:
    """Per α: each run's own budget by SPEC §8's rule (a run is one method's curve: the mean over its policy seeds
    of the strongest adversary), the budget of each (task, controller) (the largest of its methods'), and
    `budget_env_steps`, the largest own budget of every run, None where a run's curve has not converged (the
    budget is then the longest attack); the mean curve over runs (`strongest_mean`, for the figure) and each run's
    mean spread across adversaries at its last point. A curve counts where measured on the study's
    `policy_seeds` (the settings' value; 1 where absent)."""
    s = res["settings"]
    need = int(s.get("policy_seeds", 1))
    out = {}
    for alpha in s["alphas"]:
        a = f"{alpha:g}"
        runs = {label: r["curves"][a] for label, r in res["runs"].items()}
        trained = [len(c["env_steps"]) for c in runs.values()]
        steps = max((c["env_steps"] for c in runs.values()), key=len)
        mean = np.mean([convergence.strongest(c["returns"])[:min(trained)] for c in runs.values()], axis=0)
        spread = [float(np.mean(np.std(np.asarray(c["returns"])[-1], axis=1))) for c in runs.values()]
        longest = s["max_env_steps"] if s.get("max_env_steps") else max(steps)
        groups: dict[str, dict[str, Any]] = {}
        for label, c in runs.items():
            groups.setdefault(_group(label), {})[label] = c
        per_group = convergence.budgets_from_curves(groups, tolerance, longest, min_policy_seeds=need)
        methods = {label: m for g in per_group.values() for label, m in g["methods"].items()}
        own = [m["own_env_steps"] for m in methods.values()]
        out[a] = {"env_steps": steps, "strongest_mean": mean.tolist(),
                  "methods": methods, "budgets": {g: v["budget_env_steps"] for g, v in per_group.items()},
                  "budget_env_steps": None if None in own else max(own), "longest_env_steps": int(longest),
                  "adversary_spread_at_end": spread}
    return out


def plot(res: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    alphas = res["settings"]["alphas"]
    fig, axes = plt.subplots(1, len(alphas), figsize=(6 * len(alphas), 4.2), squeeze=False)
    for ax, alpha in zip(axes[0], alphas, strict=True):
        a = f"{alpha:g}"
        s = res["summary"][a]
        for j, (label, r) in enumerate(res["runs"].items()):
            c, m = r["curves"][a], s["methods"][label]
            own = f"{m['own_env_steps'] / 1e6:.1f}M" if m["own_env_steps"] else m["status"]
            ax.plot(np.asarray(c["env_steps"]) / 1e6, convergence.strongest(c["returns"]), color=f"C{j % 10}",
                    label=f"{label} ({own})", lw=1)
            if m["own_env_steps"]:
                ax.axvline(m["own_env_steps"] / 1e6, color=f"C{j % 10}", ls=":", lw=1)
        steps = np.asarray(s["env_steps"][:len(s["strongest_mean"])]) / 1e6
        ax.plot(steps, s["strongest_mean"], "k-", lw=2.5, label="mean over runs")
        if s["budget_env_steps"]:
            ax.axvline(s["budget_env_steps"] / 1e6, color="k", ls="--",
                       label=f"budget {s['budget_env_steps'] / 1e6:.1f}M (§8 rule, every method)")
        ax.set_xlabel("adversary env steps (millions)")
        ax.set_ylabel("attacked return (strongest adversary)")
        ax.set_title(f"α = {alpha:g} ({alpha / ALPHA_TRAIN:g} × α_train)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", nargs="+", required=True, help="finished run directories (any methods and tasks)")
    ap.add_argument("--preset", default="gpu", choices=tuple(DEFAULTS),
                    help="the knobs' defaults: gpu (the study's: 2048 envs, 10 points of 20 iterations, 3 adversaries, "
                         "256 episodes) or tiny (a CPU smoke run)")
    ap.add_argument("--policy-seeds", type=int, default=3,
                    help="how many seeds of each run to attack (SPEC §8: at least 3); a run with fewer counts as not "
                         "converged")
    ap.add_argument("--alphas", default=f"{ALPHA_TRAIN:g},{1.5 * ALPHA_TRAIN:g}",
                    help="the attack strengths α, comma-separated (default α_train and 1.5 α_train)")
    ap.add_argument("--segments", type=int, default=None,
                    help="curve points (each --every PPO iterations), without --max-env-steps")
    ap.add_argument("--max-env-steps", type=int, default=None,
                    help="run each curve until the rule has held from its budget B to --confirm x B, or to this many "
                         f"env steps per adversary (e.g. {convergence.MAX_ENV_STEPS}); replaces --segments")
    ap.add_argument("--confirm", type=float, default=2.0,
                    help="with --max-env-steps: a curve stops once the rule has held from B to this many times B")
    ap.add_argument("--every", type=int, default=None,
                    help="PPO iterations between curve points (default: the preset's)")
    ap.add_argument("--adv-seeds", type=int, default=None,
                    help="fresh adversaries per policy seed and α (default: the preset's)")
    ap.add_argument("--episodes", type=int, default=None, help="fixed episodes of each curve point")
    ap.add_argument("--tolerance", type=float, default=convergence.TOLERANCE,
                    help="SPEC §8's rule: the most the last quarter of training may still lower the return")
    ap.add_argument("--seed", type=int, default=0, help="seed of the adversaries and the fixed episodes")
    ap.add_argument("--out", default="experiments/results/figures",
                    help="folder of attack_convergence.json|png (a study stopped there continues)")
    args = ap.parse_args(argv)
    k = dict(DEFAULTS[args.preset])
    for name in ("segments", "every", "adv_seeds", "episodes"):
        if getattr(args, name) is not None:
            k[name] = getattr(args, name)
    if min(k.values()) < 1 or args.policy_seeds < 1:
        ap.error("--segments, --every, --adv-seeds, --episodes and --policy-seeds must be >= 1")
    if not args.tolerance > 0:
        ap.error(f"--tolerance must be > 0, got {args.tolerance}")
    if args.max_env_steps is not None:  # a curve to the rule or the cap: its length is not a setting
        del k["segments"]
        if args.max_env_steps // (k["every"] * k["envs"] * k["unroll"]) < 2:
            ap.error(f"--max-env-steps {args.max_env_steps} holds fewer than 2 points of --every {k['every']} "
                     f"iterations x {k['envs'] * k['unroll']} env steps")
        if not args.confirm >= 1:
            ap.error(f"--confirm must be >= 1, got {args.confirm}")
        k.update(max_env_steps=args.max_env_steps, confirm=args.confirm)
    try:
        alphas = [float(a) for a in args.alphas.split(",")]
    except ValueError:
        ap.error(f"--alphas: expected numbers, got {args.alphas!r}")
    res: dict[str, Any] = {"artifact": "attack_convergence", "command": " ".join(
        ["python experiments/attack_convergence.py", *(sys.argv[1:] if argv is None else argv)]),
        "versions": versions(), "date": time.strftime("%Y-%m-%d"),
        "settings": {**k, "alphas": alphas, "alpha_train": ALPHA_TRAIN, "policy_seeds": args.policy_seeds,
                     "tolerance": args.tolerance, "seed": args.seed}, "runs": {}}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if (prev := out / "attack_convergence.json").exists():  # a stopped study continues: its finished runs stay
        kept = json.loads(prev.read_text())
        if kept.get("settings") != res["settings"]:
            ap.error(f"{prev} holds a study with other settings ({kept.get('settings')}); give another --out")
        res["runs"] = kept["runs"]
        res["summary"] = summarize(res, args.tolerance)
    for d in args.runs:
        if any(Path(r["run_dir"]).resolve() == Path(d).resolve() for r in res["runs"].values()):
            print(f"{d}: already in {prev}", flush=True)
            continue
        try:
            cfg, policies = evaluate.load_run(d)
        except Exception as e:  # a run dir that is not finished or not a run: a clear line, not a traceback
            ap.error(f"{d}: {e}")
        label = f"{cfg.task}/{cfg.method}/{cfg.controller}"
        if label in res["runs"]:
            ap.error(f"{d}: {prev} already holds {label} from another run ({res['runs'][label]['run_dir']}); "
                     f"give another --out")
        n = min(args.policy_seeds, evaluate.seed_count(policies))
        policies = index(policies, np.arange(n))
        env = evaluate.evaluation_env(cfg.task_config(), policies.history_len)
        print(f"{label} ({d}): {n} policy seed(s)", flush=True)
        res["runs"][label] = {"run_dir": str(Path(d).resolve()), "physics": cfg.physics, "policy_seeds": n,
                              "command": res["command"],
                              "date": res["date"], "devices": res["versions"].get("devices"),
                              "curves": curves(env, policies, alphas, k, args.seed, args.tolerance)}
        res["summary"] = summarize(res, args.tolerance)
        write_json(out / "attack_convergence.json", res)  # after every run: a stopped study keeps what it made
    plot(res, out / "attack_convergence.png")
    for a, s in res["summary"].items():
        own = ", ".join(f"{label} " + (f"{m['own_env_steps']:,}" if m["own_env_steps"] else m["status"])
                        for label, m in s["methods"].items())
        b = s["budget_env_steps"]
        chosen = f"{b:,} env steps" if b else f"the longest attack, {s['longest_env_steps']:,} env steps"
        groups = ", ".join(f"{g} {v:,}" for g, v in s["budgets"].items())
        print(f"α = {a}: each method's own budget: {own}; budget {chosen} ({groups})", flush=True)
    return res


if __name__ == "__main__":
    main()
