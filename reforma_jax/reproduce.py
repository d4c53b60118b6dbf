"""The whole paper with one command: `python -m reforma_jax.reproduce --out DIR`.

A plan of stages over one result store in DIR (`reforma_jax.store`):

  train     every method × task × controller, the seeds vmapped in one program per run (DIR/runs/); REFORMA-n
            starts phase 2 from REFORMA's phase 1 (the same program on the same seeds, trained once)
  budgets   the learned attack's budget per task × controller × α, by SPEC §8's rule on every method's own
            convergence curve (fresh adversaries against the run's first policy seeds, until the rule holds or to
            the cap); a unit is one run × α; DIR/tables/attack_budgets.md|json say each method's budget and the
            chosen one, which the evaluate and fig3 stages attack with (Table IV's rows: curves of their own, in
            its stage; Fig. 4's picture: the preset's budget)
  evaluate  Tables II–III's 13 conditions on every run; a unit is one policy seed × condition
  physics   the first controller's hover policies of every method (the first task's, where --tasks leaves hover out)
            on the undisturbed and random conditions under the other physics (mjx.step for the closed form), paired
            seed by seed with their own (DIR/tables/physics_check.md|json: SPEC §12's check that the fast path
            trains policies that fly the reference); `--only physics` trains what it needs and runs it alone
  tables    Tables II–III (DIR/tables/table2_hover*.md|json|png, table3_gate*…) beside the paper's values
  table4    ROLAH's herd size m × worst-k grid on hover: no disturbance, noiseX, learned α_train
  fig3      REFORMA vs REFORMA-n across α from 0 to 1.5 α_train (beyond the training range), both tasks
  fig4      the 8 components of ẑ_t over a long gate episode in which α steps up every `every` steps
  report    DIR/report.md: every table and figure, the paper's numbers beside ours, and each stage's time

Every finished unit (a trained run, a policy seed × condition, a figure's data) is kept atomically under a key of
everything that determines it, so a stopped command (Ctrl-C, SIGTERM, `--time-limit`) continues where it was when
run again, and a changed setting recomputes only what it touches. `--dry-run` prints the plan with each stage's
estimated device time (from measured rates, or from DIR/timings.json once units have run there).

    python -m reforma_jax.reproduce --out paper                 # the paper, GPU preset: 10 seeds, both controllers
    python -m reforma_jax.reproduce --out paper --only table2 --controllers parity
    python -m reforma_jax.reproduce --out /tmp/tiny --preset tiny --controllers parity   # 2-core CPU: about 18 min
    python -m reforma_jax.reproduce --out paper --kept experiments/results   # what the repository keeps is done

`--kept FOLDER` starts from finished work kept in the repository: `python -m reforma_jax.archive export DIR FOLDER`
writes DIR's finished runs (policies and summaries, no checkpoints) and units there, compactly.

This module is the command; the reproduction itself is reforma_jax/reproduction/: its presets, the units of work and
their context, the estimates, the plan, the writers of the artifacts and the execution (importable from here).
"""


from __future__ import annotations

import argparse
import dataclasses
import signal
import sys
import time
from pathlib import Path
from typing import Any

from reforma_jax import methods, runlog
from reforma_jax.paper import PHYSICS_CHECK  # noqa: F401  (the physics stage's conditions)
from reforma_jax.protocol import PRESETS, TABLE4_GRID, TASKS, Preset, preset_for  # noqa: F401
from reforma_jax.reproduction.context import (  # noqa: F401  (the reproduction's API, as `reproduce.<name>`)
    ONLY,
    STAGES,
    Context,
    Stopped,
    Unit,
    _kept_only,
    device_of,
    fig3_methods,
    run_dir,
    run_of,
    suite_conditions,
    table4_config,
    table_runs,
    train_config,
)
from reforma_jax.reproduction.estimates import DEVICE_NAMES, FURTHER_ROUNDS, RATES, _train_estimate, expected  # noqa: F401
from reforma_jax.reproduction.execute import dry_run, execute  # noqa: F401
from reforma_jax.reproduction.plan import plan
from reforma_jax.reproduction.units import eval_unit, group_budgets, suite_budget, train_unit  # noqa: F401
from reforma_jax.reproduction.writers import _fig4_data, _fig4_key, _provenance, write_fig4  # noqa: F401
from reforma_jax.sim.quadrotor import PHYSICS
from reforma_jax.store import Store, now


def _stages(only: str | None) -> tuple[tuple[str, ...], tuple[str, ...] | None]:
    """--only → (stages, tasks or None for all)."""
    if not only:
        return STAGES, None
    stages: list[str] = []
    tasks: set[str] = set()
    for item in (x.strip() for x in only.split(",") if x.strip()):
        if item in ONLY:  # before STAGES: fig3 and fig4 name a stage and an artifact, which needs its runs
            stages += ONLY[item]
            tasks |= {"hover"} if item == "table2" else {"gate"} if item == "table3" else set()
        elif item in STAGES:
            stages.append(item)
        else:
            valid = ", ".join(dict.fromkeys((*STAGES, *ONLY)))  # fig3 / fig4 are both: each named once
            raise ValueError(f"--only: unknown stage or artifact {item!r}; valid: {valid}")
    if {"evaluate", "fig3"} & set(stages):  # they attack with the budgets stage's budgets
        stages.append("budgets")
    return tuple(s for s in STAGES if s in stages or s == "report"), tuple(sorted(tasks)) or None


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m reforma_jax.reproduce", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, metavar="DIR", help="the result store and every artifact")
    ap.add_argument("--preset", default="auto",
                    help=f"auto (as in train: cpu on a CPU, gpu on a GPU), {', '.join(PRESETS)}: the training presets "
                         "of these names, with the reproduction's seeds, episodes and attack budget (tiny: a whole "
                         "plan on a CPU in minutes; --dry-run first)")
    ap.add_argument("--controllers", default="parity,cascade", help="parity, cascade or both (comma-separated)")
    ap.add_argument("--physics", default="rigid", choices=PHYSICS,
                    help="what steps the drone in every run: rigid (default), the free body in closed form; mjx, "
                         "mjx.step, the reference")
    ap.add_argument("--tasks", default=None, help="hover, gate or both (default: both, or the task --only names)")
    ap.add_argument("--seeds", type=int, default=None, help="training seeds per method (default: the preset's)")
    ap.add_argument("--methods", default=None,
                    help="the methods of Tables II–III, comma-separated (default: every registered method, those of "
                         "--import included; Fig. 3 and 4 always use the methods with an adaptation module)")
    ap.add_argument("--import", dest="imports", action="append", default=[], metavar="MODULE",
                    help=methods.IMPORT_HELP + " in --methods (and enter Tables II–III by default)")
    artifacts = "; ".join(f"{k}: {', '.join(v)}" for k, v in ONLY.items())  # each with the stages it needs
    ap.add_argument("--only", default=None, metavar="ITEM[,ITEM...]",
                    help=f"what to make, comma-separated: stages ({', '.join(STAGES)}) or artifacts, each with the "
                         f"stages it needs ({artifacts}; table2 "
                         "is hover's, table3 gate's); the report is always written, e.g. --only table2,fig3 "
                         "(default: everything)")
    ap.add_argument("--kept", default=None, metavar="FOLDER",
                    help="kept results to start from, e.g. experiments/results (python -m reforma_jax.archive export "
                         "DIR FOLDER writes them): their finished runs (policies, no checkpoints) and units are copied "
                         "into DIR first, --dry-run included, and not computed again; those of another config, "
                         "simulator or store version are not used")
    ap.add_argument("--dry-run", action="store_true", help="print the plan with estimated device time; run nothing")
    ap.add_argument("--estimate-for", choices=("gpu", "h100", "h200", "cpu"), default=None,
                    help="the device the plan is for: its measured rates and, with --preset auto, its preset "
                         "(default: this machine's; gpu: an H100), e.g. a GPU run's --dry-run on a laptop")
    ap.add_argument("--time-limit", type=float, default=None, metavar="S",
                    help="stop cleanly after S seconds (a job's limit); the same command continues")
    ap.add_argument("--no-cache", action="store_true", help="no persistent XLA compilation cache")
    ap.add_argument("--ahead", choices=("auto", "on", "off"), default="auto",
                    help="compile each unit's programs while the unit before it runs (auto: on where a GPU runs the "
                         "units, off on a CPU, where compiling and running share the cores)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar per stage")
    return ap


def _settings(args: argparse.Namespace) -> dict[str, Any]:
    """The command line → what the plan is for: the device, its preset, the controllers, stages, tasks and methods
    (a ValueError that names the bad option)."""
    methods.import_modules(args.imports)  # before the plan names its methods
    import jax

    backend = jax.default_backend()
    here = device_of(backend, jax.devices()[0].device_kind)
    device = {"gpu": "h100"}.get(args.estimate_for, args.estimate_for) or here  # the device the plan is for
    preset = preset_for(args.preset, device)
    if args.seeds is not None:
        if args.seeds < 1:
            raise ValueError(f"--seeds must be >= 1, got {args.seeds}")
        preset = dataclasses.replace(preset, seeds=args.seeds)
    controllers = tuple(c.strip() for c in args.controllers.split(",") if c.strip())
    bad = [c for c in controllers if c not in ("parity", "cascade")]
    if bad or not controllers:
        raise ValueError(f"--controllers: unknown {bad or args.controllers!r}; valid: parity, cascade")
    stages, only_tasks = _stages(args.only)
    if args.tasks is not None:
        asked = tuple(t.strip() for t in args.tasks.split(",") if t.strip())
        if not asked or set(asked) - set(TASKS):
            bad = sorted(set(asked) - set(TASKS)) or args.tasks
            raise ValueError(f"--tasks: unknown {bad!r}; valid: hover, gate")
        only_tasks = tuple(t for t in TASKS if t in asked and (only_tasks is None or t in only_tasks))
        if not only_tasks:
            raise ValueError(f"--tasks {args.tasks} leaves no task that --only {args.only} makes")
    chosen = methods.names() if args.methods is None else tuple(
        dict.fromkeys(m.strip() for m in args.methods.split(",") if m.strip()))
    for m in chosen:
        methods.get(m)  # an unknown name is a clear error
    chosen = tuple(m for m in methods.names() if m in chosen)  # the table's order (a phase-1 twin comes first)
    if not chosen:
        raise ValueError("--methods: no method given")
    if args.time_limit is not None and args.time_limit <= 0:
        raise ValueError(f"--time-limit must be > 0, got {args.time_limit}")
    return {"backend": backend, "device": device, "preset": preset, "controllers": controllers, "stages": stages,
            "tasks": only_tasks or TASKS, "methods": chosen}


def _seed_kept(kept: str, out: Path) -> bool:
    """--kept: copy the kept results into DIR before the plan (what it finds there is done); False on bad input."""
    from reforma_jax import archive

    try:
        got = archive.seed(Path(kept), out)
    except archive.ArchiveError as e:
        print(f"error: --kept: {e}", file=sys.stderr)
        return False
    stale = f"; not used, of another simulator or store version: {got['stale_runs']} run(s), " \
            f"{got['stale_units']} unit(s)" if got["stale_runs"] or got["stale_units"] else ""
    print(f"kept results {kept}: {got['runs']} run(s) and {got['units']} unit(s) copied into {out}{stale}",
          flush=True)
    return True


def _run_logged(ctx: Context, units: list[Unit], argv: list[str], progress: bool) -> int:
    """Execute the plan, with SIGTERM as a Ctrl-C and the command's start and end in DIR/commands.jsonl (the
    provenance of the store's units, whose own records say when and on which device each was made)."""
    previous = signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt("SIGTERM")))
    t0 = time.perf_counter()
    log = ctx.out / "commands.jsonl"
    runlog.append_jsonl(log, {"start": now(), "argv": argv, "versions": runlog.versions()})
    outcome = "error"
    try:
        res = execute(ctx, units, progress=progress)
        outcome = "done"
    except (Stopped, KeyboardInterrupt) as e:
        outcome = f"stopped: {str(e) or 'Ctrl-C'}"
        print(f"\n{outcome}: every finished unit is kept in {ctx.out}; run the same command to continue",
              file=sys.stderr, flush=True)
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
        runlog.append_jsonl(log, {"end": now(), "seconds": round(time.perf_counter() - t0, 1), "outcome": outcome,
                                  "store_puts": ctx.store.puts})
    print(f"done in {time.perf_counter() - t0:.0f} s: {len(res['computed'])} unit(s) computed, {res['store_puts']} new "
          f"result(s) kept, {res['store_hits']} found in the store; report: {ctx.out / 'report.md'}", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = _parser()
    args = ap.parse_args(argv)
    try:
        s = _settings(args)
    except ValueError as e:
        ap.error(str(e))
    out = Path(args.out)

    def ahead_on(dev: str) -> bool:  # --ahead auto: on where a GPU runs the units
        return args.ahead == "on" or (args.ahead == "auto" and dev != "cpu")

    if not args.no_cache:
        from reforma_jax.xla_cache import enable

        enable()
    ctx = Context(out=out, preset=s["preset"], controllers=s["controllers"], tasks=s["tasks"],
                  store=Store(out / "store"), methods=s["methods"], backend=s["device"], physics=args.physics,
                  deadline=None if args.time_limit is None else time.perf_counter() + args.time_limit,
                  ahead=ahead_on(s["device"]))
    if args.kept and not _seed_kept(args.kept, out):
        return 2
    units = plan(ctx, s["stages"])
    print(dry_run(ctx, units), flush=True)  # for the device the plan is for, with its compile ahead
    if args.dry_run:
        return 0
    ctx.ahead = ahead_on(s["backend"])  # what runs here
    return _run_logged(ctx, units, list(sys.argv[1:] if argv is None else argv), progress=not args.no_progress)


if __name__ == "__main__":
    sys.exit(main())
