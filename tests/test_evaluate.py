"""The evaluation suite (reforma_jax/evaluate.py): every row end to end on tiny policies, returns in [0, 1],
common random numbers across methods, the table/JSON/PNG outputs, and clear errors for bad run dirs."""

import dataclasses
import json
import signal
import subprocess
import sys

import jax
import numpy as np
import pytest

from reforma_jax import evaluate, tasks
from reforma_jax.config import build_config
from reforma_jax.policy import Policy, export_policy
from reforma_jax.rl import networks
from reforma_jax.rundir import RunDir
from reforma_jax.store import Store

TINY_BUDGET = evaluate.AttackBudget(seeds=2, iterations=2, envs=16, unroll=8, minibatches=2, select_episodes=8)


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


def test_a_stopped_evaluation_resumes_exactly_from_the_store(suite, tmp_path):
    """Each policy seed × condition is a unit of the result store: an evaluation stopped after its first learned
    condition keeps what finished; the same call continues, computing only the rest (a sentinel written into a kept
    unit proves it is not re-run), and gives the uninterrupted numbers."""
    root, res = suite
    store = Store(tmp_path / "store")

    def stop(msg):
        if "learned1x (" in msg:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        evaluate.evaluate_runs([root / "c"], episodes=8, budget=TINY_BUDGET, log=stop, store=store)
    kept = store.units()
    # 2 seeds each; a learned unit is keyed by its α (learned1x: α_train), not by its name
    assert {(u["key"]["condition"], u["key"].get("alpha")) for u in kept} == {
        *((n, None) for n in evaluate.FIXED), ("learned", evaluate.alpha_key(evaluate.ALPHA_TRAIN))}
    assert len(kept) == 2 * (len(evaluate.FIXED) + 1)
    none0 = next(u for u in kept if u["key"]["condition"] == "none")
    store.put(none0["key"], {"return": 0.123})  # a sentinel: the resumed evaluation must read it, not recompute
    again = evaluate.evaluate_runs([root / "c"], episodes=8, budget=TINY_BUDGET, log=lambda *_: None,
                                   store=Store(tmp_path / "store"))
    (r,), want = again["runs"], res["runs"][2]
    assert list(r["conditions"]) == list(want["conditions"])  # the table's order
    assert 0.123 in r["conditions"]["none"]["per_seed"]
    for name, v in want["conditions"].items():
        if name != "none":
            assert r["conditions"][name]["per_seed"] == v["per_seed"], name
    assert r["per_adversary"] == want["per_adversary"]


def test_a_changed_setting_recomputes_only_what_it_changes(suite, tmp_path):
    root, _ = suite
    kw = dict(episodes=8, log=lambda *_: None, literal=False)
    first = Store(tmp_path / "store")
    got = evaluate.evaluate_runs([root / "a"], budget=TINY_BUDGET, store=first, **kw)
    assert first.hits == 0 and first.puts == 2 * (len(evaluate.FIXED) + 3)
    same = Store(tmp_path / "store")  # a second identical call computes nothing
    evaluate.evaluate_runs([root / "a"], budget=TINY_BUDGET, store=same, **kw)
    assert same.puts == 0 and same.hits == first.puts
    other = Store(tmp_path / "store")  # another attack budget: only the learned conditions are recomputed
    evaluate.evaluate_runs([root / "a"], budget=dataclasses.replace(TINY_BUDGET, iterations=3), store=other, **kw)
    assert other.hits == 2 * len(evaluate.FIXED) and other.puts == 2 * 3
    # the same policies in another run directory are the same units (the key is the policy's fingerprint)
    moved = Store(tmp_path / "store")
    evaluate.evaluate_runs([root / "b"], budget=TINY_BUDGET, store=moved, **kw)
    assert moved.puts == 0
    # a learned condition is its α, not its name: Fig. 3's α = 0.4 is Table II's learned1x (1.0 × α_train)
    cfg, policies = evaluate.load_run(root / "a")
    renamed = Store(tmp_path / "store")
    evaluate.evaluate_policies(cfg.task_config(), policies, episodes=8, fixed=(), learned=[("learned@0.4", 0.4)],
                               budget=TINY_BUDGET, store=renamed, log=lambda *_: None)
    assert renamed.puts == 0 and renamed.hits == 2
    fresh = evaluate.evaluate_policies(cfg.task_config(), policies, episodes=8, fixed=(),  # no store: computed
                                       learned=[("learned@0.4", 0.4)], budget=TINY_BUDGET, log=lambda *_: None)
    assert fresh["learned@0.4"] == got["runs"][0]["conditions"]["learned1x"]["per_seed"]  # the same numbers


KILLED_WRITER = """
import os, signal, sys
from reforma_jax import store as S
st = S.Store(sys.argv[1])
st.put({"unit": 1}, {"return": 0.5})
real = os.replace
def die(src, dst):  # the second unit's file is written, then the writer dies before it takes its place
    os.kill(os.getpid(), signal.SIGKILL)
os.replace = die
st.put({"unit": 2}, {"return": 0.7, "pad": "x" * 100000})
"""


def test_a_writer_killed_mid_write_leaves_the_store_readable(tmp_path):
    p = subprocess.run([sys.executable, "-c", KILLED_WRITER, str(tmp_path)], capture_output=True, timeout=120)
    assert p.returncode == -signal.SIGKILL, p.stderr.decode()[-2000:]
    assert list(tmp_path.glob("units/*/*.tmp"))  # the half-done unit is only a temporary file
    st = Store(tmp_path)
    assert st.get({"unit": 1}) == {"return": 0.5} and st.get({"unit": 2}) is None  # unit 2 is to be recomputed
    assert [u["value"] for u in st.units()] == [{"return": 0.5}]
    st.put({"unit": 2}, {"return": 0.7})
    assert Store(tmp_path).get({"unit": 2}) == {"return": 0.7}
    (next(tmp_path.glob("units/*/*.json"))).write_text('{"key": ')  # a damaged unit reads as missing
    assert sum(Store(tmp_path).get({"unit": u}) is None for u in (1, 2)) == 1
