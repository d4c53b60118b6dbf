"""Exported policies (reforma_jax/policy.py): one small file per seed that round-trips bit for bit and refuses a
damaged or mismatched file with a clear error."""

import hashlib
import json

import jax
import numpy as np
import pytest
from flax import serialization

from reforma_jax import tasks
from reforma_jax.checkpoint import CheckpointError
from reforma_jax.policy import Policy, export_policy, load_policy
from reforma_jax.rl import networks, rma


def _policy(seed: int, hidden=(16, 16), rho: bool = True) -> Policy:
    cfg = networks.NetworkConfig(actor_hidden=hidden, latent_dim=8 if rho else 0)
    params = networks.init_params(jax.random.PRNGKey(seed), tasks.OBS_DIM, 0, tasks.ACT_DIM, cfg)
    if not rho:
        return Policy(params)
    return Policy(params, rma.init_adapt(jax.random.PRNGKey(seed + 1), 40, 8, "reforma-n", 1e-3).rho, "reforma-n", 40)


@pytest.mark.parametrize("rho", [False, True], ids=["memoryless", "with-rho"])
def test_round_trip_is_one_small_file(tmp_path, rho):
    path = export_policy(tmp_path / "policy_seed0.msgpack", _policy(0, rho=rho), {"task": "gate", "seed_index": 0})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["policy_seed0.msgpack"]  # no temporary left behind
    assert path.stat().st_size < 200_000
    got, meta = load_policy(path)
    want = _policy(0, rho=rho)
    assert meta["task"] == "gate" and meta["variant"] == want.variant and got.history_len == want.history_len
    for a, b in zip(jax.tree.leaves((want.params.actor, want.params.obs_norm, want.rho)),
                    jax.tree.leaves((got.params.actor, got.params.obs_norm, got.rho)), strict=True):
        assert np.asarray(a).dtype == np.asarray(b).dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_damaged_missing_or_mismatched_files_are_clear_errors(tmp_path):
    path = export_policy(tmp_path / "p.msgpack", _policy(0), {})
    data = path.read_bytes()
    with pytest.raises(CheckpointError, match="no such file"):
        load_policy(tmp_path / "nope.msgpack")
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="not a valid exported policy"):
        load_policy(path)
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0xFF  # inside the arrays: decodes, but the checksum catches it
    path.write_bytes(bytes(flipped))
    with pytest.raises(CheckpointError, match="checksum"):
        load_policy(path)
    # arrays of a (16, 16) actor under the meta of a (32, 32) one
    small, big = (serialization.msgpack_restore(export_policy(tmp_path / f"{n}.msgpack", _policy(0, h), {})
                                                .read_bytes()) for n, h in (("s", (16, 16)), ("b", (32, 32))))
    mixed = {**big, "params": small["params"], "sha256": hashlib.sha256(small["params"]).hexdigest()}
    path.write_bytes(serialization.msgpack_serialize(mixed))
    with pytest.raises(CheckpointError, match="shape"):
        load_policy(path)
    assert json.loads(big["meta"])["network"]["actor_hidden"] == [32, 32]
