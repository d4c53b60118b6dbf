"""Fig. 3 (paper §IV-C2): REFORMA vs REFORMA-n under fresh learned adversaries across α from 0 to 1.5 α_train —
past REFORMA's training range [0, 1.2 α_train] — on hover and gate.

    PYTHONUNBUFFERED=1 python experiments/fig3_alpha_sweep.py --tasks hover,gate --seeds 3 --steps 2e7 --adapt-steps 5e6
    python experiments/fig3_alpha_sweep.py --runs runs/hover-reforma runs/hover-reforma-n   # existing runs
    python experiments/fig3_alpha_sweep.py --previous experiments/results/figures/fig3_alpha_sweep.json --tasks gate ...
    python experiments/fig3_alpha_sweep.py --preset tiny --out /tmp/fig3                    # CPU smoke (~1–2 min)

Without --runs it trains each of --methods on each of --tasks (--seeds seeds vmapped per run) into --work. Every
seed's deployed policy is evaluated with `reforma_jax.evaluate` on the same --episodes episodes (common random
numbers across methods): for each α = --alphas × α_train > 0 the strongest of --adv-seeds fresh adversaries trained
against the frozen policy at that α (--adv-iters × --adv-envs × 32 env steps each); α = 0 is the undisturbed
return (NR-MDP mixing with α = 0 executes a^p exactly). --budget-s stops starting new tasks; --previous keeps the
tasks of an earlier result (same settings), so a second process can add the other task. --parts DIR keeps each run's
finished conditions in DIR/<run dir name>.json as they finish (also when interrupted): processes that each evaluate
one run fill it side by side, a stopped process resumes at the next α, and a last one with every run and the same
--parts only merges (it evaluates nothing that is there, and reports the devices that computed it). Writes
`fig3_alpha_sweep.{json,md,png}` to --out and prints the table last.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from reforma_jax import evaluate
from reforma_jax.config import ALPHA_TRAIN
from reforma_jax.rundir import RunDir
from reforma_jax.runlog import versions

import common

MULTIPLES = (0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5)  # × α_train: 0 … 0.6 for α_train = 0.4
TRAIN_RANGE = 1.2  # REFORMA draws α ~ U[0, 1.2 α_train]
DEFAULTS = {
    "gpu": dict(tasks="hover,gate", seeds=3, steps=2e7, adapt_steps=5e6, episodes=512, adv_seeds=3, adv_iters=40,
                adv_envs=2048, adv_unroll=32, adv_minibatches=4, alphas=",".join(f"{m:g}" for m in MULTIPLES)),
    "cpu": dict(tasks="hover,gate", seeds=2, steps=4e6, adapt_steps=5e5, episodes=128, adv_seeds=2, adv_iters=20,
                adv_envs=256, adv_unroll=32, adv_minibatches=4, alphas=",".join(f"{m:g}" for m in MULTIPLES)),
    "tiny": dict(tasks="hover", seeds=2, steps=1024, adapt_steps=256, episodes=8, adv_seeds=2, adv_iters=2,
                 adv_envs=16, adv_unroll=8, adv_minibatches=2, alphas="0,0.5,1.5"),
}


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="gpu", choices=tuple(DEFAULTS), help="training preset and knob defaults")
    ap.add_argument("--tasks", default=None, help="e.g. hover,gate (ignored with --runs)")
    ap.add_argument("--methods", default="reforma,reforma-n")
    ap.add_argument("--controller", default="parity")
    ap.add_argument("--runs", nargs="+", default=None, metavar="RUN_DIR", help="existing runs (skips training)")
    ap.add_argument("--work", default="/tmp/fig3_runs", help="where trained runs go")
    ap.add_argument("--seeds", type=int, default=None)
    ap.add_argument("--steps", type=float, default=None, help="phase-1 env steps per seed")
    ap.add_argument("--adapt-steps", type=float, default=None, help="phase-2 env steps per seed")
    ap.add_argument("--alphas", default=None, help="α grid as multiples of α_train, e.g. 0,0.25,…,1.5")
    ap.add_argument("--episodes", type=int, default=None)
    ap.add_argument("--eval-seed", type=int, default=12345)
    ap.add_argument("--adv-seeds", type=int, default=None)
    ap.add_argument("--adv-iters", type=int, default=None)
    ap.add_argument("--adv-envs", type=int, default=None)
    ap.add_argument("--previous", default=None, help="an earlier fig3_alpha_sweep.json whose tasks are kept")
    ap.add_argument("--parts", default=None, metavar="DIR", help="keep each run's finished conditions here (resume)")
    ap.add_argument("--budget-s", type=float, default=1e9, help="start no new task past this wall time")
    ap.add_argument("--out", default="experiments/results/figures")
    return ap


def _train(args, task: str, method: str) -> tuple[Path, dict]:
    cfg = common.method_config(args.preset, task, method, seeds=args.seeds, steps=args.steps,
                               adapt_steps=args.adapt_steps, controller=args.controller)
    d = Path(args.work) / f"{task}_{method}"
    return d, common.train_fresh(cfg, d)


def main(argv: list[str] | None = None) -> dict:
    ap = parser()
    args, out = common.parse(ap, argv, DEFAULTS)
    t0 = time.perf_counter()
    d = DEFAULTS[args.preset]
    budget = common.attack_budget(args, d)
    multiples = [float(x) for x in args.alphas.split(",")]
    alphas = [round(m * ALPHA_TRAIN, 6) for m in multiples]
    settings = {"alphas": alphas, "alpha_train": ALPHA_TRAIN, "train_range": [0.0, TRAIN_RANGE * ALPHA_TRAIN],
                "episodes": args.episodes, "eval_seed": args.eval_seed,
                "attack_budget": budget.as_dict()}
    res = {"figure": "fig3", "command": common.command(argv, "fig3_alpha_sweep.py"), "versions": versions(),
           "settings": settings, "tasks": {}, "skipped": []}
    prev = common.load_previous(ap, args.previous, settings)
    if prev:
        res["tasks"].update(prev["tasks"])
        print(f"keeping task(s) {sorted(prev['tasks'])} from {args.previous}", flush=True)
    # {task: [(method, run_dir, training summary or None)]}
    plan: dict[str, list[tuple[str, Path | None, dict | None]]] = {}
    if args.runs:
        for r in args.runs:
            cfg = RunDir(r).read_config()
            plan.setdefault(cfg.task, []).append((cfg.method, Path(r), None))
    else:
        for task in args.tasks.split(","):
            plan[task] = [(m, None, None) for m in args.methods.split(",")]
    learned = [(f"learned@{a:g}", a) for a in alphas if a > 0]
    caches: list[Path] = []
    for task, runs in plan.items():
        if task in res["tasks"]:
            continue
        if time.perf_counter() - t0 > args.budget_s:
            print(f"skipping {task}: past --budget-s", flush=True)
            res["skipped"].append(task)
            continue
        entry = {"runs": {}}
        for method, run_dir, _ in runs:
            t1 = time.perf_counter()
            training = None
            if run_dir is None:
                run_dir, training = _train(args, task, method)
            cfg, policies = evaluate.load_run(run_dir)
            cache = Path(args.parts) / f"{run_dir.name}.json" if args.parts else None
            key = {"run": run_dir.name, "task": cfg.task, "method": cfg.method, "controller": cfg.controller,
                   "seeds": cfg.seeds, **settings}
            with common.condition_cache(cache, key) as (per, save):
                evaluate.evaluate_policies(cfg.task_config(), policies, episodes=args.episodes, seed=args.eval_seed,
                                           fixed=("none",), learned=learned, budget=budget, out=per,
                                           on_condition=save)
            if cache:
                caches.append(cache)
            names = [("none" if a == 0 else f"learned@{a:g}") for a in alphas]
            per_seed = np.array([per[n] for n in names])  # [alphas, seeds]
            entry["runs"][cfg.method] = {
                "run_dir": str(run_dir), "seeds": per_seed.shape[1], "conditions": names,
                "per_seed": per_seed.tolist(), "mean": per_seed.mean(1).tolist(), "std": per_seed.std(1).tolist(),
                "per_adversary": {k: v for k, v in per.items() if k.endswith(":per_adversary")},
                "training": training, "seconds": time.perf_counter() - t1}
            print(f"{task}/{cfg.method}: " + ", ".join(f"α={a:g} {m:.3f}" for a, m in zip(alphas, per_seed.mean(1),
                                                                                          strict=True))
                  + f" ({time.perf_counter() - t1:.0f} s)", flush=True)
        res["tasks"][task] = entry
        res["wall_s"] = time.perf_counter() - t0
        res["evaluated_on"] = _devices(prev, caches)
        write(res, out)
    res["wall_s"] = time.perf_counter() - t0
    res["evaluated_on"] = _devices(prev, caches)
    write(res, out)
    print("\n" + markdown(res))
    return res


def _devices(prev: dict | None, caches: list[Path]) -> list[str]:
    """Where the numbers were computed: the kept result's devices, plus the caches' (they record every condition
    they hold, this process's too) or, without caches, this process's."""
    return common.union(list((prev or {}).get("evaluated_on", [])),
                        common.cache_devices(caches) if caches else versions()["devices"])


def write(res: dict, out: Path) -> None:
    (out / "fig3_alpha_sweep.json").write_text(json.dumps(res, indent=1))
    (out / "fig3_alpha_sweep.md").write_text(header(res) + markdown(res))
    if res["tasks"]:
        plot(res, out / "fig3_alpha_sweep.png")


def header(res: dict) -> str:
    s = res["settings"]
    b = s["attack_budget"]
    return (f"# Fig. 3: REFORMA vs REFORMA-n across α\n\n`{res['command']}`; evaluated on "
            f"{', '.join(res.get('evaluated_on') or res['versions']['devices'][:1])}; "
            f"{s['episodes']} evaluation episodes per seed (the same for every method); learned adversary at each α: "
            f"strongest of {b['seeds']} fresh seeds, {b['env_steps_per_adversary']:,} env steps each; α = 0 is the "
            f"undisturbed return. Training range of α: [0, {s['train_range'][1]:g}] (α_train = "
            f"{s['alpha_train']}). Cells: mean ± std across seeds.\n\n")


def markdown(res: dict) -> str:
    lines = []
    for task, entry in res["tasks"].items():
        methods = list(entry["runs"])
        head = ["α", "α / α_train", *methods] + (["difference"] if len(methods) == 2 else [])
        lines += [f"**{task}**", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for i, a in enumerate(res["settings"]["alphas"]):
            cells = [f"{a:g}", f"{a / res['settings']['alpha_train']:.2f}"]
            cells += [f"{entry['runs'][m]['mean'][i]:.3f} ± {entry['runs'][m]['std'][i]:.3f}" for m in methods]
            if len(methods) == 2:
                cells.append(f"{entry['runs'][methods[0]]['mean'][i] - entry['runs'][methods[1]]['mean'][i]:+.3f}")
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    for task in res.get("skipped", []):
        lines.append(f"{task}: not run (budget)\n")
    return "\n".join(lines)


def plot(res: dict, path: str | Path) -> None:
    """A panel per task: mean normalized return across seeds (± std) against α, a line per method; the shaded
    band is REFORMA's training range of α."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = res["settings"]
    n = len(res["tasks"])
    fig, axes = plt.subplots(1, n, figsize=(5.5 * n, 4), squeeze=False)
    for ax, (task, entry) in zip(axes[0], res["tasks"].items(), strict=True):
        for j, (m, r) in enumerate(entry["runs"].items()):
            ax.errorbar(s["alphas"], r["mean"], yerr=r["std"], marker="o", capsize=3, color=f"C{j}",
                        label=f"{m.upper()} ({r['seeds']} seeds)")
        ax.axvspan(*s["train_range"], color="gray", alpha=0.12, label="training range of α")
        ax.axvline(s["alpha_train"], color="gray", lw=0.8, ls=":", label=f"α_train = {s['alpha_train']:g}")
        ax.set_xlabel("α (learned adversary)")
        ax.set_ylabel("normalized return")
        ax.set_title(task)
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    common.run_main(main, "the finished conditions are kept in --parts (if given)")
