"""Reproduce the paper's Table II (hover) and Table III (gate): train every method with --seeds seeds (vmapped) and
run the whole evaluation suite (`reforma_jax.evaluate`) on the same episodes for all of them.

One process, everything (train → evaluate → table):

    PYTHONUNBUFFERED=1 python experiments/paper_tables.py all --task hover --out experiments/results/tables

Or in stages, so several processes can share one GPU side by side and a later process can pick up the trained
policies (what the committed tables did; see their `commands`):

    python experiments/paper_tables.py train --task hover --methods ppo,rarl,rolah --keep $OUT/runs
    python experiments/paper_tables.py evaluate --task hover --runs $OUT/runs --methods ppo \
        --part $OUT/parts/hover_ppo.json
    python experiments/paper_tables.py table --task hover --runs runs --parts parts --out experiments/results/tables

`train` keeps of each run what evaluation and the record need (config, summary, exported policies, curves and, for
REFORMA, the phase-2 latent diagnostics), not the checkpoints. `evaluate` writes one part per method: the episodes
and adversary seeds depend on the evaluation seed only, so parts made in different processes share common random
numbers. `table` merges the parts into `table2_hover[_cascade].{json,md,png}` or `table3_gate[_cascade].…`, with the
paper's values, significance tests across seeds, the exact commands, configs, versions, devices and wall times.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from itertools import combinations
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from reforma_jax import evaluate, methods
from reforma_jax.latent import latent_diagnostics
from reforma_jax.rundir import RunDir
from reforma_jax.runlog import check_writable, versions, write_json

import common

METHODS = methods.names()  # table order: the methods table's (reforma_jax/methods.py)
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
SIGNIFICANCE = ("none", "noise", "random", "learned", "overall")


def paper_values(task: str) -> dict[str, dict[str, float]]:
    """{method: {row: value}} of the paper's table for `task` (no REFORMA-n column in the paper)."""
    return {m: {r: vals[j] for r, vals in zip(_ROWS, _PAPER[task], strict=True)} for j, m in enumerate(_PAPER_COLUMNS)}


def table_name(task: str, controller: str) -> str:
    return f"table{2 if task == 'hover' else 3}_{task}" + ("" if controller == "parity" else f"_{controller}")


def _methods(text: str) -> list[str]:
    out = [m for m in text.split(",") if m]
    bad = [m for m in out if m not in METHODS]
    if bad or not out:
        raise SystemExit(f"error: unknown method(s) {bad or text!r}; valid: {', '.join(METHODS)}")
    return out


def train_methods(args, keep: Path) -> bool:
    """Train each method (seeds vmapped) into --work, then copy what the table needs to keep/<table>_<method>;
    → whether every method finished (not skipped or interrupted)."""
    complete = True
    t0 = time.perf_counter()
    name = table_name(args.task, args.controller)
    for method in _methods(args.methods):
        if time.perf_counter() - t0 > args.deadline_s:
            print(f"skipping {method}: past --deadline-s {args.deadline_s:g}", flush=True)
            complete = False
            continue
        cfg = common.method_config(args.preset, args.task, method, seeds=args.seeds, steps=args.steps,
                                   adapt_steps=args.adapt_steps, controller=args.controller)
        d = Path(args.work) / f"{name}_{method}"
        s = common.train_fresh(cfg, d, f"{name}/{method}", resume=args.resume)
        if s["interrupted"]:
            print(f"{name}/{method}: not kept (rerun with --resume to continue it)", flush=True)
            complete = False
            continue
        rd = RunDir(d)
        if not rd.command.is_file() or not args.resume:
            rd.command.write_text(common.command(None, "paper_tables.py") + "\n")
        if cfg.has_adaptation and not (args.resume and rd.latent.is_file()):
            lat = latent_diagnostics(cfg, d)
            rd.latent.write_text(json.dumps(lat, indent=2))
            print(f"{name}/{method} phase 2: MSE {lat['mse_mean']:.3f} (var z {lat['z_var_mean']:.2f}), Spearman(α, "
                  f"ẑ) {lat['spearman_mean']:.2f} (z: {lat['spearman_privileged_z_mean']:.2f})", flush=True)
        if keep.resolve() != Path(args.work).resolve():
            dst = keep / d.name
            shutil.rmtree(dst, ignore_errors=True)
            dst.mkdir(parents=True)
            for f in RunDir(d).record():
                shutil.copy(f, dst / f.name)
    return complete


def _budget(args) -> evaluate.AttackBudget:
    return evaluate.AttackBudget(seeds=args.adv_seeds, iterations=args.adv_iters, envs=args.adv_envs)


def evaluate_methods(args, runs: Path, part: Path | None = None) -> dict[str, Any]:
    """One part: the suite on the given methods' runs (common random numbers: the episodes and adversary seeds
    depend on the evaluation seed only). `part`: rewritten (atomically) after every condition, so a process killed
    while the GPU computes loses at most the condition it was on."""
    t0 = time.perf_counter()
    stamp = {"command": common.command(None, "paper_tables.py"), "versions": versions()}

    def stamped(res: dict[str, Any]) -> dict[str, Any]:
        return res | stamp | {"wall_s": time.perf_counter() - t0}

    name = table_name(args.task, args.controller)
    dirs = [runs / f"{name}_{m}" for m in _methods(args.methods)]
    files: list[Path] = []
    if args.previous:  # a part file or a directory of parts: keep what they hold for these runs
        src = Path(args.previous)
        files = sorted(src.glob("*.json")) if src.is_dir() else [src]
    try:
        if part is not None:
            check_writable(part)
        previous = [p for p in map(evaluate.read_result, files)
                    if p.get("task") == args.task and p.get("controller") == args.controller]
        if part is not None and part.is_file() and part.resolve() not in {f.resolve() for f in files}:
            previous.append(evaluate.read_result(part))  # rewritten from the first condition on: keep what it holds
        res = evaluate.evaluate_runs(dirs, episodes=args.episodes, budget=_budget(args), previous=previous,
                                     save=(lambda r: write_json(part, stamped(r))) if part else None)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    return stamped(res)


def significance(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per pair of methods and category: Welch's t-test and the Mann–Whitney U test across seeds (two-sided)."""
    by = {r["method"]: r for r in runs}
    out = []
    for a, b in combinations([m for m in METHODS if m in by], 2):
        for cat in SIGNIFICANCE:
            src = "conditions" if cat == "none" else "categories"
            if cat not in by[a][src] or cat not in by[b][src]:
                continue
            x, y = np.asarray(by[a][src][cat]["per_seed"]), np.asarray(by[b][src][cat]["per_seed"])
            t = stats.ttest_ind(x, y, equal_var=False)
            # exact without ties (scipy's default switches to the normal approximation above 8 seeds, whose
            # smallest p at 10 × 10 is 1.8e-4 instead of the exact 1.1e-5)
            exact = len(np.unique(np.concatenate([x, y]))) == len(x) + len(y)
            u = stats.mannwhitneyu(x, y, alternative="two-sided", method="exact" if exact else "asymptotic")
            out.append({"a": a, "b": b, "category": cat, "mean_a": float(x.mean()), "mean_b": float(y.mean()),
                        "diff": float(x.mean() - y.mean()), "welch_p": float(t.pvalue),
                        "mannwhitney_p": float(u.pvalue), "seeds": [len(x), len(y)]})
    return out


def make_table(args, runs: Path, parts: list[dict[str, Any]], out: Path) -> dict[str, Any]:
    """Merge parts (in METHODS order) into the table files; returns the merged result."""
    if not parts:
        raise SystemExit("error: no evaluation parts to merge")
    keys = ("task", "controller", "episodes", "eval_seed", "alpha_train", "attack_budget")
    for p in parts[1:]:
        diff = [k for k in keys if p[k] != parts[0][k]]
        if diff:
            raise SystemExit(f"error: evaluation parts disagree on {diff}: they are not one table")
    res = {k: parts[0][k] for k in (*keys, "learned_alphas")}
    res["runs"] = sorted([r for p in parts for r in p["runs"]], key=lambda r: METHODS.index(r["method"]))
    name = table_name(res["task"], res["controller"])
    training = {}
    for r in res["runs"]:
        d = runs / f"{name}_{r['method']}"
        rd = RunDir(d)
        s = rd.read_summary()
        rec = {k: v for k, v in s.items() if k not in ("phase1", "phase2")}
        # a resumed run's summary times only its last process (older summaries say so per phase only)
        rec["resumed"] = bool(any(s.get(p, {}).get("resumed_from_iteration") for p in ("phase1", "phase2"))
                              or s.get("resumed_from_iteration"))  # 0 / None: this process started the run
        rec["config"] = json.loads(rd.config.read_text())
        rec["versions"] = json.loads(rd.versions.read_text())
        if rd.command.is_file():
            rec["command"] = rd.command.read_text().strip()
        if rd.latent.is_file():
            rec["latent"] = json.loads(rd.latent.read_text())
        training[r["method"]] = rec
    res.update({"training": training, "evaluation": [{k: p[k] for k in ("command", "versions", "wall_s")}
                                                      | {"interrupted": bool(p.get("interrupted")),
                                                         "resumed_from": p.get("resumed_from", [])} for p in parts],
                "significance": significance(res["runs"]), "paper": paper_values(res["task"]),
                "table_command": common.command(None, "paper_tables.py")})
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.json").write_text(json.dumps(res, indent=2))
    text = header(name, res) + evaluate.markdown(res, paper_values(res["task"])) + "\n" + significance_md(res)
    (out / f"{name}.md").write_text(text)
    evaluate.plot_bars(res, out / f"{name}.png")
    print(text)
    return res


def header(name: str, res: dict[str, Any]) -> str:
    tr = next(iter(res["training"].values()))
    cfg, b = tr["config"], res["attack_budget"]
    refs = [t for t in res["training"].values() if t["config"]["method"].startswith("reforma")]
    devices = sorted({t["versions"]["devices"][0] for t in res["training"].values()}
                     | {e["versions"]["devices"][0] for e in res["evaluation"]}
                     | {r["devices"][0] for e in res["evaluation"] for r in e.get("resumed_from", []) if r["devices"]})
    lines = [f"# {name}", "",
             f"{tr['config']['seeds']} seeds per method (vmapped), {cfg['total_steps']:,} env steps per seed"
             + (f" (REFORMA / REFORMA-n: + {refs[0]['config']['adapt_steps']:,} in phase 2)" if refs else "")
             + f", {cfg['num_envs']} envs × {cfg['unroll']} steps per iteration; {res['episodes']} "
               f"evaluation episodes (common random numbers, seed {res['eval_seed']}); learned adversary: strongest "
               f"of {b['seeds']} fresh adversaries, {b['env_steps_per_adversary']:,} env steps each. "
               f"α_train = {res['alpha_train']}. Devices: {', '.join(devices)}.", "",
             "Rows marked (paper) are the paper's values; its learned rows and category are at its literal α = "
             "0.005 / 0.01 / 0.015 (ours: the α_train multiples; the literal α are the extra `learned@` columns).",
             "", "Commands:", ""]
    lines += [f"- train {m}: `{t.get('command', '?')}` (wall {t['wall_s']:.0f} s, train {t['train_s']:.0f} s, "
              f"compile {t['compile_s']:.0f} s" + ("; its last process, which resumed a stopped run: the earlier "
                                                   "processes' times are in their logs" if t.get("resumed") else "")
              + ")" for m, t in res["training"].items()]
    for e in res["evaluation"]:
        lines.append(f"- evaluate: `{e['command']}` (wall {e['wall_s']:.0f} s)")
        lines += [f"  - resuming the conditions of `{r['command']}` ({r['devices'][0] if r['devices'] else '?'}, "
                  f"wall {r['wall_s']:.0f} s)" for r in e.get("resumed_from", [])]
    lines += [f"- table: `{res['table_command']}`", ""]
    missing = [m for m in METHODS if m not in res["training"]]
    stopped = any(e["interrupted"] for e in res["evaluation"])
    few = sorted({t["config"]["seeds"] for t in res["training"].values() if t["config"]["seeds"] < 10})
    if missing or stopped or few:
        why = ([f"no evaluated {', '.join(missing)} runs"] if missing else []) + (
            ["evaluations stopped at their time limit (missing conditions show –)"] if stopped else []) + (
            [f"{'/'.join(map(str, few))} seeds per method"] if few else [])
        lines += [f"**Partial:** {'; '.join(why)}. The protocol is 10 seeds of all five methods.", ""]
    for m, t in res["training"].items():
        if "latent" in t:
            lat = t["latent"]
            lines.append(f"- {m} phase 2: held-out MSE(z, ẑ) {lat['mse_mean']:.3f} (var z {lat['z_var_mean']:.2f}); "
                         f"Spearman(α, read-out of ẑ) {lat['spearman_mean']:.2f}, of the privileged z "
                         f"{lat['spearman_privileged_z_mean']:.2f}")
    return "\n".join(lines) + "\n\n"


def significance_md(res: dict[str, Any]) -> str:
    lines = ["Significance across seeds (two-sided; Welch's t-test / Mann–Whitney U):", "",
             "| a | b | category | mean a | mean b | a − b | Welch p | MWU p |", "|---|---|---|---|---|---|---|---|"]
    for s in res["significance"]:
        lines.append(f"| {s['a']} | {s['b']} | {s['category']} | {s['mean_a']:.3f} | {s['mean_b']:.3f} | "
                     f"{s['diff']:+.3f} | {s['welch_p']:.2g} | {s['mannwhitney_p']:.2g} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("stage", choices=("all", "train", "evaluate", "table"))
    ap.add_argument("--task", choices=("hover", "gate"), default="hover")
    ap.add_argument("--controller", choices=("parity", "cascade"), default="parity")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--steps", type=float, default=3e7)
    ap.add_argument("--adapt-steps", type=float, default=1e7)
    ap.add_argument("--preset", default="gpu")
    ap.add_argument("--episodes", type=int, default=1024)
    ap.add_argument("--adv-seeds", type=int, default=evaluate.AttackBudget.seeds)
    ap.add_argument("--adv-iters", type=int, default=evaluate.AttackBudget.iterations)
    ap.add_argument("--adv-envs", type=int, default=evaluate.AttackBudget.envs)
    ap.add_argument("--work", default="/tmp/paper_tables", help="where training writes its runs (with checkpoints)")
    ap.add_argument("--keep", default=None, help="train: copy what evaluation needs here (default: --work)")
    ap.add_argument("--runs", default=None, help="evaluate/table: the kept runs (default: --work)")
    ap.add_argument("--part", default=None, help="evaluate: write this part's JSON here")
    ap.add_argument("--parts", default=None, help="table: the directory of evaluation parts (*.json)")
    ap.add_argument("--previous", default=None,
                    help="evaluate: earlier part(s) (a file or a directory): keep their conditions, evaluate the rest")
    ap.add_argument("--resume", action="store_true",
                    help="train: continue runs of the same config found in --work (skip finished ones)")
    ap.add_argument("--deadline-s", type=float, default=float("inf"), help="train: start no method past this time")
    ap.add_argument("--out", default="experiments/results/tables")
    args = ap.parse_args()
    # `timeout`: evaluation keeps what finished (a part marks itself interrupted); training wants SIGINT (`timeout -s
    # INT`), which finishes the running chunk and saves a checkpoint
    common.stop_on_sigterm()
    work = Path(args.work)
    runs = Path(args.runs or args.keep or work)
    if args.stage in ("all", "train") and not train_methods(args, Path(args.keep or work)):
        raise SystemExit(3)  # not all trained: no evaluation
    if args.stage == "evaluate":
        path = Path(args.part or (runs / "parts" / f"{args.methods.replace(',', '_')}.json"))
        part = evaluate_methods(args, runs, path)
        write_json(path, part)
        print(evaluate.markdown(part))
    if args.stage == "all":
        make_table(args, runs, [evaluate_methods(args, runs)], Path(args.out))
    if args.stage == "table":
        if not args.parts:
            raise SystemExit("error: table needs --parts DIR")
        files = sorted(Path(args.parts).glob("*.json"))
        parts = [json.loads(f.read_text()) for f in files]
        parts = [p for p in parts if p["task"] == args.task and p["controller"] == args.controller]
        make_table(args, runs, parts, Path(args.out))


if __name__ == "__main__":
    main()
