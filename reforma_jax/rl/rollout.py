"""Rollouts: a batch of envs driven by a stochastic policy (training) or a deterministic one (evaluation)."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from reforma_jax.rl import networks
from reforma_jax.rl.networks import ACParams
from reforma_jax.rl.ppo import Transition
from reforma_jax.tasks import Disturbance, Env, EnvState


def collect(env: Env, params: ACParams, states: EnvState, key: jax.Array, unroll: int
            ) -> tuple[EnvState, Transition, dict[str, jax.Array]]:
    """`unroll` steps of the batched envs `states` [B] under the stochastic policy.

    Returns the new states, a [T, B] `Transition` (next_value from the pre-reset observation, so time limits
    are bootstrapped) and per-step episode statistics [T, B] (done, terminated, normalized return at done).
    """
    step = jax.vmap(env.step)

    def body(s: EnvState, k: jax.Array):
        action, raw, logp = networks.sample_action(params, s.obs, k)
        value = networks.value(params, s.obs, s.priv)
        s2 = step(s, action)
        next_value = networks.value(params, s2.final_obs, s2.final_priv)
        tr = Transition(obs=s.obs, priv=s.priv, raw_action=raw, log_prob=logp, value=value, reward=s2.reward,
                        next_value=next_value, terminated=s2.terminated, done=s2.done)
        stats = {"done": s2.done, "terminated": s2.terminated, "return": s2.metrics["last_return"]}
        return s2, (tr, stats)

    states, (transitions, stats) = jax.lax.scan(body, states, jax.random.split(key, unroll))
    return states, transitions, stats


def episode_returns(env: Env, act: Callable[[jax.Array], jax.Array], keys: jax.Array,
                    disturbance: Disturbance | None = None) -> jax.Array:
    """Normalized returns [N] of one full episode per key under a deterministic `act(obs [N, obs]) → [N, 4]`.

    The episodes are a pure function of `keys` (drones, starts and disturbance noise), so passing the same keys
    evaluates every policy on the same episodes (common random numbers). Rewards after the first termination
    count as 0 (the env auto-resets; those steps are masked).
    """
    T = env.cfg.max_steps
    states = jax.vmap(env.reset)(keys)
    step = jax.vmap(lambda s, a: env.step(s, a, disturbance=disturbance))

    def body(carry, _):
        s, alive, total = carry
        s = step(s, act(s.obs))
        total = total + jnp.where(alive, s.reward, 0.0)
        return (s, alive & ~s.done, total), None

    n = keys.shape[0]
    (_, _, total), _ = jax.lax.scan(body, (states, jnp.ones(n, bool), jnp.zeros(n)), None, length=T)
    return total / T
