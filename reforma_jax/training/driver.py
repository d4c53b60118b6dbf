"""The host side of training: compile a phase's programs once, run its chunks, and around them log, evaluate,
checkpoint and plot (one device→host transfer per chunk); `run` decides which phases a call trains and from which
checkpoints, then trains them in order and writes the run's policies and summary.

Seed i of a `--seeds N` run is a run with `--seed i`: its PRNG key and its evaluation episodes come from that seed
alone (`seed_keys_for`, `eval_keys_for`).
"""

from __future__ import annotations

import concurrent.futures
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from reforma_jax import callbacks as cb
from reforma_jax import checkpoint, methods, prng, rundir, runlog, xla_cache
from reforma_jax import policy as pol
from reforma_jax import sharding as shd
from reforma_jax.config import TrainConfig
from reforma_jax.runlog import versions
from reforma_jax.sim.quadrotor import SIM_VERSION
from reforma_jax.stats import sample_std
from reforma_jax.training.phase1 import Trainer, make_train
from reforma_jax.training.phase2 import deployment_policy, make_adapt
from reforma_jax.treeutil import index


def seed_keys_for(cfg: TrainConfig) -> jax.Array:
    """Seed i of a run uses PRNGKey(cfg.seed + i): a vmapped run's seed i equals a single run with --seed i (its
    evaluation episodes too: `eval_keys_for`; the same up to float32 summation order, which vmapping batches
    differently)."""
    return jax.vmap(jax.random.PRNGKey)(jnp.arange(cfg.seeds) + cfg.seed)


def _mean(x: np.ndarray) -> float:
    x = np.asarray(x, np.float64)
    return float(np.nanmean(x)) if np.isfinite(x).any() else float("nan")


_BACKGROUND = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="compile")


def compile_phase(program: Trainer, carry: Any, eval_keys: jax.Array | None = None) -> tuple[Any, Any, float]:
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
        compile_phase(trainer, carry, eval_keys)
    if cfg.has_adaptation:
        adapter = make_adapt(cfg, mesh)
        compile_phase(adapter, shd.place(mesh, adapter.init_seeds(carry, _phase2_keys(seed_keys))), eval_keys)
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
    compiled, eval_all, compile_s = compile_phase(program, carry, eval_keys)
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


@dataclass(frozen=True)
class Start:
    """Where a call of `run` begins, decided before anything trains: the run whose phase-1 checkpoints it restores
    (itself, or its phase-1 twin with `phase1_from`) and that run's config, whether phase 1 is restored (a resume,
    or the twin's), whether it is the twin's, and whether phase 2 continues from its own checkpoints."""

    rd: rundir.RunDir
    src: rundir.RunDir
    src_cfg: TrainConfig
    restore_phase1: bool
    shared_phase1: bool
    in_phase2: bool


def _start(cfg: TrainConfig, rd: rundir.RunDir, resume: bool, phase1_from: str | Path | None) -> Start:
    """Check that the run can start or continue as asked (a clear error before anything is written), then write its
    config and versions."""
    primary = shd.is_primary()
    src, src_cfg = (rd, cfg) if phase1_from is None else _phase1_source(cfg, phase1_from)
    own = rd.phase("phase2" if phase1_from is not None else "phase1")  # the first checkpoints this run writes itself
    if resume and checkpoint.latest_step(own.checkpoints) is None:
        raise checkpoint.CheckpointError(f"--resume: {own.checkpoints} holds no checkpoint")
    if not resume:
        if primary:
            rd.path.mkdir(parents=True, exist_ok=True)
        if checkpoint.latest_step(own.checkpoints) is not None:
            raise checkpoint.CheckpointError(f"{rd.path} already holds a run; use --resume {rd.path} or another --out")
    if primary:
        runlog.write_json(rd.config, cfg.to_dict())
        runlog.write_json(rd.versions, versions())
    in_phase2 = cfg.has_adaptation and checkpoint.latest_step(rd.phase("phase2").checkpoints) is not None
    return Start(rd=rd, src=src, src_cfg=src_cfg, restore_phase1=resume or phase1_from is not None,
                 shared_phase1=phase1_from is not None, in_phase2=in_phase2)


def _phase1(cfg: TrainConfig, start: Start, mesh: Any, seed_keys: jax.Array, phases: dict[str, Any],
            kw: dict[str, Any]) -> Any:
    """Phase 1's carry at its end (restored, trained, or the twin's), its record added to `phases` where this call
    has one (not when phase 2 continues from its own checkpoints)."""
    trainer = make_train(cfg, mesh)
    carry = shd.place(mesh, trainer.init_seeds(seed_keys))
    if start.restore_phase1:  # onto the template's shardings: a checkpoint of any device count resumes
        carry = shd.place(mesh, _restore(start.src.phase("phase1").checkpoints, carry, start.src_cfg))
    if start.in_phase2:
        return carry
    if start.shared_phase1:
        final = cfg.num_chunks * cfg.iters_per_chunk  # the twin's record; none of its time or steps is this run's
        phases["phase1"] = {**(start.src.read_summary() or {}).get("phase1", {}), "interrupted": False,
                            "compile_s": 0.0, "train_s": 0.0, "shared_from": str(start.src.path),
                            "env_steps_per_seed": final * cfg.steps_per_iter, "resumed_from_iteration": final}
        return carry
    carry, phases["phase1"] = _drive(cfg, "phase1", trainer, carry, start.rd.phase("phase1"), cfg.num_chunks, **kw)
    return carry


def _phase2(cfg: TrainConfig, start: Start, mesh: Any, phase1: Any, seed_keys: jax.Array, phases: dict[str, Any],
            kw: dict[str, Any]) -> Any:
    """Phase 2 from phase 1's final carry (continued from its own checkpoints where it has them); its record is
    added to `phases`. → its final carry."""
    adapter = make_adapt(cfg, mesh)
    phase1 = phase1 if jax.process_count() == 1 else shd.to_host(phase1)  # phase 2's init is per process
    carry = shd.place(mesh, adapter.init_seeds(phase1, _phase2_keys(seed_keys)))
    p2 = start.rd.phase("phase2")
    if start.in_phase2:
        carry = shd.place(mesh, _restore(p2.checkpoints, carry, cfg))
    carry, phases["phase2"] = _drive(cfg, "phase2", adapter, carry, p2, cfg.adapt_iters // cfg.iters_per_chunk, **kw)
    return carry


def _export(cfg: TrainConfig, rd: rundir.RunDir, policies: pol.Policy) -> None:
    """Each seed's deployable policy, exported by process 0 (gathered from every process first)."""
    if jax.process_count() > 1:
        policies = shd.to_host(policies)  # a collective: before process 0 writes alone
    if shd.is_primary():
        meta = {"task": cfg.task, "method": cfg.method, "controller": cfg.controller, "physics": cfg.physics,
                "config": cfg.to_dict()}
        for i in range(cfg.seeds):
            pol.export_policy(rd.policy(i), index(policies, i), {**meta, "seed_index": i})


def _summary(cfg: TrainConfig, start: Start, mesh: Any, phases: dict[str, Any], deployed: bool, interrupted: bool,
             t_start: float) -> dict[str, Any]:
    """The run's summary: its phases' records (of this call) and the totals over them."""
    final = phases["phase2" if "phase2" in phases else "phase1"]
    per_seed = np.asarray(final["return_per_seed"])
    first = "phase1" if "phase1" in phases else "phase2"
    s: dict[str, Any] = {"task": cfg.task, "method": cfg.method, "controller": cfg.controller, "physics": cfg.physics,
                         "sim_version": SIM_VERSION, "seeds": cfg.seeds, "eval_episodes": cfg.eval_episodes,
                         "mesh": shd.describe(mesh), **phases}
    s.update({
        "normalized_return_mean": float(per_seed.mean()), "normalized_return_std": sample_std(per_seed),
        "normalized_return_per_seed": per_seed.tolist(), "deployed": deployed,
        # phase 1's protagonist steps (from its last checkpoint when an earlier process finished phase 1)
        "env_steps_per_seed": phases["phase1"]["env_steps_per_seed"] if "phase1" in phases
        else checkpoint.latest_step(start.src.phase("phase1").checkpoints) * cfg.steps_per_iter,
        "adapt_env_steps_per_seed": phases["phase2"]["env_steps_per_seed"] if "phase2" in phases else 0,
        "wall_s": time.perf_counter() - t_start,
        "compile_s": sum(p["compile_s"] for p in phases.values()),
        "train_s": sum(p["train_s"] for p in phases.values()),
        "interrupted": interrupted,
        # where this process began: phase 1's iteration, or phase 2's when an earlier process finished phase 1
        "resumed_in_phase": first, "resumed_from_iteration": phases[first]["resumed_from_iteration"],
    })
    done = sum(p["env_steps_per_seed"] - p["resumed_from_iteration"] * cfg.steps_per_iter for p in phases.values())
    s["env_steps_per_s"] = done * cfg.seeds / max(s["train_s"], 1e-9)
    return s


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
    if resume and rd.config.is_file():  # before config.json is rewritten: a run of another simulator stays as it was
        rd.require_current_sim()
    mesh = shd.make_mesh(cfg, devices)  # validates the count and the divisibility rules before anything is written
    t_start = time.perf_counter()
    start = _start(cfg, rd, resume, phase1_from)
    writer = runlog.tb_writer(rd.path) if tensorboard and shd.is_primary() else None
    kw = dict(max_chunks=max_chunks, eval_keys=seeds_eval_keys_for(cfg), t_start=t_start, deadline=deadline,
              opts={"writer": writer, "progress": progress, "progress_fn": progress_fn})
    seed_keys, phases = seed_keys_for(cfg), {}
    carry = _phase1(cfg, start, mesh, seed_keys, phases, kw)
    interrupted = "phase1" in phases and phases["phase1"]["interrupted"]
    policies = pol.Policy(params=carry.learner.params)
    if cfg.has_adaptation and not interrupted:
        carry2 = _phase2(cfg, start, mesh, carry, seed_keys, phases, kw)
        interrupted, policies = phases["phase2"]["interrupted"], deployment_policy(cfg, carry2)
    if writer is not None:
        writer.close()
    deployed = "phase2" in phases or not cfg.has_adaptation  # a policy with ρ deploys only after phase 2
    if deployed:
        _export(cfg, rd, policies)
    summary = _summary(cfg, start, mesh, phases, deployed, interrupted, t_start)
    if shd.is_primary():
        runlog.write_json(rd.summary, summary)
    return summary
