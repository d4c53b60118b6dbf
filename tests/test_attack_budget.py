"""The evaluation's attack budget is the one the committed convergence study gives by DESIGN §8's rule."""

import json
from pathlib import Path

import numpy as np

from reforma_jax import evaluate
from reforma_jax.rl import attack

ROOT = Path(__file__).resolve().parents[1]


def test_the_default_budget_follows_the_committed_convergence_curve():
    res = json.loads((ROOT / attack.CONVERGED_BUDGET_CURVE).read_text())
    b, s = attack.CONVERGED_BUDGET, res["settings"]
    per_iter = s["envs"] * s["unroll"]
    assert (b.envs, b.unroll, b.minibatches, b.seeds) == (s["envs"], s["unroll"], s["minibatches"], s["adv_seeds"])
    assert evaluate.DEFAULT_BUDGET == b
    for alpha in s["alphas"]:
        curve = res["summary"][f"{alpha:g}"]
        got = attack.budget_from_curve(curve["env_steps"], np.asarray(curve["strongest_mean"]), s["tolerance"])
        assert got == curve["budget_env_steps"]  # the summary is the rule applied to the curves
        if got is not None:  # converged within the curve: the budget is the rule's
            assert b.at(alpha).iterations * per_iter == got
        else:  # not converged: the longest attack measured
            assert b.at(alpha).iterations * per_iter == curve["env_steps"][-1]
    assert b.iterations * per_iter == max(res["summary"][f"{s['alphas'][0]:g}"]["env_steps"])
    assert b.rounds >= 2 and b.spread_limit == 0.01  # DESIGN §8: more adversaries where the spread exceeds 0.01
