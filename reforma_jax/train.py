"""Training: `make_train(cfg)` builds pure, compiled programs; `run` drives them; `python -m reforma_jax.train`.

One compiled chunk = `lax.scan` over `iters_per_chunk` PPO iterations (rollout → GAE → epochs × minibatches),
vmapped over seeds, with the carry donated. The host loop around it only logs, evaluates and checkpoints.

    python -m reforma_jax.train hover                     # preset by backend (GPU: thousands of envs)
    python -m reforma_jax.train gate --seeds 10 --steps 2e7 --controller cascade
    python -m reforma_jax.train hover --resume runs/hover-ppo-20261213-150000
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import platform
import signal
import sys
import time
import warnings
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from reforma_jax import checkpoint, tasks
from reforma_jax.config import PRESETS, TrainConfig, auto_preset, build_config, parse_value
from reforma_jax.policy import export_policy
from reforma_jax.rl import herd, networks, ppo, rollout
from reforma_jax.sim.params import PRIV_DIM


@flax.struct.dataclass
class TrainCarry:
    """Everything one seed's training needs to continue: the whole run state that checkpoints hold."""

    learner: ppo.TrainState  # the protagonist
    env_state: tasks.EnvState
    key: jax.Array
    iteration: jax.Array
    herd: ppo.TrainState | None = None  # m adversaries stacked on a leading axis (rarl: m = 1)
    worst: jax.Array | None = None  # [k] indices of the adversaries that attack now
    scores: jax.Array | None = None  # [m] protagonist return against each adversary at the last scoring


@dataclass(frozen=True)
class Trainer:
    """Functions of one seed: init(key) → carry (eager), init_seeds(keys) → stacked carries, and the pure, jittable
    chunk(carry) → (carry, metrics [iters_per_chunk]) and evaluate(params, keys) → normalized returns [N] (vmap
    them over seeds)."""

    cfg: TrainConfig
    env: tasks.Env
    init: Any
    init_seeds: Any
    chunk: Any
    evaluate: Any


def make_train(cfg: TrainConfig) -> Trainer:
    env = tasks.Env(cfg.task_config())
    k = cfg.worst_k

    reset_batch = jax.jit(jax.vmap(env.reset))

    def init(key: jax.Array) -> TrainCarry:
        """One seed's fresh carry. Eager (not jitted; networks are initialized one by one, see herd.init_herd)."""
        k_net, k_env, k_herd, key = jax.random.split(key, 4)
        learner = ppo.init_train_state(k_net, tasks.OBS_DIM, PRIV_DIM, tasks.ACT_DIM, cfg.ppo)
        env_state = reset_batch(jax.random.split(k_env, cfg.num_envs))
        carry = TrainCarry(learner=learner, env_state=env_state, key=key, iteration=jnp.int32(0))
        if cfg.has_herd:
            adversaries = herd.init_herd(k_herd, cfg.herd_size, tasks.STATE_DIM, PRIV_DIM, tasks.ACT_DIM, cfg.ppo)
            carry = carry.replace(herd=adversaries, worst=jnp.arange(k, dtype=jnp.int32),
                                  scores=jnp.zeros(cfg.herd_size, jnp.float32))
        return carry

    def init_seeds(keys: jax.Array) -> TrainCarry:
        """The carries of several seeds stacked on a leading axis (what the vmapped chunk takes)."""
        return herd.stack([init(kk) for kk in keys])

    def iteration(carry: TrainCarry, _) -> tuple[TrainCarry, dict[str, jax.Array]]:
        key, k_roll, k_upd, k_adv = jax.random.split(carry.key, 4)
        attackers = herd.gather(carry.herd, carry.worst) if cfg.has_herd else None
        env_state, tr, tr_adv, stats = rollout.collect(env, carry.learner.params, carry.env_state, k_roll,
                                                       cfg.unroll, None if attackers is None else attackers.params)
        # Protagonist: one PPO update on the pooled data of the k attacked groups (gradient of eq. 3's mean).
        learner, m = ppo.update(carry.learner, tr, k_upd, cfg.ppo)
        n_done = jnp.sum(stats["done"])
        m["return"] = jnp.where(n_done > 0, jnp.sum(stats["return"] * stats["done"]) / jnp.maximum(n_done, 1),
                                jnp.nan)
        m["episodes"] = n_done.astype(jnp.float32)
        m["fail_rate"] = jnp.sum(stats["terminated"]) / jnp.maximum(n_done, 1)
        m["reward"] = jnp.mean(tr.reward)
        carry = carry.replace(learner=learner, env_state=env_state, key=key, iteration=carry.iteration + 1)
        if cfg.has_herd:  # each attacking adversary takes its own PPO update on its own group's data (reward −r)
            attackers, m_adv = jax.vmap(ppo.update, in_axes=(0, 0, 0, None))(
                attackers, tr_adv, jax.random.split(k_adv, k), cfg.ppo)
            carry = carry.replace(herd=herd.scatter(carry.herd, carry.worst, attackers))
            m.update({f"adv_{n}": jnp.mean(m_adv[n]) for n in ("policy_loss", "value_loss", "entropy", "approx_kl")})
        return carry, m

    def score(carry: TrainCarry) -> TrainCarry:
        """Re-score all m adversaries on the same deterministic episodes; re-select the worst k."""
        key, k_eps = jax.random.split(carry.key)
        keys = jax.random.split(k_eps, cfg.score_episodes)  # common random numbers for every adversary
        act = functools.partial(networks.deterministic_action, carry.learner.params)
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

    def evaluate(params: networks.ACParams, keys: jax.Array) -> jax.Array:
        return rollout.episode_returns(env, functools.partial(networks.deterministic_action, params), keys)

    return Trainer(cfg=cfg, env=env, init=init, init_seeds=init_seeds, chunk=chunk, evaluate=evaluate)


def seed_keys_for(cfg: TrainConfig) -> jax.Array:
    """Seed i of a run uses PRNGKey(cfg.seed + i): a vmapped run's seed i equals a single run with --seed i."""
    return jax.vmap(jax.random.PRNGKey)(jnp.arange(cfg.seeds) + cfg.seed)


def versions() -> dict[str, Any]:
    out: dict[str, Any] = {"python": platform.python_version()}
    for pkg in ("jax", "jaxlib", "mujoco", "mujoco-mjx", "brax", "flax", "optax", "orbax-checkpoint", "numpy"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    out["backend"] = jax.default_backend()
    out["devices"] = [d.device_kind for d in jax.devices()]
    return out


class _Interrupt:
    """First Ctrl-C: finish the running chunk, checkpoint, exit. Second: abort at once."""

    def __init__(self):
        self.requested = False

    def __enter__(self):
        self._old = signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.requested:
            signal.signal(signal.SIGINT, self._old)
            raise KeyboardInterrupt
        self.requested = True
        print("\nCtrl-C: finishing the current chunk, then saving a checkpoint (Ctrl-C again to abort).",
              file=sys.stderr, flush=True)

    def __exit__(self, *exc):
        signal.signal(signal.SIGINT, self._old)


def _mean(x: np.ndarray) -> float:
    x = np.asarray(x, np.float64)
    return float(np.nanmean(x)) if np.isfinite(x).any() else float("nan")


def _seed_slice(tree: Any, i: int) -> Any:
    return jax.tree.map(lambda x: x[i], tree)


def run(cfg: TrainConfig, run_dir: str | Path, *, resume: bool = False, progress: bool = True,
        tensorboard: bool = False, max_chunks: int | None = None) -> dict[str, Any]:
    """Train (or continue) the run in `run_dir`; returns the summary. `max_chunks` stops early (for tests:
    an interrupted run), checkpointing as a Ctrl-C would."""
    run_dir = Path(run_dir)
    ckpt_dir = run_dir / "checkpoints"
    t_start = time.perf_counter()
    trainer = make_train(cfg)
    seed_keys = seed_keys_for(cfg)
    chunk_all = jax.jit(jax.vmap(trainer.chunk), donate_argnums=0)
    eval_keys = jax.random.split(jax.random.PRNGKey(cfg.seed + 1_000_003), cfg.eval_episodes)
    eval_all = jax.jit(jax.vmap(trainer.evaluate, in_axes=(0, None)))

    carry = trainer.init_seeds(seed_keys)
    if resume:
        saved = checkpoint.latest_step(ckpt_dir)
        if saved is None:
            raise checkpoint.CheckpointError(f"--resume: {ckpt_dir} holds no checkpoint")
        expected = {k: v for k, v in cfg.to_dict().items() if k not in ("total_steps", "eval_every",
                                                                         "checkpoint_every")}
        carry, _, _ = checkpoint.restore(ckpt_dir, carry, expected_config=expected)
    else:
        run_dir.mkdir(parents=True, exist_ok=True)
        if checkpoint.latest_step(ckpt_dir) is not None:
            raise checkpoint.CheckpointError(f"{run_dir} already holds a run; use --resume {run_dir} or another --out")
    (run_dir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
    (run_dir / "versions.json").write_text(json.dumps(versions(), indent=2))

    done_iters = int(np.asarray(carry.iteration)[0])
    start_chunk = done_iters // cfg.iters_per_chunk
    metrics_path = run_dir / "metrics.jsonl"
    rows = [json.loads(r) for r in metrics_path.read_text().splitlines()] if metrics_path.exists() else []
    rows = [r for r in rows if r.get("iteration", 0) <= done_iters]  # drop rows past the checkpoint
    metrics_path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    writer = _tb_writer(run_dir) if tensorboard else None

    t0 = time.perf_counter()
    compiled = chunk_all.lower(carry).compile()
    compile_s = time.perf_counter() - t0
    steps_per_chunk = cfg.steps_per_iter * cfg.iters_per_chunk
    bar = _progress(progress, cfg.num_chunks * steps_per_chunk, start_chunk * steps_per_chunk)
    evals: list[dict[str, Any]] = []
    interrupted = False
    train_s = 0.0
    last_chunk = start_chunk
    with _Interrupt() as intr, metrics_path.open("a") as log:
        for c in range(start_chunk, cfg.num_chunks):
            t0 = time.perf_counter()
            carry, m = compiled(carry)
            m = jax.device_get(m)  # the one host round-trip of a chunk
            dt = time.perf_counter() - t0
            train_s += dt
            last_chunk = c + 1
            for i in range(cfg.iters_per_chunk):
                it = c * cfg.iters_per_chunk + i + 1
                row = {"iteration": it, "env_steps": it * cfg.steps_per_iter,
                       "wall_s": round(time.perf_counter() - t_start, 3)}
                row.update({k: _mean(v[:, i]) for k, v in m.items() if v.ndim == 2})
                row["return_per_seed"] = [float(x) for x in m["return"][:, i]]
                if cfg.has_herd and it % cfg.score_every == 0:  # per seed: every adversary's score, the worst k
                    row["adv_scores"] = np.asarray(m["adv_scores"][:, i]).round(4).tolist()
                    row["worst"] = np.asarray(m["worst"][:, i]).tolist()
                log.write(json.dumps(row) + "\n")
                rows.append(row)
                if writer is not None:
                    for k, v in row.items():
                        if isinstance(v, float):
                            writer.add_scalar(k, v, row["env_steps"])
            log.flush()
            sps = steps_per_chunk * cfg.seeds / dt
            post = {"return": f"{rows[-1]['return']:.3f}", "SPS": f"{sps:.3g}"}
            if cfg.eval_every and (c + 1) % cfg.eval_every == 0 and c + 1 < cfg.num_chunks:
                ev = np.asarray(eval_all(carry.learner.params, eval_keys))
                evals.append({"env_steps": (c + 1) * steps_per_chunk, "wall_s": time.perf_counter() - t_start,
                              "train_s": train_s + compile_s, "return_per_seed": ev.mean(1).tolist()})
                post["eval"] = f"{ev.mean():.3f}"
            bar.update(steps_per_chunk)
            bar.set_postfix(post)
            stop = intr.requested or (max_chunks is not None and c + 1 - start_chunk >= max_chunks)
            if stop or (c + 1) % cfg.checkpoint_every == 0 or c + 1 == cfg.num_chunks:
                checkpoint.save(ckpt_dir, (c + 1) * cfg.iters_per_chunk, carry, cfg.to_dict())
            if stop:
                interrupted = True
                break
    bar.close()
    if writer is not None:
        writer.close()

    ev = np.asarray(eval_all(carry.learner.params, eval_keys))  # [seeds, episodes]
    per_seed = ev.mean(axis=1)
    evals.append({"env_steps": last_chunk * steps_per_chunk, "wall_s": time.perf_counter() - t_start,
                  "train_s": train_s + compile_s, "return_per_seed": per_seed.tolist()})
    (run_dir / "evals.json").write_text(json.dumps(evals, indent=2))
    meta = {"task": cfg.task, "method": cfg.method, "controller": cfg.controller, "config": cfg.to_dict()}
    for i in range(cfg.seeds):
        export_policy(run_dir / f"policy_seed{i}", _seed_slice(carry.learner.params, i), {**meta, "seed_index": i})
    _plot(run_dir, rows, evals, cfg)
    summary = {
        "task": cfg.task, "method": cfg.method, "controller": cfg.controller, "seeds": cfg.seeds,
        "env_steps_per_seed": last_chunk * steps_per_chunk, "normalized_return_mean": float(per_seed.mean()),
        "normalized_return_std": float(per_seed.std()), "normalized_return_per_seed": per_seed.tolist(),
        "eval_episodes": cfg.eval_episodes, "wall_s": time.perf_counter() - t_start, "compile_s": compile_s,
        "train_s": train_s, "env_steps_per_s": (last_chunk - start_chunk) * steps_per_chunk * cfg.seeds
        / max(train_s, 1e-9), "interrupted": interrupted, "resumed_from_iteration": done_iters,
    }
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _progress(enabled: bool, total: int, initial: int):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="step", unit_scale=True, disable=not enabled,
                dynamic_ncols=True, desc="env steps/seed")


def _tb_writer(run_dir: Path):
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        raise SystemExit("--tensorboard needs tensorboardX: pip install 'reforma_jax[tensorboard]'") from None
    return SummaryWriter(str(run_dir / "tb"))


def _plot(run_dir: Path, rows: list[dict], evals: list[dict], cfg: TrainConfig) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    if rows:
        x = np.array([r["env_steps"] for r in rows])
        y = np.array([r["return_per_seed"] for r in rows], dtype=float)
        for s in range(y.shape[1]):
            ax.plot(x, y[:, s], lw=0.6, alpha=0.4, color="C0")
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # iterations in which no episode ended
            mean = np.nanmean(y, axis=1)
        ax.plot(x, mean, color="C0", label="training episodes (stochastic)")
    if evals:
        ax.plot([e["env_steps"] for e in evals], [np.mean(e["return_per_seed"]) for e in evals], "o-", color="C1",
                label="evaluation (deterministic)")
    ax.set_xlabel("env steps per seed")
    ax.set_ylabel("normalized return")
    ax.set_title(f"{cfg.task} / {cfg.method} / {cfg.controller}, {cfg.seeds} seed(s)")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(run_dir / "learning_curve.png", dpi=120)
    plt.close(fig)


# --- CLI ------------------------------------------------------------------------------------------------------
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m reforma_jax.train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("task", help=f"one of: {', '.join(tasks.TASKS)}")
    p.add_argument("--method", default=None, help="ppo (default), rarl, rolah (reforma, reforma-n: not yet)")
    p.add_argument("--herd-size", type=int, default=None, help="m adversaries (rarl 1, rolah 10)")
    p.add_argument("--worst-k", default=None, help="k worst adversaries that attack: an integer or e.g. 30%%")
    p.add_argument("--alpha", type=float, default=None, help="NR-MDP adversary strength α in [0, 1]")
    p.add_argument("--seeds", type=int, default=None, help="independent runs, vmapped in one program")
    p.add_argument("--seed", type=int, default=None, help="base PRNG seed")
    p.add_argument("--steps", type=float, default=None, help="env steps per seed, e.g. 3e7")
    p.add_argument("--num-envs", type=int, default=None, help="envs per seed")
    p.add_argument("--controller", default=None, help="parity (default, the paper's environment) or cascade")
    p.add_argument("--preset", default="auto", help=f"auto (by backend), {', '.join(PRESETS)}")
    p.add_argument("--out", default=None, help="run directory (default runs/<task>-<method>-<time>)")
    p.add_argument("--resume", default=None, metavar="RUN_DIR", help="continue the run saved in RUN_DIR")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, e.g. --set lr=1e-3 --set unroll=16 --set task.ctrl_hz=30")
    p.add_argument("--tensorboard", action="store_true", help="also write TensorBoard scalars (tensorboardX)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    given = {"method": args.method, "seeds": args.seeds, "seed": args.seed, "num_envs": args.num_envs,
             "controller": args.controller, "herd_size": args.herd_size, "worst_k": args.worst_k,
             "alpha": args.alpha}
    overrides: dict[str, Any] = {k: v for k, v in given.items() if v is not None}
    if args.steps is not None:
        if not (math.isfinite(args.steps) and args.steps >= 1 and args.steps == int(args.steps)):
            parser.error(f"--steps must be a positive whole number, got {args.steps:g}")
        overrides["total_steps"] = int(args.steps)
    for item in args.set:
        if "=" not in item:
            parser.error(f"--set expects KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        overrides[k.strip()] = parse_value(v.strip())
    overrides["task"] = args.task
    try:
        if args.resume:
            run_dir = Path(args.resume)
            cfg_path = run_dir / "config.json"
            if not cfg_path.is_file():
                parser.error(f"--resume: {run_dir} is not a run directory (no config.json)")
            saved = json.loads(cfg_path.read_text())
            extra = set(overrides) - {"task", "total_steps"}
            if extra or saved["task"] != args.task:
                parser.error(f"--resume continues the saved config; only --steps may change (got {sorted(extra)}"
                             f"{', task ' + args.task if saved['task'] != args.task else ''})")
            saved.update({k: v for k, v in overrides.items() if k == "total_steps"})
            cfg = TrainConfig.from_dict(saved)
        else:
            preset = auto_preset() if args.preset == "auto" else args.preset
            cfg = build_config(preset, overrides)
            run_dir = Path(args.out or f"runs/{cfg.task}-{cfg.method}-{time.strftime('%Y%m%d-%H%M%S')}")
    except (ValueError, TypeError) as e:
        parser.error(str(e))
    print(f"reforma_jax: {cfg.task} / {cfg.method} / {cfg.controller}: {cfg.seeds} seed(s) x {cfg.num_envs} envs, "
          f"{cfg.num_chunks * cfg.iters_per_chunk * cfg.steps_per_iter:,} env steps/seed on "
          f"{jax.devices()[0].device_kind} -> {run_dir}", flush=True)
    try:
        s = run(cfg, run_dir, resume=bool(args.resume), progress=not args.no_progress, tensorboard=args.tensorboard)
    except checkpoint.CheckpointError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    status = "interrupted, checkpoint saved; resume with --resume " + str(run_dir) if s["interrupted"] else "done"
    print(f"{cfg.task}/{cfg.method}: normalized return {s['normalized_return_mean']:.3f} ± "
          f"{s['normalized_return_std']:.3f} ({cfg.seeds} seed(s), {cfg.eval_episodes} deterministic episodes); "
          f"wall {s['wall_s']:.1f} s (compile {s['compile_s']:.1f} s), {s['env_steps_per_s']:.3g} env steps/s; "
          f"{status}", flush=True)
    return 130 if s["interrupted"] else 0


if __name__ == "__main__":
    sys.exit(main())
