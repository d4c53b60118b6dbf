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


def test_the_three_questions_are_read_by_fixed_rules():
    """paper.answers: a lead under attack that is only the undisturbed lead (the same drop) is not called robustness;
    a smaller drop is; a difference within the noise is none; REFORMA vs REFORMA-n is read off the paired test."""
    rng = np.random.default_rng(1)

    def run(method, none, learned):
        return _run(method, none=none + rng.normal(0, 0.01, 10), learned=learned + rng.normal(0, 0.01, 10))

    ref = _run("reforma", none=np.full(10, 0.9) + rng.normal(0, 0.01, 10), learned=np.full(10, 0.6))
    ref["categories"]["learned"]["per_seed"] = list(np.asarray(ref["conditions"]["none"]["per_seed"]) - 0.3)
    n = np.asarray(ref["categories"]["learned"]["per_seed"]) - 0.01 + rng.normal(0, 0.002, 10)  # 0.01 below, paired
    runs = [ref, _run("reforma-n", none=np.asarray(ref["conditions"]["none"]["per_seed"]), learned=n),
            run("ppo", 0.8, 0.5),  # 0.1 lower undisturbed and under attack: the same drop
            run("rarl", 0.9, 0.4),  # the same undisturbed return, a larger drop
            run("rolah", 0.9, 0.6),  # the same everywhere
            run("rolah-dr", 0.95, 0.7)]  # better under attack than REFORMA
    st = paper.statistics({"runs": runs, "learned_alphas": {}})
    q1, q2, q3 = st["answers"]
    verdict = {r["b"]: r["verdict"] for r in q1["per_method"]}
    assert verdict["ppo"].startswith("higher under attack, with no significant difference in the drop")
    assert verdict["rarl"].startswith("more robust")
    assert verdict["rolah"] == "no significant difference under attack"
    assert [r["verdict"] for r in q2["per_method"]] == ["lower under attack, with a larger drop"]  # 0.3 vs 0.25
    assert q3["per_method"][0]["verdict"] == "REFORMA higher" and "same phase 1" in q3["per_method"][0]["evidence"]
    drop = {r["b"]: r for r in st["drop"]}
    assert drop["rarl"]["diff"] == pytest.approx(-0.2, abs=0.02) and drop["rarl"]["holm_p"] < paper.LEVEL
    md = paper.statistics_md(st)
    assert "The three questions" in md and "none − learned" in md and "**more robust" in md
    assert paper.statistics({"runs": runs[2:], "learned_alphas": {}})["answers"] == []  # no REFORMA: no question
    same = [_run(m, none=[0.5, 0.5], learned=[0.4, 0.4]) for m in ("reforma", "ppo")]  # no spread: p undefined
    (q,) = paper.statistics({"runs": same, "learned_alphas": {}})["answers"]
    assert q["per_method"][0]["verdict"] == "no significant difference under attack"


def test_table_statistics_restates_a_committed_table_with_the_corrected_tests(tmp_path):
    """experiments/table_statistics.py on a committed Tables II–III JSON (made before the tables carried these
    tests): the primary family's Holm p-values are the Welch p-values of the JSON's per-seed values, corrected by
    hand here; ROLAH-DR, absent, is said to be left out; a file that is no table is a clear error."""
    import json
    import shutil
    import sys
    from pathlib import Path

    from scipy import stats

    root = Path(__file__).resolve().parents[1]
    sys.path.insert(0, str(root / "experiments"))
    try:
        import table_statistics
    finally:
        sys.path.pop(0)
    src = root / "experiments" / "results" / "tables" / "table2_hover.json"
    shutil.copy(src, tmp_path / src.name)
    assert table_statistics.main([str(tmp_path / src.name)]) == 0
    text = (tmp_path / "table2_hover_statistics.md").read_text()
    by = {r["method"]: np.asarray(r["categories"]["learned"]["per_seed"]) for r in json.loads(src.read_text())["runs"]}
    p = {b: stats.ttest_ind(by["reforma"], by[b], equal_var=False).pvalue for b in ("ppo", "rarl", "rolah")}
    order = sorted(p, key=p.get)
    holm = np.maximum.accumulate([p[b] * (3 - i) for i, b in enumerate(order)])
    for b, h in zip(order, holm, strict=True):
        assert f"| reforma | {b} |" in text and f"| {h:.2g} |" in text, (b, h)
    assert "not in this table: rolah-dr" in text and "*Does ā in ρ help (REFORMA vs REFORMA-n)?*" in text
    (tmp_path / "x.json").write_text("[1, 2]")
    assert table_statistics.main([str(tmp_path / "x.json")]) == 2
