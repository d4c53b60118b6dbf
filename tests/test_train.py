"""The trainer: CLI validation, vmapped seeds, checkpoint/resume equality, and a tiny run that learns to hover."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import SUITE_XLA_FLAGS  # the suite's compile flags, which this test's subprocess drops

from reforma_jax import checkpoint, runlog, train
from reforma_jax.config import build_config, parse_value
from reforma_jax.policy import act_fn, load_policy
from reforma_jax.rl import rollout
from reforma_jax.rundir import RunDir


def _tiny(**over):
    return build_config("tiny", over)


# --- CLI ------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("argv, msg", [
    (["hover", "--steps", "-5"], "--steps must be a positive"),
    (["hover", "--num-envs", "0"], "num-envs must be >= 1"),
    (["hover", "--num-envs", "15", "--preset", "tiny", "--set", "unroll=1"], "not divisible by num_minibatches"),
    (["hover", "--method", "sac"], "unknown method 'sac'; valid: ppo"),
    (["hover", "--method", "reforma", "--set", "history_len=20"], "history-len must be >= 40"),
    (["hover", "--method", "ppo", "--set", "latent_dim=8"], "latent_dim is REFORMA's"),
    (["hovr"], "unknown task 'hovr'; valid: hover, gate, hover-takeoff"),
    (["hover", "--controller", "pid"], "unknown controller mode"),
    (["hover", "--set", "lr=-1"], "lr > 0"),
    (["hover", "--set", "warp_speed=9"], "unknown option 'warp_speed'"),
    (["hover", "--seeds", "0"], "seeds must be >= 1"),
    (["hover", "--set", "lr=oops"], "option 'lr' expects a number, got 'oops'"),
    (["hover", "--set", "num_envs=1.5"], "option 'num_envs' expects an integer, got 1.5"),
    (["hover", "--set", "actor_hidden=32,x"], "option 'actor_hidden' expects a comma-separated list of integers"),
    (["hover", "--set", "task.ctrl_hz=fast"], "option 'task.ctrl_hz' expects an integer, got 'fast'"),
    (["hover", "--set", "normalize_advantages=1"], "option 'normalize_advantages' expects true or false, got 1"),
])
def test_bad_cli_input_is_a_clear_error(argv, msg, capsys):
    with pytest.raises(SystemExit) as e:
        train.main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert msg in err and "Traceback" not in err


def test_bad_cli_input_subprocess_no_traceback(tmp_path):
    p = subprocess.run([sys.executable, "-m", "reforma_jax.train", "hover", "--steps", "-1"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "--steps must be a positive" in p.stderr and "Traceback" not in p.stderr
    p = subprocess.run([sys.executable, "-m", "reforma_jax.train", "hover", "--resume", str(tmp_path)],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "not a run directory" in p.stderr and "Traceback" not in p.stderr


# --- seeds ----------------------------------------------------------------------------------------------------
def test_vmapped_seeds_differ_and_equal_single_seed_runs():
    cfg2 = _tiny(seeds=2)
    tr = train.make_train(cfg2)
    chunk = jax.jit(jax.vmap(tr.chunk))
    carry2, m2 = chunk(tr.init_seeds(train.seed_keys_for(cfg2)))
    p2 = carry2.learner.params.actor
    leaves = jax.tree.leaves(p2)
    assert any(not np.allclose(x[0], x[1]) for x in leaves)  # the two seeds differ
    for i in range(2):
        cfg1 = _tiny(seeds=1, seed=i)
        carry1, m1 = chunk(tr.init_seeds(train.seed_keys_for(cfg1)))
        for a, b in zip(jax.tree.leaves(carry1.learner.params.actor), leaves, strict=True):
            # float32 reductions batch differently under vmap; the gap stays far below the seed-to-seed one
            gap = np.abs(np.asarray(a[0]) - np.asarray(b[i])).max()
            assert gap < 3e-4 and gap < 0.01 * np.abs(np.asarray(b[0]) - np.asarray(b[1])).max(), gap
        np.testing.assert_allclose(np.asarray(m1["reward"][0]), np.asarray(m2["reward"][i]), rtol=1e-4)


# --- checkpoints and resume ----------------------------------------------------------------------------------
def _final_state(run_dir, cfg):
    template = train.make_train(cfg).init_seeds(train.seed_keys_for(cfg))
    state, saved_cfg, step = checkpoint.restore(run_dir / "checkpoints", template)
    return state, saved_cfg, step


def test_resume_equals_uninterrupted_run_bit_for_bit(tmp_path):
    cfg = _tiny(seeds=2)
    full = train.run(cfg, tmp_path / "full", progress=False)
    part = train.run(cfg, tmp_path / "part", progress=False, max_chunks=2)
    assert part["interrupted"] and not full["interrupted"]
    with pytest.raises(checkpoint.CheckpointError, match="already holds a run"):
        train.run(cfg, tmp_path / "part", progress=False)
    resumed = train.run(cfg, tmp_path / "part", progress=False, resume=True)
    assert resumed["resumed_from_iteration"] == 2 * cfg.iters_per_chunk and not resumed["interrupted"]
    a, cfg_a, step_a = _final_state(tmp_path / "full", cfg)
    b, cfg_b, step_b = _final_state(tmp_path / "part", cfg)
    assert step_a == step_b == cfg.num_chunks * cfg.iters_per_chunk and cfg_a == cfg_b == cfg.to_dict()
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert full["normalized_return_per_seed"] == resumed["normalized_return_per_seed"]
    rows = runlog.read_jsonl(tmp_path / "part" / "metrics.jsonl")
    assert [r["iteration"] for r in rows] == list(range(1, cfg.num_chunks * cfg.iters_per_chunk + 1))
    for f in ("config.json", "versions.json", "learning_curve.png", "summary.json", "evals.json"):
        assert (tmp_path / "full" / f).is_file(), f
    # a mismatched config is refused with a clear error, not silently restarted
    with pytest.raises(checkpoint.CheckpointError, match="num_envs"):
        train.run(_tiny(seeds=2, num_envs=32), tmp_path / "part", progress=False, resume=True)
    # the exported policy reproduces the trained policy's deterministic evaluation
    policy, meta = load_policy(RunDir(tmp_path / "full").policy(1))
    assert meta["task"] == "hover" and meta["obs_dim"] == 20
    env = train.make_train(cfg).env
    keys = train.eval_keys_for(cfg, seed_index=1)  # seed 1's own episodes
    ret = jax.jit(lambda k: rollout.episode_returns(env, act_fn(policy), k))(keys)
    assert float(jnp.mean(ret)) == pytest.approx(full["normalized_return_per_seed"][1], abs=1e-5)


# --- learning -------------------------------------------------------------------------------------------------
def test_tiny_hover_run_learns(tmp_path):
    """A small CPU run of 2 seeds (the CLI, in a subprocess) lifts the deterministic normalized return above the
    untrained policies', compared on the same evaluation episodes; the CLI's persistent cache keeps its traced
    programs.

    Margin, measured with this config (2-core AMD EPYC, jax 0.10.2, mujoco 4.2.0; `--seeds 8`): the gain over the
    untrained policy of each seed after 0.8M env steps was 0.056–0.126 (mean 0.090, sd 0.026), and 0.038–0.169 over
    every evaluation from 0.6M to 1.6M steps. The run is chaotic: XLA:CPU code generation differs from host to host,
    so a host acts like another seed. The test asserts a mean gain over 2 seeds above 0.03 (2.3 sd of one seed,
    3.3 sd of a 2-seed mean, below the mean gain) and that each seed gains. That study flew `physics="mjx"`; under
    the closed form (the default since simulator version 2) one run of this test gave gains of 0.097 and 0.056
    (untrained 0.674 / 0.670, 2026-12-25): within the study's range, not a new study. The subprocess compiles with XLA's
    default optimization: this test is mostly run time, and conftest turns LLVM's expensive passes off for the
    compile-bound rest of the suite."""
    sets = {"unroll": "16", "iters_per_chunk": "49", "eval_episodes": "64", "checkpoint_every": "100", "lr": "1e-3",
            "actor_hidden": "32,32", "critic_hidden": "64,64", "num_minibatches": "4", "num_epochs": "4"}
    over = {k: parse_value(v) for k, v in sets.items()}
    cfg = build_config("tiny", {"num_envs": 128, "total_steps": 800_000, "seeds": 2, **over})
    tr = train.make_train(cfg)
    ev = jax.jit(lambda k, keys: jnp.mean(tr.evaluate(tr.init(k), keys)))
    untrained = np.array([float(ev(k, train.eval_keys_for(cfg, i)))  # each seed on the run's own episodes
                          for i, k in enumerate(train.seed_keys_for(cfg))])
    flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split() if f not in SUITE_XLA_FLAGS)
    cmd = [sys.executable, "-m", "reforma_jax.train", "hover", "--method", "ppo", "--preset", "tiny", "--num-envs",
           "128", "--steps", "800000", "--seeds", "2", "--out", str(tmp_path / "learn"), "--no-progress",
           *[a for k, v in sets.items() for a in ("--set", f"{k}={v}")]]
    cache = tmp_path / "xla"  # the CLI's persistent cache, on by default
    p = subprocess.run(cmd, env={**os.environ, "XLA_FLAGS": flags, "REFORMA_JAX_XLA_CACHE": str(cache),
                                 "REFORMA_JAX_KEEP_TRACED": "1"},  # the CLI's default (the suite turns it off)
                       capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    kept = sorted(f.name.split("-")[0] for f in (cache / "exported").glob("*.jaxexport"))
    assert kept == ["chunk", "evaluate"], kept  # the traced programs kept beside the compiled ones
    s = json.loads((tmp_path / "learn" / "summary.json").read_text())
    assert json.loads((tmp_path / "learn" / "config.json").read_text()) == cfg.to_dict()  # the same run as `cfg`
    gain = np.asarray(s["normalized_return_per_seed"]) - untrained
    print(f"\nuntrained {untrained.round(3)} → trained {np.round(s['normalized_return_per_seed'], 3)} "
          f"after {s['env_steps_per_seed']:,} env steps ({s['wall_s']:.0f} s)")
    assert gain.mean() > 0.03 and gain.min() > 0, gain
