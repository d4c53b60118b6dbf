"""The experiment scripts' arithmetic, on synthetic numbers (the scripts themselves run on a GPU: BENCHMARKS.md)."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import attack_convergence  # noqa: E402
import bench_targets  # noqa: E402
import profile_cold_start  # noqa: E402
import profile_train  # noqa: E402

sys.path.pop(0)


def test_profile_split_recovers_rollout_and_update():
    """A phase whose rollout costs 10 s and each PPO epoch 3 s: trained at 4 and 2 epochs, the split gives back 10 s
    and 12 s, and the rest is the wall time outside every phase's compile and training."""
    def summary(epochs):
        train = 10.0 + 3.0 * epochs
        return {"phase1": {"compile_s": 20.0, "train_s": train}, "compile_s": 25.0, "train_s": train + 4.0,
                "wall_s": 100.0 + train}
    r = profile_train.split(summary(4), summary(2), 4)
    assert r["rollout_s"] == pytest.approx(10.0) and r["update_s"] == pytest.approx(12.0)
    assert r["compile_s"] == 20.0 and r["rest_s"] == pytest.approx(100.0 - 25.0 - 4.0)


def test_convergence_summary_takes_the_strongest_adversary_and_the_rule():
    """Per α: the strongest adversary of each policy seed, averaged over seeds and runs, then SPEC §8's rule; the
    spread is each run's mean std across its adversaries at the last point."""
    steps = [1, 2, 3, 4, 5, 6, 7, 8]
    flat_from_4 = [0.9, 0.6, 0.4, 0.3, 0.3, 0.3, 0.3, 0.3]
    run = {"curves": {"0.4": {"env_steps": steps,  # [segments][S = 1][n = 2]: the second adversary is stronger
                              "returns": [[[r + 0.1, r]] for r in flat_from_4]}}}
    res = {"settings": {"alphas": [0.4]}, "runs": {"a": run}}
    s = attack_convergence.summarize(res, tolerance=0.005)["0.4"]
    np.testing.assert_allclose(s["strongest_mean"], flat_from_4)
    assert s["budget_env_steps"] == 6  # 0.75 · 6 = 4.5 lies on the flat part; at 5, 0.75 · 5 = 3.75 does not
    assert s["adversary_spread_at_end"] == pytest.approx([0.05])


def test_physics_check_script_names_bad_input():
    """experiments/physics_check.py is the physics stage's computation (paper.physics_rows, tested in
    tests/test_paper.py, and run on kept policies in tests/test_archive.py) for any runs: a run that is not there is
    a one-line error and exit 2."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    import physics_check

    sys.path.pop(0)
    assert physics_check.main(["/nonexistent/run"]) == 2


def test_bench_targets_reads_each_target_from_its_measurements_and_judges_it():
    """Each target's value from the measurements it needs (the herd's a ratio of two runs, the cache's cost a
    difference of two compiles); a missing or failed measurement leaves its targets unmeasured, never met."""
    m = {"hover_off": {"result": {"env_steps_per_s": 2.5e7, "compile_s": 9.0, "to_0.88_s": 12.0}},
         "hover_cold": {"result": {"compile_s": 11.0, "to_0.88_s": 14.0}},
         "hover_warm": {"result": None},  # its command failed
         "ppo_10": {"result": {"train_s": 10.0}}, "rolah_10": {"result": {"train_s": 14.0}},
         "attack": {"result": {"env_steps_per_s": 7e7}}}
    v = bench_targets.values(m)
    assert v["ppo_1seed"] == 2.5e7 and v["hover_cold"] == 14.0 and v["hover_warm"] is None
    assert v["cache_cost"] == pytest.approx(2.0) and v["herd_ratio"] == pytest.approx(1.4)
    assert v["attack_rho"] is None and v["phase2"] is None
    goals = {name: (goal, sense) for name, _, goal, sense, _ in bench_targets.TARGETS}
    judged = {name: bench_targets.met(v[name], *goals[name]) for name in goals}
    assert judged == {"ppo_1seed": "yes", "hover_cold": "no", "hover_warm": "–", "cache_cost": "no",
                      "herd_ratio": "yes", "attack": "no", "attack_rho": "–", "phase2": "–"}
    rows = bench_targets.table([{"measurements": m}, {"measurements": {}}], ["after", "before"]).splitlines()
    assert len(rows) == 2 + len(bench_targets.TARGETS)
    assert rows[2].split(" | ")[1:] == ["≥ 2e7", "2.5e7", "–", "yes", "– |"]


def test_profile_cold_start_adds_up_each_timed_step_and_tabulates_the_three_processes():
    """A wrapped step adds its seconds to its key at every call, also when it raises, and shows its arguments to the
    byte counter; the table has a row per process and a column per part, bytes in MB."""
    class Lib:
        @staticmethod
        def write(b):
            if b == b"bad":
                raise OSError("disk full")
            return len(b)

    acc, seen = {"w": 0.0}, []
    profile_cold_start._timed(Lib, "write", acc, "w", on_call=seen.append)
    assert Lib.write(b"abc") == 3
    with pytest.raises(OSError):
        Lib.write(b"bad")
    assert seen == [b"abc", b"bad"] and acc["w"] > 0.0
    rows = {"off": {"compile_s": 9.0}, "cold": {"compile_s": 11.0, "cache_write_s": 2.0, "bytes": 5e7}, "warm": {}}
    lines = profile_cold_start.table(rows).splitlines()
    assert len(lines) == 5 and lines[0].count("|") == len(profile_cold_start.COLUMNS) + 2
    cold = lines[3].split(" | ")
    assert cold[0] == "| cold" and cold[1] == "11.00" and cold[1 + profile_cold_start.COLUMNS.index("bytes")] == "50.0"
