"""Phase 2, the adaptation module training of the paper's Fig. 1 (REFORMA, REFORMA-n): π, μ and the herd frozen,
ρ learns ẑ_t ≈ z_t from the history by supervised regression, not PPO: MSE to μ's z_t (eq. 5–6) with its own Adam
optimizer (`rma.adapt_step`: lr `adapt_lr`, gradient clip 1.0), one step per env step, while the policy acts with ẑ
(DAgger) under the attackers that ended phase 1.
"""

from __future__ import annotations

import functools
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp

from reforma_jax import policy as pol
from reforma_jax import sharding as shd
from reforma_jax import tasks
from reforma_jax.config import TrainConfig
from reforma_jax.rl import herd, networks, rma, rollout
from reforma_jax.tasks import history
from reforma_jax.training.phase1 import TrainCarry, Trainer, episode_metrics
from reforma_jax.treeutil import index, stack


@flax.struct.dataclass
class AdaptCarry:
    """One seed's phase-2 state: the frozen phase-1 protagonist and attackers, ρ's learner, envs with history."""

    protagonist: networks.ACParams  # π and μ, frozen
    attackers: networks.ACParams  # the k adversaries that attacked at the end of phase 1, frozen, [k]
    adapt: rma.AdaptState  # ρ and its optimizer
    env_state: tasks.EnvState  # with the history ring buffer
    key: jax.Array
    iteration: jax.Array


def deployment_policy(cfg: TrainConfig, carry: AdaptCarry) -> pol.Policy:
    """What a finished phase 2 deploys: π(s_t, ā_{t−1}, ρ(history)) (the paper's testing stage)."""
    return pol.Policy(params=carry.protagonist, rho=carry.adapt.rho, variant=cfg.spec.adaptation,
                      history_len=cfg.history_len)


def window_and_target(c: AdaptCarry) -> tuple[jax.Array, jax.Array]:
    """ρ's input and target at this env step: every env's history window [B, H, 24] and μ's z_t [B, latent]."""
    s, prot = c.env_state, c.protagonist
    w = jax.vmap(history.window)(s.history, s.t)
    return w, networks.latent(prot, s.obs, s.priv, networks.side_input(prot, s.prev_state, s.last_ap))


def make_adapt(cfg: TrainConfig, mesh: Any = None) -> Trainer:
    """Phase 2's programs for a REFORMA `cfg` on `mesh` (memoized like `make_train`). ρ is not a PPO learner: its
    chunk regresses ρ(history) onto μ's z_t by MSE with ρ's own Adam (`rma.adapt_step`, one step per env step)."""
    return _make_adapt(cfg, shd.single_device_mesh() if mesh is None else mesh)


@functools.lru_cache(maxsize=8)
def _make_adapt(cfg: TrainConfig, mesh: Any) -> Trainer:
    if not cfg.has_adaptation:
        raise ValueError(f"method {cfg.method} has no phase 2 (adaptation module)")
    env = tasks.Env(cfg.task_config(history=True))
    reset_batch = jax.jit(jax.vmap(env.reset))
    step_batch = jax.vmap(env.step)
    variant, lr = cfg.spec.adaptation, cfg.adapt_lr

    def init(phase1: TrainCarry, key: jax.Array) -> AdaptCarry:
        k_rho, k_env, key = jax.random.split(key, 3)
        adapt = rma.init_adapt(k_rho, cfg.history_len, cfg.latent_dim, variant, lr)
        env_state = reset_batch(jax.random.split(k_env, cfg.num_envs))
        attackers = herd.gather(phase1.herd, phase1.worst).params
        return AdaptCarry(protagonist=phase1.learner.params, attackers=attackers, adapt=adapt, env_state=env_state,
                          key=key, iteration=jnp.int32(0))

    def init_seeds(phase1: TrainCarry, keys: jax.Array) -> AdaptCarry:
        return stack([init(index(phase1, i), kk) for i, kk in enumerate(keys)])

    def env_step(c: AdaptCarry, key: jax.Array):
        """One env step: ρ takes a supervised Adam step on MSE(ẑ_t, z_t) (no reward, no PPO) and the policy acts with
        its ẑ_t (DAgger)."""
        s, prot = c.env_state, c.protagonist
        w, z = window_and_target(c)
        adapt, loss, z_hat = rma.adapt_step(c.adapt, prot, w, z, variant, lr)
        action = networks.deterministic_action(prot, s.obs, z_hat)
        a_adv, _, _ = rollout.adversary_act(c.attackers, s.obs[:, :tasks.STATE_DIM], key)
        s2 = step_batch(s, action, a_adv)  # α: each episode's draw from U[0, 1.2 α_train]
        stats = {"done": s2.done, "terminated": s2.terminated, "return": s2.metrics["last_return"]}
        return c.replace(adapt=adapt, env_state=s2), (loss, stats)

    def iteration(c: AdaptCarry, _):
        key, k_steps = jax.random.split(c.key)
        c = c.replace(key=key, env_state=shd.constrain(mesh, c.env_state))
        c, (loss, stats) = jax.lax.scan(env_step, c, jax.random.split(k_steps, cfg.unroll))
        c = c.replace(env_state=shd.constrain(mesh, c.env_state), iteration=c.iteration + 1)
        return c, {"mse": jnp.mean(loss), **episode_metrics(stats)}

    def chunk(carry: AdaptCarry):
        return jax.lax.scan(iteration, carry, None, length=cfg.iters_per_chunk)

    def evaluate(carry: AdaptCarry, keys: jax.Array) -> jax.Array:
        return rollout.episode_returns(env, pol.act_fn(deployment_policy(cfg, carry)), shd.constrain(mesh, keys))

    return Trainer(cfg=cfg, mesh=mesh, env=env, init=init, init_seeds=init_seeds, chunk=chunk, evaluate=evaluate)
