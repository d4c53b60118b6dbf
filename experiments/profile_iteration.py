"""One training iteration's parts, each timed alone at a preset's shapes: the rollout, the protagonist's PPO update,
the herd's (the k attackers'), both updates one after the other and both as one sequence of Adam steps
(`ppo.update_jointly`, what `train` runs), and the herd's re-scoring (once every `score_every` iterations). For a
method with a phase 2 (REFORMA): also its iteration (`unroll` env steps, in each of which ρ takes an Adam step on
every env's window and the policy acts with its ẑ), and ρ's `unroll` Adam steps alone on one such batch, so that the
rest of the iteration is the env, the windows and the two policies.

Each part is its own compiled program over the seeds (vmapped, as in `train`), fed the data of one real rollout of a
fresh run, and timed as the median of --repeats calls after a warm-up (the device synchronized around each call).
The two update orders compute the same numbers (tests/test_ppo.py), so their ratio is what fusing saves.

    PYTHONUNBUFFERED=1 python experiments/profile_iteration.py [--preset gpu] [--seeds 1,10] [--methods ppo,rolah]
    python experiments/profile_iteration.py --preset tiny --seeds 1 --methods reforma --repeats 2   # CPU smoke run

The first row is the whole iteration as training runs it (the chunk, `iters_per_chunk` iterations in one program,
per iteration). Parts timed alone carry each its own launch and synchronization, and on one H200 their sum was more
than training's iteration (BENCHMARKS "The learners' speed targets"): compare the parts with each other and with
that row.

Writes `profile_iteration.json` under --out and prints a markdown table (ms per iteration, all seeds together).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import re
import statistics
import time
from pathlib import Path
from typing import Any

import jax

from reforma_jax import methods
from reforma_jax.config import build_config, parse_sets
from reforma_jax.rl import herd, ppo, rma, rollout
from reforma_jax.runlog import versions, write_json
from reforma_jax.train import make_train, seed_keys_for
from reforma_jax.training import phase1, phase2


def timed(fn: Any, *args: Any, repeats: int) -> dict[str, float]:
    """Compile seconds of `fn` (jitted) on `args`, then the median and spread of `repeats` synchronized calls (ms)."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    hlo = compiled.as_text()  # the optimized program: its size and loops show whether XLA unrolled a scan
    jax.block_until_ready(compiled(*args))  # warm-up
    ms = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        ms.append(1e3 * (time.perf_counter() - t0))
    return {"compile_s": compile_s, "ms": statistics.median(ms), "ms_min": min(ms), "ms_max": max(ms),
            "hlo_chars": len(hlo), "while_loops": len(re.findall(r"\swhile\(", hlo)),
            # launch sites, approximately: the fusions and library calls (GEMMs) of the program, each loop body's
            # counted once (ops XLA leaves unfused, and kernels a command buffer batches, are not told apart)
            "launch_sites": len(re.findall(r"\s(?:fusion|custom-call)\(", hlo))}


def per_iteration(t: dict[str, float], iterations: int) -> dict[str, float]:
    """Times of a program that covers `iterations` iterations (a chunk: `iters_per_chunk`; the scoring, once every
    `score_every`) as times per iteration."""
    return {**t, **{k: t[k] / iterations for k in ("ms", "ms_min", "ms_max")}}


def phase2_parts(cfg: Any, phase1_carry: Any, repeats: int) -> dict[str, dict[str, float]]:
    """Phase 2's iteration (a chunk over its iterations) and ρ's `unroll` Adam steps alone, over the seeds."""
    adapter = phase2.make_adapt(cfg)
    c2 = adapter.init_seeds(phase1_carry, jax.random.split(jax.random.key(2), cfg.seeds))
    out = {"phase 2 iteration": per_iteration(timed(jax.vmap(adapter.chunk), c2, repeats=repeats), cfg.iters_per_chunk)}

    def rho_steps(c: Any) -> Any:  # one batch of windows and targets, as the iteration's first env step sees them
        w, z = phase2.window_and_target(c)
        step = lambda a, _: (rma.adapt_step(a, c.protagonist, w, z, cfg.spec.adaptation, cfg.adapt_lr)[0],  # noqa: E731
                             None)
        return jax.lax.scan(step, c.adapt, None, length=cfg.unroll)[0]

    out["phase 2: ρ's Adam steps alone"] = timed(jax.vmap(rho_steps), c2, repeats=repeats)
    return out


def parts(cfg: Any, repeats: int) -> dict[str, dict[str, float]]:
    """Each part of one iteration of `cfg`'s phase 1, timed over its seeds."""
    trainer = make_train(cfg)
    env, k = trainer.env, cfg.worst_k
    carry = trainer.init_seeds(seed_keys_for(cfg))

    def collect(c: Any) -> Any:
        attackers = herd.gather(c.herd, c.worst) if cfg.has_herd else None
        return rollout.collect(env, c.learner.params, c.env_state, c.key, cfg.unroll,
                               None if attackers is None else attackers.params)

    # the whole iteration as training runs it (the chunk over its iterations): what the parts below are measured against
    out = {"iteration (the chunk over its iterations)": per_iteration(timed(jax.vmap(trainer.chunk), carry,
                                                                            repeats=repeats), cfg.iters_per_chunk),
           "rollout": timed(jax.vmap(collect), carry, repeats=repeats)}
    _, tr, tr_adv, _ = jax.jit(jax.vmap(collect))(carry)
    solo = functools.partial(ppo.update, cfg=cfg.ppo)
    out["update protagonist"] = timed(jax.vmap(lambda c, t: solo(c.learner, t, c.key)), carry, tr, repeats=repeats)
    if cfg.has_adaptation:
        out.update(phase2_parts(cfg, carry, repeats))
    if not cfg.has_herd:
        return out

    def herd_alone(c: Any, ta: Any) -> Any:
        return jax.vmap(solo)(herd.gather(c.herd, c.worst), ta, jax.random.split(c.key, k))

    def in_turn(c: Any, t: Any, ta: Any) -> Any:
        return solo(c.learner, t, c.key), herd_alone(c, ta)

    def jointly(c: Any, t: Any, ta: Any) -> Any:
        return ppo.update_jointly([ppo.UpdateJob(c.learner, t, c.key, cfg.ppo),
                                   ppo.UpdateJob(herd.gather(c.herd, c.worst), ta, jax.random.split(c.key, k),
                                                 cfg.ppo, herd=True)])

    score = functools.partial(phase1.score_herd, cfg, env, trainer.mesh)  # what training runs

    out["update herd"] = timed(jax.vmap(herd_alone), carry, tr_adv, repeats=repeats)
    out["updates in turn"] = timed(jax.vmap(in_turn), carry, tr, tr_adv, repeats=repeats)
    out["updates jointly"] = timed(jax.vmap(jointly), carry, tr, tr_adv, repeats=repeats)
    out[f"score (every {cfg.score_every} iterations), per iteration"] = per_iteration(
        timed(jax.vmap(score), carry, repeats=repeats), cfg.score_every)
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="gpu", help="training preset (gpu, cpu, tiny)")
    ap.add_argument("--seeds", default="1,10", help="vmapped seeds, comma-separated: one profile each")
    ap.add_argument("--methods", default="ppo,rolah", help="the methods to profile, comma-separated")
    ap.add_argument("--task", default="hover", help="the task")
    ap.add_argument("--repeats", type=int, default=20, help="timed calls per part (the median is reported)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a config override")
    ap.add_argument("--out", default=os.environ.get("OUT", "profile_out"),
                    help="folder of profile_iteration.json (default: $OUT or profile_out)")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error(f"--repeats must be >= 1, got {args.repeats}")
    try:  # bad overrides or an unknown method: a clear error before anything runs
        extra, names = parse_sets(args.set), methods.parse_list(args.methods)
    except ValueError as e:
        ap.error(str(e))
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    res: dict[str, Any] = {"artifact": "profile_iteration", "versions": versions(), "settings": vars(args),
                           "profiles": {}}
    rows = []
    for m in names:
        for n in seeds:
            cfg = build_config(args.preset, {"task": args.task, "method": m, "seeds": n, **extra})
            prof = parts(cfg, args.repeats)
            res["profiles"][f"{m}-seeds{n}"] = {"num_envs": cfg.num_envs, "unroll": cfg.unroll,
                                                "epochs": cfg.ppo.num_epochs, "minibatches": cfg.ppo.num_minibatches,
                                                "parts": prof}
            write_json(Path(args.out) / "profile_iteration.json", res)
            for part, t in prof.items():
                rows.append([m, str(n), part, f"{t['ms']:.2f}", f"{t['ms_min']:.2f}–{t['ms_max']:.2f}",
                             f"{t['compile_s']:.1f}", f"{t['hlo_chars'] / 1e3:.0f}", str(t["while_loops"]),
                             str(t["launch_sites"])])
            print(m, n, {p: round(t["ms"], 2) for p, t in prof.items()}, flush=True)
    print(f"\ndevice: {jax.devices()[0].device_kind}; jax {jax.__version__}; preset {args.preset}, task {args.task}")
    header = ["method", "seeds", "part", "ms (median)", "range", "compile s", "HLO kchars", "loops", "launch sites"]
    print("\n".join("| " + " | ".join(r) + " |" for r in [header, ["---"] * len(header), *rows]))
    print(json.dumps({k: {p: round(t["ms"], 3) for p, t in v["parts"].items()} for k, v in res["profiles"].items()}))
    return res


if __name__ == "__main__":
    main()
