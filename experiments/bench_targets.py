"""The learners' speed targets, each measured in a fresh process on one checkout, and two checkouts side by side.

Every measurement runs a command a user can run (the benchmark and profile scripts here, `python -m
reforma_jax.train`) inside --tree (default: this checkout), so an older checkout of the project is measured by its own
code; nothing but the commands' own output files is read. The targets (all on one GPU):

| measurement | from | target |
|---|---|---|
| PPO, 1 seed: env steps/s | `bench_train.py --only-a`, cache off | ≥ 2e7 |
| hover PPO to 0.88, cold, default cache | `bench_train.py --only-a --cache NEW` | ≤ 10 s |
| hover PPO to 0.88, warm | the same command again | ≤ 4 s |
| the cold start's cost of the cache | compile s, cold with the cache − cache off | ≤ 0 s |
| the herd: ROLAH's training time / PPO's | `train --method rolah` and `--method ppo`, 10 seeds | ≤ 1.5 |
| the learned attack, memoryless: env steps/s | `profile_attack.py` (the evaluation's shape) | ≥ 8e7 |
| the learned attack, ρ carried: env steps/s | `profile_attack.py --rho 300` | ≥ 4e7 |
| phase 2 (ρ's training), 10 seeds: env steps/s | `train --method reforma` | ≥ 2.5e6 |

    PYTHONUNBUFFERED=1 python experiments/bench_targets.py --out OUT/after              # this checkout
    PYTHONUNBUFFERED=1 python experiments/bench_targets.py --tree OLD --out OUT/before  # another checkout
    python experiments/bench_targets.py --compare OUT/after/bench_targets.json OUT/before/bench_targets.json
    python experiments/bench_targets.py --only ppo_1seed,hover_cold,hover_warm --hover-set num_envs=16384 --out B
    python experiments/bench_targets.py --smoke --out /tmp/t --only herd_ratio,attack   # CPU smoke run

Writes `bench_targets.json` under --out after every measurement (a stopped run keeps what it measured) with each
command's log beside it, and prints the table of targets; --compare prints them for two such files side by side.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bench_train import first_reaching  # the script beside this one (its folder is first on sys.path)

from reforma_jax.runlog import versions, write_json

# (name, what, target, "min" (the measurement must reach it) or "max" (stay within it), unit)
TARGETS = (
    ("ppo_1seed", "PPO, 1 seed: env steps/s", 2e7, "min", "env steps/s"),
    ("hover_cold", "hover PPO to 0.88, cold, default cache", 10.0, "max", "s"),
    ("hover_warm", "hover PPO to 0.88, warm", 4.0, "max", "s"),
    ("cache_cost", "a cold start's cost of the cache (compile, cold − cache off)", 0.0, "max", "s"),
    ("herd_ratio", "the herd: ROLAH's training time / PPO's, 10 seeds", 1.5, "max", "×"),
    ("attack", "the learned attack, memoryless: env steps/s", 8e7, "min", "env steps/s"),
    ("attack_rho", "the learned attack, ρ carried: env steps/s", 4e7, "min", "env steps/s"),
    ("phase2", "phase 2 (ρ's training), 10 seeds: env steps/s", 2.5e6, "min", "env steps/s"),
)
# the measurements a target needs (each a fresh process, or two)
NEEDS = {"ppo_1seed": ("hover_off",), "hover_cold": ("hover_cold",), "hover_warm": ("hover_cold", "hover_warm"),
         "cache_cost": ("hover_off", "hover_cold"), "herd_ratio": ("ppo_10", "rolah_10"), "attack": ("attack",),
         "attack_rho": ("attack_rho",), "phase2": ("phase2",)}


def commands(args: argparse.Namespace, work: Path) -> dict[str, list[str]]:
    """Each measurement's command line, run in the checkout's root."""
    py, pre = sys.executable, ["--preset", "tiny" if args.smoke else args.preset]
    hover = [py, "experiments/bench_train.py", "--only-a", "--tasks", "hover", "--steps", f"{args.hover_steps:g}", *pre,
             *[f"--set={kv}" for kv in args.hover_set]]
    train = [py, "-m", "reforma_jax.train", "hover", *pre, "--seeds", str(args.seeds), "--no-progress", "--no-cache",
             "--steps", f"{args.train_steps:g}"]
    attack = [py, "experiments/profile_attack.py", *(["--policies", "1", "--adversaries", "2", "--envs", "64",
                                                       "--iterations", "2"] if args.smoke else [])]
    cache = work / "xla_cache"
    return {
        "hover_off": [*hover, "--out", str(work / "hover_off")],
        "hover_cold": [*hover, "--cache", str(cache), "--out", str(work / "hover_cold")],
        "hover_warm": [*hover, "--cache", str(cache), "--out", str(work / "hover_warm")],
        "ppo_10": [*train, "--method", "ppo", "--out", str(work / "ppo_10")],
        "rolah_10": [*train, "--method", "rolah", "--out", str(work / "rolah_10")],
        "attack": [*attack, "--out", str(work / "attack")],
        "attack_rho": [*attack, "--rho", "300", "--out", str(work / "attack_rho")],
        "phase2": [*train, "--method", "reforma", "--adapt-steps", f"{args.adapt_steps:g}", "--out",
                   str(work / "phase2")],
    }


def _json(path: Path) -> dict[str, Any]:
    return json.loads(path.read_text())


def _hover(d: Path) -> dict[str, Any]:
    a = _json(d / "bench_train.json")["runs"]["hover_1seed_eval"]
    hit = first_reaching(a["evals"])
    return {"env_steps_per_s": a["env_steps_per_s"], "compile_s": a["compile_s"], "train_s": a["train_s"],
            "to_0.88_s": None if hit is None else hit["train_s"],
            "to_0.88_env_steps": None if hit is None else hit["env_steps"], "return": a["normalized_return_mean"]}


def _train(d: Path) -> dict[str, Any]:
    s = _json(d / "summary.json")
    out = {"train_s": s["train_s"], "compile_s": s["compile_s"], "env_steps_per_s": s["env_steps_per_s"],
           "return": s["normalized_return_mean"]}
    for phase in ("phase1", "phase2"):
        if phase in s:
            out[phase] = {k: s[phase].get(k) for k in ("train_s", "compile_s", "env_steps_per_s")}
    return out


def _attack(d: Path) -> dict[str, Any]:
    return _json(d / "profile_attack.json")["split"]


READERS: dict[str, Callable[[Path], dict[str, Any]]] = {
    "hover_off": _hover, "hover_cold": _hover, "hover_warm": _hover, "ppo_10": _train, "rolah_10": _train,
    "attack": _attack, "attack_rho": _attack, "phase2": _train}


def values(m: dict[str, dict[str, Any]]) -> dict[str, float | None]:
    """Each target's measured value from the measurements `m` (None where one it needs is missing or failed)."""
    def get(name: str, *path: str) -> Any:
        v: Any = m.get(name, {}).get("result")
        for p in path:
            v = None if v is None else v.get(p)
        return v

    def diff(a: Any, b: Any) -> float | None:
        return None if a is None or b is None else a - b

    def ratio(a: Any, b: Any) -> float | None:
        return None if a is None or not b else a / b

    return {"ppo_1seed": get("hover_off", "env_steps_per_s"), "hover_cold": get("hover_cold", "to_0.88_s"),
            "hover_warm": get("hover_warm", "to_0.88_s"),
            "cache_cost": diff(get("hover_cold", "compile_s"), get("hover_off", "compile_s")),
            "herd_ratio": ratio(get("rolah_10", "train_s"), get("ppo_10", "train_s")),
            "attack": get("attack", "env_steps_per_s"), "attack_rho": get("attack_rho", "env_steps_per_s"),
            "phase2": get("phase2", "phase2", "env_steps_per_s")}


def _fmt(v: float | None, unit: str) -> str:
    if v is None:
        return "–"
    if unit == "env steps/s":
        return f"{v:.3g}".replace("e+0", "e").replace("e+", "e")
    return f"{v:.2f}" if unit == "×" else f"{v:.1f} s"


def met(v: float | None, goal: float, sense: str) -> str:
    """'yes', 'no' or '–' (not measured)."""
    if v is None:
        return "–"
    return "yes" if (v >= goal if sense == "min" else v <= goal) else "no"


def table(results: list[dict[str, Any]], labels: list[str]) -> str:
    """The targets against the measurements of each results file (bench_targets.json), side by side."""
    vals = [values(r["measurements"]) for r in results]
    head = ["target", "goal", *[f"{lab}" for lab in labels], *[f"met ({lab})" for lab in labels]]
    rows = [head, ["---"] * len(head)]
    for name, what, goal, sense, unit in TARGETS:
        g = ("≥ " if sense == "min" else "≤ ") + _fmt(goal, unit)
        rows.append([what, g, *[_fmt(v[name], unit) for v in vals], *[met(v[name], goal, sense) for v in vals]])
    return "\n".join("| " + " | ".join(r) + " |" for r in rows)


def _commit(tree: Path) -> str | None:
    """The short commit of `tree` where it is a git checkout's root (a folder inside another checkout is not)."""
    def git(*a: str) -> str:
        return subprocess.run(["git", "-C", str(tree), *a], capture_output=True, text=True).stdout.strip()

    top = git("rev-parse", "--show-toplevel")
    if not top or Path(top).resolve() != tree:
        return None
    return git("rev-parse", "--short", "HEAD") or None


def measure(args: argparse.Namespace) -> dict[str, Any]:
    tree, out = Path(args.tree).resolve(), Path(args.out).resolve()
    wanted = [n.strip() for n in args.only.split(",") if n.strip()] if args.only else [t[0] for t in TARGETS]
    unknown = sorted(set(wanted) - set(NEEDS))
    if unknown:
        raise SystemExit(f"bench_targets: unknown target(s) {unknown}; known: {', '.join(NEEDS)}")
    if not (tree / "reforma_jax").is_dir():
        raise SystemExit(f"bench_targets: --tree {tree} is not a checkout of the project (no reforma_jax/ in it)")
    runs = list(dict.fromkeys(r for n in wanted for r in NEEDS[n]))
    work = out / "work"
    cmds = commands(args, work)
    env = {**os.environ, "PYTHONUNBUFFERED": "1",
           "PYTHONPATH": os.pathsep.join([str(tree), *filter(None, [os.environ.get("PYTHONPATH")])])}
    commit = args.label or _commit(tree)
    res: dict[str, Any] = {"artifact": "bench_targets", "versions": versions(), "tree": str(tree), "commit": commit,
                           "settings": vars(args), "measurements": {}}
    for name in runs:
        log = out / f"{name}.log"
        log.parent.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        with log.open("w") as f:
            try:
                rc = subprocess.run(cmds[name], cwd=tree, env=env, stdout=f, stderr=subprocess.STDOUT,
                                    timeout=args.timeout).returncode
            except subprocess.TimeoutExpired:
                rc = "timeout"
        row: dict[str, Any] = {"command": " ".join(cmds[name]), "process_s": time.perf_counter() - t0,
                               "returncode": rc, "result": None}
        if rc == 0:
            row["result"] = READERS[name](work / name)
        res["measurements"][name] = row
        write_json(out / "bench_targets.json", res)
        print(f"{name}: exit {rc}, {row['process_s']:.0f} s, {row['result']} (log: {log})", flush=True)
    print(table([res], [commit or "this tree"]))
    return res


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tree", default=str(Path(__file__).resolve().parents[1]),
                    help="the checkout whose code is measured (default: this one)")
    ap.add_argument("--out", default=os.environ.get("OUT", "bench_out"), help="folder of bench_targets.json and logs")
    ap.add_argument("--only", default="", help="comma-separated targets (default: all): " + ", ".join(NEEDS))
    ap.add_argument("--preset", default="gpu", help="training preset of every run")
    ap.add_argument("--hover-steps", type=float, default=3e7, help="env steps of the hover runs")
    ap.add_argument("--train-steps", type=float, default=1e7, help="phase-1 env steps per seed of the 10-seed runs")
    ap.add_argument("--adapt-steps", type=float, default=3e6, help="phase-2 env steps per seed of the REFORMA run")
    ap.add_argument("--seeds", type=int, default=10, help="vmapped seeds of the herd and phase-2 runs")
    ap.add_argument("--hover-set", action="append", default=[], metavar="KEY=VALUE",
                    help="a config override of the three hover runs only (a candidate single-seed preset, e.g. "
                         "--hover-set num_envs=16384)")
    ap.add_argument("--timeout", type=float, default=600, help="seconds each command may take")
    ap.add_argument("--label", default=None, help="the name of --tree in the table (default: its commit)")
    ap.add_argument("--smoke", action="store_true",
                    help="the tiny preset, tiny budgets and a tiny attack: checks the plumbing, measures nothing")
    ap.add_argument("--compare", nargs="+", metavar="JSON", help="print the targets for these results side by side")
    args = ap.parse_args(argv)
    if args.compare:
        try:
            results = [_json(Path(p)) for p in args.compare]
        except (OSError, json.JSONDecodeError) as e:
            ap.error(f"--compare: {e}")
        labels = [r.get("commit") or Path(p).parent.name for r, p in zip(results, args.compare, strict=True)]
        print(table(results, labels))
        return
    if args.seeds < 1 or min(args.hover_steps, args.train_steps, args.adapt_steps) <= 0:
        ap.error("--seeds and the step budgets must be positive")
    if args.smoke:  # the tiny preset's sizes: every command runs in seconds of compute
        args.hover_steps, args.train_steps, args.adapt_steps, args.seeds = 2048, 1024, 256, 2
    measure(args)


if __name__ == "__main__":
    main()
