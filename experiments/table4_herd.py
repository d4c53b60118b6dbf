"""Table IV (paper §IV-C1): ROLAH on hover over herd size m ∈ {5, 10, 20} × worst-k ∈ {10 %, 30 %, 50 %} of the
herd, evaluated on no disturbance, noiseX and a fresh learned adversary at α_train, next to the paper's values.

    PYTHONUNBUFFERED=1 python experiments/table4_herd.py --seeds 3 --steps 2e7 --budget-s 480 --out $OUT
    python experiments/table4_herd.py --previous experiments/results/tables/table4_hover.json --seeds 3 --steps 2e7 ...
    python experiments/table4_herd.py --previous a/table4_hover.json b/table4_hover.json --budget-s 0  # merge only
    python experiments/table4_herd.py --preset tiny --out /tmp/table4                 # CPU smoke run (~1–2 min)

Each (m, k) trains ROLAH with --seeds seeds vmapped in one program (k = round(share × m), at least 1), into
--runs/<m>_<k> (a finished run there with the same config is reused, not retrained), then evaluates every seed's
deployed policy with `reforma_jax.evaluate` on the same --episodes episodes for every configuration (common random
numbers): no disturbance, noiseX, and the strongest of --adv-seeds fresh adversaries trained at α_train (the paper's
"learned α = 0.01" is its α_train). --budget-s stops starting new configurations past a wall time, and --previous
merges the configurations of an earlier partial result (same settings), so the grid can be filled over several
processes. Writes `table4_hover.{json,md}` to --out and prints the table last.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from reforma_jax import evaluate
from reforma_jax.checkpoint import CheckpointError
from reforma_jax.config import ALPHA_TRAIN
from reforma_jax.rundir import RunDir
from reforma_jax.runlog import versions

import common

# The paper's Table IV (hover): (m, k share) → (no disturbance, noiseX, learned α = 0.01 = its α_train).
PAPER = {(5, "10%"): (0.71, 0.59, 0.23), (5, "30%"): (0.73, 0.64, 0.21), (5, "50%"): (0.72, 0.57, 0.18),
         (10, "10%"): (0.74, 0.61, 0.27), (10, "30%"): (0.86, 0.79, 0.38), (10, "50%"): (0.81, 0.74, 0.33),
         (20, "10%"): (0.75, 0.54, 0.24), (20, "30%"): (0.80, 0.69, 0.35), (20, "50%"): (0.79, 0.68, 0.31)}
CONDITIONS = ("none", "noiseX", "learned1x")
LABELS = {"none": "no disturbance", "noiseX": "noiseX", "learned1x": "learned α_train"}
# Knob defaults per preset (gpu: one H100; tiny: a CPU smoke run of a reduced grid).
DEFAULTS = {
    "gpu": dict(herd_sizes="5,10,20", worst_k="10%,30%,50%", seeds=3, steps=2e7, episodes=512, adv_seeds=3,
                adv_iters=40, adv_envs=2048, adv_unroll=32, adv_minibatches=4),
    "cpu": dict(herd_sizes="5,10,20", worst_k="10%,30%,50%", seeds=2, steps=4e6, episodes=128, adv_seeds=2,
                adv_iters=20, adv_envs=256, adv_unroll=32, adv_minibatches=4),
    "tiny": dict(herd_sizes="2,4", worst_k="50%", seeds=2, steps=1024, episodes=8, adv_seeds=2, adv_iters=2,
                 adv_envs=16, adv_unroll=8, adv_minibatches=2),
}


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="gpu", choices=tuple(DEFAULTS), help="training preset and knob defaults")
    ap.add_argument("--controller", default="parity")
    ap.add_argument("--herd-sizes", default=None, help="m values, e.g. 5,10,20")
    ap.add_argument("--worst-k", default=None, help="k as shares of m (e.g. 10%%,30%%,50%%) or integers")
    ap.add_argument("--seeds", type=int, default=None)
    ap.add_argument("--steps", type=float, default=None, help="env steps per seed")
    ap.add_argument("--episodes", type=int, default=None, help="evaluation episodes per seed and condition")
    ap.add_argument("--eval-seed", type=int, default=12345)
    ap.add_argument("--adv-seeds", type=int, default=None)
    ap.add_argument("--adv-iters", type=int, default=None)
    ap.add_argument("--adv-envs", type=int, default=None)
    ap.add_argument("--runs", default="/tmp/table4_runs", help="where the trained runs go (finished ones are reused)")
    ap.add_argument("--previous", nargs="+", default=[], metavar="JSON",
                    help="earlier (partial) table4_hover.json files to merge (e.g. grid parts run side by side)")
    ap.add_argument("--budget-s", type=float, default=1e9, help="start no new configuration past this wall time")
    ap.add_argument("--out", default="experiments/results/tables")
    return ap


def _reusable(run_dir: Path, cfg) -> bool:
    rd = RunDir(run_dir)
    if not rd.summary.is_file() or not rd.policy(0).is_file():
        return False
    try:
        return rd.read_config().to_dict() == cfg.to_dict()
    except (OSError, CheckpointError):
        return False


def main(argv: list[str] | None = None) -> dict:
    ap = parser()
    args, out = common.parse(ap, argv, DEFAULTS)
    t0 = time.perf_counter()
    d = DEFAULTS[args.preset]
    budget = common.attack_budget(args, d)
    settings = {"task": "hover", "controller": args.controller, "preset": args.preset, "seeds": args.seeds,
                "steps": int(args.steps), "episodes": args.episodes, "eval_seed": args.eval_seed,
                "alpha_train": ALPHA_TRAIN, "attack_budget": budget.as_dict()}
    done: dict[tuple[int, str], dict] = {}
    merged: list[dict] = []  # where merged configurations came from
    evaluated_on: list[str] = []  # the devices that evaluated the configurations (merged ones: their files')
    for path in args.previous:
        prev = common.load_previous(ap, path, settings)
        if prev:
            done |= {(c["herd_size"], c["worst_k"]): c for c in prev["configs"]}
            evaluated_on = common.union(evaluated_on, prev.get("evaluated_on", prev["versions"]["devices"]))
            merged.append({"file": path, "command": prev["command"], "wall_s": prev.get("wall_s"),
                           "configs": [[c["herd_size"], c["worst_k"]] for c in prev["configs"]]})
            print(f"merging {len(prev['configs'])} configuration(s) from {path}", flush=True)
    grid = [(int(m), k.strip()) for m in args.herd_sizes.split(",") for k in args.worst_k.split(",")]
    res = {"table": "table4", "command": common.command(argv, "table4_herd.py"),
           "versions": versions(), "settings": settings, "configs": [], "evaluated_on": evaluated_on,
           "merged_from": merged,
           "paper": [{"herd_size": m, "worst_k": k, **dict(zip(CONDITIONS, v, strict=True))}
                     for (m, k), v in PAPER.items()], "skipped": []}
    for m, k_spec in grid:
        if (m, k_spec) in done:
            res["configs"].append(done[(m, k_spec)])
            continue
        if time.perf_counter() - t0 > args.budget_s:
            print(f"skipping m = {m}, k = {k_spec}: past --budget-s", flush=True)
            res["skipped"].append({"herd_size": m, "worst_k": k_spec})
            continue
        t1 = time.perf_counter()
        cfg = common.method_config(args.preset, "hover", "rolah", seeds=args.seeds, steps=args.steps,
                                   controller=args.controller, herd_size=m, worst_k=k_spec)
        run_dir = Path(args.runs) / f"hover_rolah_m{m}_k{cfg.worst_k}"
        if _reusable(run_dir, cfg):
            s = RunDir(run_dir).read_summary()
            s = {k: v for k, v in s.items() if k not in ("phase1", "phase2")} | {"config": cfg.to_dict()}
            print(f"m = {m}, k = {k_spec} ({cfg.worst_k}): reusing {run_dir}", flush=True)
        else:
            s = common.train_fresh(cfg, run_dir, f"ROLAH m = {m}, k = {cfg.worst_k}", resume=True)
            if s["interrupted"]:
                raise KeyboardInterrupt
        _, policies = evaluate.load_run(run_dir)
        key, cache = {"run": run_dir.name, **settings}, run_dir / "table4_eval.json"
        with common.condition_cache(cache, key) as (per, save):
            evaluate.evaluate_policies(cfg.task_config(), policies, episodes=args.episodes, seed=args.eval_seed,
                                       fixed=("none", "noiseX"), learned=[("learned1x", ALPHA_TRAIN)],
                                       budget=budget, out=per, on_condition=save)
        res["evaluated_on"] = evaluated_on = common.union(evaluated_on, common.cache_devices([cache]))
        summ = evaluate.summarize(per, ["learned1x"])
        res["configs"].append({
            "herd_size": m, "worst_k": k_spec, "k": cfg.worst_k, "num_envs": cfg.num_envs, "run_dir": str(run_dir),
            "conditions": summ["conditions"],
            "per_adversary": {k: v for k, v in per.items() if k.endswith(":per_adversary")},
            "training": s,
            "seconds": time.perf_counter() - t1})
        c = summ["conditions"]
        print(f"m = {m}, k = {k_spec} ({cfg.worst_k}): " + ", ".join(f"{n} {c[n]['mean']:.3f}" for n in CONDITIONS)
              + f" ({time.perf_counter() - t1:.0f} s)", flush=True)
        res["wall_s"] = time.perf_counter() - t0
        write(res, out)
    res["wall_s"] = time.perf_counter() - t0
    write(res, out)
    print("\n" + markdown(res))
    return res


def write(res: dict, out: Path) -> None:
    (out / "table4_hover.json").write_text(json.dumps(res, indent=1))
    (out / "table4_hover.md").write_text(header(res) + markdown(res))


def header(res: dict) -> str:
    s = res["settings"]
    b = s["attack_budget"]
    return (f"# Table IV: ROLAH herd size and worst-k (hover)\n\n`{res['command']}`; evaluated on "
            f"{', '.join(res.get('evaluated_on') or res['versions']['devices'][:1])}; {s['seeds']} seeds per "
            f"configuration, {s['steps']:,} env steps per "
            f"seed ({s['preset']} preset, {s['controller']}); {s['episodes']} evaluation episodes (the same for every "
            f"configuration); learned adversary at α_train = {s['alpha_train']}: strongest of {b['seeds']} fresh "
            f"seeds, {b['env_steps_per_adversary']:,} env steps each. Cells: mean ± std across seeds; (paper) = the "
            f"paper's Table IV, its learned column at its α_train = 0.01.\n\n"
            + "".join(f"- merged from `{m['file']}`: `{m['command']}` (its last call: wall {m['wall_s'] or 0:.0f} s; "
                      f"m, k: {', '.join(f'{a}/{b}' for a, b in m['configs'])})\n" for m in res.get("merged_from", []))
            + ("\n" if res.get("merged_from") else ""))


def markdown(res: dict) -> str:
    """A row per (m, k): ours (mean ± std across seeds) and the paper's value per condition."""
    paper = {(p["herd_size"], p["worst_k"]): p for p in res.get("paper", [])}
    head = ["m", "k", *[f"{LABELS[c]}" for c in CONDITIONS], *[f"{LABELS[c]} (paper)" for c in CONDITIONS]]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for c in sorted(res["configs"], key=lambda c: (c["herd_size"], c["k"])):
        p = paper.get((c["herd_size"], c["worst_k"]), {})
        cells = [str(c["herd_size"]), f"{c['worst_k']} → {c['k']}" if "%" in str(c["worst_k"]) else str(c["k"])]
        cells += [f"{c['conditions'][n]['mean']:.3f} ± {c['conditions'][n]['std']:.3f}" for n in CONDITIONS]
        cells += [f"{p[n]:.2f}" if n in p else "–" for n in CONDITIONS]
        lines.append("| " + " | ".join(cells) + " |")
    for s in res.get("skipped", []):
        lines.append(f"| {s['herd_size']} | {s['worst_k']} | not run (budget) |" + " |" * (len(head) - 3))
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    common.run_main(main, "finished configurations are in --out; a stopped one resumes from its checkpoint and "
                          "evaluation cache in --runs")
