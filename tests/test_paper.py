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


def test_stds_are_sample_stds_and_the_tables_say_so():
    """Every std the statistics and tables print is numpy's ddof = 1 (1.291 on 1, 2, 3, 4; the population std is
    1.118), whichever std the result stored; one value has none (NaN, printed –); the rendered text says which."""
    v = [1.0, 2.0, 3.0, 4.0]
    assert paper.sample_std(v) == pytest.approx(np.std(v, ddof=1)) == pytest.approx(1.2909944)
    assert paper.sample_std([[1.0, 3.0], [2.0, 2.0]]) == pytest.approx([np.sqrt(2.0), 0.0])  # [rows, seeds]
    assert np.isnan(paper.sample_std([0.5]))
    stored = _run("ppo", none=v)  # _run stores the population std, as an older result does
    assert stored["conditions"]["none"]["std"] == pytest.approx(np.std(v))
    assert paper.with_sample_std(stored)["conditions"]["none"]["std"] == pytest.approx(np.std(v, ddof=1))
    x, y = np.array(v), np.array([1.5, 1.0, 3.5, 2.0])
    runs = [_run("reforma", none=x + 1, learned=x), _run("reforma-n", none=x + 1, learned=y)]
    (pair,) = [r for r in paper.paired_ablation(runs) if r["category"] == "learned"]
    assert pair["diff_std"] == pytest.approx(np.std(x - y, ddof=1))
    runs[0]["per_adversary"] = {"learned:per_adversary": [[0.1, 0.3], [0.2, 0.2], [0.0, 0.4], [0.5, 0.5]]}
    (drop, _) = paper.alpha_drops(runs, {"learned": 0.4})
    assert drop["attacked_std_across_seeds"] == pytest.approx(np.std(x, ddof=1))
    assert drop["adversary_spread"] == pytest.approx(np.mean([np.sqrt(0.02), 0.0, np.sqrt(0.08), 0.0]))
    md = paper.statistics_md(paper.statistics({"runs": runs, "learned_alphas": {"learned": 0.4}}))
    assert f"± {np.std(x - y, ddof=1):.3f}" in md and md.count(paper.STD_NOTE) >= 2
    settings = {"task": "hover", "controller": "parity", "preset": "tiny", "seeds": 4, "steps": 1, "episodes": 8,
                "alpha_train": 0.4, "attack_budget": {"seeds": 2, "iterations": 2, "envs": 16, "unroll": 8,
                                                   "env_steps_per_adversary": 256}}
    conds = {n: stored["conditions"]["none"] for n in paper.TABLE4_CONDITIONS}
    t4 = {"settings": settings, "configs": [{"herd_size": 10, "worst_k": "30%", "k": 2, "conditions": conds}]}
    assert paper.STD_NOTE in paper.table4_header(t4) and "2.500 ± 1.291 |" in paper.table4_md(t4)
    fig = {"settings": {**settings, "alphas": [0.0, 0.4], "train_range": [0.0, 0.48]},
           "tasks": {"hover": {"runs": {"reforma": {"seeds": 2, "per_seed": [[1.0, 3.0], [0.5, 0.5]],
                                                    "mean": [2.0, 0.5], "std": [1.0, 0.0]}}}}}
    assert paper.STD_NOTE in paper.fig3_header(fig) and f"2.000 ± {np.sqrt(2.0):.3f} |" in paper.fig3_md(fig)
    assert "0.500 ± 0.000 |" in paper.fig3_md(fig)


def test_primary_family_is_the_declared_one_or_an_error():
    """Holm runs over REFORMA vs all four of PPO, RARL, ROLAH and ROLAH-DR: a table without one of them raises a
    ValueError naming every missing member (never a smaller family); `statistics` then marks that family untested
    and keeps the other tests. Also the paired ablation and the per-α drops."""
    rng = np.random.default_rng(0)
    base = rng.uniform(0.5, 0.7, 10)
    runs = [_run("reforma", learned=base + 0.1, none=base + 0.3, **{"learned1x": base + 0.1}),
            _run("reforma-n", learned=base + 0.09, none=base + 0.3, **{"learned1x": base + 0.09}),
            _run("ppo", learned=base, none=base + 0.35), _run("rarl", learned=base + 0.1 + rng.normal(0, 0.01, 10)),
            _run("rolah", learned=base + 0.02, none=base + 0.3), _run("rolah-dr", learned=base - 0.05)]
    prim = paper.primary_family(runs)
    assert [r["b"] for r in prim] == ["ppo", "rarl", "rolah", "rolah-dr"]
    raw = [r["welch_p"] for r in prim]
    assert [r["holm_p"] for r in prim] == pytest.approx(paper.holm(raw))
    assert all(h >= p for h, p in zip([r["holm_p"] for r in prim], raw, strict=True))
    without = [r for r in runs if r["method"] not in ("rolah", "rolah-dr")]
    with pytest.raises(ValueError, match="missing rolah, rolah-dr"):
        paper.primary_family(without)
    with pytest.raises(ValueError, match="missing reforma:"):
        paper.primary_family(runs[1:])
    with pytest.raises(ValueError, match="none − learned is missing rarl, rolah-dr"):  # no undisturbed return
        paper.drop_family(runs)
    st = paper.statistics({"runs": runs, "learned_alphas": {"learned1x": 0.4}})
    assert st["family_missing"] == {"nominal": ["rarl", "rolah-dr"], "drop": ["rarl", "rolah-dr"]}
    assert st["nominal"] is None and [r["holm_p"] for r in st["primary"]] == pytest.approx(paper.holm(raw))
    md = paper.statistics_md(st)
    assert "Holm-corrected" in md and "paired t-test" in md and "| reforma | learned1x | 0.4 |" in md
    assert "**not tested**: the table has no rarl, rolah-dr" in md
    st = paper.statistics({"runs": without, "learned_alphas": {}})
    assert st["primary"] is None and st["family_missing"]["primary"] == ["rolah", "rolah-dr"]
    assert [a["question"] for a in st["answers"]] == ["Does ā in ρ help (REFORMA vs REFORMA-n)?"]
    assert "| reforma | ppo |" not in paper.statistics_md(st)  # no row of a smaller family
    # a constant 0.01 per seed: the paired test sees it where an unpaired one cannot (between-seed sd ≈ 0.06)
    (learned,) = [r for r in paper.paired_ablation(runs) if r["category"] == "learned"]
    assert learned["diff"] == pytest.approx(0.01) and learned["diff_std"] < 1e-9
    from scipy import stats
    assert stats.ttest_ind(base + 0.1, base + 0.09).pvalue > 0.5
    drops = {r["method"]: r for r in paper.alpha_drops(runs, {"learned1x": 0.4})}
    assert set(drops) == {"reforma", "reforma-n"} and drops["reforma"]["drop"] == pytest.approx(0.2)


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
    assert verdict["ppo"] == ("its lead under attack is not shown to be more than its undisturbed lead: higher under "
                              "attack, higher undisturbed, no significant difference in the drop")
    assert verdict["rarl"] == ("more robust: higher under attack, no significant difference undisturbed, a smaller "
                               "drop")
    assert verdict["rolah"] == ("no significant difference under attack, no significant difference undisturbed, no "
                                "significant difference in the drop")
    assert [r["verdict"] for r in q2["per_method"]] == [  # 0.3 vs 0.25
        "less robust: lower under attack, lower undisturbed, a larger drop"]
    assert q3["per_method"][0]["verdict"] == "REFORMA higher under attack"
    assert "same phase 1" in q3["per_method"][0]["evidence"] and "paired p = " in q3["per_method"][0]["evidence"]
    drop = {r["b"]: r for r in st["drop"]}
    assert drop["rarl"]["diff"] == pytest.approx(-0.2, abs=0.02) and drop["rarl"]["holm_p"] < paper.LEVEL
    md = paper.statistics_md(st)
    assert "The three questions" in md and "none − learned" in md and "**more robust" in md
    assert paper.statistics({"runs": runs[2:], "learned_alphas": {}})["answers"] == []  # no REFORMA: no question
    same = [_run(m, none=[0.5, 0.5], learned=[0.4, 0.4]) for m in ("reforma", *paper.PRIMARY_OTHERS)]
    q, _ = paper.statistics({"runs": same, "learned_alphas": {}})["answers"]  # no spread: p undefined, no test
    assert q["per_method"][0]["verdict"] == ("not tested under attack (p undefined), not tested undisturbed, the "
                                             "drop not tested")


def test_a_verdict_follows_only_from_the_tests_it_names():
    """Flipping one named test (its Holm p across the level, or its direction) changes the verdict's word for that
    test and any reading resting on it; a test the reading does not name leaves the reading as it was."""
    def row(diff, p):
        return {"b": "ppo", "mean_a": 0.5 + diff, "mean_b": 0.5, "diff": diff, "welch_p": p, "holm_p": p}

    def verdict(lvl, nom, drp):
        (a,) = paper.answers({"primary": [lvl], "nominal": [nom], "drop": [drp]})
        return a["per_method"][0]["verdict"]

    hi, ns = 0.01, 0.5  # a Holm p below and above LEVEL
    assert verdict(row(0.1, hi), row(0.1, hi), row(0.0, ns)) == (
        "its lead under attack is not shown to be more than its undisturbed lead: higher under attack, higher "
        "undisturbed, no significant difference in the drop")
    # the nominal test flips: no undisturbed lead is shown, so none is read into the lead under attack
    assert verdict(row(0.1, hi), row(0.1, ns), row(0.0, ns)) == (
        "higher under attack, no significant difference undisturbed, no significant difference in the drop")
    # the drop test flips (larger, then smaller): another reading, then robustness
    assert verdict(row(0.1, hi), row(0.1, hi), row(0.05, hi)).startswith(
        "its lead under attack is what is left of its undisturbed lead: ")
    assert verdict(row(0.1, hi), row(0.1, hi), row(-0.05, hi)) == (
        "more robust: higher under attack, higher undisturbed, a smaller drop")
    # "more robust" names the attacked and the drop tests only: the nominal one does not move it
    assert verdict(row(0.1, hi), row(-0.1, hi), row(-0.05, hi)).startswith("more robust: ")
    assert verdict(row(0.1, ns), row(0.1, hi), row(-0.05, hi)) == (
        "no significant difference under attack, higher undisturbed, a smaller drop")
    assert verdict(row(-0.1, hi), row(0.1, hi), row(-0.05, hi)) == (
        "lower under attack, higher undisturbed, a smaller drop")
    # the paired verdict follows its paired p and the sign of the paired difference
    pair = {"category": "learned", "mean_a": 0.6, "mean_b": 0.5, "diff": 0.1, "diff_std": 0.01, "seeds": 10}
    words = [paper.answers({"paired": [{**pair, "paired_p": p, "diff": d}]})[0]["per_method"][0]["verdict"]
             for p, d in ((hi, 0.1), (hi, -0.1), (ns, 0.1), (float("nan"), 0.1))]
    assert words == ["REFORMA higher under attack", "REFORMA-n higher under attack",
                     "no significant difference under attack",
                     "not tested (p undefined: the paired differences have no spread)"]


def test_table_statistics_restates_a_committed_table_with_the_corrected_tests(tmp_path):
    """experiments/table_statistics.py on a committed Tables II–III JSON (made before the tables carried these
    tests, and without ROLAH-DR): the primary family is said to be untested, with no Holm p of a smaller family;
    given a ROLAH-DR run, its Holm p-values are the Welch p-values of the JSON's per-seed values, corrected over the
    four by hand here; a file that is no table is a clear error."""
    import json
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
    res = json.loads(src.read_text())
    (tmp_path / src.name).write_text(json.dumps(res))
    assert table_statistics.main([str(tmp_path / src.name)]) == 0
    text = (tmp_path / "table2_hover_statistics.md").read_text()
    assert "Not in this table: rolah-dr" in text and "**not tested**" in text and "| reforma | ppo |" not in text
    assert "*Does ā in ρ help (REFORMA vs REFORMA-n)?*" in text and "ddof = 1" in text
    rolah = next(r for r in res["runs"] if r["method"] == "rolah")
    shift = lambda e: {**e, "per_seed": [v - 0.01 * i for i, v in enumerate(e["per_seed"])]}  # noqa: E731
    res["runs"].append({**rolah, "method": "rolah-dr", "per_adversary": {},
                        "conditions": {k: shift(e) for k, e in rolah["conditions"].items()},
                        "categories": {k: shift(e) for k, e in rolah["categories"].items()}})
    (tmp_path / "full.json").write_text(json.dumps(res))
    assert table_statistics.main([str(tmp_path / "full.json")]) == 0
    text = (tmp_path / "full_statistics.md").read_text()
    by = {r["method"]: np.asarray(r["categories"]["learned"]["per_seed"]) for r in res["runs"]}
    p = {b: stats.ttest_ind(by["reforma"], by[b], equal_var=False).pvalue for b in paper.PRIMARY_OTHERS}
    order = sorted(p, key=p.get)
    holm = np.minimum(1.0, np.maximum.accumulate([p[b] * (4 - i) for i, b in enumerate(order)]))
    for b, h in zip(order, holm, strict=True):
        assert f"| reforma | {b} |" in text and f"| {h:.2g} |" in text, (b, h)
    assert "Not in this table" not in text and "*Does the latent help" in text
    (tmp_path / "x.json").write_text("[1, 2]")
    assert table_statistics.main([str(tmp_path / "x.json")]) == 2


def test_the_presets_table4_grid_is_the_papers():
    """reforma_jax.protocol writes the paper's Table IV grid out (the presets import nothing of the tables): the same
    rows, in the same order, as the paper's values."""
    from reforma_jax import protocol

    assert protocol.TABLE4_GRID == tuple(paper.TABLE4_PAPER)
    assert protocol.PRESETS["gpu"].table4_grid == protocol.TABLE4_GRID


def test_the_physics_check_pairs_seeds_and_reads_noise_by_its_rule():
    """The physics check's rows (paper.physics_row, physics_rows): the paired difference other − own seed by seed, a
    paired t-test, the own returns' spread across seeds (ddof = 1); within seed noise iff |mean diff| ≤ that spread,
    undecided with one seed; the random row is the seeds' mean of the three random conditions; the table prints
    small differences in significant digits, each row with its rule."""
    from scipy import stats

    own = np.array([0.80, 0.84, 0.78, 0.82])
    close = own + np.array([0.001, -0.002, 0.0015, 0.0])
    r = paper.physics_row("ppo", "none", own, close)
    assert r["diff"] == pytest.approx(np.mean(close - own))
    assert r["diff_std"] == pytest.approx(np.std(close - own, ddof=1)) and r["max_abs_diff"] == pytest.approx(0.002)
    assert r["seed_std"] == pytest.approx(np.std(own, ddof=1)) and r["within_seed_noise"] is True
    assert r["paired_p"] == pytest.approx(stats.ttest_rel(close, own).pvalue)
    far = paper.physics_row("ppo", "none", own, own - 0.05)  # a shift larger than the seeds' spread (0.026)
    assert far["within_seed_noise"] is False and far["diff"] == pytest.approx(-0.05)
    assert far["paired_p"] is None  # a constant difference: no t statistic
    one = paper.physics_row("ppo", "none", own[:1], close[:1])
    assert one["within_seed_noise"] is None and one["paired_p"] is None  # one seed: no spread, no test

    per = {n: (own + i / 100).tolist() for i, n in enumerate(paper.PHYSICS_CHECK)}
    shifted = {n: (np.asarray(v) + 1e-5).tolist() for n, v in per.items()}
    rows = paper.physics_rows("ppo", per, shifted)
    assert [x["condition"] for x in rows] == [*paper.PHYSICS_CHECK, "random"]
    random = np.mean([per[n] for n in ("randomX", "randomY", "randomZ")], axis=0)
    assert rows[-1]["own_per_seed"] == pytest.approx(random) and rows[-1]["diff"] == pytest.approx(1e-5)

    md = paper.physics_check_md({"own_physics": "rigid", "other_physics": "mjx", "controller": "parity",
                                 "task": "hover", "episodes": 8, "eval_seed": 1, "rows": [r, far, one, rows[-1]]})
    assert "| method | condition | seeds | rigid | mjx |" in md and "diff = mjx − rigid" in md
    assert md.count("| ppo | none |") == 3 and "| yes |" in md and "| no |" in md and "| – |" in md
    assert "| +1e-05 ± " in md  # not +0.0000: the differences are shown
