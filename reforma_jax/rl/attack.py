"""The learned-adversary attack (paper §IV-B): a fresh adversary trained by the shared PPO core to minimize a
frozen, deployed protagonist's return at a given α, then evaluated deterministically. Several adversary seeds
are vmapped; the strongest counts (a weak attack must not flatter a policy)."""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp

from reforma_jax import policy as pol
from reforma_jax import tasks
from reforma_jax.rl import herd, networks, ppo, rollout
from reforma_jax.rl.networks import ACParams
from reforma_jax.sim.params import PRIV_DIM


@flax.struct.dataclass
class AttackCarry:
    adversary: ppo.TrainState
    env_state: tasks.EnvState
    key: jax.Array


def fresh_adversaries(key: jax.Array, n: int, cfg: ppo.PPOConfig) -> ppo.TrainState:
    """n untrained adversaries (obs s_t, critic e_t, 4 actions) stacked on a leading axis; eager."""
    return herd.init_herd(key, n, tasks.STATE_DIM, PRIV_DIM, tasks.ACT_DIM, cfg)


def make_attack(env: tasks.Env, cfg: ppo.PPOConfig, num_envs: int, unroll: int, iterations: int) -> Any:
    """→ attack(policy, adversary, key, alpha) → (trained adversary, mean training return per iteration).

    `policy` is the frozen `policy.Policy` under attack (acting as deployed); `adversary` a fresh `ppo.TrainState`
    made outside the jitted program (`fresh_adversaries`, vmap for several seeds). The adversary sees s_t and
    gets −r. α is a traced argument: one compiled program serves every α of a sweep.
    """

    def attack(policy: pol.Policy, adversary: ppo.TrainState, key: jax.Array, alpha: jax.Array):
        k_env, key = jax.random.split(key)
        env_state = jax.vmap(env.reset)(jax.random.split(k_env, num_envs))

        def iteration(c: AttackCarry, _):
            key, k_roll, k_upd = jax.random.split(c.key, 3)
            adv1 = jax.tree.map(lambda x: x[None], c.adversary.params)  # one adversary group = all envs
            # α overrides each episode's own draw, so the attack's strength is exactly `alpha`
            s, _, tr_adv, stats = rollout.collect(env, None, c.env_state, k_roll, unroll, adv1,
                                                  frozen_act=pol.act_fn(policy), alpha=alpha)
            adversary, _ = ppo.update(c.adversary, jax.tree.map(lambda x: x[0], tr_adv), k_upd, cfg)
            n = jnp.maximum(jnp.sum(stats["done"]), 1)
            ret = jnp.sum(stats["return"] * stats["done"]) / n
            return AttackCarry(adversary, s, key), ret

        carry, returns = jax.lax.scan(iteration, AttackCarry(adversary, env_state, key), None, length=iterations)
        return carry.adversary, returns

    return attack


def attacked_returns(env: tasks.Env, policy: pol.Policy, adversary: ACParams, keys: jax.Array,
                     alpha: jax.Array) -> jax.Array:
    """Deterministic normalized returns [N] of the policy under the (deterministic) adversary at α."""
    adv = lambda s: networks.deterministic_action(adversary, s)  # noqa: E731
    return rollout.episode_returns(env, pol.act_fn(policy), keys, adversary=adv, alpha=alpha)


def make_trained_attack(env: tasks.Env, cfg: ppo.PPOConfig, num_envs: int, unroll: int, iterations: int,
                        eval_keys: jax.Array) -> Any:
    """→ attack(policy, adversaries [n], keys [n], alpha) → (trained adversary params [n], mean return [n] of the
    policy against each on the evaluation episodes `eval_keys`): n fresh adversary seeds trained against the
    frozen policy, iterations × num_envs × unroll env steps each. Pure and jittable."""
    attack = make_attack(env, cfg, num_envs, unroll, iterations)

    def run(policy: pol.Policy, adversaries: ppo.TrainState, keys: jax.Array,
            alpha: jax.Array) -> tuple[ACParams, jax.Array]:
        trained, _ = jax.vmap(attack, in_axes=(None, 0, 0, None))(policy, adversaries, keys, alpha)
        returns = jax.vmap(lambda a: jnp.mean(attacked_returns(env, policy, a, eval_keys, alpha)))(trained.params)
        return trained.params, returns

    return run


def make_strongest_attack(env: tasks.Env, cfg: ppo.PPOConfig, num_envs: int, unroll: int, iterations: int,
                          eval_keys: jax.Array) -> Any:
    """→ strongest(policy, adversaries [n], keys [n], alpha) → mean return [n] of the policy against each of n
    freshly trained adversary seeds on the evaluation episodes `eval_keys` (the attack's result is the min).

    Pure and jittable; vmap it over a stack of policies (e.g. the seeds of a run) with `in_axes=(0, 0, 0, None)`.
    The budget per adversary seed is iterations × num_envs × unroll env steps.
    """
    run = make_trained_attack(env, cfg, num_envs, unroll, iterations, eval_keys)
    return lambda policy, adversaries, keys, alpha: run(policy, adversaries, keys, alpha)[1]
