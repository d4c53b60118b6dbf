"""The paper's tables (reforma_jax/paper.py): the tests across seeds and the table files."""

import numpy as np
import pytest

from reforma_jax import paper


def test_significance_is_exact_without_ties():
    """paper.significance: with 10 seeds per method and no ties the Mann–Whitney p is exact (complete
    separation gives 2 / C(20, 10) = 1.1e-5, not the normal approximation's 1.8e-4); with ties it falls back to
    the approximation instead of failing."""
    def run(method, values):
        return {"method": method, "conditions": {"none": {"per_seed": list(values)}}, "categories": {}}

    (row,) = paper.significance([run("ppo", np.arange(10) + 10.0), run("rarl", np.arange(10.0))])
    assert (row["a"], row["b"], row["category"], row["seeds"]) == ("ppo", "rarl", "none", [10, 10])
    assert row["mannwhitney_p"] == pytest.approx(2 / 184756) and row["diff"] == pytest.approx(10.0)
    (tied,) = paper.significance([run("ppo", [1.0] * 5 + [2.0] * 5), run("rarl", [1.0] * 5 + [1.5] * 5)])
    assert 0.0 < tied["mannwhitney_p"] < 1.0


def _run(method, **per_seed):
    """A result row as evaluate.evaluate_runs makes it, from per-seed values by condition or category name."""
    cats = ("noise", "random", "learned", "overall")
    entry = lambda v: {"per_seed": list(v), "mean": float(np.mean(v)), "std": float(np.std(v))}  # noqa: E731
    return {"method": method, "conditions": {k: entry(v) for k, v in per_seed.items() if k not in cats},
            "categories": {k: entry(v) for k, v in per_seed.items() if k in cats}}


def test_holm_by_hand():
    """p = (0.01, 0.04, 0.03, 0.005): sorted × (4, 3, 2, 1) = 0.02, 0.03, 0.06, 0.04, made monotone: 0.06."""
    assert paper.holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert paper.holm([0.5, 0.9]) == pytest.approx([1.0, 1.0])  # capped at 1


def test_primary_family_paired_ablation_and_drops():
    rng = np.random.default_rng(0)
    base = rng.uniform(0.5, 0.7, 10)
    runs = [_run("reforma", learned=base + 0.1, none=base + 0.3, **{"learned1x": base + 0.1}),
            _run("reforma-n", learned=base + 0.09, none=base + 0.3, **{"learned1x": base + 0.09}),
            _run("ppo", learned=base, none=base + 0.35), _run("rarl", learned=base + 0.1 + rng.normal(0, 0.01, 10)),
            _run("rolah-dr", learned=base - 0.05)]
    prim = paper.primary_family(runs)
    assert [r["b"] for r in prim] == ["ppo", "rarl", "rolah-dr"]  # the family holds what is present
    raw = [r["welch_p"] for r in prim]
    assert [r["holm_p"] for r in prim] == pytest.approx(paper.holm(raw))
    assert all(h >= p for h, p in zip([r["holm_p"] for r in prim], raw, strict=True))
    # a constant 0.01 per seed: the paired test sees it where an unpaired one cannot (between-seed sd ≈ 0.06)
    (learned,) = [r for r in paper.paired_ablation(runs) if r["category"] == "learned"]
    assert learned["diff"] == pytest.approx(0.01) and learned["diff_std"] < 1e-9
    from scipy import stats
    assert stats.ttest_ind(base + 0.1, base + 0.09).pvalue > 0.5
    drops = {r["method"]: r for r in paper.alpha_drops(runs, {"learned1x": 0.4})}
    assert set(drops) == {"reforma", "reforma-n"} and drops["reforma"]["drop"] == pytest.approx(0.2)
    md = paper.statistics_md(paper.statistics({"runs": runs, "learned_alphas": {"learned1x": 0.4}}))
    assert "Holm-corrected" in md and "paired t-test" in md and "| reforma | learned1x | 0.4 |" in md
