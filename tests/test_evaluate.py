"""The evaluation suite (reforma_jax/evaluate.py): every row end to end on tiny policies, returns in [0, 1],
common random numbers across methods, the table/JSON/PNG outputs, and clear errors for bad run dirs."""

import json
from pathlib import Path

import jax
import numpy as np
import pytest

from reforma_jax import evaluate, tasks
from reforma_jax.config import build_config
from reforma_jax.policy import Policy, export_policy
from reforma_jax.rl import networks
from reforma_jax.rundir import RunDir

TINY_BUDGET = evaluate.AttackBudget(seeds=2, iterations=2, envs=16, unroll=8, minibatches=2)


def _fake_run(path, method, key, task="hover", seeds=2):
    """A run directory holding untrained exported policies (what a finished run leaves)."""
    cfg = build_config("tiny", {"method": "ppo", "task": task, "task.episode_s": 0.5})
    d = cfg.to_dict()
    d["method"] = method  # a label for the table; the policies are memoryless either way
    path.mkdir(parents=True)
    (path / "config.json").write_text(json.dumps({**d, "method": "ppo"}))
    for i in range(seeds):
        p = networks.init_params(jax.random.PRNGKey(key + i), tasks.OBS_DIM, 0, tasks.ACT_DIM, cfg.ppo.network)
        export_policy(RunDir(path).policy(i), Policy(p), {"task": task, "method": method})
    return path


@pytest.fixture(scope="module")
def suite(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    a = _fake_run(root / "a", "ppo", 0)
    b = _fake_run(root / "b", "ppo", 0)  # the same policies as a: must score identically
    c = _fake_run(root / "c", "ppo", 10)
    res = evaluate.evaluate_runs([a, b, c], episodes=8, budget=TINY_BUDGET, log=lambda *_: None)
    return root, res


def test_every_row_and_returns_in_unit_interval(suite):
    _, res = suite
    expected = list(evaluate.FIXED) + [n for n, _ in evaluate.learned_conditions()]
    assert [n for n, _ in evaluate.learned_conditions()][:3] == ["learned0.5x", "learned1x", "learned1.5x"]
    for r in res["runs"]:
        assert list(r["conditions"]) == expected and r["seeds"] == 2
        for c in r["conditions"].values():
            assert len(c["per_seed"]) == 2 and all(0.0 <= x <= 1.0 for x in c["per_seed"])
        assert set(r["categories"]) == {"noise", "random", "learned", "overall"}
        assert len(r["categories"]["overall"]["conditions"]) == 10  # none + 3 noise + 3 random + 3 learned
        assert np.array(r["per_adversary"]["learned1x:per_adversary"]).shape == (2, 2)
    assert res["attack_budget"]["env_steps_per_adversary"] == 2 * 16 * 8


def test_common_random_numbers_across_methods(suite):
    _, res = suite
    a, b, c = res["runs"]
    for name in evaluate.FIXED:  # the same policy in two run dirs: bit-identical episodes, noise included
        assert a["conditions"][name]["per_seed"] == b["conditions"][name]["per_seed"], name
    assert a["conditions"]["none"]["per_seed"] != c["conditions"]["none"]["per_seed"]
    # disturbances change the outcome (the suite really applies them)
    assert a["conditions"]["randomZ"]["per_seed"] != a["conditions"]["none"]["per_seed"]


def test_outputs_and_cli_errors(suite, tmp_path, capsys, monkeypatch):
    root, res = suite
    md = evaluate.markdown(res)
    assert md.count("\n") == 2 + 3 and "learned1x (α=0.4)" in md and "± " in md
    evaluate.plot_bars(res, tmp_path / "bars.png")
    assert (tmp_path / "bars.png").stat().st_size > 1000
    assert evaluate.main([str(tmp_path / "nope")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert evaluate.main([str(root)]) == 2
    assert "not a run directory" in capsys.readouterr().err
    _fake_run(tmp_path / "gate", "ppo", 0, task="gate", seeds=1)
    assert evaluate.main([str(root / "a"), str(tmp_path / "gate"), "--no-learned", "--episodes", "4"]) == 2
    assert "cannot share a table" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        evaluate.main([str(root / "a"), "--adv-seeds", "0"])
    assert "seeds must be >= 1" in capsys.readouterr().err
    # an output that cannot be written is named before anything is evaluated (not after every condition)
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setattr(evaluate, "evaluate_runs", lambda *a, **k: pytest.fail("evaluated before checking outputs"))
    assert evaluate.main([str(root / "a"), "--json", str(blocker / "out.json")]) == 2
    assert f"cannot write {blocker / 'out.json'}" in capsys.readouterr().err
    assert evaluate.main([str(root / "a"), "--md", str(tmp_path)]) == 2
    assert "it is a directory" in capsys.readouterr().err


def test_resume_keeps_earlier_conditions_and_recomputes_the_rest_identically(suite):
    """A stopped evaluation resumes: conditions of the earlier result are kept as they are (a sentinel proves they
    are not re-run), the missing ones come out exactly as in an uninterrupted run (same episodes, same adversary
    seeds), and an earlier result of other settings is refused."""
    root, res = suite
    c = json.loads(json.dumps(res["runs"][2]))  # run "c"
    c["conditions"]["none"]["per_seed"] = [0.123, 0.456]
    for name in ("randomZ", "learned@0.015"):
        del c["conditions"][name]
    del c["per_adversary"]["learned@0.015:per_adversary"]
    earlier = {**res, "runs": [c], "interrupted": True}
    again = evaluate.evaluate_runs([root / "c"], episodes=8, budget=TINY_BUDGET, log=lambda *_: None,
                                   previous=[earlier])
    r = again["runs"][0]
    assert r["kept_conditions"] == len(res["runs"][2]["conditions"]) - 2 and r["complete"]
    assert [e["runs"] for e in again["resumed_from"]] == [["c"]]  # the provenance of the kept conditions
    assert list(r["conditions"]) == list(res["runs"][2]["conditions"])  # the table's order
    assert r["conditions"]["none"]["per_seed"] == [0.123, 0.456]
    for name in ("randomZ", "learned@0.015"):
        assert r["conditions"][name]["per_seed"] == res["runs"][2]["conditions"][name]["per_seed"], name
    with pytest.raises(ValueError, match="episodes"):
        evaluate.evaluate_runs([root / "c"], episodes=4, budget=TINY_BUDGET, log=lambda *_: None, previous=[earlier])


def test_saved_result_keeps_every_finished_condition_through_a_kill(suite):
    """evaluate_runs(save=…), with which paper_tables.py rewrites its part after every condition: at any moment the
    saved result holds every finished condition, also those an earlier result kept for a run not reached yet, so a
    process killed while the GPU computes (no handler runs) loses only the condition it was on; resuming from the
    last saved result gives the uninterrupted numbers."""
    root, res = suite
    c = json.loads(json.dumps(res["runs"][2]))  # run "c", partly evaluated earlier
    for name in ("randomZ", "learned@0.015"):
        del c["conditions"][name]
    del c["per_adversary"]["learned@0.015:per_adversary"]
    earlier = {**res, "runs": [c], "interrupted": True}
    saved = []

    def killed(msg):  # run "a" dies right after its first learned condition was saved
        if "learned1x (" in msg:
            raise KeyboardInterrupt

    stopped = evaluate.evaluate_runs([root / "a", root / "c"], episodes=8, budget=TINY_BUDGET, log=killed,
                                     previous=[earlier], save=lambda r: saved.append(json.loads(json.dumps(r))))
    last = saved[-1]
    assert last["interrupted"] and [Path(r["run_dir"]).name for r in last["runs"]] == ["a", "c"]
    assert [r["conditions"] for r in stopped["runs"]] == [r["conditions"] for r in last["runs"]]  # = what it returns
    assert not last["runs"][1]["complete"]  # "c" lacks two conditions
    assert set(last["runs"][0]["conditions"]) == {*evaluate.FIXED, "learned1x"}
    assert last["runs"][1]["conditions"] == c["conditions"]
    again = evaluate.evaluate_runs([root / "a", root / "c"], episodes=8, budget=TINY_BUDGET, log=lambda *_: None,
                                   previous=[last])
    for got, want in zip(again["runs"], (res["runs"][0], res["runs"][2]), strict=True):
        assert got["complete"] and list(got["conditions"]) == list(want["conditions"])
        for name, v in want["conditions"].items():
            assert got["conditions"][name]["per_seed"] == v["per_seed"], name


def test_condition_cache_keeps_finished_conditions_through_an_interrupt(suite, tmp_path, monkeypatch):
    """experiments/common.condition_cache (what fig3_alpha_sweep.py and table4_herd.py resume from): an evaluation
    stopped after its first learned condition keeps what finished on disk; the resumed one evaluates only the rest
    (a sentinel proves the kept ones are not re-run) and equals an uninterrupted evaluation; the file says where
    each condition was computed, and a cache of other settings is refused."""
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "experiments"))
    import common

    root, _ = suite
    cfg, pol = evaluate.load_run(root / "c")
    kw = dict(episodes=8, budget=TINY_BUDGET, fixed=("none",), learned=[("learned1x", 0.4), ("learned0.5x", 0.2)])
    path, key = tmp_path / "cache.json", {"run": "c", "episodes": 8}

    on_disk = []

    def stop(*_):  # after the first learned condition: what a SIGKILL (no handler runs) would leave on disk
        on_disk.append(set(json.loads(path.read_text())["conditions"]))
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt), common.condition_cache(path, key) as (per, save):
        evaluate.evaluate_policies(cfg.task_config(), pol, log=stop, out=per, on_condition=save, **kw)
    kept = json.loads(path.read_text())
    assert set(kept["conditions"]) == on_disk[0] == {"none", "learned1x", "learned1x:per_adversary"}
    kept["conditions"]["none"] = [0.5, 0.5]
    path.write_text(json.dumps(kept))
    with common.condition_cache(path, key) as (per, save):
        evaluate.evaluate_policies(cfg.task_config(), pol, log=lambda *_: None, out=per, on_condition=save, **kw)
    full = evaluate.evaluate_policies(cfg.task_config(), pol, log=lambda *_: None, **kw)
    done = json.loads(path.read_text())
    assert done["conditions"]["none"] == [0.5, 0.5]
    for name in ("learned1x", "learned0.5x"):
        assert done["conditions"][name] == full[name], name
    assert [c["conditions"] for c in done["computed_on"]][1] == ["learned0.5x", "learned0.5x:per_adversary"]
    assert common.cache_devices([path]) == [d.device_kind for d in jax.devices()]
    with pytest.raises(SystemExit, match="other settings"), common.condition_cache(path, {**key, "episodes": 4}):
        pass


def test_significance_is_exact_without_ties(monkeypatch):
    """paper_tables.significance: with 10 seeds per method and no ties the Mann–Whitney p is exact (complete
    separation gives 2 / C(20, 10) = 1.1e-5, not the normal approximation's 1.8e-4); with ties it falls back to
    the approximation instead of failing."""
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "experiments"))
    import paper_tables

    def run(method, values):
        return {"method": method, "conditions": {"none": {"per_seed": list(values)}}, "categories": {}}

    (row,) = paper_tables.significance([run("ppo", np.arange(10) + 10.0), run("rarl", np.arange(10.0))])
    assert (row["a"], row["b"], row["category"], row["seeds"]) == ("ppo", "rarl", "none", [10, 10])
    assert row["mannwhitney_p"] == pytest.approx(2 / 184756) and row["diff"] == pytest.approx(10.0)
    (tied,) = paper_tables.significance([run("ppo", [1.0] * 5 + [2.0] * 5), run("rarl", [1.0] * 5 + [1.5] * 5)])
    assert 0.0 < tied["mannwhitney_p"] < 1.0
