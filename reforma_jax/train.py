"""`python -m reforma_jax.train`: train one run. The programs and their driver live in reforma_jax/training/, by the
paper's Fig. 1: `phase1.make_train(cfg)` and `phase2.make_adapt(cfg)` build pure, compiled programs, and
`driver.run` drives them (all importable from here).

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
import functools
import math
import sys
import time
from pathlib import Path
from typing import Any

import jax

from reforma_jax import checkpoint, methods, rundir, tasks, xla_cache
from reforma_jax import sharding as shd
from reforma_jax.config import PRESETS, TrainConfig, build_config, parse_value, resolve_preset
from reforma_jax.runlog import versions  # noqa: F401  (the run's versions, as `train.versions`)
from reforma_jax.sim.quadrotor import PHYSICS

# the training API, by the paper's Fig. 1 (reforma_jax/training/): what scripts and tests import from here
from reforma_jax.training.driver import (  # noqa: F401
    PHASE2_KEYS,
    compile_phase,
    eval_keys_for,
    precompile,
    run,
    seed_keys_for,
    seeds_eval_keys_for,
)
from reforma_jax.training.phase1 import TrainCarry, Trainer, make_train  # noqa: F401
from reforma_jax.training.phase2 import AdaptCarry, deployment_policy, make_adapt  # noqa: F401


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


def _launch(args: argparse.Namespace, parser: argparse.ArgumentParser) -> None:
    """Import the user's methods and, with --distributed, join the other processes."""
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


def _overrides(args: argparse.Namespace, parser: argparse.ArgumentParser) -> dict[str, Any]:
    """The config entries the command line sets (flags and --set KEY=VALUE), the task included."""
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
    return overrides


def _config(args: argparse.Namespace, parser: argparse.ArgumentParser,
            overrides: dict[str, Any]) -> tuple[TrainConfig, Path]:
    """The run's config and directory: a resumed run's own (only --steps and --adapt-steps may change), else the
    preset's with the overrides."""
    try:
        if not args.resume:
            preset = resolve_preset(args.preset)
            env_shards = shd.mesh_shape(int(overrides.get("seeds", 1)), shd.global_devices(args.devices))[1]
            cfg = build_config(preset, {"method": methods.DEFAULT, **overrides}, env_shards=env_shards)
            return cfg, Path(args.out or f"runs/{cfg.task}-{cfg.method}-{time.strftime('%Y%m%d-%H%M%S')}")
        run_dir = Path(args.resume)
        try:
            rundir.RunDir(run_dir).require_current_sim()
            saved = rundir.RunDir(run_dir).read_config().to_dict()
        except checkpoint.CheckpointError as e:  # not a run directory, a damaged config, another simulator
            parser.error(f"--resume: {e}")
        extra = set(overrides) - {"task", "total_steps", "adapt_steps"}
        if extra or saved["task"] != args.task:
            parser.error(f"--resume continues the saved config; only --steps and --adapt-steps may change (got "
                         f"{sorted(extra)}{', task ' + args.task if saved['task'] != args.task else ''})")
        saved.update({k: v for k, v in overrides.items() if k in ("total_steps", "adapt_steps")})
        return TrainConfig.from_dict(saved), run_dir
    except (ValueError, TypeError) as e:
        parser.error(str(e))
        raise  # unreachable: parser.error exits


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    _launch(args, parser)
    cfg, run_dir = _config(args, parser, _overrides(args, parser))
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
