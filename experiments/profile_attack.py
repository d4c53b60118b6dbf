"""Where the learned attack's time goes: rollout (env, frozen protagonist, adversary) vs the adversaries' PPO update.

The learned attack (`rl.attack`) is most of the paper's device time: each of its iterations is a rollout of
`envs` × `unroll` env steps per adversary, then `num_epochs` PPO epochs over that batch. This trains the evaluation
budget's shape (S policies × n fresh adversaries vmapped, 2048 envs × 32 steps, 4 minibatches) at E = 4 and E = 2
epochs: one epoch costs (T(4) − T(2)) / 2, the rollout is T(4) less 4 of those. The protagonists are untrained
memoryless policies (PPO's network; a step's cost does not depend on the weights), or a trained run's (`--run`:
a REFORMA run's policies read their history through ρ at every step).

    PYTHONUNBUFFERED=1 python experiments/profile_attack.py [--policies 10] [--adversaries 3] [--iterations 40]
    python experiments/profile_attack.py --policies 1 --adversaries 2 --envs 64 --iterations 2      # CPU smoke run
    python experiments/profile_attack.py --rho 300 [--rho-window]     # ρ carried step by step, or over the window

Prints one JSON line and a markdown table; writes `profile_attack.json` under --out.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from profile_train import epoch_split, table  # experiments/ is on sys.path when a script in it runs

from reforma_jax import evaluate, tasks
from reforma_jax.config import ALPHA_TRAIN
from reforma_jax.policy import Policy, act_fn, carried_act
from reforma_jax.rl import attack, networks, rma
from reforma_jax.runlog import versions, write_json
from reforma_jax.treeutil import index, stack


def timed(fn, *args) -> tuple[float, float]:
    """(compile s, median of 3 timed calls s) of a jitted fn."""
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return compile_s, sorted(times)[1]


def peak_bytes() -> int | None:
    """The device's peak bytes in use so far (None where the backend keeps no statistics, e.g. the CPU)."""
    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="hover", help="the task (hover, gate, hover-takeoff)")
    ap.add_argument("--controller", default="parity", help="parity (the paper's environment) or cascade")
    ap.add_argument("--run", default=None, help="attack this trained run's policies (default: untrained PPO ones)")
    ap.add_argument("--rho", type=int, default=0, metavar="H",
                    help="untrained REFORMA policies whose ρ reads H history steps (default: memoryless ones)")
    ap.add_argument("--rho-window", action="store_true",
                    help="run ρ over the whole window at every rollout step instead of carrying its blocks "
                         "(`rl.deploy.carried_act`): the two side by side")
    ap.add_argument("--policies", type=int, default=10, help="policy seeds S")
    ap.add_argument("--adversaries", type=int, default=3, help="fresh adversaries n per policy")
    ap.add_argument("--envs", type=int, default=2048, help="envs of each adversary's PPO iterations")
    ap.add_argument("--unroll", type=int, default=32, help="steps per env and iteration")
    ap.add_argument("--minibatches", type=int, default=4, help="PPO minibatches per epoch")
    ap.add_argument("--iterations", type=int, default=40, help="PPO iterations per adversary")
    ap.add_argument("--out", default=os.environ.get("OUT", "profile_out"),
                    help="folder of profile_attack.json (default: $OUT or profile_out)")
    args = ap.parse_args(argv)
    base = attack.AttackBudget(minibatches=args.minibatches).ppo
    if args.run:  # a trained run's policies (its seeds repeated up to --policies), in the env they are evaluated in
        cfg, trained = evaluate.load_run(args.run)
        policies = index(trained, np.arange(args.policies) % evaluate.seed_count(trained))
        env = evaluate.evaluation_env(cfg.task_config(), policies.history_len)
    else:
        env = tasks.make(args.task, controller=args.controller, alpha_range=(0.0, 0.0), alpha_norm=1.0,
                         history_len=args.rho)
        net = dataclasses.replace(base.network, latent_dim=8) if args.rho else base.network
        policies = stack([Policy(networks.init_params(jax.random.PRNGKey(i), tasks.OBS_DIM, 0, tasks.ACT_DIM, net),
                                 rma.init_adapt(jax.random.PRNGKey(1000 + i), args.rho, 8, "reforma", 1e-3).rho
                                 if args.rho else None, "reforma" if args.rho else "", args.rho)
                          for i in range(args.policies)])
    S, n = args.policies, args.adversaries
    alpha = jnp.float32(ALPHA_TRAIN)
    row: dict[str, Any] = {}
    for e in (base.num_epochs, base.num_epochs // 2):
        cfg = dataclasses.replace(base, num_epochs=e)
        train_one = attack.make_attack(env, cfg, args.envs, args.unroll, args.iterations,
                                       act=act_fn if args.rho_window else carried_act)
        fn = jax.jit(jax.vmap(jax.vmap(train_one, in_axes=(None, 0, 0, None)), in_axes=(0, 0, 0, None)))
        fresh = stack([attack.fresh_adversaries(jax.random.PRNGKey(100 + i), n, cfg) for i in range(S)])
        keys = jax.random.split(jax.random.PRNGKey(7), S * n).reshape(S, n, -1)
        row[e] = timed(fn, policies, fresh, keys, alpha)
        print(f"epochs {e}: compile {row[e][0]:.1f} s, run {row[e][1]:.2f} s", flush=True)
    E = base.num_epochs
    (c_full, t_full), (_, t_half) = row[E], row[E // 2]
    rollout_s, update_s = epoch_split(t_full, t_half, E)
    steps = S * n * args.envs * args.unroll * args.iterations
    split = {"compile_s": c_full, "wall_s": t_full, "rollout_s": rollout_s, "update_s": update_s,
             "env_steps": steps, "env_steps_per_s": steps / t_full,
             "rollout_env_steps_per_s": steps / max(rollout_s, 1e-9),
             "peak_device_bytes": peak_bytes()}
    res = {"artifact": "profile_attack", "versions": versions(), "settings": vars(args), "split": split}
    write_json(Path(args.out) / "profile_attack.json", res)
    print(f"\ndevice: {jax.devices()[0].device_kind}; jax {jax.__version__}; {S} policies × {n} adversaries × "
          f"{args.envs} envs × {args.unroll} steps × {args.iterations} iterations, {E} epochs")
    print(table(["compile s", "wall s", "rollout s", "update s", "env steps/s", "rollout env steps/s"],
                [[f"{c_full:.1f}", f"{t_full:.2f}", f"{rollout_s:.2f}", f"{update_s:.2f}",
                  f"{split['env_steps_per_s']:.3g}", f"{split['rollout_env_steps_per_s']:.3g}"]]))
    print(json.dumps({"split": split}))
    return res


if __name__ == "__main__":
    main()
