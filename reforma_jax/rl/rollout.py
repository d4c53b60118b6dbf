"""Rollouts: a batch of envs driven by a stochastic policy (training) or a deterministic one (evaluation)."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from reforma_jax.rl import networks
from reforma_jax.rl.networks import ACParams
from reforma_jax.rl.ppo import Transition
from reforma_jax.tasks import STATE_DIM, Disturbance, Env, EnvState


def _adv_act(adv: ACParams, obs: jax.Array, key: jax.Array):
    """Stacked adversaries [k] act on their groups: obs [B, ...] is split into k contiguous groups of B/k."""
    k = jax.tree.leaves(adv)[0].shape[0]
    grouped = obs.reshape((k, -1) + obs.shape[1:])
    a, raw, logp = jax.vmap(networks.sample_action)(adv, grouped, jax.random.split(key, k))
    return a.reshape(obs.shape[:1] + a.shape[2:]), raw, logp


def _adv_value(adv: ACParams, obs: jax.Array, priv: jax.Array) -> jax.Array:
    k = jax.tree.leaves(adv)[0].shape[0]
    g = lambda x: x.reshape((k, -1) + x.shape[1:])  # noqa: E731
    return jax.vmap(networks.value)(adv, g(obs), g(priv))


def collect(env: Env, params: ACParams, states: EnvState, key: jax.Array, unroll: int,
            adv: ACParams | None = None, *, deterministic_protagonist: bool = False,
            alpha: jax.Array | None = None) -> tuple[EnvState, Transition, Transition | None, dict[str, jax.Array]]:
    """`unroll` steps of the batched envs `states` [B] under the stochastic protagonist policy.

    adv: optional stacked adversaries [k] (B divisible by k); adversary j attacks envs j·B/k … (j+1)·B/k − 1
    through NR-MDP mixing with each episode's α (paper eq. 2). Adversaries see s_t only and get −r (zero-sum).

    Returns the new states, the protagonist's [T, B] `Transition` (next_value from the pre-reset observation,
    so time limits are bootstrapped), the adversaries' [k, T, B/k] `Transition` (None without adversaries) and
    per-step episode statistics [T, B] (done, terminated, normalized return at done).
    deterministic_protagonist: the protagonist acts as deployed, tanh(mean) (a frozen policy under attack).
    alpha: override every episode's α (default: the α each episode drew at reset).
    """
    step = jax.vmap(lambda s, a, aa: env.step(s, a, aa, alpha), in_axes=(0, 0, None if adv is None else 0))

    def body(s: EnvState, key: jax.Array):
        k_p, k_a = jax.random.split(key)
        if deterministic_protagonist:  # frozen (deployed) policy: no critic needed, none may be loaded
            action = networks.deterministic_action(params, s.obs)
            raw, logp = action, jnp.zeros(action.shape[:-1])
            value_fn = lambda p, o, e: jnp.zeros(o.shape[:-1])  # noqa: E731
        else:
            action, raw, logp = networks.sample_action(params, s.obs, k_p)
            value_fn = networks.value
        value = value_fn(params, s.obs, s.priv)
        if adv is None:
            s2 = step(s, action, None)
        else:
            adv_obs = s.obs[:, :STATE_DIM]
            a_adv, raw_a, logp_a = _adv_act(adv, adv_obs, k_a)
            s2 = step(s, action, a_adv)
        next_value = value_fn(params, s2.final_obs, s2.final_priv)
        tr = Transition(obs=s.obs, priv=s.priv, raw_action=raw, log_prob=logp, value=value, reward=s2.reward,
                        next_value=next_value, terminated=s2.terminated, done=s2.done)
        tr_adv = None
        if adv is not None:
            k = logp_a.shape[0]
            g = lambda x: x.reshape((k, -1) + x.shape[1:])  # noqa: E731
            tr_adv = Transition(obs=g(adv_obs), priv=g(s.priv), raw_action=raw_a, log_prob=logp_a,
                                value=_adv_value(adv, adv_obs, s.priv), reward=-g(s2.reward),
                                next_value=_adv_value(adv, s2.final_obs[:, :STATE_DIM], s2.final_priv),
                                terminated=g(s2.terminated), done=g(s2.done))
        stats = {"done": s2.done, "terminated": s2.terminated, "return": s2.metrics["last_return"]}
        return s2, (tr, tr_adv, stats)

    states, (transitions, tr_adv, stats) = jax.lax.scan(body, states, jax.random.split(key, unroll))
    if tr_adv is not None:  # [T, k, B/k] → [k, T, B/k]: one rollout per adversary for vmap(ppo.update)
        tr_adv = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), tr_adv)
    return states, transitions, tr_adv, stats


def episode_returns(env: Env, act: Callable[[jax.Array], jax.Array], keys: jax.Array,
                    disturbance: Disturbance | None = None,
                    adversary: Callable[[jax.Array], jax.Array] | None = None,
                    alpha: jax.Array | None = None) -> jax.Array:
    """Normalized returns [N] of one full episode per key under a deterministic `act(obs [N, obs]) → [N, 4]`.

    The episodes are a pure function of `keys` (drones, starts and disturbance noise), so passing the same keys
    evaluates every policy on the same episodes (common random numbers). Rewards after the first termination
    count as 0 (the env auto-resets; those steps are masked). `adversary(s_t [N, 16]) → a^a [N, 4]` attacks
    with `alpha` (default: each episode's α).
    """
    T = env.cfg.max_steps
    states = jax.vmap(env.reset)(keys)
    step = jax.vmap(lambda s, a, aa: env.step(s, a, aa, alpha, disturbance),
                    in_axes=(0, 0, None if adversary is None else 0))

    def body(carry, _):
        s, alive, total = carry
        a_adv = None if adversary is None else adversary(s.obs[:, :STATE_DIM])
        s = step(s, act(s.obs), a_adv)
        total = total + jnp.where(alive, s.reward, 0.0)
        return (s, alive & ~s.done, total), None

    n = keys.shape[0]
    (_, _, total), _ = jax.lax.scan(body, (states, jnp.ones(n, bool), jnp.zeros(n)), None, length=T)
    return total / T
