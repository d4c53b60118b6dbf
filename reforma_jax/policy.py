"""Exported policies: the obs normalizer plus the actor, small and self-describing (`policy_meta.json`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

from reforma_jax import checkpoint
from reforma_jax.rl import networks
from reforma_jax.rl.networks import ACParams, NetworkConfig

META = "policy_meta.json"


def export_policy(path: str | Path, params: ACParams, meta: dict[str, Any]) -> Path:
    """Write the deployable part of `params` (actor + normalizer; not the critic) to `path`."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    cfg = params.cfg
    obs_dim = params.obs_norm.mean.shape[-1]
    act_dim = params.actor["params"]["log_std"].shape[-1]
    meta = {**meta, "obs_dim": obs_dim, "act_dim": act_dim,
            "network": {"actor_hidden": list(cfg.actor_hidden), "init_log_std": cfg.init_log_std,
                        "obs_clip": cfg.obs_clip, "obs_std_min": cfg.obs_std_min}}
    checkpoint.save_pytree(path / "params", {"actor": params.actor, "obs_norm": params.obs_norm}, meta,
                           overwrite=True)
    tmp = path / (META + ".tmp")
    tmp.write_text(json.dumps(meta, indent=2))
    tmp.replace(path / META)
    return path


def load_policy(path: str | Path) -> tuple[ACParams, dict[str, Any]]:
    """Load an exported policy → (params usable with `networks.deterministic_action`, meta)."""
    path = Path(path)
    if not (path / META).is_file():
        raise checkpoint.CheckpointError(f"{path} is not an exported policy (no {META})")
    try:
        meta = json.loads((path / META).read_text())
        net = meta["network"]
        cfg = NetworkConfig(actor_hidden=tuple(net["actor_hidden"]), init_log_std=net["init_log_std"],
                            obs_clip=net["obs_clip"], obs_std_min=net["obs_std_min"])
        obs_dim, act_dim = int(meta["obs_dim"]), int(meta["act_dim"])
    except (ValueError, KeyError, TypeError) as e:
        raise checkpoint.CheckpointError(f"{path / META} is corrupt: {e}") from None
    template = networks.init_params(jax.random.PRNGKey(0), obs_dim, 0, act_dim, cfg)
    tree, _ = checkpoint.load_pytree(path / "params", {"actor": template.actor, "obs_norm": template.obs_norm})
    return template.replace(actor=tree["actor"], obs_norm=tree["obs_norm"]), meta


def act_fn(params: ACParams):
    """obs [..., obs_dim] → deterministic action tanh(mean) [..., act_dim]."""
    return lambda obs: networks.deterministic_action(params, jnp.asarray(obs, jnp.float32))
