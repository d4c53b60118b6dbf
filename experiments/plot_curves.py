"""Redraw the committed hover learning curve (deterministic evaluation after every chunk) from bench_train.json.

    python experiments/plot_curves.py experiments/results/bench/bench_train.json

Writes hover_ppo_1seed_curve.png beside the JSON and prints its path.
"""

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main(path: str) -> None:
    d = json.loads(Path(path).read_text())
    run = d["runs"]["hover_1seed_eval"]
    ev = run["evals"]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot([e["env_steps"] for e in ev], [e["return_per_seed"][0] for e in ev], "o-", ms=3,
            label=f"deterministic eval, {run['eval_episodes']} episodes")
    ax.axhline(0.88, color="gray", ls="--", lw=0.8, label="0.88")
    ax.set_xlabel("env steps")
    ax.set_ylabel("normalized return")
    ax.set_ylim(0.5, 1.0)
    ax.set_title(f"hover / ppo / parity, 1 seed, {d['versions']['devices'][0]}")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    out = Path(path).with_name("hover_ppo_1seed_curve.png")
    fig.savefig(out, dpi=120)
    print(out)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bench_json", metavar="BENCH_TRAIN_JSON",
                    help="a bench_train.json (experiments/bench_train.py); the PNG is written beside it")
    args = ap.parse_args()
    if not Path(args.bench_json).is_file():
        ap.error(f"no such file: {args.bench_json}")
    main(args.bench_json)
