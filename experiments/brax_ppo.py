"""brax's own PPO (`brax.training.agents.ppo.train`, its default wrappers) on the hover task through
`reforma_jax.envs.BraxQuadrotor`: the README's "Other learners" run.

    python experiments/brax_ppo.py [--steps 4e6] [--envs 256] [--privileged critic] [--json out.json]

The hyperparameters follow our own PPO's `cpu` preset where brax has the same knob (256 envs × 32-step unrolls,
4 minibatches × 4 epochs, lr 3e-4, γ 0.99, λ 0.95, clip 0.2, reward × 0.1, grad norm 0.5, actor 64×64, critic
128×128 reading e_t). Prints one line per evaluation (deterministic policy, `--eval-envs` full 480-step episodes
with Table I randomization) and a summary line; `--json` writes the summary.
"""

from __future__ import annotations

import argparse
import functools
import json
import time

import jax

from reforma_jax.envs import BraxQuadrotor, brax_training_compat
from reforma_jax.runlog import versions


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="hover", help="the task (hover, gate, hover-takeoff)")
    ap.add_argument("--controller", default="parity", help="parity (the paper's environment) or cascade")
    ap.add_argument("--steps", type=float, default=4e6, help="env steps")
    ap.add_argument("--envs", type=int, default=256, help="training envs")
    ap.add_argument("--evals", type=int, default=5, help="evaluations, the first before training")
    ap.add_argument("--eval-envs", type=int, default=256, help="episodes of each evaluation")
    ap.add_argument("--privileged", default="critic", choices=("none", "critic", "obs"),
                    help="e_t besides (s_t, ā_{t−1}): none; critic, for the critic only; obs, in the observation")
    ap.add_argument("--seed", type=int, default=0, help="brax's training seed")
    ap.add_argument("--json", default=None, help="write the summary to this file")
    args = ap.parse_args()

    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as ppo

    env = BraxQuadrotor(args.task, args.controller, privileged=args.privileged)
    value_key = "privileged_state" if args.privileged == "critic" else "state"
    network_factory = functools.partial(
        ppo_networks.make_ppo_networks,
        value_obs_key=value_key,
        policy_hidden_layer_sizes=(64, 64),
        value_hidden_layer_sizes=(128, 128),
    )
    t0 = time.perf_counter()
    rows = []

    def progress(step: int, m: dict) -> None:
        row = {
            "env_steps": int(step),
            "wall_s": round(time.perf_counter() - t0, 1),
            "return": float(m["eval/episode_reward"]),
            "normalized_return": float(m["eval/episode_normalized_return"]),
            "mean_distance_m": float(m["eval/episode_distance_per_step"]),
            "failure_rate": float(m["eval/episode_failure"]),
        }
        rows.append(row)
        print(json.dumps(row), flush=True)

    with brax_training_compat():
        ppo.train(
            environment=env,
            num_timesteps=int(args.steps),
            episode_length=env.episode_length,
            num_envs=args.envs,
            unroll_length=32,
            batch_size=args.envs // 4,
            num_minibatches=4,
            num_updates_per_batch=4,
            learning_rate=3e-4,
            entropy_cost=0.0,
            discounting=0.99,
            gae_lambda=0.95,
            clipping_epsilon=0.2,
            reward_scaling=0.1,
            max_grad_norm=0.5,
            normalize_observations=True,
            network_factory=network_factory,
            num_evals=args.evals,
            num_eval_envs=args.eval_envs,
            deterministic_eval=True,
            seed=args.seed,
            progress_fn=progress,
        )
    summary = {
        "task": args.task,
        "controller": args.controller,
        "physics": env.backend,
        "privileged": args.privileged,
        "env_steps": rows[-1]["env_steps"],
        "wall_s": round(time.perf_counter() - t0, 1),
        "normalized_return": rows[-1]["normalized_return"],
        "return": rows[-1]["return"],
        "backend": jax.default_backend(),
        "versions": versions(),
        "evals": rows,
    }
    print(json.dumps({k: v for k, v in summary.items() if k != "evals"}), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(summary, f, indent=1)


if __name__ == "__main__":
    main()
