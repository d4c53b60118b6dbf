"""Phase 1, the base policy training of the paper's Fig. 1: the protagonist π_θ (REFORMA: π(s_t, ā_{t−1}, z_t) with
the factor encoder μ trained through its loss, eq. 4) and, for RARL / ROLAH / REFORMA, the worst-k herd of
adversaries π_{φ_i} (eq. 3), as pure programs of one seed.

One iteration: a rollout in which the k worst adversaries attack (reward −r for them), then one PPO update of the
protagonist on the pooled data and one of each attacker on its own group's, run as one sequence of Adam steps
(`ppo.update_jointly`). Every `score_every` iterations all m adversaries are scored on common deterministic episodes
and the worst k re-selected. A chunk is a `lax.scan` over `iters_per_chunk` iterations; the driver vmaps it over
seeds (reforma_jax/training/driver.py).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp

from reforma_jax import sharding as shd
from reforma_jax import tasks
from reforma_jax.config import TrainConfig
from reforma_jax.rl import herd, networks, ppo, rollout
from reforma_jax.sim.params import PRIV_DIM
from reforma_jax.treeutil import stack


@flax.struct.dataclass
class TrainCarry:
    """Everything one seed's phase 1 needs to continue: the whole run state that checkpoints hold."""

    learner: ppo.TrainState  # the protagonist (REFORMA: with the factor encoder μ)
    env_state: tasks.EnvState
    key: jax.Array
    iteration: jax.Array
    herd: ppo.TrainState | None = None  # m adversaries stacked on a leading axis (rarl: m = 1)
    worst: jax.Array | None = None  # [k] indices of the adversaries that attack now
    scores: jax.Array | None = None  # [m] protagonist return against each adversary at the last scoring


@dataclass(frozen=True)
class Trainer:
    """One training phase's functions of one seed (phase 1: `make_train`, phase 2: `phase2.make_adapt`): init →
    carry (eager; phase 1 takes a key, phase 2 the phase-1 carry and a key), init_seeds → carries stacked over seeds,
    and the pure, jittable chunk(carry) → (carry, metrics [iters_per_chunk]) and evaluate(carry, keys) → normalized
    returns [N] (phase 2: of the deployment policy π(s, ā, ρ(history))); vmap them over seeds (with
    `spmd_axis_name=sharding.SEEDS` on a mesh of several devices: `driver.compile_phase`). `mesh` is the device mesh the
    programs' sharding constraints refer to (reforma_jax/sharding.py; one device: the 1 × 1 mesh)."""

    cfg: TrainConfig
    mesh: Any
    env: tasks.Env
    init: Any
    init_seeds: Any
    chunk: Any
    evaluate: Any
    compiled: dict = field(default_factory=dict, repr=False)  # see `driver.compile_phase`


def episode_metrics(stats: dict[str, jax.Array]) -> dict[str, jax.Array]:
    """A rollout's episode statistics [T, N] → the mean return of the episodes that ended, their count, the
    failure rate."""
    n_done = jnp.sum(stats["done"])
    return {"return": jnp.where(n_done > 0, jnp.sum(stats["return"] * stats["done"]) / jnp.maximum(n_done, 1),
                                jnp.nan),
            "episodes": n_done.astype(jnp.float32), "fail_rate": jnp.sum(stats["terminated"]) / jnp.maximum(n_done, 1)}


def make_train(cfg: TrainConfig, mesh: Any = None) -> Trainer:
    """Phase 1's programs for `cfg` on `mesh` (default: the 1-device mesh; memoized: a resumed or repeated run in
    one process reuses them compiled)."""
    return _make_train(cfg, shd.single_device_mesh() if mesh is None else mesh)


@functools.lru_cache(maxsize=8)
def _make_train(cfg: TrainConfig, mesh: Any) -> Trainer:
    shd.check(cfg, (int(mesh.shape[shd.SEEDS]), shd.env_shards(mesh)))
    env = tasks.Env(cfg.task_config())
    encoder = None if cfg.spec.encoder is None else cfg.spec.encoder(cfg)  # the method's latent z_t, if any
    reset_batch = jax.jit(jax.vmap(env.reset))
    init = functools.partial(_init, cfg, encoder, reset_batch)
    iteration = functools.partial(_iteration, cfg, env, mesh)
    return Trainer(cfg=cfg, mesh=mesh, env=env, init=init, init_seeds=lambda keys: stack([init(k) for k in keys]),
                   chunk=functools.partial(_chunk, cfg, iteration, functools.partial(score_herd, cfg, env, mesh)),
                   evaluate=functools.partial(_evaluate, env, mesh))


def _init(cfg: TrainConfig, encoder: networks.Encoder | None, reset_batch: Any, key: jax.Array) -> TrainCarry:
    """One seed's fresh carry (networks are initialized one by one, not vmapped: see herd.init_herd)."""
    k_net, k_env, k_herd, key = jax.random.split(key, 4)
    learner = ppo.init_train_state_jit(k_net, tasks.OBS_DIM, PRIV_DIM, tasks.ACT_DIM, cfg.ppo, encoder)
    env_state = reset_batch(jax.random.split(k_env, cfg.num_envs))
    carry = TrainCarry(learner=learner, env_state=env_state, key=key, iteration=jnp.int32(0))
    if cfg.has_herd:  # adversaries see s_t only: no encoder
        adversaries = herd.init_herd(k_herd, cfg.herd_size, tasks.STATE_DIM, PRIV_DIM, tasks.ACT_DIM, cfg.ppo)
        carry = carry.replace(herd=adversaries, worst=jnp.arange(cfg.worst_k, dtype=jnp.int32),
                              scores=jnp.zeros(cfg.herd_size, jnp.float32))
    return carry


def _iteration(cfg: TrainConfig, env: tasks.Env, mesh: Any, carry: TrainCarry, _) -> tuple[TrainCarry, dict]:
    """One PPO iteration: rollout under the k worst adversaries, then the protagonist's and the attackers' updates."""
    key, k_roll, k_upd, k_adv = jax.random.split(carry.key, 4)
    minibatches = shd.constrainer(mesh, axis=1)  # [num_minibatches, mb_size, ...]: samples over the env devices
    attackers = herd.gather(carry.herd, carry.worst) if cfg.has_herd else None
    env_state, tr, tr_adv, stats = rollout.collect(env, carry.learner.params, shd.constrain(mesh, carry.env_state),
                                                   k_roll, cfg.unroll, None if attackers is None else attackers.params)
    env_state, tr = shd.constrain(mesh, env_state), shd.constrain(mesh, tr, axis=1)  # [N], [T, N]
    # Protagonist: one PPO update on the pooled data of the k attacked groups (gradient of eq. 3's mean); each
    # attacking adversary: its own PPO update on its own group's data (reward −r). The updates are independent,
    # so they run as one sequence of Adam steps (`ppo.update_jointly`: the same numbers as one after the other).
    jobs = [ppo.UpdateJob(carry.learner, tr, k_upd, cfg.ppo, minibatches)]
    if cfg.has_herd:
        tr_adv = shd.constrain(mesh, tr_adv, axis=2)  # [k, T, N/k]: each group over the env devices
        jobs.append(ppo.UpdateJob(attackers, tr_adv, jax.random.split(k_adv, cfg.worst_k), cfg.ppo, minibatches,
                                  herd=True))
    (learner, m), *adv = ppo.update_jointly(jobs)
    m.update(episode_metrics(stats))
    m["reward"] = jnp.mean(tr.reward)
    carry = carry.replace(learner=learner, env_state=env_state, key=key, iteration=carry.iteration + 1)
    if cfg.has_herd:
        (attackers, m_adv), = adv
        carry = carry.replace(herd=herd.scatter(carry.herd, carry.worst, attackers))
        m.update({f"adv_{n}": jnp.mean(m_adv[n]) for n in ("policy_loss", "value_loss", "entropy", "approx_kl")})
    return carry, m


def score_herd(cfg: TrainConfig, env: tasks.Env, mesh: Any, carry: TrainCarry) -> TrainCarry:
    """Re-score all m adversaries on the same deterministic episodes; re-select the worst k."""
    key, k_eps = jax.random.split(carry.key)
    keys = shd.constrain(mesh, jax.random.split(k_eps, cfg.score_episodes))  # common random numbers
    act = rollout.training_act(carry.learner.params)
    scores = jax.vmap(lambda p: jnp.mean(rollout.episode_returns(
        env, act, keys, adversary=functools.partial(networks.deterministic_action, p))))(carry.herd.params)
    return carry.replace(key=key, scores=scores, worst=herd.worst_k(scores, cfg.worst_k).astype(jnp.int32))


def _chunk(cfg: TrainConfig, iteration: Any, score: Any, carry: TrainCarry) -> tuple[TrainCarry, dict]:
    """`iters_per_chunk` iterations; with a herd, in blocks of `score_every` iterations, each ended by a scoring."""
    if not cfg.has_herd:
        return jax.lax.scan(iteration, carry, None, length=cfg.iters_per_chunk)

    def block(carry: TrainCarry, _) -> tuple[TrainCarry, dict]:
        carry, m = jax.lax.scan(iteration, carry, None, length=cfg.score_every)
        carry = score(carry)
        m["adv_scores"] = jnp.broadcast_to(carry.scores, (cfg.score_every, cfg.herd_size))
        m["worst"] = jnp.broadcast_to(carry.worst, (cfg.score_every, cfg.worst_k))
        return carry, m

    carry, m = jax.lax.scan(block, carry, None, length=cfg.iters_per_chunk // cfg.score_every)
    return carry, jax.tree.map(lambda x: x.reshape((cfg.iters_per_chunk,) + x.shape[2:]), m)


def _evaluate(env: tasks.Env, mesh: Any, carry: TrainCarry, keys: jax.Array) -> jax.Array:
    """The protagonist's deterministic normalized returns [N] on the episodes of `keys` [N, 2]."""
    return rollout.episode_returns(env, rollout.training_act(carry.learner.params), shd.constrain(mesh, keys))
