"""Rollouts: a batch of envs driven by a stochastic policy (training) or a deterministic one (evaluation)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from reforma_jax.rl import networks
from reforma_jax.rl.networks import ACParams
from reforma_jax.rl.ppo import Transition
from reforma_jax.tasks import STATE_DIM, Disturbance, Env, EnvState, history


def group(x: jax.Array, k: int) -> jax.Array:
    """[B, ...] → [k, B/k, ...]: group j holds envs j, j + k, j + 2k, ... (strided, not contiguous, so that an
    env batch split into equal contiguous blocks over devices holds an equal share of every group; see
    reforma_jax/sharding.py)."""
    return jnp.swapaxes(x.reshape((-1, k) + x.shape[1:]), 0, 1)


def ungroup(x: jax.Array) -> jax.Array:
    """The inverse of `group`: [k, B/k, ...] → [B, ...]."""
    return jnp.swapaxes(x, 0, 1).reshape((-1,) + x.shape[2:])


def adversary_act(adv: ACParams, obs: jax.Array, key: jax.Array):
    """Stacked adversaries [k] act on their groups (`group`: adversary j attacks envs j, j + k, ...); returns the
    actions [B, 4] in env order and the raw actions and log-probs [k, B/k, ...] in group order."""
    k = jax.tree.leaves(adv)[0].shape[0]
    a, raw, logp = jax.vmap(networks.sample_action)(adv, group(obs, k), jax.random.split(key, k))
    return ungroup(a), raw, logp


def _adv_value(adv: ACParams, obs: jax.Array, priv: jax.Array) -> jax.Array:
    k = jax.tree.leaves(adv)[0].shape[0]
    return jax.vmap(networks.value)(adv, group(obs, k), group(priv, k))


# A deterministic protagonist: batched env state [N] → action [N, 4]. It picks what it may see: a deployed
# `deploy.Policy` reads only obs and the history window; `training_act` may also read e_t through its encoder.
Act = Callable[[EnvState], jax.Array]


@dataclasses.dataclass(frozen=True)
class CarryAct:
    """A frozen deterministic protagonist that carries per-env state of its own from step to step (a cache of its
    layers, `deploy.carried_act`): init(states [B]) → carry, built from what the states hold (a rollout may start
    mid-episode); step(carry, states [B]) → (actions [B, 4], carry). `collect` threads the carry through its scan."""

    init: Callable[[EnvState], Any]
    step: Callable[[Any, EnvState], tuple[jax.Array, Any]]


def obs_window(s: EnvState) -> jax.Array | None:
    """The batch's history windows [B, H, 24] (tasks/history.py), None when the env keeps no history."""
    return jax.vmap(history.window)(s.history, s.t) if s.history.shape[-2] else None


def _side(params: ACParams, s: EnvState) -> jax.Array:
    """The learner's encoder side input at s_t, from s_{t−1} and its own a_{t−1} (zero-width without an encoder)."""
    return networks.side_input(params, s.prev_state, s.last_ap)


def training_act(params: ACParams) -> Act:
    """The protagonist as trained, deterministic: π(obs), or π(obs, z) with z from its encoder."""

    def act(s: EnvState) -> jax.Array:
        z = networks.latent(params, s.obs, s.priv, _side(params, s))
        return networks.deterministic_action(params, s.obs, z)

    return act


def _learner_transition(params: ACParams, s: EnvState, s2: EnvState, action: jax.Array, raw: jax.Array,
                        logp: jax.Array, side_t: jax.Array | None) -> Transition:
    """The protagonist's [B] transition s → s2 (next_value from s2's pre-reset observation: time limits bootstrap)."""
    # s_{t+1}'s side input before any auto-reset: its previous state is s_t and its own last action `action`
    side_next = networks.side_input(params, s.obs[:, :STATE_DIM], action)
    enc = params.encoder is not None
    return Transition(obs=s.obs, priv=s.priv, raw_action=raw, log_prob=logp,
                      value=networks.value(params, s.obs, s.priv, side_t if enc else None), reward=s2.reward,
                      next_value=networks.value(params, s2.final_obs, s2.final_priv, side_next if enc else None),
                      terminated=s2.terminated, done=s2.done, side=side_t if enc else None)


def _adversary_transition(adv: ACParams, s: EnvState, s2: EnvState, raw_a: jax.Array,
                          logp_a: jax.Array) -> Transition:
    """The k adversaries' [k, B/k] transitions s → s2: each sees s_t only and gets −r (zero-sum)."""
    k = logp_a.shape[0]
    g = lambda x: group(x, k)  # noqa: E731
    adv_obs = s.obs[:, :STATE_DIM]
    return Transition(obs=g(adv_obs), priv=g(s.priv), raw_action=raw_a, log_prob=logp_a,
                      value=_adv_value(adv, adv_obs, s.priv), reward=-g(s2.reward),
                      next_value=_adv_value(adv, s2.final_obs[:, :STATE_DIM], s2.final_priv),
                      terminated=g(s2.terminated), done=g(s2.done))


def collect(env: Env, params: ACParams | None, states: EnvState, key: jax.Array, unroll: int,
            adv: ACParams | None = None, *, frozen_act: Act | CarryAct | None = None,
            alpha: jax.Array | None = None
            ) -> tuple[EnvState, Transition | None, Transition | None, dict[str, jax.Array]]:
    """`unroll` steps of the batched envs `states` [B] under the stochastic protagonist policy `params`.

    adv: optional stacked adversaries [k] (B divisible by k); adversary j attacks envs j, j + k, j + 2k, … (`group`)
    through NR-MDP mixing with each episode's α (paper eq. 2). Adversaries see s_t only and get −r (zero-sum).
    frozen_act: instead of `params`, a frozen deterministic protagonist as deployed (a policy under attack; a
    `CarryAct` carries its own state through the rollout); it yields no protagonist transitions. alpha: override
    every episode's α (default: the α drawn at reset); a [T] array is a per-episode-step schedule (`tasks.alpha_at`,
    `Env.step`).

    Returns the new states, the protagonist's [T, B] `Transition` (next_value from the pre-reset observation,
    so time limits are bootstrapped; None with `frozen_act`), the adversaries' [k, T, B/k] `Transition` (None
    without adversaries) and per-step episode statistics [T, B] (done, terminated, normalized return at done).
    """
    step = jax.vmap(lambda s, a, aa: env.step(s, a, aa, alpha), in_axes=(0, 0, None if adv is None else 0))

    carried = isinstance(frozen_act, CarryAct)

    def body(carry, key: jax.Array):
        s, c = carry if carried else (carry, None)
        k_p, k_a = jax.random.split(key)
        tr, tr_adv = None, None
        if carried:
            action, c = frozen_act.step(c, s)
        elif frozen_act is not None:
            action = frozen_act(s)
        else:
            side_t = _side(params, s)
            action, raw, logp = networks.sample_action(params, s.obs, k_p,
                                                       networks.latent(params, s.obs, s.priv, side_t))
        if adv is None:
            s2 = step(s, action, None)
        else:
            a_adv, raw_a, logp_a = adversary_act(adv, s.obs[:, :STATE_DIM], k_a)
            s2 = step(s, action, a_adv)
            tr_adv = _adversary_transition(adv, s, s2, raw_a, logp_a)
        if frozen_act is None:
            tr = _learner_transition(params, s, s2, action, raw, logp, side_t)
        stats = {"done": s2.done, "terminated": s2.terminated, "return": s2.metrics["last_return"]}
        return ((s2, c) if carried else s2), (tr, tr_adv, stats)

    init = (states, frozen_act.init(states)) if carried else states
    out, (transitions, tr_adv, stats) = jax.lax.scan(body, init, jax.random.split(key, unroll))
    states = out[0] if carried else out
    if tr_adv is not None:  # [T, k, B/k] → [k, T, B/k]: one rollout per adversary for vmap(ppo.update)
        tr_adv = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), tr_adv)
    return states, transitions, tr_adv, stats


def episode_returns(env: Env, act: Act, keys: jax.Array, disturbance: Disturbance | None = None,
                    adversary: Callable[[jax.Array], jax.Array] | None = None,
                    alpha: jax.Array | None = None) -> jax.Array:
    """Normalized returns [N] of one full episode per key under a deterministic protagonist `act` (see `Act`).

    The episodes are a pure function of `keys` (drones, starts and disturbance noise), so passing the same keys
    evaluates every policy on the same episodes (common random numbers). Rewards after the first termination
    count as 0 (the env auto-resets; those steps are masked). `adversary(s_t [N, 16]) → a^a [N, 4]` attacks
    with `alpha` (default: each episode's α; a [T] array is a per-step schedule, see `Env.step`).
    """
    T = env.cfg.max_steps
    states = jax.vmap(env.reset)(keys)
    step = jax.vmap(lambda s, a, aa: env.step(s, a, aa, alpha, disturbance),
                    in_axes=(0, 0, None if adversary is None else 0))

    def body(carry, _):
        s, alive, total = carry
        a_adv = None if adversary is None else adversary(s.obs[:, :STATE_DIM])
        s = step(s, act(s), a_adv)
        total = total + jnp.where(alive, s.reward, 0.0)
        return (s, alive & ~s.done, total), None

    n = keys.shape[0]
    (_, _, total), _ = jax.lax.scan(body, (states, jnp.ones(n, bool), jnp.zeros(n)), None, length=T)
    return total / T
