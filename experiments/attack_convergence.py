"""How long must a fresh adversary train before the attacked return stops falling? (SPEC §8)

Trains fresh adversaries far past the evaluation budget against frozen trained policies (the first --policy-seeds
seeds of each run given, every method and task), at α_train and 1.5 α_train, and records the attacked return of
each adversary on fixed episodes every --every PPO iterations. The budget is the §8 rule applied to the curve of
the strongest adversary's return (mean over every policy of every run): the smallest number of adversary env steps
B such that the last quarter of training, from 0.75 B to B, lowers it by less than --tolerance (0.005), at B and at
every later point of the curve. It is one budget for every policy and method, per α.

    python experiments/attack_convergence.py --runs DIR/runs/parity-* --out experiments/results/figures
    python experiments/attack_convergence.py --runs RUN --preset tiny --out /tmp/conv     # CPU smoke run

Writes `attack_convergence.{json,png}` to --out (every curve, each policy seed × adversary seed, and the budget
per α) and prints the budget per α. Every α of a run trains in one program. The JSON is written after each run, and
the same command continues a stopped study: runs already in --out's JSON (same settings) are kept, not redone, and
each run records the command, date and devices that made it.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from reforma_jax import evaluate, prng
from reforma_jax.config import ALPHA_TRAIN
from reforma_jax.policy import fingerprint
from reforma_jax.rl import attack
from reforma_jax.runlog import versions, write_json
from reforma_jax.treeutil import index, stack

# Knob defaults per preset (gpu: the tables' attack settings, trained to 13M env steps; tiny: a CPU smoke run).
DEFAULTS = {"gpu": dict(envs=2048, unroll=32, minibatches=4, every=20, segments=10, adv_seeds=3, episodes=256),
            "tiny": dict(envs=16, unroll=8, minibatches=2, every=1, segments=4, adv_seeds=2, episodes=8)}


@functools.lru_cache(maxsize=8)
def segment_program(env: Any, ppo_cfg: Any, envs: int, unroll: int, every: int) -> Any:
    """(policies [S], adversaries [A, S, n], keys [A, S, n], score keys [E], α [A]) → (adversaries trained `every`
    more iterations, their attacked returns [A, S, n] on the score keys); one program, vmapped over α × policies ×
    adversaries (α is data, so every α of the study trains side by side)."""
    train_seg = attack.make_attack(env, ppo_cfg, envs, unroll, every)

    def per_policy(policy, advs, keys, score_keys, alpha):
        trained, _ = jax.vmap(train_seg, in_axes=(None, 0, 0, None))(policy, advs, keys, alpha)
        ret = jax.vmap(lambda a: jnp.mean(attack.attacked_returns(env, policy, a, score_keys, alpha)))(trained.params)
        return trained, ret

    per_alpha = jax.vmap(per_policy, in_axes=(0, 0, 0, None, None))
    return jax.jit(jax.vmap(per_alpha, in_axes=(None, 0, 0, None, 0)))


def curves(env: Any, policies: Any, alphas: list[float], k: dict[str, Any], seed: int) -> dict[str, Any]:
    """Per α: the attacked return of each policy seed × adversary seed after every segment of training. Each α's
    adversaries have their own streams (the same as when that α is studied alone)."""
    ppo_cfg = attack.AttackBudget(minibatches=k["minibatches"]).ppo
    program = segment_program(env, ppo_cfg, k["envs"], k["unroll"], k["every"])
    root = jax.random.PRNGKey(seed)
    prints = [fingerprint(index(policies, i)) for i in range(evaluate.seed_count(policies))]
    roots = [[prng.stream(root, f"convergence/{alpha:g}/{fp}") for fp in prints] for alpha in alphas]  # [A][S]
    advs = stack([stack([attack.fresh_adversaries(prng.stream(r, "init"), k["adv_seeds"], ppo_cfg) for r in rs])
                  for rs in roots])
    score = jax.random.split(prng.stream(root, "convergence/episodes"), k["episodes"])
    out, t0 = [], time.perf_counter()
    for s in range(k["segments"]):
        keys = jnp.stack([jnp.stack([jax.random.split(prng.stream(r, f"segment{s}"), k["adv_seeds"]) for r in rs])
                          for rs in roots])
        advs, ret = program(policies, advs, keys, score, jnp.float32(alphas))
        ret = np.asarray(ret)
        out.append(ret)
        steps = (s + 1) * k["every"] * k["envs"] * k["unroll"]
        print(f"  {steps:,} env steps ({time.perf_counter() - t0:.0f} s): strongest " + ", ".join(
            f"α = {a:g} {ret[i].min(1).mean():.3f}" for i, a in enumerate(alphas)), flush=True)
    steps = [(s + 1) * k["every"] * k["envs"] * k["unroll"] for s in range(k["segments"])]
    return {f"{a:g}": {"env_steps": steps, "returns": [o[i].tolist() for o in out]}  # returns: [segments][S][n]
            for i, a in enumerate(alphas)}


def summarize(res: dict[str, Any], tolerance: float) -> dict[str, Any]:
    """Per α: the mean curve of the strongest adversary (over every policy of every run) and its budget."""
    out = {}
    for alpha in res["settings"]["alphas"]:
        curves = [np.asarray(r["curves"][f"{alpha:g}"]["returns"]).min(2).mean(1) for r in res["runs"].values()]
        steps = next(iter(res["runs"].values()))["curves"][f"{alpha:g}"]["env_steps"]
        mean = np.mean(curves, axis=0)
        spread = [float(np.mean(np.std(np.asarray(r["curves"][f"{alpha:g}"]["returns"])[-1], axis=1)))
                  for r in res["runs"].values()]
        out[f"{alpha:g}"] = {"env_steps": steps, "strongest_mean": mean.tolist(),
                             "budget_env_steps": attack.budget_from_curve(steps, mean, tolerance),
                             "adversary_spread_at_end": spread}
    return out


def plot(res: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    alphas = res["settings"]["alphas"]
    fig, axes = plt.subplots(1, len(alphas), figsize=(6 * len(alphas), 4.2), squeeze=False)
    for ax, alpha in zip(axes[0], alphas, strict=True):
        a = f"{alpha:g}"
        for j, (label, r) in enumerate(res["runs"].items()):
            c = r["curves"][a]
            ax.plot(np.asarray(c["env_steps"]) / 1e6, np.asarray(c["returns"]).min(2).mean(1), color=f"C{j % 10}",
                    label=label, lw=1)
        s = res["summary"][a]
        ax.plot(np.asarray(s["env_steps"]) / 1e6, s["strongest_mean"], "k-", lw=2.5, label="mean")
        if s["budget_env_steps"]:
            ax.axvline(s["budget_env_steps"] / 1e6, color="k", ls="--",
                       label=f"budget {s['budget_env_steps'] / 1e6:.1f}M (§8 rule)")
        ax.set_xlabel("adversary env steps (millions)")
        ax.set_ylabel("attacked return (strongest adversary)")
        ax.set_title(f"α = {alpha:g} ({alpha / ALPHA_TRAIN:g} × α_train)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", nargs="+", required=True, help="finished run directories (any methods and tasks)")
    ap.add_argument("--preset", default="gpu", choices=tuple(DEFAULTS),
                    help="the knobs' defaults: gpu (the study's: 2048 envs, 10 points of 20 iterations, 3 adversaries, "
                         "256 episodes) or tiny (a CPU smoke run)")
    ap.add_argument("--policy-seeds", type=int, default=2, help="how many seeds of each run to attack")
    ap.add_argument("--alphas", default=f"{ALPHA_TRAIN:g},{1.5 * ALPHA_TRAIN:g}",
                    help="the attack strengths α, comma-separated (default α_train and 1.5 α_train)")
    ap.add_argument("--segments", type=int, default=None, help="curve points (each --every PPO iterations)")
    ap.add_argument("--every", type=int, default=None,
                    help="PPO iterations between curve points (default: the preset's)")
    ap.add_argument("--adv-seeds", type=int, default=None,
                    help="fresh adversaries per policy seed and α (default: the preset's)")
    ap.add_argument("--episodes", type=int, default=None, help="fixed episodes of each curve point")
    ap.add_argument("--tolerance", type=float, default=0.005,
                    help="SPEC §8's rule: the most the last quarter of training may still lower the return")
    ap.add_argument("--seed", type=int, default=0, help="seed of the adversaries and the fixed episodes")
    ap.add_argument("--out", default="experiments/results/figures",
                    help="folder of attack_convergence.json|png (a study stopped there continues)")
    args = ap.parse_args(argv)
    k = dict(DEFAULTS[args.preset])
    for name in ("segments", "every", "adv_seeds", "episodes"):
        if getattr(args, name) is not None:
            k[name] = getattr(args, name)
    if min(k.values()) < 1 or args.policy_seeds < 1:
        ap.error("--segments, --every, --adv-seeds, --episodes and --policy-seeds must be >= 1")
    try:
        alphas = [float(a) for a in args.alphas.split(",")]
    except ValueError:
        ap.error(f"--alphas: expected numbers, got {args.alphas!r}")
    res: dict[str, Any] = {"artifact": "attack_convergence", "command": " ".join(
        ["python experiments/attack_convergence.py", *(sys.argv[1:] if argv is None else argv)]),
        "versions": versions(), "date": time.strftime("%Y-%m-%d"),
        "settings": {**k, "alphas": alphas, "alpha_train": ALPHA_TRAIN, "policy_seeds": args.policy_seeds,
                     "tolerance": args.tolerance, "seed": args.seed}, "runs": {}}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if (prev := out / "attack_convergence.json").exists():  # a stopped study continues: its finished runs stay
        kept = json.loads(prev.read_text())
        if kept.get("settings") != res["settings"]:
            ap.error(f"{prev} holds a study with other settings ({kept.get('settings')}); give another --out")
        res["runs"] = kept["runs"]
        res["summary"] = summarize(res, args.tolerance)
    for d in args.runs:
        if any(Path(r["run_dir"]).resolve() == Path(d).resolve() for r in res["runs"].values()):
            print(f"{d}: already in {prev}", flush=True)
            continue
        try:
            cfg, policies = evaluate.load_run(d)
        except Exception as e:  # a run dir that is not finished or not a run: a clear line, not a traceback
            ap.error(f"{d}: {e}")
        label = f"{cfg.task}/{cfg.method}/{cfg.controller}"
        if label in res["runs"]:
            ap.error(f"{d}: {prev} already holds {label} from another run ({res['runs'][label]['run_dir']}); "
                     f"give another --out")
        n = min(args.policy_seeds, evaluate.seed_count(policies))
        policies = index(policies, np.arange(n))
        env = evaluate.evaluation_env(cfg.task_config(), policies.history_len)
        print(f"{label} ({d}): {n} policy seed(s)", flush=True)
        res["runs"][label] = {"run_dir": str(Path(d).resolve()), "physics": cfg.physics, "policy_seeds": n,
                              "command": res["command"],
                              "date": res["date"], "devices": res["versions"].get("devices"),
                              "curves": curves(env, policies, alphas, k, args.seed)}
        res["summary"] = summarize(res, args.tolerance)
        write_json(out / "attack_convergence.json", res)  # after every run: a stopped study keeps what it made
    plot(res, out / "attack_convergence.png")
    for a, s in res["summary"].items():
        b = s["budget_env_steps"]
        print(f"α = {a}: budget {'not reached within the curve' if b is None else f'{b:,} env steps'}; strongest "
              f"return at the end {s['strongest_mean'][-1]:.3f}", flush=True)
    return res


if __name__ == "__main__":
    main()
