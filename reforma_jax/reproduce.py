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
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from reforma_jax import config, convergence, evaluate, methods, paper, runlog
from reforma_jax.config import ALPHA_TRAIN, TrainConfig, build_config
from reforma_jax.convergence import Study
from reforma_jax.rl import attack
from reforma_jax.rl.attack import AttackBudget, alpha_key
from reforma_jax.rl.herd import parse_worst_k
from reforma_jax.rundir import RunDir
from reforma_jax.sim.quadrotor import PHYSICS, SIM_VERSION
from reforma_jax.stats import sample_std
from reforma_jax.store import Store, digest, now

TASKS = ("hover", "gate")
STAGES = ("train", "budgets", "evaluate", "tables", "table4", "fig3", "fig4", "report")
# --only also takes a table or figure, which selects the stages it needs (and, for table2/3, its task); a stage that
# attacks with the budgets stage's budgets (evaluate, fig3) always brings it
ONLY = {"table2": ("train", "budgets", "evaluate", "tables"), "table3": ("train", "budgets", "evaluate", "tables"),
        "table4": ("table4",), "fig3": ("train", "budgets", "fig3"), "fig4": ("train", "fig4")}


@dataclasses.dataclass(frozen=True)
class Preset:
    """Every knob of a reproduction, as data. `name` is a training preset (`reforma_jax.config.PRESETS`, the one
    table of preset names that `train` and `reproduce` share): every run of the plan trains with its per-seed config,
    the env steps of both phases included (`steps` and `adapt_steps` default to the training preset's). What a
    reproduction adds is its own: how many seeds per method, the evaluation episodes and attack budget, the
    convergence study that sets the budget's length per task, controller and α (`study`: the budgets stage; the
    budget's other fields, adversaries, envs, rounds, are `budget`'s), the ablation grids, and `train_overrides`
    (tiny: 1-s training episodes)."""

    name: str
    seeds: int  # training seeds per method (vmapped in one program per run)
    episodes: int  # evaluation episodes per condition (common random numbers)
    budget: AttackBudget
    study: Study = Study()  # SPEC §8: 3 policy seeds, a point every 20 iterations, to the rule or 100M env steps
    train_preset: str = ""  # reforma_jax.config preset of every training run ("": `name`)
    steps: int = 0  # phase-1 env steps per seed (0: the training preset's `total_steps`)
    adapt_steps: int = 0  # phase-2 env steps per seed, REFORMA and REFORMA-n (0: the training preset's)
    train_overrides: tuple[tuple[str, Any], ...] = ()
    table4_grid: tuple[tuple[int, str], ...] = tuple(paper.TABLE4_PAPER)
    table4_seeds: int = 5
    fig3_multiples: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5)
    fig4_levels: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75, 1.0, 1.25)
    fig4_every: int = 200
    fig4_episodes: tuple[int, int] = (16, 64)  # staircase episodes, calibration episodes
    eval_seed: int = 12345

    def __post_init__(self):
        train_preset = self.train_preset or self.name
        if train_preset not in config.PRESETS:
            raise ValueError(f"reproduction preset {self.name!r}: unknown training preset {train_preset!r}; valid: "
                             f"{', '.join(config.PRESETS)}")
        t = config.PRESETS[train_preset]
        object.__setattr__(self, "train_preset", train_preset)
        object.__setattr__(self, "steps", int(self.steps or t["total_steps"]))
        object.__setattr__(self, "adapt_steps", int(self.adapt_steps or t["adapt_steps"]))
        self.study.points(self.budget)  # a cap that holds fewer than 2 curve points is a clear error here


# One entry per training preset, under its name: `--preset cpu` trains the cpu preset's runs (8M + 1M env steps per
# seed) in `train` and in `reproduce` alike.
PRESETS = {
    "gpu": Preset("gpu", seeds=10, episodes=1024, budget=attack.CONVERGED_BUDGET),
    # cpu and tiny: curves on both policy seeds, short enough that the longest attack is the preset's own length
    # (cpu: 4 points of 5 iterations; tiny: 2 points of 1, the fewest the rule can read)
    "cpu": Preset("cpu", seeds=2, episodes=128,
                  budget=AttackBudget(seeds=2, iterations=20, envs=256, select_episodes=64, rounds=3),
                  study=Study(policy_seeds=2, every=5, max_env_steps=4 * 5 * 256 * 32, episodes=32), table4_seeds=2),
    "tiny": Preset("tiny", seeds=2, episodes=8,
                   budget=AttackBudget(seeds=2, iterations=2, envs=16, unroll=8, minibatches=2, select_episodes=8,
                                      rounds=3),
                   study=Study(policy_seeds=2, every=1, max_env_steps=2 * 16 * 8, episodes=4),
                   train_overrides=(("task.episode_s", 1.0),), table4_grid=((10, "30%"),), table4_seeds=2,
                   fig3_multiples=(0.0, 1.0, 1.5), fig4_levels=(0.0, 0.5, 1.0), fig4_every=20,
                   fig4_episodes=(2, 4)),
}


def preset_for(name: str, device: str) -> Preset:
    """`--preset NAME` for the device a plan is for (a DEVICE_NAMES key): "auto" is `config.auto_preset`'s choice, as
    in `train` (cpu on a CPU, gpu on a GPU); an unknown name is a ValueError that lists the valid ones."""
    return PRESETS[config.resolve_preset(name, "cpu" if device == "cpu" else "gpu")]


# Rates for --dry-run's estimates before anything has run in DIR (then DIR/timings.json replaces them), per device
# (`--estimate-for`; by default this machine's): env steps/s of all seeds together per kind of training run
# ("herd_adapt": REFORMA's and REFORMA-n's phase 1), of the learned attack ("attack_adapt": against a policy with ρ)
# and of a clean evaluation; seconds to compile a training phase ("compile", "compile_phase2") and one evaluation
# program ("eval_compile": a policy shape's learned attack of one budget length, the first with its clean
# evaluation); seconds per training phase outside compiling and training ("phase_overhead": the periodic and final
# evaluations, checkpoints, export). BENCHMARKS.md, "Reproducing the paper", has the runs they come from:
# - h200: one NVIDIA H200, the train stage of parity hover at 10 vmapped seeds; the attack rates from
#   experiments/profile_attack.py at the evaluation's shape (10 policies × 3 adversaries × 2048 envs; PPO's policies,
#   and REFORMA-shaped ones with ρ carried), the clean evaluation's from "Evaluation cost";
# - h100: one NVIDIA H100, the train stage of parity hover at 10 seeds and the evaluate stage's first units on parity
#   gate (the attack rate from its conditions that ran one round). Not measured there, so the H200's: "eval" and
#   "eval_compile"; "attack_adapt" is the H200's scaled by the two GPUs' "attack" ratio;
# - cpu: 2 cores, the tiny plan, where compiling is nearly all of it (its overhead is counted in "compile").
# --estimate-for gpu is the H100, the GPU the reproduction's time targets are set on.
RATES = {"h200": {"ppo": 1.04e7, "rarl": 7.1e6, "herd": 6.2e6, "herd_adapt": 5.2e6, "phase2": 1.36e6,
                  "attack": 1.44e7, "attack_adapt": 9.4e6, "eval": 1.0e7,
                  "compile": 45.0, "compile_phase2": 20.0, "eval_compile": 30.0, "phase_overhead": 25.0},
         "h100": {"ppo": 9.6e6, "rarl": 6.4e6, "herd": 5.6e6, "herd_adapt": 4.65e6, "phase2": 1.08e6,
                  "attack": 1.25e7, "attack_adapt": 8.2e6, "eval": 1.0e7,
                  "compile": 50.0, "compile_phase2": 25.0, "eval_compile": 30.0, "phase_overhead": 15.0},
         "cpu": {"ppo": 7.0e4, "rarl": 4.0e4, "herd": 2.5e4, "herd_adapt": 2.5e4, "phase2": 1.0e4,
                 "attack": 5.0e4, "attack_adapt": 5.0e4, "eval": 5.0e4,
                 "compile": 45.0, "compile_phase2": 45.0, "eval_compile": 45.0, "phase_overhead": 0.0}}
DEVICE_NAMES = {"h100": "one NVIDIA H100", "h200": "one NVIDIA H200", "cpu": "a 2-core CPU"}  # --estimate-for
# The further rounds of fresh adversaries (AttackBudget.rounds: more where their spread exceeds the limit) and the
# programs they compile (a round over another number of policies is another program), as a fraction of a learned
# condition's one-round attack time: what they added on the first 13 learned conditions of the parity-gate
# evaluations on the H100 (BENCHMARKS.md, "Reproducing the paper"). How many rounds a condition needs is known only
# once it has run.
FURTHER_ROUNDS = 0.64


def device_of(backend: str, kind: str = "") -> str:
    """The RATES entry for a JAX backend and device kind ('NVIDIA H200' → h200; any other GPU → h100)."""
    return "cpu" if backend == "cpu" else "h200" if "H200" in kind.upper() else "h100"


@dataclasses.dataclass
class Unit:
    """One resumable piece of work: `done()` says whether its result is already kept, `run(progress)` makes it
    (progress(fraction) may be called as it goes), `estimate` is the device seconds it is expected to take. A
    `derived` unit (a table, a figure file, the report) only reads kept results and writes files: it always runs,
    and computes nothing. `prepare()`, where given, compiles the unit's programs without running them: `execute`
    calls it in a thread while the unit before it runs. `speculate(wanted)`, where given, then compiles in the same
    thread the programs the unit may need besides (an evaluation's further attack rounds), one at a time while
    wanted() holds: until the unit is due to start."""

    stage: str
    name: str
    estimate: float
    done: Callable[[], bool]
    run: Callable[[Callable[[float], None]], None]
    derived: bool = False
    prepare: Callable[[], Any] | None = None
    speculate: Callable[[Callable[[], bool]], Any] | None = None
    compile: float = 0.0  # the part of `estimate` that is compiling (`expected` hides it behind the unit before)


def derived(stage: str, name: str, write: Callable[[], Any]) -> Unit:
    return Unit(stage, name, 0.0, lambda: False, lambda _p: write(), derived=True)


class Stopped(Exception):
    """Ctrl-C, SIGTERM or --time-limit: the finished units are kept; the same command continues."""


@dataclasses.dataclass
class Context:
    out: Path
    preset: Preset
    controllers: tuple[str, ...]
    tasks: tuple[str, ...]
    store: Store
    methods: tuple[str, ...]
    backend: str  # whose RATES the estimates use (a DEVICE_NAMES key): this machine's, or --estimate-for
    deadline: float | None = None  # perf_counter() past which no unit starts and training stops at a chunk
    ahead: bool = True  # compile the next unit's programs while one runs (`Unit.prepare`; --ahead)
    physics: str = "rigid"  # what steps the drone in every run (SPEC §12; --physics): "rigid" or "mjx"
    finished_units: int = 0  # units this command finished (`execute`): with the store's puts, whether it moved on
    # the plan's convergence curves (`plan`): per budget group ("suite": Tables II–III and Fig. 3; "table4"), per
    # (task, controller, α as the attack sees it) the runs whose own curves set its budget, {label: run dir}
    curves: dict[str, dict[tuple[str, str, float], dict[str, Path]]] = dataclasses.field(default_factory=dict)
    timings: dict[str, float] = dataclasses.field(default_factory=dict)
    counted: set = dataclasses.field(default_factory=set)  # program shapes and (run, condition) units estimated

    def check_time(self, need: float = 0.0) -> None:
        """Stop at the deadline, or `need` seconds before it: what is expected to take `need` would end past it."""
        if self.deadline is None:
            return
        if time.perf_counter() >= self.deadline:
            raise Stopped("the time limit was reached")
        if time.perf_counter() + need >= self.deadline:
            raise Stopped(f"the time limit was reached: the next condition (est. {need:.0f} s) would end past it")


# --- training runs -------------------------------------------------------------------------------------------------
def train_config(p: Preset, task: str, method: str, controller: str, physics: str = "rigid",
                 **extra: Any) -> TrainConfig:
    over = {"task": task, "method": method, "controller": controller, "physics": physics,
            "seeds": extra.pop("seeds", p.seeds),
            "total_steps": p.steps, **dict(p.train_overrides), **extra}
    if methods.get(method).adaptation is not None:
        over["adapt_steps"] = p.adapt_steps
    return build_config(p.train_preset, over)


def run_label(cfg: TrainConfig) -> str:
    """controller-task-method, with -m<m>-k<k> where the herd is not the method's own (Table IV's grid)."""
    spec = methods.get(cfg.method)
    own = (cfg.herd_size, cfg.worst_k) == (spec.herd_size, parse_worst_k(spec.worst_k, spec.herd_size))
    return f"{cfg.controller}-{cfg.task}-{cfg.method}" + ("" if own else f"-m{cfg.herd_size}-k{cfg.worst_k}")


def run_dir(ctx: Context, cfg: TrainConfig) -> Path:
    """A run's directory: its label and the digest of its whole config (its physics and simulator version
    included). A changed setting is another run, and one config is one run wherever the plan needs it (Table IV's
    m = 10, k = 3 row is Table II's ROLAH run)."""
    return ctx.out / "runs" / f"{run_label(cfg)}-{digest(cfg.to_dict())[:10]}"


def _finished(d: Path) -> bool:
    s = RunDir(d).read_summary()
    return bool(s and s.get("deployed") and not s.get("interrupted"))


def twin_dir(ctx: Context, cfg: TrainConfig) -> Path | None:
    """The run whose phase 1 this run shares (`methods.phase1_twin`: REFORMA-n starts from REFORMA's), or None."""
    twin = methods.phase1_twin(cfg.method)
    return None if twin is None else run_dir(ctx, dataclasses.replace(cfg, method=twin))


def _rates(ctx: Context) -> dict[str, float]:
    return RATES[ctx.backend]


def _train_estimate(ctx: Context, cfg: TrainConfig, shared: bool = False) -> tuple[float, float]:
    """(seconds, of which compiling) of a training run; `shared`: phase 1 is its twin's."""
    r = _rates(ctx)
    rate = (r["ppo"] if not cfg.has_herd else r["rarl"] if cfg.herd_size == 1
            else r["herd_adapt"] if cfg.has_adaptation else r["herd"])
    steps = cfg.num_chunks * cfg.iters_per_chunk * cfg.steps_per_iter * cfg.seeds
    t, c = (0.0, 0.0) if shared else (steps / rate + r["phase_overhead"], r["compile"])
    if cfg.has_adaptation:
        t += cfg.adapt_iters * cfg.steps_per_iter * cfg.seeds / r["phase2"] + r["phase_overhead"]
        c += r["compile_phase2"]
    return t + c, c


def _kept_only(d: Path) -> bool:
    """A finished run without checkpoints: one copied from kept results (--kept), which holds its policies only."""
    from reforma_jax import checkpoint

    return _finished(d) and checkpoint.latest_step(RunDir(d).phase("phase1").checkpoints) is None


def train_unit(ctx: Context, cfg: TrainConfig, stage: str = "train", twin: Path | None = None,
               needs_checkpoints: Callable[[], bool] = lambda: False, then: Callable[[], Any] | None = None) -> Unit:
    """`twin`: the run dir of this run's phase-1 twin, trained earlier in the plan: phase 2 starts from its phase 1,
    unless the twin was copied from kept results without its checkpoints (this run then trains its own phase 1: the
    same program on the same seeds). `needs_checkpoints()`: whether a later unit reads this run's checkpoints (Fig. 4
    reads μ, which no exported policy holds): a run copied from kept results is then trained again. `then()`: that
    unit's work, done as soon as the run is trained, while its checkpoints are surely there (a run kept by an export
    holds none); its time is that unit's estimate."""
    from reforma_jax import checkpoint, train

    d, label = run_dir(ctx, cfg), run_label(cfg)

    def source() -> Path | None:  # asked when it runs: the twin may be trained again in this command (Fig. 4's)
        return None if twin is None or _kept_only(twin) else twin

    def is_done() -> bool:
        return _finished(d) and not (needs_checkpoints() and _kept_only(d))

    def run(progress: Callable[[float], None]) -> None:
        total = cfg.num_chunks * cfg.iters_per_chunk + (cfg.adapt_iters if cfg.has_adaptation else 0)
        done = {"phase1": 0, "phase2": 0}

        def on_chunk(phase: str, row: dict) -> None:
            done[phase] = row["iteration"]
            progress((done["phase1"] + done["phase2"]) / total)

        src = source()
        own = RunDir(d).phase("phase1" if src is None else "phase2").checkpoints
        s = train.run(cfg, d, resume=checkpoint.latest_step(own) is not None, progress=False, progress_fn=on_chunk,
                      deadline=ctx.deadline, phase1_from=src)
        if s["interrupted"]:
            raise Stopped(f"training {label} stopped at a checkpoint")
        if then is not None:
            then()

    def prepare() -> None:  # the phases still to train: phase 2 only when phase 1 is the twin's or is finished here
        in_phase2 = source() is not None or checkpoint.latest_step(RunDir(d).phase("phase2").checkpoints) is not None
        train.precompile(cfg, phase1=not in_phase2)

    t, c = _train_estimate(ctx, cfg, shared=source() is not None)
    return Unit(stage, label, t, is_done, run, prepare=prepare, compile=c)


def run_of(ctx: Context, controller: str, task: str, method: str) -> tuple[TrainConfig, Path]:
    cfg = train_config(ctx.preset, task, method, controller, physics=ctx.physics)
    return cfg, run_dir(ctx, cfg)


def table_runs(ctx: Context) -> dict[tuple[str, str, str], tuple[TrainConfig, Path]]:
    """{(controller, task, method): (config, run dir)} of Tables II–III."""
    return {(c, t, m): run_of(ctx, c, t, m) for c in ctx.controllers for t in ctx.tasks for m in ctx.methods}


def fig3_methods() -> tuple[str, ...]:
    """Fig. 3 compares the methods with an adaptation module (REFORMA, REFORMA-n), whatever --methods says."""
    return tuple(m for m in methods.names() if methods.get(m).adaptation)


# --- evaluation units ----------------------------------------------------------------------------------------------
def _eval_estimate(ctx: Context, cfg: TrainConfig, learned: list[tuple[str, float]], fixed: tuple[str, ...],
                   d: Path | None, budget: AttackBudget) -> tuple[float, float]:
    """(seconds, of which compiling): the conditions' run time, plus compiling their programs the first time the plan
    meets them: one learned attack per policy shape and budget length (`AttackBudget.at`: 40, 260 and 400
    iterations are three programs), the clean evaluation with the first; later runs of that shape reuse them
    (evaluate.evaluation_env).
    A learned condition counts one round of adversaries at its α's budget (`AttackBudget.at`) and, where the budget
    allows further rounds, FURTHER_ROUNDS of that on average. A condition that an earlier unit of the plan evaluates
    on the same run `d` (Fig. 3's α that are Table II's) is one unit of the store: counted once."""
    r, b = _rates(ctx), budget
    shape = (cfg.task, cfg.controller, cfg.physics, cfg.spec.adaptation, cfg.seeds)
    programs = {(shape, b.at(a).iterations) for _, a in learned}
    new_programs = len(programs - ctx.counted)
    ctx.counted.update(programs)
    new_fixed = [n for n in fixed if d is None or (d, n) not in ctx.counted]
    new_learned = [a for _, a in learned if d is None or (d, alpha_key(a)) not in ctx.counted]
    if d is not None:
        ctx.counted.update([(d, n) for n in fixed] + [(d, alpha_key(a)) for _, a in learned])
    clean = ctx.preset.episodes * cfg.task_config().max_steps * cfg.seeds / r["eval"]
    c = r["eval_compile"] * new_programs
    return len(new_fixed) * clean + sum(_attack_estimate(ctx, cfg, a, b) for a in new_learned) + c, c


def _attack_estimate(ctx: Context, cfg: TrainConfig, alpha: float, budget: AttackBudget) -> float:
    """Seconds of one learned condition at α for every seed of `cfg`, compile excluded: one round at α's budget and,
    where the budget allows further rounds, FURTHER_ROUNDS of that."""
    r, b = _rates(ctx), budget
    rate = r["attack_adapt"] if cfg.has_adaptation else r["attack"]
    further = 1.0 + (FURTHER_ROUNDS if b.rounds > 1 else 0.0)
    return b.at(alpha).env_steps * b.seeds * cfg.seeds / rate * further


def _fig4_estimate(ctx: Context, cfg: TrainConfig) -> float:
    """Fig. 4 is one policy seed: its fresh adversaries at α_train (one round), the staircase and calibration
    episodes, and compiling their own programs (a longer episode, one policy)."""
    r, p = _rates(ctx), ctx.preset
    attack_s = p.budget.at(ALPHA_TRAIN).env_steps * p.budget.seeds / r["attack_adapt"]
    staircase_steps = p.fig4_episodes[0] * len(p.fig4_levels) * p.fig4_every
    calibration_steps = p.fig4_episodes[1] * cfg.task_config().max_steps
    return r["eval_compile"] + attack_s + (staircase_steps + calibration_steps) / r["eval"]


def _eval_kw(ctx: Context, fixed: tuple[str, ...], learned: list[tuple[str, float]],
             budget: AttackBudget) -> dict[str, Any]:
    """The preset's evaluation settings for these conditions with this attack budget (what
    `evaluate.evaluate_policies`, `pending_units` and `prepare_evaluation` take besides the task and the policies)."""
    return {"episodes": ctx.preset.episodes, "seed": ctx.preset.eval_seed, "fixed": fixed, "learned": learned,
            "budget": budget}


def _conditions_done(ctx: Context, d: Path, fixed: tuple[str, ...], learned: list[tuple[str, float]],
                     budget: AttackBudget) -> bool:
    """Whether every unit of these conditions of run `d` is in the store (False while the run is not trained)."""
    if not _finished(d):
        return False
    cfg, policies = evaluate.load_run(d)
    return evaluate.pending_units(cfg.task_config(), policies, Store(ctx.store.root),
                                  **_eval_kw(ctx, fixed, learned, budget)) == 0


def _evaluate(ctx: Context, cfg: TrainConfig, policies: Any, fixed: tuple[str, ...],
              learned: list[tuple[str, float]], store: Store, budget: AttackBudget,
              log: Callable[[str], None] = lambda _: None) -> dict[str, list]:
    return evaluate.evaluate_policies(cfg.task_config(), policies, log=log, store=store,
                                      **_eval_kw(ctx, fixed, learned, budget))


def eval_unit(ctx: Context, cfg: TrainConfig, d: Path, label: str, fixed: tuple[str, ...],
              learned: list[tuple[str, float]], stage: str,
              budget: Callable[[bool], AttackBudget] | None = None) -> Unit:
    """`budget(estimate)`: the attack budget of these conditions, asked when the unit is checked or runs (the budgets
    stage sets it; `estimate`: for the plan's estimate, before its curves exist); default: `suite_budget` of the
    run's task and controller."""
    if budget is None:
        budget = functools.partial(suite_budget, ctx, cfg.task, cfg.controller)

    def run(progress: Callable[[float], None]) -> None:
        c, policies = evaluate.load_run(d)
        b = budget(False)
        kw = _eval_kw(ctx, fixed, learned, b)
        # each learned condition's expected seconds for the seeds it still lacks (0 where the store has them all)
        need = [_attack_estimate(ctx, c, a, b) * evaluate.pending_units(c.task_config(), policies, ctx.store,
                                                                        **{**kw, "fixed": (), "learned": [(n, a)]})
                / c.seeds for n, a in learned]
        # a command's first work always starts (every command moves on); after a unit or a kept result, only in time
        if learned and need[0] and (ctx.store.puts or ctx.finished_units):
            ctx.check_time(need[0])
        done = [0]

        def after_condition(line: str) -> None:  # a learned condition is kept: report it, stop here at the deadline
            from tqdm import tqdm

            tqdm.write(f"{stage}/{label}:{line}")  # above the stage's bar, where there is one
            done[0] += 1
            progress(done[0] / max(len(learned), 1))
            if done[0] < len(learned):  # after the last one the unit is done: it finishes
                ctx.check_time(need[done[0]])  # and the next starts only where it is expected to end in time

        _evaluate(ctx, c, policies, fixed, learned, ctx.store, b, log=after_condition)

    def prepare() -> None:  # a run trained by an earlier unit of the plan (Table IV's next run is not yet)
        if _finished(d):
            c, policies = evaluate.load_run(d)
            evaluate.prepare_evaluation(c.task_config(), policies, **_eval_kw(ctx, fixed, learned, budget(False)))

    def speculate(wanted: Callable[[], bool]) -> None:
        if _finished(d):
            c, policies = evaluate.load_run(d)
            evaluate.prepare_further_rounds(c.task_config(), policies, wanted,
                                            **_eval_kw(ctx, fixed, learned, budget(False)))

    t, c = _eval_estimate(ctx, cfg, learned, fixed, d, budget(True))
    return Unit(stage, label, t, lambda: _conditions_done(ctx, d, fixed, learned, budget(False)), run,
                prepare=prepare, speculate=speculate, compile=c)


def suite_conditions() -> tuple[tuple[str, ...], list[tuple[str, float]]]:
    conds = evaluate.learned_conditions(ALPHA_TRAIN)
    return evaluate.FIXED, [conds[i] for i in (1, 0, 2)] + conds[3:]  # α_train first


def fig3_conditions(p: Preset) -> tuple[tuple[str, ...], list[tuple[str, float]]]:
    alphas = [round(m * ALPHA_TRAIN, 6) for m in p.fig3_multiples]
    return ("none",), [(f"learned@{a:g}", a) for a in alphas if a > 0]


def table4_config(ctx: Context, m: int, k: str) -> TrainConfig:
    return train_config(ctx.preset, "hover", "rolah", ctx.controllers[0], physics=ctx.physics, herd_size=m,
                        worst_k=k, seeds=ctx.preset.table4_seeds)


# --- the attack's budgets (SPEC §8: each method's own convergence curve) -------------------------------------------
@functools.lru_cache(maxsize=2)
def _loaded(d: str, stamp: int) -> tuple[TrainConfig, Any]:
    """`evaluate.load_run`, kept for the units that follow (a run's curves at every α are consecutive units);
    `stamp`: its summary's mtime, so a run trained again is read again."""
    return evaluate.load_run(d)


def _load(d: Path) -> tuple[TrainConfig, Any]:
    return _loaded(str(d), RunDir(d).summary.stat().st_mtime_ns)


@functools.lru_cache(maxsize=256)
def _run_prints(d: str, stamp: int) -> tuple[TrainConfig, tuple[str, ...], int]:
    """A finished run's config, its policies' fingerprints [S] and the history they read (`stamp` as `_loaded`'s)."""
    from reforma_jax.policy import fingerprint
    from reforma_jax.treeutil import index

    cfg, policies = _loaded(d, stamp)
    prints = tuple(fingerprint(index(policies, i)) for i in range(evaluate.seed_count(policies)))
    return cfg, prints, policies.history_len


def curve_key(ctx: Context, d: Path, alpha: float) -> dict[str, Any]:
    """The result-store key of run `d`'s convergence curve at α: the attacked policies (the run's first
    `study.policy_seeds`), the evaluation env (its physics included), the simulator's version, α as the attack sees
    it, the adversaries' settings and the study's (its cap and stop rule: they set where the curve ends)."""
    cfg, prints, history_len = _run_prints(str(d), RunDir(d).summary.stat().st_mtime_ns)
    b, st = ctx.preset.budget, ctx.preset.study
    ps = list(prints[:st.policy_seeds])
    return {"kind": "attack_curve", "sim_version": SIM_VERSION,
            "task": dataclasses.asdict(evaluate.evaluation_env(cfg.task_config(), history_len).cfg),
            "policy": ps[0],  # the run's first policy: the kept-results archive files the unit with its run
            "policies": ps, "alpha": alpha_key(alpha),
            "attack": {"seeds": b.seeds, "envs": b.envs, "unroll": b.unroll, "minibatches": b.minibatches},
            "study": {**st.as_dict(), "points": st.points(b)}}


def _curve(ctx: Context, d: Path, alpha: float) -> dict[str, Any] | None:
    """Run `d`'s kept curve at α (`convergence.curves`' value for one α), None while it is not kept."""
    return ctx.store.get(curve_key(ctx, d, alpha)) if _finished(d) else None


def _curve_estimate(ctx: Context, cfg: TrainConfig, alpha: float) -> tuple[float, float]:
    """(seconds, of which compiling) of a curve at α: its adversaries trained to `confirm` × the preset's budget at α
    (a prior: where the rule is met is known once the curve has run), within the cap; one evaluation per point; one
    program per policy shape (every α shares it)."""
    r, b, st = _rates(ctx), ctx.preset.budget, ctx.preset.study
    points = min(st.points(b), max(2, math.ceil(st.confirm * b.at(alpha).iterations / st.every)))
    n = min(st.policy_seeds, cfg.seeds)
    rate = r["attack_adapt"] if cfg.has_adaptation else r["attack"]
    train = points * st.every * b.envs * b.unroll * b.seeds * n / rate
    score = points * st.episodes * cfg.task_config().max_steps * b.seeds * n / r["eval"]
    shape = ("curve", cfg.task, cfg.controller, cfg.physics, cfg.spec.adaptation, n)
    c = 0.0 if shape in ctx.counted else r["eval_compile"]
    ctx.counted.add(shape)
    return train + score + c, c


def curve_unit(ctx: Context, cfg: TrainConfig, d: Path, alpha: float, label: str, stage: str = "budgets") -> Unit:
    """Run `d`'s convergence curve at α: fresh adversaries against its first `study.policy_seeds` policies, a point
    every `study.every` iterations, until the rule has held from its budget to `study.confirm` × it or to the cap
    (`convergence.curves`), kept in the store."""
    b, st = ctx.preset.budget, ctx.preset.study
    once = (d, "curve", alpha_key(alpha))  # a curve another stage's unit also runs (Table IV's ROLAH row): once
    t, c = (0.0, 0.0) if once in ctx.counted else _curve_estimate(ctx, cfg, alpha)
    ctx.counted.add(once)

    def run(progress: Callable[[float], None]) -> None:
        import jax

        from reforma_jax.treeutil import index

        if ctx.store.puts or ctx.finished_units:  # a command's first work always starts (every command moves on)
            ctx.check_time(t)
        rc, policies = _load(d)
        policies = index(policies, np.arange(min(st.policy_seeds, evaluate.seed_count(policies))))
        env = evaluate.evaluation_env(rc.task_config(), policies.history_len)
        got = convergence.curves(env, policies, [alpha], b, every=st.every, points=st.points(b), episodes=st.episodes,
                                 seed=st.seed, stop=(st.tolerance, st.confirm))
        ctx.store.put(curve_key(ctx, d, alpha), got[f"{alpha:g}"], {"devices": [x.device_kind for x in jax.devices()]})

    return Unit(stage, label, t, lambda: _curve(ctx, d, alpha) is not None, run, compile=c)


def group_budgets(ctx: Context, group: str, task: str | None = None,
                  controller: str | None = None) -> dict[tuple[str, str, float], dict[str, Any]]:
    """`convergence.budgets_from_curves` over the kept curves of a budget group of the plan (`Context.curves`), its
    (task, controller) only where given: per (task, controller, α) each method's own budget and the largest. A
    method whose curve is not kept counts as having none (the longest attack)."""
    b, st = ctx.preset.budget, ctx.preset.study
    curves = {k: {m: _curve(ctx, d, k[2]) for m, d in members.items()}
              for k, members in ctx.curves.get(group, {}).items()
              if task is None or k[:2] == (task, controller)}
    return convergence.budgets_from_curves(curves, st.tolerance, st.longest(b) * b.envs * b.unroll,
                                           min_policy_seeds=st.policy_seeds)


def _budget_of(ctx: Context, got: dict[tuple[str, str, float], dict[str, Any]], estimate: bool) -> AttackBudget:
    """The preset's budget with the group's iterations per α, and the longest attack at every other α; `estimate`:
    an α whose curves are not all kept yet takes the preset's own (the plan's prior)."""
    b, st = ctx.preset.budget, ctx.preset.study
    per_iter = b.envs * b.unroll
    per_alpha = []
    for (_, _, alpha), g in got.items():
        missing = any(m["status"] == "no curve" for m in g["methods"].values())
        per_alpha.append((alpha, b.at(alpha).iterations if estimate and missing else g["budget_env_steps"] // per_iter))
    return dataclasses.replace(b, iterations=st.longest(b), per_alpha=tuple(per_alpha))


def suite_budget(ctx: Context, task: str, controller: str, estimate: bool = False) -> AttackBudget:
    """The learned attack's budget for Tables II–III and Fig. 3 on (task, controller): per α, the largest of the
    own budgets of the methods whose curves the plan runs there (`group_budgets`); the longest attack at an α the
    plan runs no curve for."""
    return _budget_of(ctx, group_budgets(ctx, "suite", task, controller), estimate)


def table4_budget(ctx: Context, estimate: bool = False) -> AttackBudget:
    """Table IV's budget: at α_train the largest own budget of its rows (each herd size m × worst-k is a run with a
    curve of its own), so that every row is attacked alike."""
    return _budget_of(ctx, group_budgets(ctx, "table4"), estimate)


def add_curve(ctx: Context, group: str, task: str, controller: str, alpha: float, label: str, d: Path) -> None:
    """Enter run `d`'s curve at α (as `label`) into a budget group of the plan."""
    ctx.curves.setdefault(group, {}).setdefault((task, controller, alpha_key(alpha)), {})[label] = d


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
    (out / "attack_budgets.md").write_text(f"# The learned attack's budgets (SPEC §8)\n\n{md}")
    return res


# --- the plan ------------------------------------------------------------------------------------------------------
def plan(ctx: Context, stages: tuple[str, ...]) -> list[Unit]:
    units: list[Unit] = []
    planned: set[Path] = set()  # the run directories of the train stage
    runs = table_runs(ctx)
    fixed, learned = suite_conditions()
    c0 = ctx.controllers[0]
    if "train" in stages:
        # the tables' runs, unless the other stages asked for need only some (--only fig3 / fig4)
        needed = dict(runs) if {"tables", "evaluate"} & set(stages) or set(stages) <= {"train", "report"} else {}
        if "fig3" in stages:
            needed.update({(c0, t, m): run_of(ctx, c0, t, m) for t in ctx.tasks for m in fig3_methods()})
        if "fig4" in stages and "gate" in ctx.tasks:
            needed[(c0, "gate", "reforma")] = run_of(ctx, c0, "gate", "reforma")
        planned |= {d for _, d in needed.values()}
        # a run whose phase-1 twin is trained earlier in the plan starts phase 2 from it (REFORMA-n from REFORMA)
        # Fig. 4's run: its data is computed as soon as it is trained, and the run trained again where it was
        # copied from kept results (--kept) without checkpoints and the data is not kept
        fig4_run = run_of(ctx, c0, "gate", "reforma")[1] if "fig4" in stages and "gate" in ctx.tasks else None
        fig4 = {"needs_checkpoints": lambda: _fig4_data(ctx, fig4_run, compute=False) is None,
                "then": lambda: _fig4_data(ctx, fig4_run, compute=True)}
        units += [train_unit(ctx, cfg, twin=t if (t := twin_dir(ctx, cfg)) in planned else None,
                             **(fig4 if d == fig4_run else {}))
                  for cfg, d in needed.values()]
    # the curves that set the budgets (SPEC §8): every run that Tables II–III and Fig. 3 attack, at each α it is
    # attacked at; a (task, controller, α)'s budget is the largest of those runs' own
    ctx.curves.clear()
    curved: dict[tuple[Path, float], tuple[TrainConfig, str]] = {}  # (run, α) → its config and unit name
    if "evaluate" in stages or stages == ("budgets", "report"):  # --only budgets: the tables' curves
        for (c, t, m), (cfg, d) in runs.items():
            for _, a in learned:
                add_curve(ctx, "suite", t, c, a, m, d)
                curved.setdefault((d, alpha_key(a)), (cfg, f"{c}-{t}-{m}@{a:g}"))
    if "fig3" in stages:
        for t in ctx.tasks:
            for m in fig3_methods():
                cfg, d = run_of(ctx, c0, t, m)
                for _, a in fig3_conditions(ctx.preset)[1]:
                    add_curve(ctx, "suite", t, c0, a, m, d)
                    curved.setdefault((d, alpha_key(a)), (cfg, f"{c0}-{t}-{m}@{a:g}"))
    if "budgets" in stages:
        units += [curve_unit(ctx, cfg, d, a, name) for (d, a), (cfg, name) in curved.items()]
        units.append(derived("budgets", "attack_budgets", lambda: write_attack_budgets(ctx)))
    if "evaluate" in stages:
        units += [eval_unit(ctx, cfg, d, f"{'-'.join(k)}", fixed, learned, "evaluate") for k, (cfg, d) in runs.items()]
    if "tables" in stages:
        for c in ctx.controllers:
            for t in ctx.tasks:
                units.append(derived("tables", paper.table_name(t, c), lambda c=c, t=t: write_suite_table(ctx, c, t)))
    if "table4" in stages:
        # every row trained, then every row's curve at α_train (Table II's ROLAH row: its unit, found), then each
        # row evaluated at the budget of them all
        grid = [table4_config(ctx, m, k) for m, k in ctx.preset.table4_grid]
        units += [train_unit(ctx, cfg, stage="table4") for cfg in grid
                  if run_dir(ctx, cfg) not in planned]  # else a run of the train stage (Table II's ROLAH run)
        for cfg in grid:
            add_curve(ctx, "table4", "hover", cfg.controller, ALPHA_TRAIN, run_label(cfg), run_dir(ctx, cfg))
            units.append(curve_unit(ctx, cfg, run_dir(ctx, cfg), ALPHA_TRAIN, run_label(cfg) + "-curve", "table4"))
        units += [eval_unit(ctx, cfg, run_dir(ctx, cfg), run_label(cfg) + "-eval", ("none", "noiseX"),
                            [("learned1x", ALPHA_TRAIN)], "table4", budget=functools.partial(table4_budget, ctx))
                  for cfg in grid]
        units.append(derived("table4", "table4_hover", lambda: write_table4(ctx)))
    if "fig3" in stages:
        f_fixed, f_learned = fig3_conditions(ctx.preset)
        for t in ctx.tasks:
            for m in fig3_methods():
                cfg, d = run_of(ctx, c0, t, m)
                units.append(eval_unit(ctx, cfg, d, f"{t}-{m}-alpha-sweep", f_fixed, f_learned, "fig3"))
        units.append(derived("fig3", "fig3_alpha_sweep", lambda: write_fig3(ctx)))
    if "fig4" in stages and "gate" in ctx.tasks:
        cfg, d = run_of(ctx, c0, "gate", "reforma")
        units.append(Unit("fig4", "fig4_latent_gate", _fig4_estimate(ctx, cfg),
                          lambda: _fig4_data(ctx, d, compute=False) is not None,
                          lambda _p: _fig4_data(ctx, d, compute=True)))
        # the figure of the kept data, written every time as the tables are (the data may come from --kept)
        units.append(derived("fig4", "fig4_latent_gate.png", lambda: write_fig4(ctx, d)))
    if "report" in stages:
        units.append(derived("report", "report.md", lambda: write_report(ctx)))
    return units


# --- artifacts -----------------------------------------------------------------------------------------------------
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
              f"numbers); learned adversary: {paper.budget_text(budget.as_dict())}, by SPEC §8's rule on every "
              "method's own convergence curve (attack_budgets.md); "
              f"α_train = {ALPHA_TRAIN}. Rows marked (paper) are the paper's; its learned rows and category are at "
              "its literal α = 0.005 / 0.01 / 0.015 (ours: the α_train multiples; the literal α are the `learned@` "
              "columns).")
    res = paper.write_table(res | {"provenance": _provenance(ctx, paper.table_name(task, controller))},
                            ctx.out / "tables", header)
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
    (out / "table4_hover.md").write_text(paper.table4_header(res) + paper.table4_md(res))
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
    (out / "fig3_alpha_sweep.md").write_text(paper.fig3_header(res) + paper.fig3_md(res))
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
    for name in ("tables/attack_budgets.md", "tables/table4_hover.md", "figures/fig3_alpha_sweep.md"):
        if (ctx.out / name).is_file():
            lines += [(ctx.out / name).read_text(), ""]
    for png in ("figures/fig3_alpha_sweep.png", "figures/fig4_latent_gate.png"):
        if (ctx.out / png).is_file():
            lines += [f"![{Path(png).stem}]({png})", ""]
    times = json.loads((ctx.out / "timings.json").read_text()) if (ctx.out / "timings.json").is_file() else {}
    if times:
        lines += ["## Device time per stage (measured, seconds)", "",
                  "| stage | units finished | seconds (with the time of units stopped part-way) |", "|---|---|---|"]
        by: dict[str, list[float]] = {}
        for k, v in times.items():
            e = by.setdefault(k.split("/", 1)[0], [0, 0.0])
            e[0] += not k.endswith(":partial")
            e[1] += v
        lines += [f"| {s} | {n:.0f} | {t:.0f} |" for s, (n, t) in by.items()]
    (ctx.out / "report.md").write_text("\n".join(lines) + "\n")


# --- driving the plan ----------------------------------------------------------------------------------------------
def _timings_path(ctx: Context) -> Path:
    return ctx.out / "timings.json"


def _left(times: dict[str, float], stage: str, u: Unit) -> float:
    """A pending unit's expected seconds: its measured time where DIR/timings.json has one, else its estimate less
    what a stopped part-way run of it already spent (`<key>:partial`)."""
    key = f"{stage}/{u.name}"
    return times[key] if key in times else max(u.estimate - times.get(key + ":partial", 0.0), 0.0)


def expected(ctx: Context, times: dict[str, float], stage: str, pending: list[Unit]) -> dict[str, float]:
    """Each pending unit's expected seconds (`_left`), in the order they run: with `ctx.ahead`, a unit compiled while
    the one before it runs (`execute`) counts only the part of its compile that outlasts that unit's run."""
    out: dict[str, float] = {}
    before = 0.0  # the run time (compile excluded) of the unit before, which hides the next one's compile
    for u in pending:
        t, compile_s = _left(times, stage, u), 0.0 if f"{stage}/{u.name}" in times else u.compile
        if ctx.ahead and u.prepare is not None:
            hidden = min(compile_s, before)
            t, compile_s = t - hidden, compile_s - hidden
        out[u.name] = t
        if not u.derived:
            before = max(t - compile_s, 0.0)
    return out


class _Ahead:
    """The next unit's programs, compiled in a thread while the current unit runs (`Unit.prepare`): the device
    trains one run while the host compiles the next. A unit waits for its own before it starts, so nothing is
    compiled twice; a prepare that fails is reported, and the unit then compiles when it runs (where the same
    error, if it is one, stops it). Its `speculate` compiles until the unit is due (it waits for one compile at
    most)."""

    def __init__(self) -> None:
        self.unit: Unit | None = None
        self.thread: threading.Thread | None = None
        self.error: BaseException | None = None
        self.due = threading.Event()

    def start(self, u: Unit) -> None:
        def work() -> None:
            try:
                u.prepare()
                if u.speculate is not None:
                    u.speculate(lambda: not self.due.is_set())
            except Exception as e:  # noqa: BLE001 (reported when the unit starts)
                self.error = e

        self.unit, self.error = u, None
        self.due.clear()
        self.thread = threading.Thread(target=work, name=f"compile {u.name}", daemon=True)
        self.thread.start()

    def close(self) -> None:
        """Wait for a compile still running: the process must not exit while XLA compiles in a thread."""
        self.due.set()  # no more speculative compiles
        if self.thread is not None and self.thread.is_alive():
            print(f"finishing the compile of {self.unit.stage}/{self.unit.name} started ahead (up to a compile's "
                  "time) before stopping", file=sys.stderr, flush=True)
            self.thread.join()

    def wait(self, u: Unit) -> None:
        if self.unit is not u:
            return
        self.due.set()
        self.thread.join()
        if self.error is not None:
            print(f"compiling {u.stage}/{u.name} ahead failed ({self.error!r}); it compiles when it starts",
                  file=sys.stderr, flush=True)
        self.unit = None


def execute(ctx: Context, units: list[Unit], progress: bool = True) -> dict[str, Any]:
    """Run every unit that is not done, stage by stage, with a progress bar per stage (its total is the stage's
    estimated seconds, so its rate and ETA read in estimated device seconds). With `ctx.ahead`, the next unit of
    the stage that can be prepared compiles in a thread while one runs."""
    from tqdm import tqdm

    times = json.loads(_timings_path(ctx).read_text()) if _timings_path(ctx).is_file() else {}
    computed: list[str] = []
    for stage in dict.fromkeys(u.stage for u in units):
        todo = [u for u in units if u.stage == stage]
        pending = [u for u in todo if not u.done()]
        est = expected(ctx, times, stage, pending)
        bar = tqdm(total=max(sum(est.values()), 1e-9), disable=not progress, desc=f"{stage} ({len(pending)}/"
                   f"{len(todo)} to do)", unit="s", bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} est. s "
                   "[{elapsed}<{remaining}]")
        ahead = _Ahead()
        try:
            for i, u in enumerate(pending):
                ctx.check_time()
                base = bar.n
                t0 = time.perf_counter()  # a unit's time includes waiting for what was compiled ahead for it
                key = f"{stage}/{u.name}"
                ahead.wait(u)
                nxt = next((v for v in pending[i + 1:] if v.prepare is not None), None)
                # one at a time, and not for a unit that the time limit will not let start (this one is expected to
                # end past it)
                if (ctx.ahead and nxt is not None and ahead.unit is None
                        and (ctx.deadline is None or t0 + est[u.name] < ctx.deadline)):
                    ahead.start(nxt)
                try:
                    u.run(lambda f, base=base, e=est[u.name], bar=bar: bar.update(base + f * e - bar.n))
                except (Stopped, KeyboardInterrupt):
                    if not u.derived:  # the time a unit stopped part-way took counts when it finishes
                        times[key + ":partial"] = times.get(key + ":partial", 0.0) + time.perf_counter() - t0
                        runlog.write_json(_timings_path(ctx), times)
                    raise
                if not u.derived:
                    times[key] = times.pop(key + ":partial", 0.0) + time.perf_counter() - t0
                    runlog.write_json(_timings_path(ctx), times)
                    computed.append(key)
                    ctx.finished_units += 1
                bar.update(base + est[u.name] - bar.n)
        finally:  # a stop or an error: the compile running ahead finishes before the process may exit
            ahead.close()
        bar.close()
    return {"computed": computed, "store_puts": ctx.store.puts, "store_hits": ctx.store.hits}


def dry_run(ctx: Context, units: list[Unit]) -> str:
    times = json.loads(_timings_path(ctx).read_text()) if _timings_path(ctx).is_file() else {}
    lines = [f"plan: preset {ctx.preset.name}, controllers {', '.join(ctx.controllers)}, physics {ctx.physics}, tasks "
             f"{', '.join(ctx.tasks)}, out {ctx.out} (estimated device seconds on {DEVICE_NAMES[ctx.backend]}"
             f"{', each unit compiled while the one before runs' if ctx.ahead else ''}; 'measured' where "
             "DIR/timings.json has the unit)", "", "| stage | units | to do | estimated s | of which measured |",
             "|---|---|---|---|---|"]
    total = 0.0
    for stage in dict.fromkeys(u.stage for u in units):
        todo = [u for u in units if u.stage == stage]
        pending = [u for u in todo if not u.done()]
        measured = [u for u in pending if f"{stage}/{u.name}" in times]
        est = sum(expected(ctx, times, stage, pending).values())
        total += est
        lines.append(f"| {stage} | {len(todo)} | {len(pending)} | {est:.0f} | {len(measured)} |")
    lines.append(f"| all | {len(units)} | | {total:.0f} ({total / 60:.1f} min) | |")
    return "\n".join(lines)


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


def main(argv: list[str] | None = None) -> int:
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
    args = ap.parse_args(argv)
    try:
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
    except ValueError as e:
        ap.error(str(e))
    out = Path(args.out)

    def ahead_on(dev: str) -> bool:  # --ahead auto: on where a GPU runs the units
        return args.ahead == "on" or (args.ahead == "auto" and dev != "cpu")

    if not args.no_cache:
        from reforma_jax.xla_cache import enable

        enable()
    ctx = Context(out=out, preset=preset, controllers=controllers, tasks=only_tasks or TASKS,
                  store=Store(out / "store"), methods=chosen, backend=device, physics=args.physics,
                  deadline=None if args.time_limit is None else time.perf_counter() + args.time_limit,
                  ahead=ahead_on(device))
    if args.kept:  # before the plan: what it finds kept there is done
        from reforma_jax import archive

        try:
            got = archive.seed(Path(args.kept), out)
        except archive.ArchiveError as e:
            print(f"error: --kept: {e}", file=sys.stderr)
            return 2
        stale = f"; not used, of another simulator or store version: {got['stale_runs']} run(s), " \
                f"{got['stale_units']} unit(s)" if got["stale_runs"] or got["stale_units"] else ""
        print(f"kept results {args.kept}: {got['runs']} run(s) and {got['units']} unit(s) copied into {out}{stale}",
              flush=True)
    units = plan(ctx, stages)
    print(dry_run(ctx, units), flush=True)  # for the device the plan is for, with its compile ahead
    if args.dry_run:
        return 0
    ctx.ahead = ahead_on(backend)  # what runs here
    previous = signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt("SIGTERM")))
    t0 = time.perf_counter()
    # DIR/commands.jsonl: each command's start and end, what it ran on and how it ended (the provenance of the
    # store's units, whose own records say when and on which device each was made)
    log = out / "commands.jsonl"
    runlog.append_jsonl(log, {"start": now(), "argv": list(sys.argv[1:] if argv is None else argv),
                              "versions": runlog.versions()})
    outcome = "error"
    try:
        res = execute(ctx, units, progress=not args.no_progress)
        outcome = "done"
    except (Stopped, KeyboardInterrupt) as e:
        outcome = f"stopped: {str(e) or 'Ctrl-C'}"
        print(f"\n{outcome}: every finished unit is kept in {out}; run the same command to continue",
              file=sys.stderr, flush=True)
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
        runlog.append_jsonl(log, {"end": now(), "seconds": round(time.perf_counter() - t0, 1), "outcome": outcome,
                                  "store_puts": ctx.store.puts})
    print(f"done in {time.perf_counter() - t0:.0f} s: {len(res['computed'])} unit(s) computed, {res['store_puts']} new "
          f"result(s) kept, {res['store_hits']} found in the store; report: {out / 'report.md'}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
