"""The attack budget follows SPEC §8's rule on every method's own curve (`convergence.budgets_from_curves`): the
committed studies' budgets recomputed per method, and the rule itself on synthetic curves made to fail."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from reforma_jax import convergence, evaluate
from reforma_jax.rl import attack

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
import attack_convergence  # noqa: E402

sys.path.pop(0)

STEPS = [100, 200, 300, 400, 500, 600, 700, 800]


def curve(values, seeds=3, adversaries=2, steps=STEPS):
    """A curve whose strongest adversary's return, on every policy seed, is `values` (the others 0.1 above)."""
    v = np.asarray(values, float)[:, None, None]
    returns = np.concatenate([v + 0.1, v], axis=2).repeat(seeds, axis=1)[:, :, :adversaries]
    return {"env_steps": steps[:len(values)], "returns": returns[:, :, ::-1].tolist()}


FLAT_FROM_300 = [0.9, 0.6, 0.4, 0.4, 0.4, 0.4, 0.4, 0.4]  # the rule holds from 400 (0.75 · 400 = 300 is flat)
FLAT_FROM_500 = [0.9, 0.8, 0.7, 0.6, 0.5, 0.5, 0.5, 0.5]  # from 700 (0.75 · 600 = 450 lies on the slope)
FALLING = [0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2]  # never
SLOW = [0.9, 0.6, 0.4, 0.39, 0.38, 0.37, 0.36, 0.35]  # its last quarter lowers it by 0.02


def test_the_default_budget_follows_each_method_s_committed_curves():
    """`CONVERGED_BUDGET` (evaluate's gpu default) is the per-method rule on the committed studies, per α the largest
    need of any method of any study; a method whose curve does not converge needs the longest attack measured. The
    committed studies attacked 2 policy seeds per method (their --policy-seeds): the rule is applied to those."""
    b = attack.CONVERGED_BUDGET
    assert evaluate.DEFAULT_BUDGET == b
    needed: dict[float, list[int]] = {}  # α → the iterations each (task, controller) of each study calls for
    longest = 0
    for path in attack.CONVERGED_BUDGET_CURVES:
        res = json.loads((ROOT / path).read_text())
        s = res["settings"]
        assert s["tolerance"] == convergence.TOLERANCE  # SPEC §8's rule
        per_iter = s["envs"] * s["unroll"]
        assert (b.envs, b.unroll, b.minibatches, b.seeds) == (s["envs"], s["unroll"], s["minibatches"], s["adv_seeds"])
        summary = attack_convergence.summarize(res, s["tolerance"])
        for alpha in s["alphas"]:
            a = f"{alpha:g}"
            # the files' mean curves are their runs' (the per-run data is what the study wrote)
            np.testing.assert_allclose(summary[a]["strongest_mean"], res["summary"][a]["strongest_mean"])
            by_group: dict[tuple[str, str], dict[str, dict]] = {}
            for label, run in res["runs"].items():
                task, method, controller = label.split("/")
                assert run["policy_seeds"] == s["policy_seeds"] == 2
                by_group.setdefault((task, controller, alpha), {})[method] = run["curves"][a]
            last = max(len(c["env_steps"]) for g in by_group.values() for c in g.values())
            trained = last * s["every"] * per_iter
            got = convergence.budgets_from_curves(by_group, s["tolerance"], trained,
                                                  min_policy_seeds=s["policy_seeds"])
            for key, g in got.items():
                for method, m in g["methods"].items():  # each method's own curve, by the rule
                    c = by_group[key][method]
                    own = attack.budget_from_curve(c["env_steps"], convergence.strongest(c["returns"]), s["tolerance"])
                    assert m["own_env_steps"] == own and m["budget_env_steps"] == (own or trained), (path, key, method)
                    assert summary[a]["methods"][f"{key[0]}/{method}/{key[1]}"] == m
                assert g["budget_env_steps"] == max(m["budget_env_steps"] for m in g["methods"].values())
                needed.setdefault(attack.alpha_key(alpha), []).append(g["budget_env_steps"] // per_iter)
            longest = max(longest, trained // per_iter)
    for alpha, its in needed.items():  # an α that several studies measured (tasks, α sets) takes the longest need
        assert b.at(alpha).iterations == max(its), (alpha, its)
    assert {attack.alpha_key(a) for a, _ in b.per_alpha} <= set(needed)  # no per-α budget without its curves
    assert b.iterations == longest  # an α no study measured takes the longest attack measured
    assert b.rounds >= 2 and b.spread_limit == 0.01  # SPEC §8: more adversaries where the spread exceeds 0.01
    # the case: at α_train on hover the mean curve of three methods hides REFORMA's and PPO's
    res = json.loads((ROOT / attack.CONVERGED_BUDGET_CURVES[0]).read_text())
    hover = attack_convergence.summarize(res, convergence.TOLERANCE)["0.4"]["methods"]
    assert hover["hover/rolah/parity"]["status"] == "converged"
    assert hover["hover/reforma/parity"]["status"] == hover["hover/ppo/parity"]["status"] == "not converged"


def test_each_method_s_own_budget_and_the_largest_over_methods():
    got = convergence.budgets_from_curves({("hover", "parity", 0.4): {"a": curve(FLAT_FROM_300),
                                                                      "b": curve(FLAT_FROM_500)}}, 0.005, 800)
    g = got[("hover", "parity", 0.4)]
    assert {m: v["own_env_steps"] for m, v in g["methods"].items()} == {"a": 400, "b": 700}
    assert g["budget_env_steps"] == 700  # the largest: it holds for both
    assert g["methods"]["a"] == {"status": "converged", "own_env_steps": 400, "budget_env_steps": 400,
                                 "policy_seeds": 3, "trained_env_steps": 800}


def test_a_method_that_does_not_converge_or_has_no_curve_takes_the_longest_attack():
    curves = {("gate", "parity", 0.4): {"a": curve(FLAT_FROM_300), "b": curve(FALLING)},
              ("gate", "parity", 0.6): {"a": curve(FLAT_FROM_300), "b": None},
              ("gate", "cascade", 0.4): {"a": curve(FLAT_FROM_300), "b": curve(FLAT_FROM_300, seeds=2)}}
    got = convergence.budgets_from_curves(curves, 0.005, 1000)
    not_converged, missing, few = (got[k] for k in curves)
    assert not_converged["methods"]["b"]["status"] == "not converged" and not_converged["budget_env_steps"] == 1000
    assert missing["methods"]["b"] == {"status": "no curve", "own_env_steps": None, "budget_env_steps": 1000,
                                       "policy_seeds": 0, "trained_env_steps": 0}
    assert missing["budget_env_steps"] == 1000
    assert few["methods"]["b"]["status"] == "too few policy seeds" and few["budget_env_steps"] == 1000
    # the mean curve of a converged and a slowly falling method converges (the mean rule this replaces); the
    # falling one's own does not, so the budget is the longest
    mean = np.mean([convergence.strongest(curve(v)["returns"]) for v in (FLAT_FROM_300, SLOW)], axis=0)
    assert attack.budget_from_curve(STEPS, mean, tolerance=0.015) == 400
    slow = convergence.budgets_from_curves({0: {"a": curve(FLAT_FROM_300), "b": curve(SLOW)}}, 0.015, 1000)[0]
    assert slow["methods"]["b"]["status"] == "not converged" and slow["budget_env_steps"] == 1000
    # fewer seeds suffice where the study asks for fewer (the tiny preset's 2)
    assert convergence.budgets_from_curves({0: {"b": curve(FLAT_FROM_300, seeds=2)}}, 0.005, 1000,
                                           min_policy_seeds=2)[0]["budget_env_steps"] == 400


@pytest.mark.parametrize("curves, kw, message", [
    ({0: {}}, {}, "lists no method"),
    ({0: {"a": curve(FLAT_FROM_300)}}, {"longest": 500}, "past the longest attack"),
    ({0: {"a": {"env_steps": [1, 2], "returns": [[[0.5]]]}}}, {}, "must be [points = 2, policy seeds, adversaries]"),
    ({0: {"a": {"env_steps": [2, 1], "returns": [[[0.5]], [[0.5]]]}}}, {}, "positive and increasing"),
    ({0: {"a": curve(FLAT_FROM_300)}}, {"tolerance": 0.0}, "tolerance must be > 0"),
])
def test_bad_curves_are_one_clear_line(curves, kw, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")) as e:
        convergence.budgets_from_curves(curves, **{"tolerance": 0.005, "longest": 1000, **kw})
    assert "\n" not in str(e.value)


def test_a_curve_stops_once_the_rule_has_held_from_its_budget_to_confirm_times_it():
    """`trained_enough`: the budget B of the curve so far exists and the curve reaches confirm · B; a later fall
    moves B on, so a curve that stopped early would have read a shorter budget than one trained on."""
    s = [100, 200, 300, 400, 500, 600, 700, 800]
    flat = convergence.strongest(curve(FLAT_FROM_300)["returns"])
    assert not convergence.trained_enough(s[:4], flat[:4], 0.005, 2.0)  # B = 400 at 400: not confirmed
    assert not convergence.trained_enough(s[:7], flat[:7], 0.005, 2.0)
    assert convergence.trained_enough(s, flat, 0.005, 2.0)  # 800 = 2 · 400
    assert convergence.trained_enough(s[:6], flat[:6], 0.005, 1.5)
    late = np.array([0.9, 0.6, 0.4, 0.4, 0.4, 0.4, 0.3, 0.3])  # falls again at 700: B moves to 800
    assert attack.budget_from_curve(s, late) is None and not convergence.trained_enough(s, late, 0.005, 2.0)
    study = convergence.Study(every=20, max_env_steps=100_000_000)
    assert study.points(attack.CONVERGED_BUDGET) == 76 and study.longest(attack.CONVERGED_BUDGET) == 1520
    with pytest.raises(ValueError, match="holds 1 point"):
        convergence.Study(every=1, max_env_steps=200).points(attack.AttackBudget(envs=16, unroll=8, minibatches=2))
    with pytest.raises(ValueError, match="confirm must be >= 1"):
        convergence.Study(confirm=0.5)
