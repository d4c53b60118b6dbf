"""Where a training phase's time goes: compile, rollout, update and the rest (setup, evaluation, export).

PPO's update is `num_epochs` passes over the batch, so a phase's training time is rollout + epochs × one epoch's
update (the herd's adversaries take the same number of epochs). Each method is trained twice, at the preset's
epochs E and at E / 2, on the same budget: one epoch costs (T(E) − T(E/2)) / (E/2), the rollout (with the herd's
scoring) is T(E) less E of those. Compile is phase 1's compile time, "rest" the wall time outside compiling and
training (building the env and its setup programs, the final evaluation and its compile, the export). Phase 1 only:
REFORMA's phase 2 is cut to one chunk, whose compile and training are left out (its setup and evaluation are in
"rest").

    PYTHONUNBUFFERED=1 python experiments/profile_train.py [--preset gpu] [--steps 5e6] [--seeds 10]
    python experiments/profile_train.py --methods rolah --set iters_per_chunk=20 --set score_every=20  # half the scores
    python experiments/profile_train.py --preset cpu --steps 8e4 --seeds 1 --methods ppo     # CPU smoke run

Writes `profile_train.json` (every run's summary) under --out and prints a markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
from pathlib import Path
from typing import Any

import jax

from reforma_jax import methods
from reforma_jax.config import build_config, parse_sets
from reforma_jax.runlog import versions, write_json
from reforma_jax.train import run


def epoch_split(t_full: float, t_half: float, epochs: int) -> tuple[float, float]:
    """Seconds of one program trained at `epochs` and at `epochs // 2` PPO epochs, same budget → (rollout s, update
    s) at `epochs`: one epoch costs the difference over the epochs dropped, the rollout is the rest."""
    update = (t_full - t_half) / (epochs - epochs // 2) * epochs
    return t_full - update, update


def table(header: list[str], rows: list[list[str]]) -> str:
    """A markdown table (what the profile scripts print last)."""
    return "\n".join("| " + " | ".join(r) + " |" for r in [header, ["---"] * len(header), *rows])


def split(full: dict[str, Any], half: dict[str, Any], epochs: int) -> dict[str, float]:
    """Two runs' summaries (at `epochs` and `epochs // 2` PPO epochs) → seconds of phase 1's compile, rollout and
    update, and of the run's rest, at `epochs`."""
    rollout, update = epoch_split(full["phase1"]["train_s"], half["phase1"]["train_s"], epochs)
    return {"compile_s": full["phase1"]["compile_s"], "rollout_s": rollout, "update_s": update,
            "rest_s": full["wall_s"] - full["compile_s"] - full["train_s"], "wall_s": full["wall_s"]}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="gpu", help="training preset of every run (gpu, cpu, tiny)")
    ap.add_argument("--steps", type=float, default=5e6, help="phase-1 env steps per seed")
    ap.add_argument("--seeds", type=int, default=10, help="vmapped seeds per run")
    ap.add_argument("--task", default="hover", help="the task every run trains on")
    ap.add_argument("--methods", default="ppo,rolah,reforma", help="the methods to profile, comma-separated")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a config override for every run, e.g. --set score_every=20 --set iters_per_chunk=20")
    ap.add_argument("--out", default=os.environ.get("OUT", "profile_out"),
                    help="folder of the run directories and profile_train.json (default: $OUT or profile_out)")
    args = ap.parse_args(argv)
    try:  # bad overrides or an unknown method: a clear error before anything runs
        extra, names = parse_sets(args.set), methods.parse_list(args.methods)
    except ValueError as e:
        ap.error(str(e))
    out = Path(args.out)
    res: dict[str, Any] = {"artifact": "profile_train", "versions": versions(), "settings": vars(args), "runs": {}}
    rows = {}
    for m in names:
        base = {"task": args.task, "method": m, "seeds": args.seeds, "total_steps": int(args.steps), **extra}
        epochs = build_config(args.preset, base).ppo.num_epochs
        if epochs < 2:
            ap.error(f"the {args.preset} preset trains {epochs} PPO epoch(s): the split needs at least 2")
        if methods.get(m).adaptation is not None:
            base["adapt_steps"] = 1  # phase 2: one chunk
        summaries = {}
        for e in (epochs, epochs // 2):
            cfg = build_config(args.preset, {**base, "ppo.num_epochs": e})
            d = out / f"{m}-epochs{e}"
            shutil.rmtree(d, ignore_errors=True)
            summaries[e] = s = run(cfg, d, progress=False)
            res["runs"][f"{m}-epochs{e}"] = s
            write_json(out / "profile_train.json", res)
        rows[m] = split(summaries[epochs], summaries[epochs // 2], epochs)
        print(m, {k: round(v, 1) for k, v in rows[m].items()}, flush=True)
    res["split"] = rows
    write_json(out / "profile_train.json", res)
    print(f"\ndevice: {jax.devices()[0].device_kind}; jax {jax.__version__}; preset {args.preset}; "
          f"{int(args.steps):,} env steps/seed × {args.seeds} seeds, task {args.task} (phase 1)")
    print(table(["method", "compile s", "rollout s", "update s", "rest s", "wall s"],
                [[m, *(f"{r[k]:.1f}" for k in ("compile_s", "rollout_s", "update_s", "rest_s", "wall_s"))]
                 for m, r in rows.items()]))
    print(json.dumps({"split": rows}))
    return res


if __name__ == "__main__":
    main()
