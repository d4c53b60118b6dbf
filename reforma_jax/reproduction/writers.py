"""The artifacts a reproduction writes from its kept units: Tables II–IV, Figs. 3–4, the attack budgets and the
report (beside `reforma_jax.paper`, which formats the tables and tests them)."""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from reforma_jax import convergence, evaluate, paper, runlog
from reforma_jax.config import ALPHA_TRAIN
from reforma_jax.reproduction.context import (
    Context,
    _finished,
    fig3_conditions,
    fig3_methods,
    physics_runs,
    run_dir,
    run_of,
    table4_config,
    table_runs,
)
from reforma_jax.reproduction.estimates import read_timings
from reforma_jax.reproduction.units import (
    _evaluate,
    group_budgets,
    physics_configs,
    physics_returns,
    suite_budget,
    table4_budget,
)
from reforma_jax.rl import attack
from reforma_jax.rundir import RunDir
from reforma_jax.sim.quadrotor import SIM_VERSION
from reforma_jax.stats import sample_std


def write_attack_budgets(ctx: Context) -> dict[str, Any]:
    """DIR/tables/attack_budgets.json and .md: per (task, controller, α) of Tables II–III and Fig. 3, each method's
    own budget (or why it is the longest attack) and the chosen one."""
    b, st = ctx.preset.budget, ctx.preset.study
    per_iter, longest = b.envs * b.unroll, st.longest(b) * b.envs * b.unroll
    got = group_budgets(ctx, "suite")
    rows = [{"task": t, "controller": c, "alpha": float(f"{a:.6g}"), "alpha_key": a,
             "alpha_x_train": float(f"{a / ALPHA_TRAIN:.6g}"), **g,
             "iterations": g["budget_env_steps"] // per_iter} for (t, c, a), g in sorted(got.items())]
    res = {"artifact": "attack_budgets", "rule": convergence.RULE, "study": st.as_dict(),
           "attack": {"seeds": b.seeds, "envs": b.envs, "unroll": b.unroll, "minibatches": b.minibatches},
           "env_steps_per_iteration": per_iter, "longest_env_steps": longest, "longest_iterations": st.longest(b),
           "budgets": rows, "provenance": _provenance(ctx, "attack_budgets")}
    out = ctx.out / "tables"
    out.mkdir(parents=True, exist_ok=True)
    runlog.write_json(out / "attack_budgets.json", res)
    md = convergence.budgets_md(rows, per_iter, longest, st.policy_seeds)
    runlog.write_atomic(out / "attack_budgets.md", f"# The learned attack's budgets (SPEC §8)\n\n{md}")
    return res


def _provenance(ctx: Context, what: str, **extra: Any) -> dict[str, Any]:
    return {"artifact": what, "command": " ".join(["python -m reforma_jax.reproduce", *sys.argv[1:]]),
            "preset": dataclasses.asdict(ctx.preset), "controllers": list(ctx.controllers), "physics": ctx.physics,
            "sim_version": SIM_VERSION, "versions": runlog.versions(),
            "date": time.strftime("%Y-%m-%d"), **extra}


def write_suite_table(ctx: Context, controller: str, task: str) -> dict[str, Any]:
    runs = table_runs(ctx)
    dirs = [runs[(controller, task, m)][1] for m in ctx.methods]
    budget = suite_budget(ctx, task, controller)
    res = evaluate.evaluate_runs(dirs, episodes=ctx.preset.episodes, seed=ctx.preset.eval_seed,
                                 budget=budget, log=lambda *_: None, store=ctx.store)
    cfg = runs[(controller, task, ctx.methods[0])][0]
    header = (f"{cfg.physics} physics (simulator version {SIM_VERSION}); {cfg.seeds} seeds per method (vmapped), "
              f"{cfg.num_chunks * cfg.iters_per_chunk * cfg.steps_per_iter:,} env steps per seed "
              f"({ctx.preset.train_preset} preset; REFORMA / REFORMA-n: + "
              f"{ctx.preset.adapt_steps:,} in phase 2); {res['episodes']} evaluation episodes (common random "
              f"numbers); learned adversary: {attack.budget_text(budget.as_dict())}, by SPEC §8's rule on every "
              "method's own convergence curve (attack_budgets.md); "
              f"α_train = {ALPHA_TRAIN}. Rows marked (paper) are the paper's; its learned rows and category are at "
              "its literal α = 0.005 / 0.01 / 0.015 (ours: the α_train multiples; the literal α are the `learned@` "
              "columns).")
    res = paper.write_table(res | {"provenance": _provenance(ctx, paper.table_name(task, controller))},
                            ctx.out / "tables", header)
    return res


def write_physics_check(ctx: Context) -> dict[str, Any]:
    """DIR/tables/physics_check.json and .md (SPEC §12): every method's policies of `physics_runs`, evaluated under
    their own physics and the other on `paper.PHYSICS_CHECK`'s conditions and the random category, paired seed by seed
    (`paper.physics_rows`)."""
    rows, runs = [], physics_runs(ctx)
    for (_, _, m), (_, d) in runs.items():
        rows += paper.physics_rows(m, *physics_returns(*evaluate.load_run(d), episodes=ctx.preset.episodes,
                                                       seed=ctx.preset.eval_seed, store=ctx.store))
    (c0, task, _), (cfg, _) = next(iter(runs.items()))
    own_p, other_p = (x.physics for x in physics_configs(cfg))
    res = {"artifact": "physics_check", "task": task, "controller": c0, "own_physics": own_p,
           "other_physics": other_p, "episodes": ctx.preset.episodes, "eval_seed": ctx.preset.eval_seed,
           "rows": rows, "provenance": _provenance(ctx, "physics_check")}
    out = ctx.out / "tables"
    out.mkdir(parents=True, exist_ok=True)
    runlog.write_json(out / "physics_check.json", res)
    runlog.write_atomic(out / "physics_check.md", paper.physics_check_md(res))
    return res


def write_table4(ctx: Context) -> dict[str, Any]:
    p = ctx.preset
    budget = table4_budget(ctx)
    configs = []
    for m, k in p.table4_grid:
        cfg = table4_config(ctx, m, k)
        d = run_dir(ctx, cfg)
        c, policies = evaluate.load_run(d)
        per = _evaluate(ctx, c, policies, ("none", "noiseX"), [("learned1x", ALPHA_TRAIN)], ctx.store, budget)
        summ = evaluate.summarize(per, ["learned1x"])
        configs.append({"herd_size": m, "worst_k": k, "k": cfg.worst_k, "num_envs": cfg.num_envs,
                        "run_dir": str(d), "conditions": summ["conditions"],
                        "per_adversary": {n: v for n, v in per.items() if n.endswith(":per_adversary")},
                        "training": RunDir(d).read_summary()})
    res = {"table": "table4", "settings": {"task": "hover", "controller": ctx.controllers[0], "physics": ctx.physics,
                                           "preset": p.train_preset, "seeds": p.table4_seeds, "steps": p.steps,
                                           "episodes": p.episodes, "eval_seed": p.eval_seed,
                                           "alpha_train": ALPHA_TRAIN,
                                           "attack_budget": budget.at(ALPHA_TRAIN).as_dict(),
                                           # each row's own budget at α_train (SPEC §8), the largest of them counts
                                           "attack_budget_rows": [
                                               {"task": t, "controller": c, "alpha": a, **g}
                                               for (t, c, a), g in group_budgets(ctx, "table4").items()]},
           "configs": configs, "skipped": [],
           "paper": [{"herd_size": m, "worst_k": k, **dict(zip(paper.TABLE4_CONDITIONS, v, strict=True))}
                     for (m, k), v in paper.TABLE4_PAPER.items()], "provenance": _provenance(ctx, "table4_hover")}
    out = ctx.out / "tables"
    out.mkdir(parents=True, exist_ok=True)
    runlog.write_json(out / "table4_hover.json", res)
    runlog.write_atomic(out / "table4_hover.md", paper.table4_header(res) + paper.table4_md(res))
    return res


def write_fig3(ctx: Context) -> dict[str, Any]:
    p = ctx.preset
    f_fixed, f_learned = fig3_conditions(p)
    alphas = [round(m * ALPHA_TRAIN, 6) for m in p.fig3_multiples]
    first = suite_budget(ctx, ctx.tasks[0], ctx.controllers[0])
    res = {"figure": "fig3", "settings": {"alphas": alphas, "alpha_train": ALPHA_TRAIN,
                                          "train_range": [0.0, 1.2 * ALPHA_TRAIN], "episodes": p.episodes,
                                          "eval_seed": p.eval_seed,
                                          # the first task's (each task's own: tasks.<task>.attack_budget)
                                          "attack_budget": first.as_dict()},
           "tasks": {}, "skipped": [], "provenance": _provenance(ctx, "fig3_alpha_sweep")}
    for t in ctx.tasks:
        budget = suite_budget(ctx, t, ctx.controllers[0])
        entry = {"runs": {}, "attack_budget": budget.as_dict()}
        for m in fig3_methods():
            d = run_of(ctx, ctx.controllers[0], t, m)[1]
            c, policies = evaluate.load_run(d)
            per = _evaluate(ctx, c, policies, f_fixed, f_learned, ctx.store, budget)
            names = ["none" if a == 0 else f"learned@{a:g}" for a in alphas]
            ps = np.array([per[n] for n in names])  # [alphas, seeds]
            entry["runs"][m] = {"run_dir": str(d), "seeds": ps.shape[1], "conditions": names,
                                "per_seed": ps.tolist(), "mean": ps.mean(1).tolist(), "std": sample_std(ps),
                                "per_adversary": {n: v for n, v in per.items() if n.endswith(":per_adversary")}}
        res["tasks"][t] = entry
    out = ctx.out / "figures"
    out.mkdir(parents=True, exist_ok=True)
    runlog.write_json(out / "fig3_alpha_sweep.json", res)
    runlog.write_atomic(out / "fig3_alpha_sweep.md", paper.fig3_header(res) + paper.fig3_md(res))
    paper.plot_fig3(res, out / "fig3_alpha_sweep.png")
    return res


def _fig4_key(ctx: Context, d: Path) -> dict[str, Any]:
    from reforma_jax.policy import fingerprint, load_policy

    p = ctx.preset
    return {"kind": "fig4", "sim_version": SIM_VERSION, "physics": RunDir(d).read_config().physics,
            "policy": fingerprint(load_policy(RunDir(d).policy(0))[0]), "levels": p.fig4_levels,
            "every": p.fig4_every, "episodes": p.fig4_episodes,
            "budget": p.budget.at(ALPHA_TRAIN).as_dict(),  # its α's only: another α's budget changes nothing here
            "seed": p.eval_seed}


def _fig4_data(ctx: Context, d: Path, compute: bool) -> dict[str, Any] | None:
    if not _finished(d):
        return None
    key = _fig4_key(ctx, d)
    if (got := ctx.store.get(key)) is not None or not compute:
        return got
    from reforma_jax import latent, tasks

    p = ctx.preset
    cfg, carry = latent.load_phase2(d)
    policy, prot, _ = latent.seed_parts(cfg, carry, 0)
    T = len(p.fig4_levels) * p.fig4_every
    schedule = latent.staircase(np.float32(p.fig4_levels) * ALPHA_TRAIN, p.fig4_every)[:T]
    adversary, scores = latent.fresh_adversary(cfg.task_config(), policy, ALPHA_TRAIN, p.budget,
                                               episodes=p.fig4_episodes[1], seed=p.eval_seed)
    data = latent.figure4_data(tasks.Env(latent.long_task(cfg, T)), policy, adversary, schedule, prot=prot,
                               stair_episodes=p.fig4_episodes[0], calib_episodes=p.fig4_episodes[1],
                               seed=p.eval_seed)
    value = json.loads(json.dumps({**data, "adversary": {"kind": "fresh", "alpha": ALPHA_TRAIN,
                                                         "return_per_adv_seed_at_alpha_train": scores}},
                                  default=lambda x: np.asarray(x).tolist()))
    ctx.store.put(key, value)
    return value


def write_fig4(ctx: Context, d: Path) -> dict[str, Any]:
    from reforma_jax import latent

    data = _fig4_data(ctx, d, compute=True)
    cfg = RunDir(d).read_config()
    res = {"figure": "fig4", "task": cfg.task, "method": cfg.method, "controller": cfg.controller,
           "physics": cfg.physics, "run_dir": str(d), "seed_index": 0, "alpha_train": ALPHA_TRAIN,
           "levels_x_alpha_train": list(ctx.preset.fig4_levels), "every": ctx.preset.fig4_every, **data,
           "provenance": _provenance(ctx, "fig4_latent_gate")}
    out = ctx.out / "figures"
    out.mkdir(parents=True, exist_ok=True)
    runlog.write_json(out / "fig4_latent_gate.json", res)
    latent.plot(res, out / "fig4_latent_gate.png",
                title=f"Fig. 4: ẑ on {cfg.task} ({cfg.method}, {cfg.controller}, {cfg.physics}), α stepping up "
                      f"every {ctx.preset.fig4_every} steps")
    return res


def write_report(ctx: Context) -> None:
    """report.md: every table and figure written so far, the paper's values beside ours, each stage's time."""
    lines = ["# REFORMA reproduced", "",
             f"`python -m reforma_jax.reproduce {' '.join(sys.argv[1:])}` — preset {ctx.preset.name}, controllers "
             f"{', '.join(ctx.controllers)}, physics {ctx.physics} (simulator version {SIM_VERSION}), tasks "
             f"{', '.join(ctx.tasks)}; {time.strftime('%Y-%m-%d')}; "
             f"{', '.join(runlog.versions()['devices'])}.", ""]
    for f in sorted((ctx.out / "tables").glob("table[23]_*.md")):
        lines += [f.read_text(), f"![{f.stem}](tables/{f.stem}.png)", ""]
    for name in ("tables/attack_budgets.md", "tables/physics_check.md", "tables/table4_hover.md",
                 "figures/fig3_alpha_sweep.md"):
        if (ctx.out / name).is_file():
            lines += [(ctx.out / name).read_text(), ""]
    for png in ("figures/fig3_alpha_sweep.png", "figures/fig4_latent_gate.png"):
        if (ctx.out / png).is_file():
            lines += [f"![{Path(png).stem}]({png})", ""]
    times = read_timings(ctx)
    if times:
        lines += ["## Device time per stage (measured, seconds)", "",
                  "| stage | units finished | seconds (with the time of units stopped part-way) |", "|---|---|---|"]
        by: dict[str, list[float]] = {}
        for k, v in times.items():
            e = by.setdefault(k.split("/", 1)[0], [0, 0.0])
            e[0] += not k.endswith(":partial")
            e[1] += v
        lines += [f"| {s} | {n:.0f} | {t:.0f} |" for s, (n, t) in by.items()]
    runlog.write_atomic(ctx.out / "report.md", "\n".join(lines) + "\n")
