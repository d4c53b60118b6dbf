"""When each evaluation condition of a `reproduce` DIR was made, on which device, and how long it took; or, with
`--stage train`, what each training run of the DIR cost.

The result store keeps, per unit (a policy seed × condition), when and on which device it was made; this groups a
DIR's units by run and condition and times each condition as the gap since the condition made before it. Where
DIR/commands.jsonl (written by `python -m reforma_jax.reproduce`) says a command started in between, the gap counts
from that command's start. Without it (a DIR made before commands were recorded), a run whose gaps add up to more
than its unit's seconds in DIR/timings.json had a command start inside it: its longest gap is taken as that
command's first condition and timed as the unit's seconds less its other conditions (`derived_from_unit`; one
command start per unit is assumed, and work a stopped command lost stays in that figure). DIR/timings.json is
copied beside.

    python experiments/reproduce_timeline.py DIR --task gate --controller parity --out bench/FILE.json
    python experiments/reproduce_timeline.py DIR --stage train --task gate --controller cascade --out bench/FILE.json

Prints a markdown table (one row per run) and writes the JSON. The train record is each run's summary.json (its
phases' compile and train seconds, env steps/s, returns, device) beside its unit's seconds in DIR/timings.json (the
unit's wait for what was compiled ahead of it included).
"""

from __future__ import annotations

import argparse
import json
import sys
from datetime import datetime
from pathlib import Path
from typing import Any

from reforma_jax import evaluate
from reforma_jax.policy import fingerprint
from reforma_jax.runlog import read_jsonl, write_json
from reforma_jax.store import Store
from reforma_jax.treeutil import index


def _time(s: str) -> datetime:
    return datetime.strptime(s, "%Y-%m-%dT%H:%M:%S%z")


def _label(key: dict[str, Any]) -> str:
    return key["condition"] if key["condition"] != "learned" else f"learned α={float(key['alpha']):g}"


def runs_of(out: Path, task: str | None = None, controller: str | None = None) -> list[tuple[Path, dict[str, Any]]]:
    """DIR's run directories with their config.json (of this task and controller, where given)."""
    runs = []
    for d in sorted((out / "runs").iterdir()):
        if not (d / "config.json").is_file():
            continue
        cfg = json.loads((d / "config.json").read_text())
        if task in (None, cfg["task"]) and controller in (None, cfg["controller"]):
            runs.append((d, cfg))
    return runs


def runs_by_policy(out: Path, task: str | None = None, controller: str | None = None) -> dict[str, str]:
    """{policy fingerprint: run name} for DIR's runs (of this task and controller, where given)."""
    prints = {}
    for d, cfg in runs_of(out, task, controller):
        _, policies = evaluate.load_run(d)
        for i in range(cfg["seeds"]):
            prints[fingerprint(index(policies, i))] = d.name
    return prints


def _unit_name(run: str) -> str:
    return f"evaluate/{run.rsplit('-', 1)[0]}"  # a run dir is <controller>-<task>-<method>-<digest>


def _unit_seconds(timings: dict[str, float], run: str) -> float | None:
    name = _unit_name(run)
    return timings.get(name, timings.get(name + ":partial"))


def _split_by_units(runs: dict[str, dict[str, Any]], timings: dict[str, float]) -> None:
    """Where no recorded command start falls inside a run and its gaps exceed its unit's seconds, its longest gap spans
    the time between two commands; time that condition as the unit's seconds less the others' (so too the DIR's very
    first condition, which has no gap)."""
    for run, conds in runs.items():
        if any(c.get("first_of_a_command") for c in conds.values()):  # commands.jsonl timed it
            continue
        unit = _unit_seconds(timings, run)
        timed = {n: c["seconds"] for n, c in conds.items() if "seconds" in c}
        untimed = [n for n in conds if n not in timed]  # the DIR's first condition: nothing made before it
        if unit is None:
            continue
        total = sum(timed.values())
        if len(untimed) == 1 and total <= unit + 2.0:
            conds[untimed[0]].update(seconds=round(max(0.0, unit - total), 1), first_of_a_command=True,
                                     derived_from_unit=True)
        elif total > unit + 2.0:
            first = max(timed, key=timed.get)
            rest = unit - (total - timed[first])
            if rest >= 0:
                conds[first].update(gap_s=timed[first], seconds=round(rest, 1), first_of_a_command=True,
                                    derived_from_unit=True)


def timeline(out: Path, task: str, controller: str, timings: dict[str, float] | None = None) -> dict[str, Any]:
    """This task and controller's runs → their conditions, timed over every evaluation unit of the store (a
    command that evaluated several tasks made the others' units in between)."""
    prints = runs_by_policy(out)
    mine = {d.name for d, _ in runs_of(out, task, controller)}
    groups: dict[tuple[str, str], dict[str, Any]] = {}
    for u in Store(out / "store").units():
        key = u["key"]
        if key.get("kind") != "evaluation" or key["policy"] not in prints:
            continue
        g = groups.setdefault((prints[key["policy"]], _label(key)), {"finished": u["made"]["time"], "devices": set(),
                                                                      "policy_seeds": 0, "adversaries_per_seed": []})
        g["finished"] = max(g["finished"], u["made"]["time"])
        g["devices"].update(u["made"].get("devices", []))
        g["policy_seeds"] += 1
        if key["condition"] == "learned":
            g["iterations"] = key["budget"]["iterations"]
            g["adversaries_per_seed"].append(len(u["value"].get("per_adversary") or []))
    starts = sorted(_time(r["start"]) for r in read_jsonl(out / "commands.jsonl") if "start" in r)
    order = sorted(groups, key=lambda k: groups[k]["finished"])
    before = None
    for k in order:
        t = _time(groups[k]["finished"])
        since = [s for s in starts if before is None or s > before]
        since = [s for s in since if s <= t]
        if since:  # the first condition of a command
            groups[k]["seconds"], groups[k]["first_of_a_command"] = (t - since[-1]).total_seconds(), True
        elif before is not None:
            groups[k]["seconds"] = (t - before).total_seconds()
        before = t
    runs: dict[str, dict[str, Any]] = {}
    for (run, label), g in sorted(groups.items(), key=lambda kv: kv[1]["finished"]):
        if run not in mine:
            continue
        g["devices"] = sorted(g["devices"])
        if not g["adversaries_per_seed"]:
            del g["adversaries_per_seed"]
        runs.setdefault(run, {})[label] = g
    _split_by_units(runs, timings or {})
    return runs


def _commands_for(records: list[dict[str, Any]], task: str, controller: str) -> list[dict[str, Any]]:
    """The DIR's command records (a start with its argv, then its end) of the commands that may have made this task
    and controller's units: their --tasks and --controllers name them, or leave them out (all)."""
    def names(argv: list[str], flag: str) -> list[str] | None:
        """The last value given to `flag` (as argparse takes it), `--flag v` or `--flag=v`; None if absent."""
        got = None
        for i, a in enumerate(argv):
            if a == flag and i + 1 < len(argv):
                got = argv[i + 1]
            elif a.startswith(flag + "="):
                got = a[len(flag) + 1:]
        return None if got is None else [x.strip() for x in got.split(",")]

    kept, keep = [], False
    for r in records:
        if "argv" in r:
            tasks, ctrls, only = (names(r["argv"], f) for f in ("--tasks", "--controllers", "--only"))
            if tasks is None and only and set(only) <= {"table2", "table3"}:  # these artifacts name their task
                tasks = [{"table2": "hover", "table3": "gate"}[x] for x in only]
            keep = (tasks is None or task in tasks) and (ctrls is None or controller in ctrls)
        if keep:
            kept.append(r)
    return kept


def train_record(out: Path, task: str, controller: str) -> dict[str, dict[str, Any]]:
    """{run name: its summary.json} for DIR's finished training runs of this task and controller."""
    return {d.name: json.loads((d / "summary.json").read_text()) for d, _ in runs_of(out, task, controller)
            if (d / "summary.json").is_file()}


def _unit(name: str, timings: dict[str, float]) -> str:
    return (f"{timings[name]:.0f}" if name in timings else
            f"{timings[name + ':partial']:.0f} so far" if name + ":partial" in timings else "–")


def _phases(p1: dict[str, Any], p2: dict[str, Any] | None, key: str) -> str:
    return f"{p1.get(key, 0.0):.1f} + {p2.get(key, 0.0):.1f}" if p2 else f"{p1[key]:.1f}"


def markdown_train(runs: dict[str, dict[str, Any]], timings: dict[str, float]) -> str:
    lines = ["| run | unit s | wall s | train s (phase 1 + 2) | compile s (phase 1 + 2) | env steps/s, all seeds "
             "(phase 1; phase 2) | return |", "|---|---|---|---|---|---|---|"]
    for run, s in runs.items():
        p1, p2 = s.get("phase1", {}), s.get("phase2")
        rate = f"{p1['env_steps_per_s']:.3g}" if p1.get("train_s") else "–"
        rate += f"; {p2['env_steps_per_s']:.3g}" if p2 else ""
        lines.append(f"| {run} | {_unit('train/' + run.rsplit('-', 1)[0], timings)} | {s['wall_s']:.1f} | "
                     f"{_phases(p1, p2, 'train_s')} | {_phases(p1, p2, 'compile_s')} | {rate} | "
                     f"{s['normalized_return_mean']:.3f} ± {s['normalized_return_std']:.3f} |")
    return "\n".join(lines)


def markdown(runs: dict[str, dict[str, Any]], timings: dict[str, float]) -> str:
    lines = ["| run | unit s | fixed conditions s | learned conditions: s (policies that took more rounds) |",
             "|---|---|---|---|"]
    for run, conds in runs.items():
        unit = _unit(_unit_name(run), timings)
        fixed = sum(c.get("seconds", 0.0) for n, c in conds.items() if not n.startswith("learned"))
        learned = [f"{n[len('learned '):]} {c.get('seconds', float('nan')):.0f}"
                   f"{'*' if c.get('first_of_a_command') else ''}"
                   f" ({sum(a > min(c['adversaries_per_seed']) for a in c['adversaries_per_seed'])})"
                   for n, c in conds.items() if n.startswith("learned")]
        lines.append(f"| {run} | {unit} | {fixed:.0f} | {', '.join(learned)} |")
    note = ("* the first condition of a command: counted from its start (DIR/commands.jsonl) or, where no "
            "recorded start falls inside the run, its unit's seconds less the unit's other conditions; a command's "
            "first condition that neither finds counts the time since the condition made before it")
    return "\n".join(lines) + f"\n({note})"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dir", type=Path, help="a reproduce --out DIR")
    ap.add_argument("--stage", default="evaluate", choices=("evaluate", "train"),
                    help="evaluate: when each condition was made and what it took; train: what each run cost")
    ap.add_argument("--task", default="gate", choices=("hover", "gate"), help="the runs of this task")
    ap.add_argument("--controller", default="parity", choices=("parity", "cascade"), help="the runs of this controller")
    ap.add_argument("--command", default="", help="the reproduce command(s) that made the units, for the record")
    ap.add_argument("--versions-from", type=Path, default=None,
                    help="a JSON whose 'versions' to record where DIR has no commands.jsonl (made before it existed)")
    ap.add_argument("--out", type=Path, required=True, help="the JSON file to write")
    args = ap.parse_args(argv)
    if not (args.dir / "store").is_dir() or not (args.dir / "runs").is_dir():
        print(f"error: {args.dir} has no store/ and runs/: not a reproduce --out DIR", file=sys.stderr)
        return 2
    timings = json.loads((args.dir / "timings.json").read_text()) if (args.dir / "timings.json").is_file() else {}
    timings = {k: v for k, v in timings.items() if k.startswith(f"{args.stage}/{args.controller}-{args.task}-")}
    commands = _commands_for(read_jsonl(args.dir / "commands.jsonl"), args.task, args.controller)
    versions = next((r["versions"] for r in commands if "versions" in r), None)
    if versions is None and args.versions_from is not None:
        versions = json.loads(args.versions_from.read_text())["versions"]
    if args.stage == "train":
        runs = train_record(args.dir, args.task, args.controller)
        devices = sorted({s["mesh"]["device_kind"] for s in runs.values()})
        write_json(args.out, {"artifact": args.out.stem, "command": args.command, "device": ", ".join(devices),
                              "versions": versions, "commands": commands, "timings_s": timings, "runs": runs})
        print(markdown_train(runs, timings))
        return 0
    runs = timeline(args.dir, args.task, args.controller, timings)
    devices = sorted({d for conds in runs.values() for c in conds.values() for d in c["devices"]})
    dates = sorted({c["finished"][:10] for conds in runs.values() for c in conds.values()})
    write_json(args.out, {"artifact": args.out.stem, "command": args.command, "device": ", ".join(devices),
                          "dates": dates, "versions": versions, "commands": commands, "timings_s": timings,
                          "conditions": runs})
    print(markdown(runs, timings))
    return 0


if __name__ == "__main__":
    sys.exit(main())
