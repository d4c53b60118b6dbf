"""Training: `make_train(cfg)` / `make_adapt(cfg)` build pure, compiled programs; `run` drives them;
`python -m reforma_jax.train`.

One compiled chunk = `lax.scan` over `iters_per_chunk` iterations, vmapped over seeds, with the carry donated;
the host loop around it only logs, evaluates and checkpoints (one device→host transfer per chunk).

- Phase 1 (every method): PPO iterations (rollout → GAE → epochs × minibatches) of the protagonist, and for
  RARL/ROLAH/REFORMA the worst-k herd (paper eq. 3): the k attackers' own PPO updates and periodic re-scoring.
  REFORMA's protagonist is π(s_t, ā_{t−1}, z_t) with the factor encoder μ trained through its loss (eq. 4).
- Phase 2 (REFORMA, REFORMA-n): π, μ and the herd frozen; the adaptation module ρ learns ẑ_t ≈ z_t from the
  history by supervised regression, not PPO: MSE to μ's z_t (eq. 5–6) with its own Adam optimizer
  (`rma.adapt_step`: lr `adapt_lr`, gradient clip 1.0), one step per env step, while the policy acts with ẑ (DAgger)
  under attack. PPO trains the protagonist, μ through it, and the adversaries; ρ alone is regressed.
- Seed i of a `--seeds N` run is a run with `--seed i`: its PRNG key and its evaluation episodes come from that seed
  alone (`seed_keys_for`, `eval_keys_for`).

    python -m reforma_jax.train hover                     # REFORMA, preset by backend (GPU: thousands of envs)
    python -m reforma_jax.train gate --method ppo --seeds 10 --steps 2e7 --controller cascade
    python -m reforma_jax.train hover --resume runs/hover-reforma-20261213-150000
"""

from __future__ import annotations

import argparse
import concurrent.futures
import functools
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from reforma_jax import callbacks as cb
from reforma_jax import checkpoint, methods, prng, rundir, runlog, tasks, xla_cache
from reforma_jax import policy as pol
from reforma_jax import sharding as shd
from reforma_jax.config import PRESETS, TrainConfig, build_config, parse_value, resolve_preset
from reforma_jax.rl import herd, networks, ppo, rma, rollout
from reforma_jax.runlog import versions
from reforma_jax.sim.params import PRIV_DIM
from reforma_jax.sim.quadrotor import PHYSICS, SIM_VERSION
from reforma_jax.stats import sample_std
from reforma_jax.tasks import history
from reforma_jax.treeutil import index, stack


# --- phase 1 ----------------------------------------------------------------------------------------------------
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
    """One training phase's functions of one seed (phase 1: `make_train`, phase 2: `make_adapt`): init → carry
    (eager; phase 1 takes a key, phase 2 the phase-1 carry and a key), init_seeds → carries stacked over seeds, and
    the pure, jittable chunk(carry) → (carry, metrics [iters_per_chunk]) and evaluate(carry, keys) → normalized
    returns [N] (phase 2: of the deployment policy π(s, ā, ρ(history))); vmap them over seeds (with
    `spmd_axis_name=sharding.SEEDS` on a mesh of several devices: `_compiled`). `mesh` is the device mesh the
    programs' sharding constraints refer to (reforma_jax/sharding.py; one device: the 1 × 1 mesh)."""

    cfg: TrainConfig
    mesh: Any
    env: tasks.Env
    init: Any
    init_seeds: Any
    chunk: Any
    evaluate: Any
    compiled: dict = field(default_factory=dict, repr=False)  # see `_compiled`


def _episode_metrics(stats: dict[str, jax.Array]) -> dict[str, jax.Array]:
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
    k = cfg.worst_k
    adv_cfg = cfg.ppo  # adversaries see s_t only: no encoder
    encoder = None if cfg.spec.encoder is None else cfg.spec.encoder(cfg)  # the method's latent z_t, if any

    reset_batch = jax.jit(jax.vmap(env.reset))

    def init(key: jax.Array) -> TrainCarry:
        """One seed's fresh carry (networks are initialized one by one, not vmapped: see herd.init_herd)."""
        k_net, k_env, k_herd, key = jax.random.split(key, 4)
        learner = ppo.init_train_state_jit(k_net, tasks.OBS_DIM, PRIV_DIM, tasks.ACT_DIM, cfg.ppo, encoder)
        env_state = reset_batch(jax.random.split(k_env, cfg.num_envs))
        carry = TrainCarry(learner=learner, env_state=env_state, key=key, iteration=jnp.int32(0))
        if cfg.has_herd:
            adversaries = herd.init_herd(k_herd, cfg.herd_size, tasks.STATE_DIM, PRIV_DIM, tasks.ACT_DIM, adv_cfg)
            carry = carry.replace(herd=adversaries, worst=jnp.arange(k, dtype=jnp.int32),
                                  scores=jnp.zeros(cfg.herd_size, jnp.float32))
        return carry

    def init_seeds(keys: jax.Array) -> TrainCarry:
        """The carries of several seeds stacked on a leading axis (what the vmapped chunk takes)."""
        return stack([init(kk) for kk in keys])

    minibatches = shd.constrainer(mesh, axis=1)  # [num_minibatches, mb_size, ...]: samples over the env devices

    def iteration(carry: TrainCarry, _) -> tuple[TrainCarry, dict[str, jax.Array]]:
        key, k_roll, k_upd, k_adv = jax.random.split(carry.key, 4)
        attackers = herd.gather(carry.herd, carry.worst) if cfg.has_herd else None
        env_state, tr, tr_adv, stats = rollout.collect(env, carry.learner.params, shd.constrain(mesh, carry.env_state),
                                                       k_roll, cfg.unroll,
                                                       None if attackers is None else attackers.params)
        env_state, tr = shd.constrain(mesh, env_state), shd.constrain(mesh, tr, axis=1)  # [N], [T, N]
        # Protagonist: one PPO update on the pooled data of the k attacked groups (gradient of eq. 3's mean); each
        # attacking adversary: its own PPO update on its own group's data (reward −r). The updates are independent,
        # so they run as one sequence of Adam steps (`ppo.update_jointly`: the same numbers as one after the other).
        jobs = [ppo.UpdateJob(carry.learner, tr, k_upd, cfg.ppo, minibatches)]
        if cfg.has_herd:
            tr_adv = shd.constrain(mesh, tr_adv, axis=2)  # [k, T, N/k]: each group over the env devices
            jobs.append(ppo.UpdateJob(attackers, tr_adv, jax.random.split(k_adv, k), adv_cfg, minibatches, herd=True))
        (learner, m), *adv = ppo.update_jointly(jobs)
        m.update(_episode_metrics(stats))
        m["reward"] = jnp.mean(tr.reward)
        carry = carry.replace(learner=learner, env_state=env_state, key=key, iteration=carry.iteration + 1)
        if cfg.has_herd:
            (attackers, m_adv), = adv
            carry = carry.replace(herd=herd.scatter(carry.herd, carry.worst, attackers))
            m.update({f"adv_{n}": jnp.mean(m_adv[n]) for n in ("policy_loss", "value_loss", "entropy", "approx_kl")})
        return carry, m

    def score(carry: TrainCarry) -> TrainCarry:
        """Re-score all m adversaries on the same deterministic episodes; re-select the worst k."""
        key, k_eps = jax.random.split(carry.key)
        keys = shd.constrain(mesh, jax.random.split(k_eps, cfg.score_episodes))  # common random numbers
        act = rollout.training_act(carry.learner.params)
        scores = jax.vmap(lambda p: jnp.mean(rollout.episode_returns(
            env, act, keys, adversary=functools.partial(networks.deterministic_action, p))))(carry.herd.params)
        return carry.replace(key=key, scores=scores, worst=herd.worst_k(scores, k).astype(jnp.int32))

    def block(carry: TrainCarry, _):
        carry, m = jax.lax.scan(iteration, carry, None, length=cfg.score_every)
        carry = score(carry)
        m["adv_scores"] = jnp.broadcast_to(carry.scores, (cfg.score_every, cfg.herd_size))
        m["worst"] = jnp.broadcast_to(carry.worst, (cfg.score_every, k))
        return carry, m

    def chunk(carry: TrainCarry):
        if not cfg.has_herd:
            return jax.lax.scan(iteration, carry, None, length=cfg.iters_per_chunk)
        carry, m = jax.lax.scan(block, carry, None, length=cfg.iters_per_chunk // cfg.score_every)
        return carry, jax.tree.map(lambda x: x.reshape((cfg.iters_per_chunk,) + x.shape[2:]), m)

    def evaluate(carry: TrainCarry, keys: jax.Array) -> jax.Array:
        return rollout.episode_returns(env, rollout.training_act(carry.learner.params), shd.constrain(mesh, keys))

    return Trainer(cfg=cfg, mesh=mesh, env=env, init=init, init_seeds=init_seeds, chunk=chunk, evaluate=evaluate)


# --- phase 2 (REFORMA) ------------------------------------------------------------------------------------------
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
    return pol.Policy(params=carry.protagonist, rho=carry.adapt.rho, variant=cfg.spec.adaptation,
                      history_len=cfg.history_len)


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
        w = jax.vmap(history.window)(s.history, s.t)
        z = networks.latent(prot, s.obs, s.priv, networks.side_input(prot, s.prev_state, s.last_ap))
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
        return c, {"mse": jnp.mean(loss), **_episode_metrics(stats)}

    def chunk(carry: AdaptCarry):
        return jax.lax.scan(iteration, carry, None, length=cfg.iters_per_chunk)

    def evaluate(carry: AdaptCarry, keys: jax.Array) -> jax.Array:
        return rollout.episode_returns(env, pol.act_fn(deployment_policy(cfg, carry)), shd.constrain(mesh, keys))

    return Trainer(cfg=cfg, mesh=mesh, env=env, init=init, init_seeds=init_seeds, chunk=chunk, evaluate=evaluate)


def seed_keys_for(cfg: TrainConfig) -> jax.Array:
    """Seed i of a run uses PRNGKey(cfg.seed + i): a vmapped run's seed i equals a single run with --seed i (its
    evaluation episodes too: `eval_keys_for`; the same up to float32 summation order, which vmapping batches
    differently)."""
    return jax.vmap(jax.random.PRNGKey)(jnp.arange(cfg.seeds) + cfg.seed)


def _mean(x: np.ndarray) -> float:
    x = np.asarray(x, np.float64)
    return float(np.nanmean(x)) if np.isfinite(x).any() else float("nan")


# --- the host loop --------------------------------------------------------------------------------------------
_BACKGROUND = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="compile")


def _compiled(program: Trainer, carry: Any, eval_keys: jax.Array | None = None) -> tuple[Any, Any, float]:
    """The seeds-vmapped chunk and evaluation compiled for this carry's shapes (once per program and shapes: a resume
    or a `precompile`d run in the same process neither retraces nor recompiles), and the compile seconds. The
    evaluation takes every seed's own episodes (`eval_keys` [seeds, N, 2], `seeds_eval_keys_for`); without
    `eval_keys` it is jitted only (compiled at its first call). The carry must be placed on the program's mesh
    (`sharding.place`); the chunk returns it on the same shardings."""
    key = (jax.tree.structure(carry), tuple((x.shape, str(x.dtype)) for x in jax.tree.leaves(carry)),
           None if eval_keys is None else eval_keys.shape)
    t0 = time.perf_counter()
    if key not in program.compiled:
        shardings = shd.carry_shardings(program.mesh, carry)
        vchunk = jax.vmap(program.chunk, spmd_axis_name=shd.SEEDS)

        def chunk(c):
            c, m = vchunk(c)
            return jax.lax.with_sharding_constraint(c, shardings), m

        what = {"config": program.cfg.to_dict(), "mesh": dict(program.mesh.shape)}
        evaluate = jax.vmap(program.evaluate, spmd_axis_name=shd.SEEDS)  # each seed its own episodes [S, N, 2]
        if eval_keys is None:
            evaluate, pending = jax.jit(evaluate), None
        elif jax.process_count() > 1 or jax.default_backend() == "cpu":  # see below
            evaluate, pending = xla_cache.compile_program(evaluate, (carry, eval_keys), key=what, name="evaluate"), None
        else:  # beside the chunk: XLA compiles outside the GIL, so a cold start waits for the longer one only (not
            # on a CPU, whose compiles already use every core; nor with several processes, which compile in step)
            pending = _BACKGROUND.submit(xla_cache.compile_program, evaluate, (carry, eval_keys), key=what,
                                         name="evaluate")
        compiled = xla_cache.compile_program(chunk, (carry,), key=what, donate_argnums=(0,), name="chunk")
        if pending is not None:
            evaluate = pending.result()
        program.compiled[key] = (compiled, evaluate)
    return (*program.compiled[key], time.perf_counter() - t0)


def _phase2_keys(seed_keys: jax.Array) -> jax.Array:
    return jax.vmap(jax.random.fold_in, in_axes=(0, None))(seed_keys, 2)


def precompile(cfg: TrainConfig, *, devices: int | None = None, phase1: bool = True) -> float:
    """Compile a run's programs into this process's caches without training or writing anything, so that a later
    `run` of the same config and device count starts its first chunk at once: phase 1's chunk and evaluation (not
    with `phase1=False`: a run that starts from its twin's phase 1), and phase 2's where the method has one. The
    initial carries are built and dropped, which compiles their setup programs too (the envs' reset). reproduce
    calls it in a thread for the next run while one trains. One process only; returns the seconds it took."""
    if jax.process_count() > 1:
        raise ValueError("precompile: one process only (several processes compile together in `run`)")
    t0 = time.perf_counter()
    mesh = shd.make_mesh(cfg, devices)
    eval_keys, seed_keys = seeds_eval_keys_for(cfg), seed_keys_for(cfg)
    trainer = make_train(cfg, mesh)
    carry = shd.place(mesh, trainer.init_seeds(seed_keys))
    if phase1:
        _compiled(trainer, carry, eval_keys)
    if cfg.has_adaptation:
        adapter = make_adapt(cfg, mesh)
        _compiled(adapter, shd.place(mesh, adapter.init_seeds(carry, _phase2_keys(seed_keys))), eval_keys)
    return time.perf_counter() - t0


def _rows(cfg: TrainConfig, log: cb.PhaseLog, chunk: int, m: dict[str, np.ndarray]) -> list[dict]:
    """The metrics rows of chunk `chunk` (0-based): one per iteration, means over seeds plus per-seed returns (and,
    with a herd, every adversary's score and the worst k at each scoring)."""
    rows = []
    herd_rows = log.name == "phase1" and cfg.has_herd
    for i in range(cfg.iters_per_chunk):
        it = chunk * cfg.iters_per_chunk + i + 1
        row = {"iteration": it, "env_steps": it * cfg.steps_per_iter,
               "wall_s": round(time.perf_counter() - log.t_start, 3)}
        row.update({k: _mean(v[:, i]) for k, v in m.items() if v.ndim == 2})
        row["return_per_seed"] = [float(x) for x in m["return"][:, i]]
        if herd_rows and it % cfg.score_every == 0:
            row["adv_scores"] = np.asarray(m["adv_scores"][:, i]).round(4).tolist()
            row["worst"] = np.asarray(m["worst"][:, i]).tolist()
        rows.append(row)
    return rows


def _callbacks(cfg: TrainConfig, name: str, evaluate: Any, opts: dict[str, Any]) -> list[cb.Callback]:
    """A phase's callbacks, in the order they run after each chunk."""
    label = {"phase1": "phase 1 env steps/seed" if cfg.has_adaptation else "env steps/seed",
             "phase2": "phase 2 env steps/seed"}[name]
    title = f"{cfg.task} / {cfg.method} / {cfg.controller} ({cfg.physics}), {cfg.seeds} seed(s)" + (
        ", phase 2 (ρ; policy acts with ẑ)" if name == "phase2" else "")
    # Several processes: all of them evaluate and checkpoint (collectives), only process 0 writes the run's files
    primary = shd.is_primary()
    out: list[cb.Callback] = [cb.MetricsFile()] if primary else []
    if opts["writer"] is not None:
        out.append(cb.TensorBoard(opts["writer"]))
    out += [cb.Evaluation(evaluate, cfg.eval_every, write=primary),
            cb.Checkpoints(cfg.checkpoint_every, cfg.to_dict()),
            cb.Progress(opts["progress"] and primary, label, cfg.seeds)]
    if primary:
        out.append(cb.Curve(title))
    if opts["progress_fn"] is not None:
        out.append(cb.ProgressFn(opts["progress_fn"]))
    return out


def _drive(cfg: TrainConfig, name: str, program: Trainer, carry: Any, files: Any, num_chunks: int, *,
           max_chunks: int | None, eval_keys: jax.Array, t_start: float, opts: dict[str, Any],
           deadline: float | None = None) -> tuple[Any, dict[str, Any]]:
    """Run one phase's chunks from the carry's iteration to the end, or to a Ctrl-C / SIGTERM, the `deadline`
    (a time.perf_counter() value) or `max_chunks` (for tests); the callbacks log, evaluate, checkpoint and plot."""
    compiled, eval_all, compile_s = _compiled(program, carry, eval_keys)
    if jax.process_count() > 1:  # all processes start together
        shd.barrier("compiled")
    done_iters = int(np.asarray(shd.to_host(carry.iteration))[0])
    log = cb.PhaseLog(name=name, files=files, start_chunk=done_iters // cfg.iters_per_chunk, num_chunks=num_chunks,
                      iters_per_chunk=cfg.iters_per_chunk, steps_per_iter=cfg.steps_per_iter, t_start=t_start,
                      compile_s=compile_s)
    log.chunks_done = log.start_chunk
    callbacks = _callbacks(cfg, name, lambda c: shd.to_host(eval_all(c, eval_keys)), opts)
    for f in callbacks:
        f.begin(log)
    interrupted = False
    with runlog.Interrupt() as intr:
        for c in range(log.start_chunk, num_chunks):
            t0 = time.perf_counter()
            carry, m = compiled(carry)
            m = shd.to_host(m)  # the one host round-trip of a chunk (several processes: gathered)
            dt = time.perf_counter() - t0
            log.train_s += dt
            log.chunks_done = c + 1
            rows = _rows(cfg, log, c, m)
            log.rows += rows
            # max_chunks interrupts a phase only before its end; a Ctrl-C always stops (also before phase 2)
            # several processes: a stop requested on any (Ctrl-C, the deadline) stops them all at this chunk
            local = intr.requested or (deadline is not None and c + 1 < num_chunks and time.perf_counter() >= deadline)
            stop = shd.any_process(local) or (max_chunks is not None and c + 1 - log.start_chunk >= max_chunks
                                              and c + 1 < num_chunks)
            chunk = cb.Chunk(index=c + 1, carry=carry, metrics=m, rows=rows, seconds=dt, stop=stop)
            for f in callbacks:
                f.chunk(log, chunk)
            if stop:
                interrupted = True
                break
    for f in callbacks:
        f.end(log, carry)
    stats = {"env_steps_per_seed": log.chunks_done * log.steps_per_chunk, "compile_s": compile_s,
             "train_s": log.train_s, "interrupted": interrupted, "resumed_from_iteration": done_iters,
             "env_steps_per_s": (log.chunks_done - log.start_chunk) * log.steps_per_chunk * cfg.seeds
             / max(log.train_s, 1e-9), "return_per_seed": log.final_return.tolist()}
    if name == "phase2":
        stats["mse_last"] = log.rows[-1]["mse"] if log.rows else float("nan")
    return carry, stats


def _restore(ckpt_dir: Path, template: Any, cfg: TrainConfig) -> Any:
    expected = {k: v for k, v in cfg.to_dict().items() if k not in ("total_steps", "adapt_steps", "eval_every",
                                                                     "checkpoint_every")}
    carry, _, _ = checkpoint.restore(ckpt_dir, template, expected_config=expected)
    return carry


def eval_keys_for(cfg: TrainConfig, seed_index: int = 0) -> jax.Array:
    """Seed `seed_index`'s deterministic evaluation episodes [eval_episodes, 2], the same in both phases: drawn from
    PRNGKey(cfg.seed + seed_index) alone, so seed i of a `--seeds N` run is evaluated on the episodes of a run with
    `--seed i` (and a 1-seed run on the episodes it always had). Every seed: `seeds_eval_keys_for`."""
    if not 0 <= seed_index < cfg.seeds:
        raise ValueError(f"seed_index must be in 0 .. {cfg.seeds - 1} (seeds = {cfg.seeds}), got {seed_index}")
    return _eval_keys(jax.random.PRNGKey(cfg.seed + seed_index), cfg.eval_episodes)


def seeds_eval_keys_for(cfg: TrainConfig) -> jax.Array:
    """Every seed's evaluation episodes [seeds, eval_episodes, 2] (row i: `eval_keys_for(cfg, i)`)."""
    return jax.vmap(lambda k: _eval_keys(k, cfg.eval_episodes))(seed_keys_for(cfg))


def _eval_keys(seed_key: jax.Array, episodes: int) -> jax.Array:
    return jax.random.split(prng.stream(seed_key, "train/eval-episodes"), episodes)


# config entries that only phase 2 reads: a run may share phase 1 with a run that differs in these and the method
PHASE2_KEYS = ("method", "adapt_steps", "adapt_lr")


def _phase1_source(cfg: TrainConfig, run_dir: str | Path) -> tuple[rundir.RunDir, TrainConfig]:
    """The run whose finished phase 1 `cfg` starts phase 2 from; a clear error unless it is that run's twin."""
    src = rundir.RunDir(run_dir)
    src.require_current_sim()  # its phase-1 checkpoint holds this simulator's env state, or it cannot be restored
    src_cfg = src.read_config()
    if methods.phase1_twin(cfg.method) != src_cfg.method:
        raise ValueError(f"phase1_from: a {cfg.method} run cannot share the phase 1 of a {src_cfg.method} run "
                         f"({src.path}); its phase-1 twin is {methods.phase1_twin(cfg.method)}")
    a, b = cfg.to_dict(), src_cfg.to_dict()
    diff = sorted(k for k in a.keys() | b.keys() if k not in PHASE2_KEYS and a.get(k) != b.get(k))
    if diff:
        raise ValueError(f"phase1_from: {src.path} differs from this run in {', '.join(diff)}: "
                         + "; ".join(f"{k} {b.get(k)!r} there, {a.get(k)!r} here" for k in diff[:3]))
    final = cfg.num_chunks * cfg.iters_per_chunk
    if checkpoint.latest_step(src.phase("phase1").checkpoints) != final:
        raise checkpoint.CheckpointError(f"phase1_from: {src.path} has not finished phase 1 (iteration {final})")
    return src, src_cfg


def run(cfg: TrainConfig, run_dir: str | Path, *, resume: bool = False, progress: bool = True,
        tensorboard: bool = False, max_chunks: int | None = None, devices: int | None = None,
        progress_fn: Any = None, deadline: float | None = None,
        phase1_from: str | Path | None = None) -> dict[str, Any]:
    """Train (or continue) the run in `run_dir` through its method's phases; returns the summary. A resume continues
    whichever phase was running. `max_chunks` stops early (for tests: an interrupted run), checkpointing as a Ctrl-C
    would. `devices`: how many local devices share the work (default all; the result does not depend on it beyond
    float summation order, and a run may resume on another count). `progress_fn(phase, row)`: called with the last
    metrics row of every chunk. `deadline` (a time.perf_counter() value): stop at the first chunk past it, with a
    checkpoint, as a Ctrl-C would. After `jax.distributed.initialize()` every process calls `run` alike: the mesh
    spans `devices` local devices of each, and only process 0 writes the run directory's files (the checkpoints are
    written by all of them together, through Orbax: the run directory must be on a filesystem they share).
    `phase1_from`: the run directory of this run's phase-1 twin (`methods.phase1_twin`: REFORMA for REFORMA-n), same
    config but for phase 2: phase 1 is not trained again but restored from its final checkpoint there (SPEC §7:
    the pair shares phase 1), and the summary's phase 1 is that run's, with `shared_from`."""
    rd = rundir.RunDir(run_dir)
    primary = shd.is_primary()
    if resume and rd.config.is_file():  # before config.json is rewritten: a run of another simulator stays as it was
        rd.require_current_sim()
    mesh = shd.make_mesh(cfg, devices)  # validates the count and the divisibility rules before anything is written
    t_start = time.perf_counter()
    seed_keys = seed_keys_for(cfg)
    p1, p2 = rd.phase("phase1"), rd.phase("phase2")
    src_rd, src_cfg = (rd, cfg) if phase1_from is None else _phase1_source(cfg, phase1_from)
    p1_src = src_rd.phase("phase1")
    own = p2 if phase1_from is not None else p1  # the first checkpoints this run writes itself
    if resume:
        if checkpoint.latest_step(own.checkpoints) is None:
            raise checkpoint.CheckpointError(f"--resume: {own.checkpoints} holds no checkpoint")
    else:
        if primary:
            rd.path.mkdir(parents=True, exist_ok=True)
        if checkpoint.latest_step(own.checkpoints) is not None:
            raise checkpoint.CheckpointError(f"{rd.path} already holds a run; use --resume {rd.path} or another --out")
    if primary:
        runlog.write_json(rd.config, cfg.to_dict())
        runlog.write_json(rd.versions, versions())
    writer = runlog.tb_writer(rd.path) if tensorboard and primary else None
    kw = dict(max_chunks=max_chunks, eval_keys=seeds_eval_keys_for(cfg), t_start=t_start, deadline=deadline,
              opts={"writer": writer, "progress": progress, "progress_fn": progress_fn})

    trainer = make_train(cfg, mesh)
    carry = shd.place(mesh, trainer.init_seeds(seed_keys))
    in_phase2 = cfg.has_adaptation and checkpoint.latest_step(p2.checkpoints) is not None
    summary: dict[str, Any] = {"task": cfg.task, "method": cfg.method, "controller": cfg.controller,
                               "physics": cfg.physics, "sim_version": SIM_VERSION, "seeds": cfg.seeds,
                               "eval_episodes": cfg.eval_episodes, "mesh": shd.describe(mesh)}
    if resume or phase1_from is not None:  # onto the template's shardings: a checkpoint of any device count resumes
        carry = shd.place(mesh, _restore(p1_src.checkpoints, carry, src_cfg))
    if phase1_from is not None and not in_phase2:
        # the twin's phase-1 record; none of its time or steps is this run's
        summary["phase1"] = {**(src_rd.read_summary() or {}).get("phase1", {}), "interrupted": False,
                             "compile_s": 0.0, "train_s": 0.0, "shared_from": str(src_rd.path),
                             "env_steps_per_seed": cfg.num_chunks * cfg.iters_per_chunk * cfg.steps_per_iter,
                             "resumed_from_iteration": cfg.num_chunks * cfg.iters_per_chunk}
    elif not in_phase2:
        carry, summary["phase1"] = _drive(cfg, "phase1", trainer, carry, p1, cfg.num_chunks, **kw)
    interrupted = not in_phase2 and summary["phase1"]["interrupted"]
    if cfg.has_adaptation and not interrupted:
        adapter = make_adapt(cfg, mesh)
        phase1 = carry if jax.process_count() == 1 else shd.to_host(carry)  # phase 2's init is per process
        carry2 = shd.place(mesh, adapter.init_seeds(phase1, _phase2_keys(seed_keys)))
        if in_phase2:
            carry2 = shd.place(mesh, _restore(p2.checkpoints, carry2, cfg))
        carry2, summary["phase2"] = _drive(cfg, "phase2", adapter, carry2, p2, cfg.adapt_iters // cfg.iters_per_chunk,
                                           **kw)
        interrupted = summary["phase2"]["interrupted"]
        policies = deployment_policy(cfg, carry2)
    else:
        policies = pol.Policy(params=carry.learner.params)
    if writer is not None:
        writer.close()
    final = summary["phase2" if "phase2" in summary else "phase1"]
    deployed = "phase2" in summary or not cfg.has_adaptation  # a policy with ρ deploys only after phase 2
    if deployed and jax.process_count() > 1:
        policies = shd.to_host(policies)  # a collective: before process 0 writes alone
    if deployed and primary:
        meta = {"task": cfg.task, "method": cfg.method, "controller": cfg.controller, "physics": cfg.physics,
                "config": cfg.to_dict()}
        for i in range(cfg.seeds):
            pol.export_policy(rd.policy(i), index(policies, i), {**meta, "seed_index": i})
    per_seed = np.asarray(final["return_per_seed"])
    first_phase = "phase1" if "phase1" in summary else "phase2"
    summary.update({
        "normalized_return_mean": float(per_seed.mean()), "normalized_return_std": sample_std(per_seed),
        "normalized_return_per_seed": per_seed.tolist(), "deployed": deployed,
        # phase 1's protagonist steps (from its last checkpoint when an earlier process finished phase 1)
        "env_steps_per_seed": summary["phase1"]["env_steps_per_seed"] if "phase1" in summary
        else checkpoint.latest_step(p1_src.checkpoints) * cfg.steps_per_iter,
        "adapt_env_steps_per_seed": summary["phase2"]["env_steps_per_seed"] if "phase2" in summary else 0,
        "wall_s": time.perf_counter() - t_start,
        "compile_s": sum(summary[p]["compile_s"] for p in ("phase1", "phase2") if p in summary),
        "train_s": sum(summary[p]["train_s"] for p in ("phase1", "phase2") if p in summary),
        "interrupted": interrupted,
        # where this process began: phase 1's iteration, or phase 2's when an earlier process finished phase 1
        "resumed_in_phase": first_phase, "resumed_from_iteration": summary[first_phase]["resumed_from_iteration"],
    })
    done = sum(summary[p]["env_steps_per_seed"] - summary[p]["resumed_from_iteration"] * cfg.steps_per_iter
               for p in ("phase1", "phase2") if p in summary)
    summary["env_steps_per_s"] = done * cfg.seeds / max(summary["train_s"], 1e-9)
    if primary:
        runlog.write_json(rd.summary, summary)
    return summary


# --- CLI ------------------------------------------------------------------------------------------------------
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m reforma_jax.train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("task", help=f"one of: {', '.join(tasks.TASKS)}")
    p.add_argument("--method", default=None,
                   help=f"{', '.join(methods.names())} (default {methods.DEFAULT}), or one that an --import module "
                        "registers")
    p.add_argument("--import", dest="imports", action="append", default=[], metavar="MODULE",
                   help=methods.IMPORT_HELP + " with --method")
    p.add_argument("--herd-size", type=int, default=None, help="m adversaries (rarl 1, rolah/reforma 10)")
    p.add_argument("--worst-k", default=None, help="k worst adversaries that attack: an integer or e.g. 30%%")
    p.add_argument("--alpha", type=float, default=None, help="NR-MDP adversary strength α in [0, 1]")
    p.add_argument("--seeds", type=int, default=None, help="independent runs, vmapped in one program")
    p.add_argument("--seed", type=int, default=None, help="base PRNG seed")
    p.add_argument("--steps", type=float, default=None, help="env steps per seed, e.g. 3e7 (REFORMA: phase 1)")
    p.add_argument("--adapt-steps", type=float, default=None, help="REFORMA phase 2 (ρ) env steps per seed")
    p.add_argument("--num-envs", type=int, default=None, help="envs per seed")
    p.add_argument("--controller", default=None, help="parity (default, the paper's environment) or cascade")
    p.add_argument("--physics", default=None, choices=PHYSICS,
                   help="rigid (default): the drone's free body in closed form; mjx: mjx.step, the reference")
    p.add_argument("--preset", default="auto", help=f"auto (cpu on a CPU, gpu on a GPU, as in reproduce and evaluate), "
                                                     f"{', '.join(PRESETS)}")
    p.add_argument("--out", default=None, help="run directory (default runs/<task>-<method>-<time>)")
    p.add_argument("--resume", default=None, metavar="RUN_DIR", help="continue the run saved in RUN_DIR")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, e.g. --set lr=1e-3 --set unroll=16 --set task.ctrl_hz=30")
    p.add_argument("--devices", type=int, default=None,
                   help="local devices (GPUs) of each process to shard the env batch over (default: all); may "
                        "differ on --resume")
    p.add_argument("--distributed", action="store_true",
                   help="several processes (hosts): call jax.distributed.initialize() first, which detects SLURM, "
                        "Open MPI, ... (docs/several-hosts.md)")
    p.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="with --distributed: process 0's address (else detected, or $JAX_COORDINATOR_ADDRESS)")
    p.add_argument("--num-processes", type=int, default=None, help="with --distributed: the number of processes")
    p.add_argument("--process-id", type=int, default=None, help="with --distributed: this process's index")
    p.add_argument("--tensorboard", action="store_true", help="also write TensorBoard scalars (tensorboardX)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-cache", action="store_true",
                   help="no persistent compilation cache (default: on, in $REFORMA_JAX_XLA_CACHE or "
                        "~/.cache/reforma_jax/xla, with the traced programs: a repeated run neither traces nor "
                        "compiles)")
    return p


def launch_error(coordinator_address: str | None, num_processes: int | None, process_id: int | None) -> str | None:
    """What is wrong with `--coordinator`, `--num-processes`, `--process-id` (None: nothing)."""
    if coordinator_address is not None:
        host, _, port = coordinator_address.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            return f"--coordinator must be HOST:PORT (port 1-65535), got {coordinator_address!r}"
    if num_processes is not None and num_processes < 1:
        return f"--num-processes must be >= 1, got {num_processes}"
    if process_id is not None and (process_id < 0 or (num_processes is not None and process_id >= num_processes)):
        return f"--process-id must be in 0 .. num-processes - 1, got {process_id} (num-processes {num_processes})"
    return None


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        methods.import_modules(args.imports)  # before the config is built (or a resumed one read): its methods
    except ValueError as e:
        parser.error(str(e))
    launch = {"coordinator_address": args.coordinator, "num_processes": args.num_processes,
              "process_id": args.process_id}
    if any(v is not None for v in launch.values()) and not args.distributed:
        parser.error("--coordinator, --num-processes and --process-id go with --distributed")
    if (why := launch_error(**launch)) is not None:
        parser.error(why)
    if args.distributed:  # what is not given is detected (SLURM, Open MPI, ...; $JAX_COORDINATOR_ADDRESS)
        jax.distributed.initialize(**{k: v for k, v in launch.items() if v is not None})
    given = {"method": args.method, "seeds": args.seeds, "seed": args.seed, "num_envs": args.num_envs,
             "controller": args.controller, "physics": args.physics, "herd_size": args.herd_size,
             "worst_k": args.worst_k, "alpha": args.alpha}
    overrides: dict[str, Any] = {k: v for k, v in given.items() if v is not None}
    for flag, key, val in (("--steps", "total_steps", args.steps), ("--adapt-steps", "adapt_steps", args.adapt_steps)):
        if val is not None:
            if not (math.isfinite(val) and val >= 1 and val == int(val)):
                parser.error(f"{flag} must be a positive whole number, got {val:g}")
            overrides[key] = int(val)
    for item in args.set:
        if "=" not in item:
            parser.error(f"--set expects KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        overrides[k.strip()] = parse_value(v.strip())
    overrides["task"] = args.task
    try:
        if args.resume:
            run_dir = Path(args.resume)
            try:
                rundir.RunDir(run_dir).require_current_sim()
                saved = rundir.RunDir(run_dir).read_config().to_dict()
            except checkpoint.CheckpointError as e:  # not a run directory, a damaged config, another simulator
                parser.error(f"--resume: {e}")
            extra = set(overrides) - {"task", "total_steps", "adapt_steps"}
            if extra or saved["task"] != args.task:
                parser.error(f"--resume continues the saved config; only --steps and --adapt-steps may change (got "
                             f"{sorted(extra)}"
                             f"{', task ' + args.task if saved['task'] != args.task else ''})")
            saved.update({k: v for k, v in overrides.items() if k in ("total_steps", "adapt_steps")})
            cfg = TrainConfig.from_dict(saved)
        else:
            preset = resolve_preset(args.preset)
            env_shards = shd.mesh_shape(int(overrides.get("seeds", 1)), shd.global_devices(args.devices))[1]
            cfg = build_config(preset, {"method": methods.DEFAULT, **overrides}, env_shards=env_shards)
            run_dir = Path(args.out or f"runs/{cfg.task}-{cfg.method}-{time.strftime('%Y%m%d-%H%M%S')}")
    except (ValueError, TypeError) as e:
        parser.error(str(e))
    try:
        mesh = shd.make_mesh(cfg, args.devices)
    except ValueError as e:
        parser.error(str(e))
    if not args.no_cache:
        xla_cache.enable()
    procs = f" in {jax.process_count()} processes" if jax.process_count() > 1 else ""
    say = functools.partial(print, flush=True) if shd.is_primary() else lambda *a, **k: None
    say(f"reforma_jax: {cfg.task} / {cfg.method} / {cfg.controller} / {cfg.physics}: {cfg.seeds} seed(s) x "
          f"{cfg.num_envs} envs, "
          f"{cfg.num_chunks * cfg.iters_per_chunk * cfg.steps_per_iter:,} env steps/seed"
          + (f" + {cfg.adapt_iters * cfg.steps_per_iter:,} in phase 2 (ρ)" if cfg.has_adaptation else "") + " on "
          f"{mesh.devices.size} x {mesh.devices.flat[0].device_kind}{procs} (seed shards x env shards "
          f"{mesh.shape[shd.SEEDS]} x {mesh.shape[shd.ENVS]}) -> {run_dir}")
    try:
        s = run(cfg, run_dir, resume=bool(args.resume), progress=not args.no_progress, tensorboard=args.tensorboard,
                devices=args.devices)
    except checkpoint.CheckpointError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    status = "interrupted, checkpoint saved; resume with --resume " + str(run_dir) if s["interrupted"] else "done"
    spread = f" ± {s['normalized_return_std']:.3f} (sample std)" if cfg.seeds > 1 else ""
    say(f"{cfg.task}/{cfg.method}: normalized return {s['normalized_return_mean']:.3f}{spread} "
          f"({cfg.seeds} seed(s), {cfg.eval_episodes} deterministic episodes); "
          f"wall {s['wall_s']:.1f} s (compile {s['compile_s']:.1f} s), {s['env_steps_per_s']:.3g} env steps/s; "
          f"{status}")
    return 130 if s["interrupted"] else 0


if __name__ == "__main__":
    sys.exit(main())
