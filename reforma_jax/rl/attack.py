"""The learned-adversary attack (paper §IV-B): a fresh adversary trained by the shared PPO core to minimize a
frozen, deployed protagonist's return at a given α, then evaluated deterministically. Several adversary seeds
and policy seeds are vmapped in one program (`learned_attack`); the strongest counts (a weak attack must not flatter
a policy)."""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from reforma_jax import prng, tasks, xla_cache
from reforma_jax.rl import deploy, herd, networks, ppo, rollout
from reforma_jax.rl.networks import ACParams
from reforma_jax.sim.params import PRIV_DIM
from reforma_jax.stats import sample_std
from reforma_jax.treeutil import index, stack


@flax.struct.dataclass
class AttackCarry:
    adversary: ppo.TrainState
    env_state: tasks.EnvState
    key: jax.Array


def fresh_adversaries(key: jax.Array, n: int, cfg: ppo.PPOConfig) -> ppo.TrainState:
    """n untrained adversaries (obs s_t, critic e_t, 4 actions) stacked on a leading axis; eager."""
    return herd.init_herd(key, n, tasks.STATE_DIM, PRIV_DIM, tasks.ACT_DIM, cfg)


def make_attack(env: tasks.Env, cfg: ppo.PPOConfig, num_envs: int, unroll: int, iterations: int,
                act: Callable[[deploy.Policy], Any] = deploy.carried_act) -> Any:
    """→ attack(policy, adversary, key, alpha) → (trained adversary, mean training return per iteration).

    `policy` is the frozen `deploy.Policy` under attack, acting through `act(policy)` in the rollouts (default
    `deploy.carried_act`: as deployed, with ρ carried from step to step; `deploy.act_fn` runs ρ over the window);
    `adversary` a fresh `ppo.TrainState` made outside the jitted program (`fresh_adversaries`, vmap for several
    seeds). The adversary sees s_t and gets −r. α is a traced argument: one compiled program serves every α of a
    sweep.
    """

    def attack(policy: deploy.Policy, adversary: ppo.TrainState, key: jax.Array, alpha: jax.Array):
        k_env, key = jax.random.split(key)
        env_state = jax.vmap(env.reset)(jax.random.split(k_env, num_envs))

        def iteration(c: AttackCarry, _):
            key, k_roll, k_upd = jax.random.split(c.key, 3)
            adv1 = jax.tree.map(lambda x: x[None], c.adversary.params)  # one adversary group = all envs
            # α overrides each episode's own draw, so the attack's strength is exactly `alpha`
            s, _, tr_adv, stats = rollout.collect(env, None, c.env_state, k_roll, unroll, adv1,
                                                  frozen_act=act(policy), alpha=alpha)
            adversary, _ = ppo.update(c.adversary, jax.tree.map(lambda x: x[0], tr_adv), k_upd, cfg)
            n = jnp.maximum(jnp.sum(stats["done"]), 1)
            ret = jnp.sum(stats["return"] * stats["done"]) / n
            return AttackCarry(adversary, s, key), ret

        carry, returns = jax.lax.scan(iteration, AttackCarry(adversary, env_state, key), None, length=iterations)
        return carry.adversary, returns

    return attack


def attacked_returns(env: tasks.Env, policy: deploy.Policy, adversary: ACParams, keys: jax.Array,
                     alpha: jax.Array) -> jax.Array:
    """Deterministic normalized returns [N] of the policy under the (deterministic) adversary at α."""
    adv = lambda s: networks.deterministic_action(adversary, s)  # noqa: E731
    return rollout.episode_returns(env, deploy.act_fn(policy), keys, adversary=adv, alpha=alpha)


def alpha_key(alpha: float) -> float:
    """α as the attack sees it (a float32, traced into the program): 1.5 × 0.4 and 0.6 are one α, for the per-α
    budget and for the result store alike."""
    return float(np.float32(alpha))


@dataclasses.dataclass(frozen=True)
class AttackBudget:
    """The learned adversary's budget: `seeds` fresh adversaries per policy and α, each trained for `iterations` PPO
    iterations of `envs` × `unroll` env steps; the strongest on `select_episodes` episodes of its own (SPEC §8:
    never the scoring episodes) counts.

    `rounds`: SPEC §8's "more where the spread exceeds 0.01": after a round, each policy whose adversaries' returns
    on the selection episodes spread (std) more than `spread_limit` gets `seeds` more fresh adversaries, up to
    `rounds` rounds (trained against those policies only). `per_alpha`: ((α, iterations), ...) where the
    convergence study set a budget of its own for an α (`at`)."""

    seeds: int = 3
    iterations: int = 60
    envs: int = 2048
    unroll: int = 32
    minibatches: int = 4
    select_episodes: int = 256
    rounds: int = 1
    spread_limit: float = 0.01
    per_alpha: tuple[tuple[float, int], ...] = ()

    def __post_init__(self):
        for f in ("seeds", "iterations", "envs", "unroll", "minibatches", "select_episodes", "rounds"):
            if int(getattr(self, f)) < 1:
                raise ValueError(f"attack budget: {f} must be >= 1, got {getattr(self, f)}")
        if not self.spread_limit >= 0:
            raise ValueError(f"attack budget: spread_limit must be >= 0, got {self.spread_limit}")
        for a, it in self.per_alpha:
            if int(it) < 1:
                raise ValueError(f"attack budget: per_alpha iterations must be >= 1, got {it} at α = {a}")
        if (self.envs * self.unroll) % self.minibatches:
            raise ValueError(f"attack budget: envs x unroll = {self.envs * self.unroll} is not divisible by "
                             f"minibatches = {self.minibatches}")

    def at(self, alpha: float) -> AttackBudget:
        """The budget of one α: `per_alpha`'s iterations where it names α (as the attack sees it, `alpha_key`), else
        `iterations`. The result has no `per_alpha`, so an α's result-store key does not change when another α's
        budget does."""
        its = next((int(it) for a, it in self.per_alpha if alpha_key(a) == alpha_key(alpha)), self.iterations)
        return dataclasses.replace(self, iterations=its, per_alpha=())

    @property
    def env_steps(self) -> int:
        return self.iterations * self.envs * self.unroll

    @property
    def ppo(self) -> ppo.PPOConfig:
        return ppo.PPOConfig(num_minibatches=self.minibatches)

    def as_dict(self) -> dict[str, Any]:
        """The fields plus the env steps per adversary (what results record)."""
        d = dataclasses.asdict(self)
        d["per_alpha"] = [list(x) for x in self.per_alpha]
        return {**d, "env_steps_per_adversary": self.env_steps}


# The evaluation budget of `python -m reforma_jax.evaluate --preset gpu`, from the committed convergence studies by
# SPEC §8's rule on each method's own curve (`convergence.budgets_from_curves`: the largest own budget of the methods
# studied; where several studies measured one α, the longest need; tests/test_attack_budget.py recomputes these
# numbers from the files). 3 fresh adversaries against 2 policy seeds of each method studied (fewer than the 3 the
# rule asks: `reproduce`'s budgets stage derives each (task, controller, α) budget from 3 seeds of its own runs),
# parity controller, 2048 envs x 32 steps per iteration, to 26.2M env steps:
# - attack_convergence_long.json (hover; PPO, ROLAH, REFORMA; α_train and 1.5 α_train): at 0.6 PPO's curve meets the
#   rule from 220 iterations, ROLAH's from 260, REFORMA's from 200: 260 (17.0M env steps); at α_train = 0.4 PPO's and
#   REFORMA's do not within the 400 iterations trained (the last quarter still lowers them by 0.007 and 0.016);
# - attack_convergence_alphas.json (hover; 0.5 α_train and the paper's literal α): at 0.005, 0.01 and 0.015 every
#   method's curve is flat from its first points and meets the rule from 40 iterations (2.6M); at 0.2 PPO's and
#   REFORMA's do not within 400;
# - attack_convergence_gate.json (gate; PPO, ROLAH, ROLAH-DR; α_train and 1.5 α_train): at 0.6 every curve meets the
#   rule from 60 iterations; at 0.4 ROLAH's does not within 400.
# Where a method's curve does not meet the rule (0.2, 0.4) and at every α no study measured, the budget is all 400
# iterations: the longest attack measured, not a converged one.
CONVERGED_BUDGET_CURVES = ("experiments/results/figures/attack_convergence_long.json",
                           "experiments/results/figures/attack_convergence_alphas.json",
                           "experiments/results/figures/attack_convergence_gate.json")


@flax.struct.dataclass
class AttackResult:
    """Fresh adversaries trained against each of S frozen policies at one α, n in all per policy (`rounds` × seeds).

    adversaries: trained parameters [S, n]; returns: each policy's mean deterministic return against each on the
    scoring episodes [S, n]; selection: the same on the selection episodes [S, n] (the scoring ones when the attack
    has no separate set); valid: [S, n] which adversaries count for that policy (a later round's adversaries count
    only for the policies whose spread called for them); strongest: [S] the index of each policy's strongest valid
    adversary (lowest selection return)."""

    adversaries: ACParams
    returns: jax.Array
    selection: jax.Array
    strongest: jax.Array
    valid: jax.Array

    @property
    def strongest_return(self) -> jax.Array:
        """[S] each policy's return against its strongest adversary, on the scoring episodes."""
        return jnp.take_along_axis(self.returns, self.strongest[:, None], axis=1)[:, 0]

    def per_adversary(self) -> list[list[float]]:
        """Each policy's scoring returns of its valid adversaries (host lists; lengths may differ)."""
        r, v = np.asarray(self.returns), np.asarray(self.valid)
        return [row[ok].tolist() for row, ok in zip(r, v, strict=True)]


def make_learned_attack(env: tasks.Env, budget: AttackBudget, score_episodes: int, select_episodes: int = 0) -> Any:
    """One round of the learned attack as one compiled program (memoized per env, the budget's shape of one round
    and episode counts: budgets that differ only in rounds, spread limit or per-α table share it):
    attack(policies [S], fresh adversaries [S, n], train keys [S, n], score keys [E], select keys [E'], α)
    → `AttackResult`. Vmapped over policy seeds × adversary seeds; α and the episode keys are traced, so one program
    serves every α of a sweep and every episode set. `select_episodes` = 0: the strongest is picked on the scoring
    episodes themselves."""
    return _round_program(env, dataclasses.replace(budget, rounds=1, spread_limit=0.0, per_alpha=()), score_episodes,
                          select_episodes)


@functools.lru_cache(maxsize=64)
def _round_program(env: tasks.Env, budget: AttackBudget, score_episodes: int, select_episodes: int) -> Any:
    train_one = make_attack(env, budget.ppo, budget.envs, budget.unroll, budget.iterations)

    def per_policy(policy, fresh, keys, score_keys, select_keys, alpha):
        trained, _ = jax.vmap(train_one, in_axes=(None, 0, 0, None))(policy, fresh, keys, alpha)
        # both episode sets in one rollout (one copy of the env step in the program, not two)
        both = score_keys if not select_episodes else jnp.concatenate([score_keys, select_keys])
        ret = jax.vmap(lambda a: attacked_returns(env, policy, a, both, alpha))(trained.params)  # [n, E + E']
        score = jnp.mean(ret[:, :score_episodes], axis=1)
        select = score if not select_episodes else jnp.mean(ret[:, score_episodes:], axis=1)
        return trained.params, score, select

    def attack(policies, fresh, keys, score_keys, select_keys, alpha) -> AttackResult:
        params, score, select = jax.vmap(per_policy, in_axes=(0, 0, 0, None, None, None))(
            policies, fresh, keys, score_keys, select_keys, alpha)
        return AttackResult(adversaries=params, returns=score, selection=select,
                            strongest=jnp.argmin(select, axis=1), valid=jnp.ones(score.shape, bool))

    key = {"task": dataclasses.asdict(env.cfg), "budget": dataclasses.asdict(budget), "score_episodes": score_episodes,
           "select_episodes": select_episodes}
    return xla_cache.KeptJit(attack, key=key, name="attack")


def _spread(selection: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """[S] the sample std (ddof = 1, as every spread the tables report) across each policy's valid adversaries of
    their selection returns; NaN, which asks for no further round, where fewer than two are valid."""
    return np.array([sample_std(row[ok]) for row, ok in zip(selection, valid, strict=True)], np.float64)


def _round_setup(env: tasks.Env, alpha: float, budget: AttackBudget, score_keys: jax.Array,
                 select_keys: jax.Array | None) -> tuple[AttackBudget, Any, jax.Array]:
    """α's budget, its round program and the selection keys (the scoring ones when there is no separate set)."""
    budget = budget.at(alpha)
    program = make_learned_attack(env, budget, int(score_keys.shape[0]),
                                  0 if select_keys is None else int(select_keys.shape[0]))
    return budget, program, score_keys if select_keys is None else select_keys


def learned_attack(env: tasks.Env, policies: deploy.Policy, alpha: float, budget: AttackBudget, keys: jax.Array,
                   score_keys: jax.Array, select_keys: jax.Array | None = None) -> AttackResult:
    """Train `budget.seeds` fresh adversaries against each of the stacked frozen `policies` [S] at α and score them
    (`make_learned_attack`); then, up to `budget.rounds` rounds in all, `seeds` more for each policy whose
    adversaries' selection returns still spread more than `budget.spread_limit`: a later round trains against those
    policies only. `keys` [S] root each policy's adversaries (their init and training streams, one pair per round),
    so a policy's result does not depend on which others are attacked with it. The one learned attack: evaluation,
    the latent figures, the calibration and the videos use it. `budget.per_alpha` applies (`AttackBudget.at`)."""
    budget, program, sel = _round_setup(env, alpha, budget, score_keys, select_keys)

    def one_round(r: int, which: np.ndarray | None = None) -> AttackResult:
        """Round r against the policies `which` (None: all)."""
        tag = "attack" if r == 0 else f"attack/round{r}"  # round 0 keeps the single-round streams
        sub_keys = keys if which is None else keys[which]
        sub = policies if which is None else index(policies, which)
        fresh = stack([fresh_adversaries(prng.stream(k, f"{tag}/init"), budget.seeds, budget.ppo) for k in sub_keys])
        ks = jax.vmap(lambda k: jax.random.split(prng.stream(k, f"{tag}/train"), budget.seeds))(sub_keys)
        return program(sub, fresh, ks, score_keys, sel, jnp.float32(alpha))

    res = one_round(0)
    for r in range(1, budget.rounds):
        more = _spread(np.asarray(res.selection), np.asarray(res.valid)) > budget.spread_limit
        if not more.any():
            break
        which = np.flatnonzero(more)
        res = merge_rounds(res, one_round(r, None if more.all() else which), more)
    return res


def compile_ahead(env: tasks.Env, policies: deploy.Policy, alpha: float, budget: AttackBudget, score_keys: jax.Array,
                  select_keys: jax.Array | None = None, n_policies: int | None = None) -> None:
    """Compile the first round of `learned_attack` with these arguments for their shapes, without running it: the
    round program (`xla_cache.KeptJit`) keeps it for the call that runs it, and the persistent compilation cache for
    later processes (reproduce compiles the next evaluation's attacks while one runs). A later round against fewer
    policies is another shape: `n_policies` compiles the round for that many of `policies` instead."""
    budget, program, sel = _round_setup(env, alpha, budget, score_keys, select_keys)
    if n_policies is not None:
        policies = index(policies, np.arange(n_policies))
    S, key = jax.tree.leaves(policies)[0].shape[0], jax.random.PRNGKey(0)
    one = jax.eval_shape(lambda k: fresh_adversaries(k, budget.seeds, budget.ppo), key)
    fresh = jax.tree.map(lambda x: jax.ShapeDtypeStruct((S,) + x.shape, x.dtype), one)
    keys = jax.ShapeDtypeStruct((S, budget.seeds) + key.shape, key.dtype)
    program.compile(policies, fresh, keys, score_keys, sel, jnp.float32(alpha))


def merge_rounds(res: AttackResult, new: AttackResult, more: np.ndarray) -> AttackResult:
    """`res` [S, n] and another round `new` → [S, n + n'], where `new`'s adversaries count only for the policies in
    `more` [S] (bool); the strongest is re-picked among each policy's valid adversaries. `new` is [S, n'], or
    [sum(more), n'] when the round trained against those policies only: the others' entries are then NaN returns and
    zero parameters, never valid."""
    more = np.asarray(more, bool)
    if new.returns.shape[0] != more.shape[0]:  # a round against the policies in `more` only: place it in [S, n']
        which = np.flatnonzero(more)
        if new.returns.shape[0] != which.size:
            raise ValueError(f"merge_rounds: a round of {new.returns.shape[0]} policies for {which.size} in `more`")

        def place(x: jax.Array, fill: float) -> jax.Array:
            return jnp.full((more.shape[0],) + x.shape[1:], fill, x.dtype).at[which].set(x)

        new = AttackResult(adversaries=jax.tree.map(lambda x: place(x, 0.0), new.adversaries),
                           returns=place(new.returns, jnp.nan), selection=place(new.selection, jnp.nan),
                           strongest=place(new.strongest, 0), valid=place(new.valid, False))
    valid = jnp.concatenate([res.valid, jnp.broadcast_to(jnp.asarray(more)[:, None], new.valid.shape)], axis=1)
    selection = jnp.concatenate([res.selection, new.selection], axis=1)
    return AttackResult(
        adversaries=jax.tree.map(lambda a, b: jnp.concatenate([a, b], axis=1), res.adversaries, new.adversaries),
        returns=jnp.concatenate([res.returns, new.returns], axis=1), selection=selection, valid=valid,
        strongest=jnp.argmin(jnp.where(valid, selection, jnp.inf), axis=1))


def budget_from_curve(steps: list[int], ret: np.ndarray, tolerance: float = 0.005) -> int | None:
    """SPEC §8's rule: the smallest B of `steps` such that ret(0.75 B) − ret(B) < tolerance at B and at every later
    point (ret is interpolated linearly at 0.75 B; before the first point it is not defined). None if no point
    qualifies: the curve has not converged within the steps trained."""
    steps_a, ret = np.asarray(steps, np.float64), np.asarray(ret, np.float64)
    ok = []
    for b, r in zip(steps_a, ret, strict=True):
        q = 0.75 * b
        ok.append(q >= steps_a[0] and np.interp(q, steps_a, ret) - r < tolerance)
    for i in range(len(ok)):
        if all(ok[i:]):
            return int(steps_a[i])
    return None


CONVERGED_BUDGET = AttackBudget(iterations=400, rounds=3,
                                per_alpha=((0.6, 260), (0.005, 40), (0.01, 40), (0.015, 40)))


def budget_text(b: dict[str, Any]) -> str:
    """The learned attack's budget (`AttackBudget.as_dict()`) in words, its per-α budgets and extra rounds included."""
    steps = b["envs"] * b["unroll"]
    text = f"the strongest of {b['seeds']} fresh adversaries"
    if b.get("rounds", 1) > 1:
        text += (f" (up to {b['seeds'] * b['rounds']} where their spread on the selection episodes exceeds "
                 f"{b['spread_limit']:g})")
    text += f", {b['env_steps_per_adversary']:,} env steps each"
    if b.get("per_alpha"):
        text += " (" + ", ".join(f"{it * steps:,} at α = {a:g}" for a, it in b["per_alpha"]) + ")"
    return text
