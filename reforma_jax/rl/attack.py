"""The learned-adversary attack (paper §IV-B): a fresh adversary trained by the shared PPO core to minimize a
frozen protagonist's return at a given α, then evaluated deterministically. Several adversary seeds are
vmapped; the strongest counts (a weak attack must not flatter a policy)."""

from __future__ import annotations

import functools
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp

from reforma_jax import tasks
from reforma_jax.rl import networks, ppo, rollout
from reforma_jax.rl.networks import ACParams


@flax.struct.dataclass
class AttackCarry:
    adversary: ppo.TrainState
    env_state: tasks.EnvState
    key: jax.Array


def make_attack(env: tasks.Env, cfg: ppo.PPOConfig, num_envs: int, unroll: int, iterations: int) -> Any:
    """→ attack(protagonist params, adversary, key, alpha) → (trained adversary, mean training return per iteration).

    `adversary` is a fresh `ppo.TrainState` (obs s_t, priv e_t, 4 actions) made outside the jitted program, e.g.
    `herd.init_herd(key, n_seeds, ...)` for a vmapped set of seeds.

    The protagonist acts deterministically (as deployed) and is never updated; the adversary sees s_t and gets
    −r. α is a traced argument: one compiled program serves every α of a sweep.
    """

    def attack(prot: ACParams, adversary: ppo.TrainState, key: jax.Array, alpha: jax.Array):
        k_env, key = jax.random.split(key)
        env_state = jax.vmap(env.reset)(jax.random.split(k_env, num_envs))

        def iteration(c: AttackCarry, _):
            key, k_roll, k_upd = jax.random.split(c.key, 3)
            adv1 = jax.tree.map(lambda x: x[None], c.adversary.params)  # one adversary group = all envs
            # α overrides each episode's own draw, so the attack's strength is exactly `alpha`
            s, _, tr_adv, stats = rollout.collect(env, prot, c.env_state, k_roll, unroll, adv1,
                                                  deterministic_protagonist=True, alpha=alpha)
            adversary, _ = ppo.update(c.adversary, jax.tree.map(lambda x: x[0], tr_adv), k_upd, cfg)
            n = jnp.maximum(jnp.sum(stats["done"]), 1)
            ret = jnp.sum(stats["return"] * stats["done"]) / n
            return AttackCarry(adversary, s, key), ret

        carry, returns = jax.lax.scan(iteration, AttackCarry(adversary, env_state, key), None, length=iterations)
        return carry.adversary, returns

    return attack


def attacked_returns(env: tasks.Env, prot: ACParams, adversary: ACParams, keys: jax.Array,
                     alpha: jax.Array) -> jax.Array:
    """Deterministic normalized returns [N] of the protagonist under the (deterministic) adversary at α."""
    act = functools.partial(networks.deterministic_action, prot)
    adv = functools.partial(networks.deterministic_action, adversary)
    return rollout.episode_returns(env, act, keys, adversary=adv, alpha=alpha)
