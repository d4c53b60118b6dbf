"""The evaluation's attack budget is the one the committed convergence study gives by SPEC §8's rule."""

import json
import sys
from pathlib import Path

import numpy as np

from reforma_jax import evaluate
from reforma_jax.rl import attack

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
import attack_convergence  # noqa: E402

sys.path.pop(0)


def test_the_default_budget_follows_the_committed_convergence_curves():
    b = attack.CONVERGED_BUDGET
    assert evaluate.DEFAULT_BUDGET == b
    needed: dict[float, list[int]] = {}  # α → the iterations each study's curve calls for
    longest = 0
    for path in attack.CONVERGED_BUDGET_CURVES:
        res = json.loads((ROOT / path).read_text())
        s = res["settings"]
        assert s["tolerance"] == 0.005  # SPEC §8's rule
        # the summary is the study's own reduction of its per-run curves (not an edited number)
        assert attack_convergence.summarize(res, s["tolerance"]) == res["summary"]
        per_iter = s["envs"] * s["unroll"]
        assert (b.envs, b.unroll, b.minibatches, b.seeds) == (s["envs"], s["unroll"], s["minibatches"], s["adv_seeds"])
        for alpha in s["alphas"]:
            curve = res["summary"][f"{alpha:g}"]
            got = attack.budget_from_curve(curve["env_steps"], np.asarray(curve["strongest_mean"]), s["tolerance"])
            assert got == curve["budget_env_steps"]
            # converged within the curve: the rule's budget; not converged: the longest attack measured
            needed.setdefault(attack.alpha_key(alpha), []).append((curve["env_steps"][-1] if got is None else got)
                                                                  // per_iter)
            longest = max(longest, curve["env_steps"][-1] // per_iter)
    for alpha, its in needed.items():  # an α that several studies measured (tasks, α sets) takes the longest need
        assert b.at(alpha).iterations == max(its), (alpha, its)
    studied = set(needed)
    assert {attack.alpha_key(a) for a, _ in b.per_alpha} <= studied  # no per-α budget without its curve
    assert b.iterations == longest  # an α no study measured takes the longest attack measured
    assert b.rounds >= 2 and b.spread_limit == 0.01  # SPEC §8: more adversaries where the spread exceeds 0.01
