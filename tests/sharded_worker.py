"""Run by tests/test_sharding.py in a subprocess, because XLA_FLAGS must ask for several CPU devices before jax is
imported: `chunks` training chunks of a tiny config on a mesh of `devices` devices, from a given initial carry.

    XLA_FLAGS=--xla_force_host_platform_device_count=4 python tests/sharded_worker.py CFG.json DEVICES IN.pkl OUT.pkl \
        CKPT_DIR

CFG.json: build_config("tiny", overrides) overrides plus "chunks"; IN.pkl: the host copy of the initial carry (the
seeds-stacked TrainCarry); OUT.pkl gets {"learner", "reward", "mesh", "env_obs_spec", "env_obs_devices",
"actor_spec"} (host copies of the final learner and the per-iteration reward, and where the carry lived); CKPT_DIR
a checkpoint of the final (sharded) carry.
"""

import json
import pickle
import sys

import jax

from reforma_jax import checkpoint, train
from reforma_jax import sharding as shd
from reforma_jax.config import build_config


def main() -> None:
    over = json.loads(open(sys.argv[1]).read())
    chunks = int(over.pop("chunks"))
    devices = int(sys.argv[2])
    with open(sys.argv[3], "rb") as f:
        host0 = pickle.load(f)
    cfg = build_config("tiny", over)
    mesh = shd.make_mesh(cfg, devices)
    program = train.make_train(cfg, mesh)
    carry = shd.place(mesh, host0)
    chunk = train.compile_phase(program, carry)[0]
    rewards = []
    for _ in range(chunks):
        carry, m = chunk(carry)
        rewards.append(m["reward"])
    out = {"learner": jax.device_get(carry.learner), "reward": jax.device_get(rewards), "mesh": shd.describe(mesh),
           "env_obs_spec": str(carry.env_state.obs.sharding.spec),
           "env_obs_devices": len(carry.env_state.obs.sharding.device_set),
           "actor_spec": str(carry.learner.params.actor["params"]["mlp"]["Dense_0"]["kernel"].sharding.spec)}
    with open(sys.argv[4], "wb") as f:
        pickle.dump(out, f)
    checkpoint.save(sys.argv[5], chunks * cfg.iters_per_chunk, carry, cfg.to_dict())


if __name__ == "__main__":
    main()
