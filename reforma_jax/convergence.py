"""How long must a fresh adversary train before the attacked return stops falling? (SPEC §8)

The convergence study trains fresh adversaries against frozen policies and records, every `every` PPO iterations,
each adversary's attacked return on fixed episodes: a curve per (task, controller, α, method). SPEC §8's rule reads a
budget off each method's own curve (`budgets_from_curves`); the budget of a (task, controller, α) is the largest of
its methods' budgets, so that it holds for every one of them. `reforma_jax.reproduce`'s budgets stage runs the study
on the run's own trained policies; `experiments/attack_convergence.py` runs it on any finished runs.

A curve is one program per segment of `every` iterations, vmapped over α × policy seeds × adversary seeds, which keeps
its adversaries (parameters and optimizer state) from segment to segment: a long curve costs its training and one
evaluation per point, never a restart. With a stop (`curves(..., stop=...)`) it runs until the rule has held from
its budget B to `confirm` × B, or to its last point (the cap).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable, Hashable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from reforma_jax import prng
from reforma_jax.policy import fingerprint
from reforma_jax.rl import attack
from reforma_jax.rl.attack import AttackBudget
from reforma_jax.treeutil import index, stack

TOLERANCE = 0.005  # SPEC §8: the most the last quarter of training may still lower the attacked return
MAX_ENV_STEPS = 100_000_000  # the longest a curve runs (per adversary), where the rule has not held before
RULE = ("SPEC §8: a method's budget is the smallest B (adversary env steps) of its curve (the mean over its policy "
        "seeds of the strongest adversary's attacked return) such that training from 0.75 B to B lowers the return "
        "by less than the tolerance, at B and at every later point of the curve; where the curve did not converge "
        "within what was trained, was measured on too few policy seeds, or does not exist, the method's budget is the "
        "longest attack. The budget of a (task, controller, α) is the largest of its methods' budgets.")


@dataclasses.dataclass(frozen=True)
class Study:
    """The convergence study's settings (the attack's own, adversaries per policy, envs, unroll and minibatches, are
    the evaluation's `AttackBudget`, so that a budget read off a curve is a number of its PPO iterations).

    policy_seeds: the policy seeds of each run attacked (its first ones), and the fewest a curve must have been
    measured on to count; every: PPO iterations between curve points; max_env_steps: the cap, per adversary (a curve
    has at most `points(budget)` points, and the longest attack is that many × `every` iterations); episodes: fixed
    episodes of each point; confirm: a curve stops once the rule has held from its budget B to `confirm` × B;
    tolerance: the rule's; seed: of the adversaries and the episodes."""

    policy_seeds: int = 3
    every: int = 20
    max_env_steps: int = MAX_ENV_STEPS
    episodes: int = 256
    confirm: float = 2.0
    tolerance: float = TOLERANCE
    seed: int = 0

    def __post_init__(self):
        for f in ("policy_seeds", "every", "max_env_steps", "episodes"):
            if int(getattr(self, f)) < 1:
                raise ValueError(f"convergence study: {f} must be >= 1, got {getattr(self, f)}")
        if not self.confirm >= 1.0:
            raise ValueError(f"convergence study: confirm must be >= 1, got {self.confirm}")
        if not self.tolerance > 0:
            raise ValueError(f"convergence study: tolerance must be > 0, got {self.tolerance}")

    def points(self, budget: AttackBudget) -> int:
        """The most points a curve has: as many `every`-iteration segments as fit in `max_env_steps`; at least 2
        (the rule cannot hold at the first point: 0.75 of it lies before the curve)."""
        n = self.max_env_steps // (self.every * budget.envs * budget.unroll)
        if n < 2:
            raise ValueError(f"convergence study: max_env_steps = {self.max_env_steps:,} holds {n} point(s) of "
                             f"{self.every} iterations x {budget.envs * budget.unroll:,} env steps; the rule needs 2")
        return int(n)

    def longest(self, budget: AttackBudget) -> int:
        """The longest attack, in PPO iterations: a curve's last possible point."""
        return self.points(budget) * self.every

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def strongest(returns: Any) -> np.ndarray:
    """[P] the curve: at each of P points the mean over policy seeds of the strongest (lowest) adversary's attacked
    return, from `returns` [P, S policy seeds, n adversaries]."""
    r = np.asarray(returns, np.float64)
    if r.ndim != 3 or 0 in r.shape:
        raise ValueError(f"a curve's returns must be [points, policy seeds, adversaries], got shape {r.shape}")
    return r.min(axis=2).mean(axis=1)


def trained_enough(steps: list[int], curve: np.ndarray, tolerance: float, confirm: float) -> bool:
    """Whether a curve trained to steps[-1] may stop: the rule's budget B on it exists
    (`attack.budget_from_curve`) and the rule has held from B to `confirm` × B."""
    b = attack.budget_from_curve(steps, curve, tolerance)
    return b is not None and steps[-1] >= confirm * b


@functools.lru_cache(maxsize=8)
def segment_program(env: Any, ppo_cfg: Any, envs: int, unroll: int, every: int) -> Any:
    """(policies [S], adversaries [A, S, n], keys [A, S, n], score keys [E], α [A]) → (adversaries trained `every`
    more iterations, their attacked returns [A, S, n] on the score keys); one program, vmapped over α × policies ×
    adversaries (α is data, so every α of a study trains side by side, and one α's curve is the same alone)."""
    train_seg = attack.make_attack(env, ppo_cfg, envs, unroll, every)

    def per_policy(policy, advs, keys, score_keys, alpha):
        trained, _ = jax.vmap(train_seg, in_axes=(None, 0, 0, None))(policy, advs, keys, alpha)
        ret = jax.vmap(lambda a: jnp.mean(attack.attacked_returns(env, policy, a, score_keys, alpha)))(trained.params)
        return trained, ret

    per_alpha = jax.vmap(per_policy, in_axes=(0, 0, 0, None, None))
    return jax.jit(jax.vmap(per_alpha, in_axes=(None, 0, 0, None, 0)))


def curves(env: Any, policies: Any, alphas: list[float], budget: AttackBudget, *, every: int, points: int,
           episodes: int, seed: int, stop: tuple[float, float] | None = None,
           log: Callable[[str], None] = lambda _: None) -> dict[str, dict[str, Any]]:
    """Per α (keyed "{α:g}"): {"env_steps": [P], "returns": [P][S][n], "stopped": "rule" | "length"}, the attacked
    return of each of the stacked `policies` [S] × `budget.seeds` fresh adversaries after every segment of `every`
    PPO iterations (`budget`'s envs, unroll and minibatches), on `episodes` fixed episodes.

    `stop` = (tolerance, confirm): an α's curve ends at the first point where the rule has held from its budget B to
    confirm × B (`trained_enough`), else at `points`; without it every curve has `points` points. Each α's and each
    policy's adversaries have streams of their own (of α and the policy's fingerprint), so a curve is the same
    whichever α and policies are studied with it, and a shorter curve is a prefix of a longer one."""
    ppo_cfg = budget.ppo
    program = segment_program(env, ppo_cfg, budget.envs, budget.unroll, every)
    root = jax.random.PRNGKey(seed)
    S = jax.tree.leaves(policies)[0].shape[0]
    prints = [fingerprint(index(policies, i)) for i in range(S)]
    roots = [[prng.stream(root, f"convergence/{alpha:g}/{fp}") for fp in prints] for alpha in alphas]  # [A][S]
    advs = stack([stack([attack.fresh_adversaries(prng.stream(r, "init"), budget.seeds, ppo_cfg) for r in rs])
                  for rs in roots])
    score = jax.random.split(prng.stream(root, "convergence/episodes"), episodes)
    per_iter = every * budget.envs * budget.unroll
    out = {f"{a:g}": {"env_steps": [], "returns": [], "stopped": "length"} for a in alphas}
    t0 = time.perf_counter()
    for s in range(points):
        keys = jnp.stack([jnp.stack([jax.random.split(prng.stream(r, f"segment{s}"), budget.seeds) for r in rs])
                          for rs in roots])
        advs, ret = program(policies, advs, keys, score, jnp.float32(alphas))
        ret = np.asarray(ret)  # [A, S, n]
        live = [i for i, a in enumerate(alphas) if out[f"{a:g}"]["stopped"] == "length"]
        for i in live:  # a stopped α's adversaries train on with the others; its curve is done
            c = out[f"{alphas[i]:g}"]
            c["env_steps"].append((s + 1) * per_iter)
            c["returns"].append(ret[i].tolist())
            if stop is not None and trained_enough(c["env_steps"], strongest(c["returns"]), *stop):
                c["stopped"] = "rule"
        log(f"  {(s + 1) * per_iter:,} env steps ({time.perf_counter() - t0:.0f} s): strongest " + ", ".join(
            f"α = {alphas[i]:g} {ret[i].min(1).mean():.3f}" for i in live))
        if all(c["stopped"] != "length" for c in out.values()):
            break
    return out


def method_budget(curve: Mapping[str, Any] | None, tolerance: float, min_policy_seeds: int) -> dict[str, Any]:
    """One method's own budget by SPEC §8's rule: {"status", "own_env_steps", "policy_seeds", "trained_env_steps"}.
    status: "converged" (own_env_steps is B), "not converged" (no B within the curve), "too few policy seeds"
    (measured on fewer than `min_policy_seeds`) or "no curve" (`curve` is None); own_env_steps is None unless
    converged. `curve`: {"env_steps": [P] increasing, "returns": [P][S][n]}."""
    if curve is None:
        return {"status": "no curve", "own_env_steps": None, "policy_seeds": 0, "trained_env_steps": 0}
    steps = [int(x) for x in curve["env_steps"]]
    returns = np.asarray(curve["returns"], np.float64)
    if returns.ndim != 3 or returns.shape[0] != len(steps) or not steps:
        raise ValueError(f"a curve's returns must be [points = {len(steps)}, policy seeds, adversaries], got shape "
                         f"{returns.shape}")
    if any(b <= a for a, b in zip(steps, steps[1:], strict=False)) or steps[0] <= 0:
        raise ValueError(f"a curve's env_steps must be positive and increasing, got {steps[:4]}...")
    got = {"policy_seeds": int(returns.shape[1]), "trained_env_steps": steps[-1]}
    if returns.shape[1] < min_policy_seeds:
        return {"status": "too few policy seeds", "own_env_steps": None, **got}
    b = attack.budget_from_curve(steps, strongest(returns), tolerance)
    return {"status": "not converged" if b is None else "converged", "own_env_steps": b, **got}


def budgets_from_curves(curves: Mapping[Hashable, Mapping[str, Mapping[str, Any] | None]], tolerance: float,
                        longest: int, *, min_policy_seeds: int = 3) -> dict[Hashable, dict[str, Any]]:
    """SPEC §8's rule on every method's own curve, and the largest over methods.

    `curves`: {key, e.g. (task, controller, α): {method: its curve, or None where none was measured}}, a curve being
    {"env_steps": [P] increasing, "returns": [P][S policy seeds][n adversaries]} (`curves` above). A method's curve is
    the mean over its policy seeds of the strongest adversary's return (`strongest`); its own budget is the smallest
    B of its env_steps such that ret(0.75 B) − ret(B) < `tolerance` at B and at every later point
    (`attack.budget_from_curve`). Where the curve did not converge within what was trained, was measured on fewer
    than `min_policy_seeds` policy seeds, or is None, the method's budget is `longest` (the longest attack, in env
    steps; no curve may be longer). The key's budget is the largest of its methods' budgets: one that holds for every
    method listed under it.

    → {key: {"budget_env_steps": int, "methods": {method: {"status", "own_env_steps", "budget_env_steps",
    "policy_seeds", "trained_env_steps"}}}} (`method_budget`'s fields and each method's budget)."""
    if not tolerance > 0:
        raise ValueError(f"budgets_from_curves: tolerance must be > 0, got {tolerance}")
    if int(longest) < 1:
        raise ValueError(f"budgets_from_curves: longest must be >= 1 env step, got {longest}")
    out: dict[Hashable, dict[str, Any]] = {}
    for key, by_method in curves.items():
        if not by_method:
            raise ValueError(f"budgets_from_curves: {key} lists no method")
        methods = {}
        for m, curve in by_method.items():
            got = method_budget(curve, tolerance, min_policy_seeds)
            if got["trained_env_steps"] > longest:
                raise ValueError(f"budgets_from_curves: {key} {m}'s curve runs to {got['trained_env_steps']:,} env "
                                 f"steps, past the longest attack ({int(longest):,})")
            own = got["own_env_steps"]
            methods[m] = {**got, "budget_env_steps": int(longest) if own is None else own}
        out[key] = {"budget_env_steps": max(v["budget_env_steps"] for v in methods.values()), "methods": methods}
    return out


def steps_text(n: int) -> str:
    """Env steps in a few characters: 26.2M, 1.3k, 256."""
    return f"{n / 1e6:.1f}M" if n >= 1e6 else f"{n / 1e3:.1f}k" if n >= 1e3 else f"{n}"


def _cell(m: dict[str, Any], per_iter: int) -> str:
    """A method's own budget in words (a markdown cell)."""
    if m["status"] == "converged":
        return f"{steps_text(m['own_env_steps'])} ({m['own_env_steps'] // per_iter} it.)"
    if m["status"] == "not converged":
        return f"not converged within {steps_text(m['trained_env_steps'])} → longest"
    if m["status"] == "too few policy seeds":
        return f"{m['policy_seeds']} policy seed(s) → longest"
    return "no curve → longest"


def budgets_md(rows: list[dict[str, Any]], per_iter: int, longest: int, min_policy_seeds: int) -> str:
    """A markdown table of derived budgets: a row per (task, controller, α) with each method's own budget and the
    chosen one. `rows`: [{"task", "controller", "alpha", "budget_env_steps", "methods": {method: `method_budget`'s
    fields}}]; `per_iter`: env steps per PPO iteration; `longest`: the longest attack in env steps."""
    methods = list(dict.fromkeys(m for r in rows for m in r["methods"]))
    head = ["task", "controller", "α", *methods, "budget"]
    lines = [f"{RULE} Curves count where measured on at least {min_policy_seeds} policy seed(s); the longest attack "
             f"is {steps_text(longest)} env steps ({longest // per_iter} PPO iterations of {per_iter:,} env steps).",
             "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["task"], r["controller"], f"{r['alpha']:g}"]
        cells += [_cell(r["methods"][m], per_iter) if m in r["methods"] else "–" for m in methods]
        b = r["budget_env_steps"]
        cells.append(f"**{steps_text(b)} ({b // per_iter} it.)**")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
