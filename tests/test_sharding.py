"""Several devices (reforma_jax/sharding.py): the --devices option and its divisibility rules, and a sharded run
that equals the single-device run (4 virtual CPU devices, in a subprocess: XLA_FLAGS must precede jax's import)."""

import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from reforma_jax import checkpoint, train
from reforma_jax import sharding as shd
from reforma_jax.config import build_config

REPO = Path(__file__).resolve().parents[1]


def test_mesh_shape_and_divisibility_rules():
    assert shd.mesh_shape(1, 4) == (1, 4) and shd.mesh_shape(2, 4) == (2, 2) and shd.mesh_shape(10, 8) == (2, 4)
    shd.check(build_config("tiny", {"num_envs": 16}), (1, 4))
    with pytest.raises(ValueError, match="num-envs = 18 must be divisible by the 4 env shards"):
        shd.check(build_config("tiny", {"num_envs": 18}), (1, 4))
    # a herd with k = 2: each attacker group of N/k envs is split over the env devices → N a multiple of 2 × 4
    with pytest.raises(ValueError, match=r"num-envs / worst-k = 12 / 2 = 6 .* multiple of 8"):
        shd.check(build_config("tiny", {"method": "rolah", "worst_k": 2, "num_envs": 12}), (1, 4))
    shd.check(build_config("tiny", {"method": "rolah", "worst_k": 2, "num_envs": 12, "seeds": 2}), (2, 2))
    # a preset's env count is rounded down to fit the env shards (k = 3, 8 shards: a multiple of 24)
    assert build_config("gpu", {"method": "rolah"}, env_shards=8).num_envs == 4080
    assert build_config("gpu", {"method": "rolah"}).num_envs == 4095
    with pytest.raises(ValueError, match="devices = 99 but only 1 local"):
        shd.resolve_devices(99)
    with pytest.raises(ValueError, match="positive integer"):
        shd.resolve_devices(0)
    assert shd.resolve_devices(None) == len(jax.local_devices())


def test_devices_cli_errors(capsys):
    with pytest.raises(SystemExit) as e:
        train.main(["hover", "--preset", "tiny", "--devices", "99"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "devices = 99 but only" in err and "Traceback" not in err


def test_sharded_run_equals_single_device_run(tmp_path):
    """2 seeds on 4 devices (mesh 2 seed shards × 2 env shards) vs 1 device: the same 2 tiny PPO chunks from the same
    initial carry give the same parameters up to float summation order. The 1-device program is the one
    test_train's resume test compiles (same config), so in a full session only the 4-device one is new."""
    over = {"seeds": 2}
    cfg = build_config("tiny", over)
    mesh = shd.make_mesh(cfg, 1)
    program = train.make_train(cfg, mesh)
    host0 = program.init_seeds(train.seed_keys_for(cfg))
    (tmp_path / "cfg.json").write_text(json.dumps({**over, "chunks": 2}))
    (tmp_path / "in.pkl").write_bytes(pickle.dumps(host0))
    cache = jax.config.jax_compilation_cache_dir
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4".strip()
    env = {**os.environ, "XLA_FLAGS": flags, "PYTHONPATH": str(REPO),
           **({"JAX_COMPILATION_CACHE_DIR": cache, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0.5"}
              if cache else {})}
    files = [str(tmp_path / f) for f in ("cfg.json", "in.pkl", "out.pkl", "ckpt")]
    p = subprocess.Popen([sys.executable, str(REPO / "tests" / "sharded_worker.py"), files[0], "4", *files[1:]],
                         env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    # meanwhile, the reference on this process's single device
    carry = shd.place(mesh, host0)
    chunk = train.compile_phase(program, carry)[0]
    rewards = []
    for _ in range(2):
        carry, m = chunk(carry)
        rewards.append(m["reward"])
    ref_learner, ref_reward = jax.device_get(carry.learner), jax.device_get(rewards)
    log, _ = p.communicate(timeout=900)
    assert p.returncode == 0, log[-4000:]
    out = pickle.loads((tmp_path / "out.pkl").read_bytes())
    # it really ran sharded: env state over all 4 devices, parameters split by seed only
    assert out["mesh"]["seed_shards"] == 2 and out["mesh"]["env_shards"] == 2
    assert out["env_obs_spec"] == "P('seeds', 'envs')" and out["env_obs_devices"] == 4
    assert out["actor_spec"] == "P('seeds',)"
    np.testing.assert_allclose(np.asarray(out["reward"]), np.asarray(ref_reward), rtol=1e-5, atol=1e-6)
    paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(ref_learner)[0]]
    for path, a, b in zip(paths, jax.tree.leaves(ref_learner), jax.tree.leaves(out["learner"]), strict=True):
        # Adam turns float-order noise in near-zero gradients into steps of up to lr: a few 1e-5 after 4 updates;
        # a semantic difference (other envs, other minibatches) moves parameters by ~1e-3 and more
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=2e-4, err_msg=path)
    # the 4-device checkpoint resumes on 1 device: restored onto the 1-device template, bit for bit, and runs on
    restored, _, step = checkpoint.restore(tmp_path / "ckpt", shd.place(mesh, host0))
    assert step == 2 * cfg.iters_per_chunk and restored.env_state.obs.sharding.mesh == mesh
    for x, y in zip(jax.tree.leaves(restored.learner), jax.tree.leaves(out["learner"]), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    carry, _ = chunk(shd.place(mesh, restored))
    assert np.isfinite(np.asarray(carry.learner.params.actor["params"]["mlp"]["Dense_0"]["kernel"])).all()
