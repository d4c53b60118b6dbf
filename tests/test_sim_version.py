"""The simulator's version and physics in everything that outlives a process: the CLIs' --physics, the config's
`sim_version` (JSON round trip, an old config's default physics, reproduce's run digests), a resume of another
simulator's run refused before anything is written, the result store's keys, the kept programs and the results'
records."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reforma_jax import checkpoint, config, evaluate, reproduce, tasks, train, xla_cache
from reforma_jax.config import TrainConfig, build_config
from reforma_jax.policy import Policy, export_policy, load_policy
from reforma_jax.rl import networks
from reforma_jax.rundir import RunDir
from reforma_jax.sim.quadrotor import SIM_VERSION
from reforma_jax.store import Store


def _tiny(**over):
    return build_config("tiny", over)


def _ctx(tmp_path, physics="rigid"):
    return reproduce.Context(out=tmp_path, preset=reproduce.PRESETS["tiny"], controllers=("parity",),
                             tasks=("hover",), store=Store(tmp_path / "store"), methods=("ppo",), backend="cpu",
                             physics=physics)


def _fake_run(path, physics="rigid", seeds=1, key=0):
    """A finished run's layout (config.json and untrained exported policies)."""
    cfg = _tiny(physics=physics, **{"task.episode_s": 0.5})
    path.mkdir(parents=True)
    (path / "config.json").write_text(json.dumps(cfg.to_dict()))
    for i in range(seeds):
        p = networks.init_params(jax.random.PRNGKey(key + i), tasks.OBS_DIM, 0, tasks.ACT_DIM, cfg.ppo.network)
        export_policy(RunDir(path).policy(i), Policy(p), {"task": cfg.task, "method": cfg.method})
    return path


# --- the CLIs -------------------------------------------------------------------------------------------------------
def test_train_cli_takes_physics_into_the_config(monkeypatch, capsys):
    seen = []

    def fake_run(cfg, run_dir, **kw):
        seen.append(cfg)
        raise checkpoint.CheckpointError("stop here")

    monkeypatch.setattr(train, "run", fake_run)
    for argv, want in ((["--physics", "mjx"], "mjx"), (["--physics", "rigid"], "rigid"), ([], "rigid")):
        assert train.main(["hover", "--preset", "tiny", "--method", "ppo", "--no-cache", "--no-progress",
                           *argv]) == 2
        assert seen[-1].physics == want
    assert "/ parity / rigid:" in capsys.readouterr().out
    text = " ".join(train._parser().format_help().split())
    assert "rigid (default)" in text and "mjx.step" in text


@pytest.mark.parametrize("main", [lambda a: train.main(["hover", *a]),
                                  lambda a: reproduce.main(["--out", "unused", "--dry-run", *a])])
def test_a_bad_physics_is_a_clear_cli_error(main, capsys):
    with pytest.raises(SystemExit) as e:
        main(["--physics", "bullet"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "--physics: invalid choice: 'bullet'" in err and "Traceback" not in err


def test_reproduce_physics_goes_into_every_run_and_the_plan(tmp_path, capsys):
    rigid, mjx = _ctx(tmp_path), _ctx(tmp_path, "mjx")
    for ctx in (rigid, mjx):
        cfgs = [cfg for cfg, _ in reproduce.table_runs(ctx).values()] + [reproduce.table4_config(ctx, 10, "30%")]
        assert {c.physics for c in cfgs} == {ctx.physics}
        assert reproduce._provenance(ctx, "x")["physics"] == ctx.physics
    assert reproduce.run_of(rigid, "parity", "hover", "ppo")[1] != reproduce.run_of(mjx, "parity", "hover", "ppo")[1]
    assert reproduce.main(["--out", str(tmp_path / "p"), "--preset", "tiny", "--controllers", "parity", "--tasks",
                           "hover", "--methods", "ppo", "--dry-run", "--no-cache", "--physics", "mjx"]) == 0
    assert "controllers parity, physics mjx, tasks hover" in capsys.readouterr().out


# --- the config's version -------------------------------------------------------------------------------------------
def test_the_config_carries_its_simulator_version():
    for cfg in (_tiny(), _tiny(physics="mjx"), _tiny(method="reforma", controller="cascade")):
        d = cfg.to_dict()
        assert d["sim_version"] == SIM_VERSION and d["physics"] == cfg.physics
        assert TrainConfig.from_dict(d) == cfg
        assert TrainConfig.from_dict(json.loads(json.dumps(d))).to_dict() == d
    old = _tiny().to_dict()
    del old["sim_version"], old["physics"]  # a config.json written before either field: the runs all flew mjx.step
    assert TrainConfig.from_dict(old).physics == "mjx"
    assert TrainConfig.from_dict({**old, "physics": "rigid"}).physics == "rigid"
    with pytest.raises(ValueError, match=f"sim_version {SIM_VERSION + 1} is newer .*version {SIM_VERSION}"):
        TrainConfig.from_dict({**old, "sim_version": SIM_VERSION + 1})
    with pytest.raises(ValueError, match="unknown option 'sim_version'"):
        build_config("tiny", {"sim_version": 1})


def test_a_run_directory_s_digest_changes_with_physics_and_the_simulator_version(tmp_path, monkeypatch):
    ctx = _ctx(tmp_path)
    cfg = _tiny()
    here = reproduce.run_dir(ctx, cfg)
    assert reproduce.run_dir(ctx, cfg) == here
    assert reproduce.run_dir(ctx, _tiny(physics="mjx")) != here
    monkeypatch.setattr(config, "SIM_VERSION", SIM_VERSION + 1)
    assert reproduce.run_dir(ctx, cfg) != here


# --- resume ---------------------------------------------------------------------------------------------------------
def test_a_run_of_an_older_simulator_is_not_continued_and_not_touched(tmp_path, capsys):
    cfg = _tiny(seeds=1)
    d = tmp_path / "run"
    part = train.run(cfg, d, progress=False, max_chunks=1)
    assert part["interrupted"] and part["physics"] == "rigid" and part["sim_version"] == SIM_VERSION
    rd = RunDir(d)
    current = rd.config.read_text()
    old = json.loads(current)
    del old["sim_version"]
    rd.config.write_text(json.dumps(old))
    before = {p: p.stat().st_mtime_ns for p in d.rglob("*")}
    message = (f"{d} was trained under simulator version 1 (its env state held an mjx.Data); this reforma_jax steps "
               f"version {SIM_VERSION} and cannot continue it: train it again, or evaluate its exported policies")
    with pytest.raises(checkpoint.CheckpointError) as e:
        train.run(cfg, d, progress=False, resume=True)
    assert str(e.value) == message
    # phase 2 from it as a phase-1 twin: refused too, before the new run's directory exists
    with pytest.raises(checkpoint.CheckpointError, match="simulator version 1"):
        train.run(_tiny(seeds=1, method="reforma-n"), tmp_path / "twin", progress=False, phase1_from=d)
    assert not (tmp_path / "twin").exists()
    # the CLI: one line, no traceback
    with pytest.raises(SystemExit) as e:
        train.main(["hover", "--resume", str(d), "--no-cache", "--no-progress"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and message in err and "Traceback" not in err
    assert rd.config.read_text() == json.dumps(old)
    assert {p: p.stat().st_mtime_ns for p in d.rglob("*")} == before
    # a newer simulator's run: refused as well
    rd.config.write_text(json.dumps({**old, "sim_version": SIM_VERSION + 1}))
    with pytest.raises(checkpoint.CheckpointError, match=f"simulator version {SIM_VERSION + 1}; .*cannot continue"):
        train.run(cfg, d, progress=False, resume=True)
    # this simulator's run resumes, and its records name the physics
    rd.config.write_text(current)
    done = train.run(cfg, d, progress=False, resume=True)
    assert not done["interrupted"] and done["resumed_from_iteration"] == cfg.iters_per_chunk
    assert done["physics"] == json.loads(rd.summary.read_text())["physics"] == "rigid"
    meta = load_policy(rd.policy(0))[1]
    assert meta["physics"] == "rigid" and meta["config"]["sim_version"] == SIM_VERSION


# --- the result store -----------------------------------------------------------------------------------------------
def test_store_units_are_keyed_by_physics_and_simulator_version(tmp_path, monkeypatch):
    d = _fake_run(tmp_path / "run")
    cfg, policies = evaluate.load_run(d)
    kw = dict(episodes=4, seed=1, fixed=("none", "noiseX"), learned=[("learned1x", 0.4)],
              budget=evaluate.AttackBudget(seeds=1, iterations=1, envs=16))
    rigid = cfg.task_config()
    mjx = TrainConfig.from_dict({**cfg.to_dict(), "physics": "mjx"}).task_config()
    store = Store(tmp_path / "store")

    def keep(task_cfg):
        env = evaluate.evaluation_env(task_cfg, policies.history_len)
        for dets in evaluate.condition_units(env, policies, **kw).values():
            for det in dets:
                assert det["sim_version"] == evaluate.SIM_VERSION and det["task"]["sim"]["physics"] == \
                    task_cfg.sim.physics
                store.put(det, {"return": 0.5})

    keep(mjx)
    assert evaluate.pending_units(mjx, policies, store, **kw) == 0
    assert evaluate.pending_units(rigid, policies, store, **kw) == 3  # a unit of mjx physics is not rigid's
    monkeypatch.setattr(evaluate, "SIM_VERSION", 1)  # units that the version-1 simulator computed
    keep(rigid)
    assert evaluate.pending_units(rigid, policies, store, **kw) == 0
    monkeypatch.setattr(evaluate, "SIM_VERSION", SIM_VERSION)
    assert evaluate.pending_units(rigid, policies, store, **kw) == 3  # are not this simulator's


def test_fig4_s_store_key_names_physics_and_simulator_version(tmp_path):
    d = _fake_run(tmp_path / "run", physics="mjx")
    key = reproduce._fig4_key(_ctx(tmp_path), d)
    assert key["sim_version"] == SIM_VERSION and key["physics"] == "mjx"


def test_runs_of_different_physics_cannot_share_a_table(tmp_path):
    a, b = _fake_run(tmp_path / "a"), _fake_run(tmp_path / "b", physics="mjx")
    with pytest.raises(ValueError, match=r"cannot share a table.*physics \['mjx', 'rigid'\]"):
        evaluate.evaluate_runs([a, b], episodes=2, learned=False, log=lambda *_: None)


def test_an_evaluation_names_its_physics(tmp_path):
    d = _fake_run(tmp_path / "run")
    res = evaluate.evaluate_runs([d], episodes=2, learned=False, log=lambda *_: None)
    assert res["physics"] == "rigid" and res["controller"] == "parity" and res["sim_version"] == SIM_VERSION
    assert set(res["runs"][0]["conditions"]) == set(evaluate.FIXED)


# --- the kept programs ----------------------------------------------------------------------------------------------
def test_a_kept_program_is_keyed_by_the_simulator_version(monkeypatch):
    monkeypatch.setenv("REFORMA_JAX_KEEP_TRACED", "1")  # the suite runs with it off (conftest.py)
    tag = f"test-simver-{np.random.default_rng().integers(1 << 30)}"
    folder = Path(jax.config.jax_compilation_cache_dir) / "exported"
    x = jnp.arange(4.0)
    xla_cache.compile_program(lambda v: v * 2, (x,), key={"run": 1}, name=tag)
    xla_cache.compile_program(lambda v: v * 2, (x,), key={"run": 1}, name=tag)
    assert len(list(folder.glob(f"{tag}-*.jaxexport"))) == 1
    monkeypatch.setattr(xla_cache, "SIM_VERSION", SIM_VERSION + 1)
    f = xla_cache.compile_program(lambda v: v * 2, (x,), key={"run": 1}, name=tag)
    assert len(list(folder.glob(f"{tag}-*.jaxexport"))) == 2 and np.array_equal(f(x), x * 2)


def test_task_physics_and_controller_set_the_run_s_own_fields():
    """`--set task.physics=mjx` is the run's `physics` (as `--physics mjx`), not a second value beside it."""
    cfg = build_config("tiny", {"task.physics": "mjx", "task.controller": "cascade"})
    assert (cfg.physics, cfg.controller) == ("mjx", "cascade")
    assert (cfg.task_config().sim.physics, cfg.task_config().sim.controller) == ("mjx", "cascade")
    with pytest.raises(ValueError, match="both set physics"):
        build_config("tiny", {"task.physics": "mjx", "physics": "rigid"})
    with pytest.raises(ValueError, match="unknown physics 'bullet'; valid: rigid, mjx"):
        build_config("tiny", {"physics": "bullet"})
