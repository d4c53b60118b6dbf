"""`--dry-run`'s model of device time: measured rates per device and what each unit is expected to take."""

from __future__ import annotations

import json
import math
from pathlib import Path

from reforma_jax.config import ALPHA_TRAIN, TrainConfig
from reforma_jax.reproduction.context import (
    Context,
    Unit,
    other_physics,
)
from reforma_jax.rl.attack import AttackBudget, alpha_key

# Rates for --dry-run's estimates before anything has run in DIR (then DIR/timings.json replaces them), per device
# (`--estimate-for`; by default this machine's): env steps/s of all seeds together per kind of training run
# ("herd_adapt": REFORMA's and REFORMA-n's phase 1), of the learned attack ("attack_adapt": against a policy with ρ)
# and of a clean evaluation; seconds to compile a training phase ("compile", "compile_phase2") and one evaluation
# program ("eval_compile": a policy shape's learned attack of one budget length, the first with its clean
# evaluation); seconds per training phase outside compiling and training ("phase_overhead": the periodic and final
# evaluations, checkpoints, export). BENCHMARKS.md, "Reproducing the paper", has the runs they come from:
# - h200: one NVIDIA H200 with the closed form: "ppo" and "herd" (ROLAH; "rarl" the same) are the training rates of
#   experiments/bench_targets.py's 10-seed runs, "attack" and "attack_adapt" (ρ carried, `--rho 300`) its
#   profile_attack.py runs at the evaluation's shape (results/bench/bench_targets_h200_961f6b5.json). Not measured
#   with the closed form there: "herd_adapt" and "phase2" are the H100's below times the H200 / H100 ratio of their
#   `mjx.step` measurements (1.12, 1.26); compile times, "eval" and overhead are the H200's own on `mjx.step`;
# - h100: one NVIDIA H100 with the closed-form physics (`physics="rigid"`, SIM_VERSION 2): "ppo", "herd" (ROLAH) and
#   "herd_adapt" (REFORMA's phase 1) are experiments/profile_train.py's training rates at 10 seeds, "compile" its
#   longest phase-1 compile (REFORMA's), "attack" experiments/profile_attack.py's at the evaluation's shape
#   (results/bench/profile_*_h100_rigid.json). Not measured with it: "rarl" is ROLAH's (a herd of one does no more
#   work per step), "attack_adapt" the H100's "attack" times the H200's measured ratio of the two (0.389), and
#   "phase2", "eval", "eval_compile" and "phase_overhead" are the mjx.step ones (slower than the closed form's:
#   the estimate errs long there);
# - cpu: 2 cores, the tiny plan, where compiling is nearly all of it (its overhead is counted in "compile").
# --estimate-for gpu is the H100, the GPU the reproduction's time targets are set on.
RATES = {"h200": {"ppo": 3.40e7, "rarl": 1.41e7, "herd": 1.41e7, "herd_adapt": 9.2e6, "phase2": 1.36e6,
                  "attack": 4.19e7, "attack_adapt": 1.63e7, "eval": 1.0e7,
                  "compile": 45.0, "compile_phase2": 20.0, "eval_compile": 30.0, "phase_overhead": 25.0},
         "h100": {"ppo": 2.9e7, "rarl": 1.18e7, "herd": 1.18e7, "herd_adapt": 8.2e6, "phase2": 1.08e6,
                  "attack": 3.48e7, "attack_adapt": 1.35e7, "eval": 1.0e7,
                  "compile": 40.0, "compile_phase2": 25.0, "eval_compile": 30.0, "phase_overhead": 15.0},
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


def _clean_seconds(ctx: Context, cfg: TrainConfig) -> float:
    """Seconds of one clean (fixed) condition for every seed of `cfg`: the preset's episodes of full length."""
    return ctx.preset.episodes * cfg.task_config().max_steps * cfg.seeds / _rates(ctx)["eval"]


def _clean_program(cfg: TrainConfig, physics: str) -> tuple:
    """The key in `ctx.counted` of a policy shape's clean evaluation program under `physics`."""
    return ("clean", cfg.task, cfg.controller, physics, cfg.spec.adaptation, cfg.seeds)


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
    if learned:  # the clean program compiles with the first attack's
        ctx.counted.add(_clean_program(cfg, cfg.physics))
    new_fixed = [n for n in fixed if d is None or (d, n) not in ctx.counted]
    new_learned = [a for _, a in learned if d is None or (d, alpha_key(a)) not in ctx.counted]
    if d is not None:
        ctx.counted.update([(d, n) for n in fixed] + [(d, alpha_key(a)) for _, a in learned])
    c = r["eval_compile"] * new_programs
    return (len(new_fixed) * _clean_seconds(ctx, cfg) + sum(_attack_estimate(ctx, cfg, a, b) for a in new_learned)
            + c), c


def _physics_estimate(ctx: Context, cfg: TrainConfig, fixed: tuple[str, ...], d: Path) -> tuple[float, float]:
    """(seconds, of which compiling) of the physics check on run `d`: its clean conditions under the run's own physics
    where no earlier unit of the plan evaluates them (the evaluate stage does) and under the other physics, each
    physics' clean program compiled once per policy shape. "eval" is a mjx.step rate (above): the other physics of a
    closed-form run."""
    own = [n for n in fixed if (d, n) not in ctx.counted]
    ctx.counted.update((d, n) for n in fixed)
    t, c = (len(own) + len(fixed)) * _clean_seconds(ctx, cfg), 0.0
    for physics, needed in ((cfg.physics, bool(own)), (other_physics(cfg.physics), True)):
        if needed and _clean_program(cfg, physics) not in ctx.counted:
            ctx.counted.add(_clean_program(cfg, physics))
            c += _rates(ctx)["eval_compile"]
    return t + c, c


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


def timings_path(ctx: Context) -> Path:
    """DIR/timings.json: each finished unit's seconds, and `<key>:partial` for the time of one stopped part-way."""
    return ctx.out / "timings.json"


def read_timings(ctx: Context) -> dict[str, float]:
    """DIR/timings.json's times ({} before the first unit finishes)."""
    path = timings_path(ctx)
    return json.loads(path.read_text()) if path.is_file() else {}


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
