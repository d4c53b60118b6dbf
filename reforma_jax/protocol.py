"""A reproduction's protocol per preset, as data: seeds, evaluation episodes, the attack budget and its convergence
study, the ablation grids (`--preset`)."""

from __future__ import annotations

import dataclasses
from typing import Any

from reforma_jax import config
from reforma_jax.convergence import Study
from reforma_jax.rl import attack
from reforma_jax.rl.attack import AttackBudget

# The paper's Table IV grid: herd size m × worst k (paper.TABLE4_PAPER holds its values under the same keys; tests
# check the two agree). Written out here, so that the presets need nothing of the tables.
TABLE4_GRID = tuple((m, k) for m in (5, 10, 20) for k in ("10%", "30%", "50%"))
TASKS = ("hover", "gate")


@dataclasses.dataclass(frozen=True)
class Preset:
    """Every knob of a reproduction, as data. `name` is a training preset (`reforma_jax.config.PRESETS`, the one
    table of preset names that `train` and `reproduce` share): every run of the plan trains with its per-seed config,
    the env steps of both phases included (`steps` and `adapt_steps` default to the training preset's). What a
    reproduction adds is its own: how many seeds per method, the evaluation episodes and attack budget, the
    convergence study that sets the budget's length per task, controller and α (`study`: the budgets stage; the
    budget's other fields, adversaries, envs, rounds, are `budget`'s), the ablation grids, and `train_overrides`
    (tiny: 1-s training episodes)."""

    name: str
    seeds: int  # training seeds per method (vmapped in one program per run)
    episodes: int  # evaluation episodes per condition (common random numbers)
    budget: AttackBudget
    study: Study = Study()  # SPEC §8: 3 policy seeds, a point every 20 iterations, to the rule or 100M env steps
    train_preset: str = ""  # reforma_jax.config preset of every training run ("": `name`)
    steps: int = 0  # phase-1 env steps per seed (0: the training preset's `total_steps`)
    adapt_steps: int = 0  # phase-2 env steps per seed, REFORMA and REFORMA-n (0: the training preset's)
    train_overrides: tuple[tuple[str, Any], ...] = ()
    table4_grid: tuple[tuple[int, str], ...] = TABLE4_GRID
    table4_seeds: int = 5
    fig3_multiples: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5)
    fig4_levels: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75, 1.0, 1.25)
    fig4_every: int = 200
    fig4_episodes: tuple[int, int] = (16, 64)  # staircase episodes, calibration episodes
    eval_seed: int = 12345

    def __post_init__(self):
        train_preset = self.train_preset or self.name
        if train_preset not in config.PRESETS:
            raise ValueError(f"reproduction preset {self.name!r}: unknown training preset {train_preset!r}; valid: "
                             f"{', '.join(config.PRESETS)}")
        t = config.PRESETS[train_preset]
        object.__setattr__(self, "train_preset", train_preset)
        object.__setattr__(self, "steps", int(self.steps or t["total_steps"]))
        object.__setattr__(self, "adapt_steps", int(self.adapt_steps or t["adapt_steps"]))
        self.study.points(self.budget)  # a cap that holds fewer than 2 curve points is a clear error here


# One entry per training preset, under its name: `--preset cpu` trains the cpu preset's runs (8M + 1M env steps per
# seed) in `train` and in `reproduce` alike.
PRESETS = {
    "gpu": Preset("gpu", seeds=10, episodes=1024, budget=attack.CONVERGED_BUDGET),
    # cpu and tiny: curves on both policy seeds, short enough that the longest attack is the preset's own length
    # (cpu: 4 points of 5 iterations; tiny: 2 points of 1, the fewest the rule can read)
    "cpu": Preset("cpu", seeds=2, episodes=128,
                  budget=AttackBudget(seeds=2, iterations=20, envs=256, select_episodes=64, rounds=3),
                  study=Study(policy_seeds=2, every=5, max_env_steps=4 * 5 * 256 * 32, episodes=32), table4_seeds=2),
    "tiny": Preset("tiny", seeds=2, episodes=8,
                   budget=AttackBudget(seeds=2, iterations=2, envs=16, unroll=8, minibatches=2, select_episodes=8,
                                      rounds=3),
                   study=Study(policy_seeds=2, every=1, max_env_steps=2 * 16 * 8, episodes=4),
                   train_overrides=(("task.episode_s", 1.0),), table4_grid=((10, "30%"),), table4_seeds=2,
                   fig3_multiples=(0.0, 1.0, 1.5), fig4_levels=(0.0, 0.5, 1.0), fig4_every=20,
                   fig4_episodes=(2, 4)),
}


def preset_for(name: str, device: str) -> Preset:
    """`--preset NAME` for the device a plan is for (a DEVICE_NAMES key): "auto" is `config.auto_preset`'s choice, as
    in `train` (cpu on a CPU, gpu on a GPU); an unknown name is a ValueError that lists the valid ones."""
    return PRESETS[config.resolve_preset(name, "cpu" if device == "cpu" else "gpu")]
