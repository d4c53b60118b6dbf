"""Deployable policies: `Policy` (what evaluation, export and rendering act with) and its export format.

A memoryless policy (PPO, RARL, ROLAH) is the actor plus its obs normalizer: a = π(s_t, ā_{t−1}). A REFORMA
policy adds the adaptation module ρ: a = π(s_t, ā_{t−1}, ρ(history)) (paper Fig. 1, deployment). `act` takes
only the observation and the history window — never e_t, the critic or the factor encoder μ — so a deployed
policy cannot use privileged information. An export is one small, self-describing file per seed (flax msgpack:
the arrays and a JSON meta with the config they need).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization, struct

from reforma_jax import checkpoint
from reforma_jax.rl import networks, rma, rollout
from reforma_jax.rl.networks import ACParams, NetworkConfig, Params
from reforma_jax.tasks import history

FORMAT = "reforma_jax.policy/1"  # the export format's name and version


@struct.dataclass
class Policy:
    """A deterministic deployable policy; a pytree (vmap it over seeds)."""

    params: ACParams  # actor + obs normalizer (critic and encoder, if present, are never used)
    rho: Params | None = None  # REFORMA's adaptation module; None for a memoryless policy
    variant: str = struct.field(pytree_node=False, default="")  # "", "reforma" or "reforma-n"
    history_len: int = struct.field(pytree_node=False, default=0)  # steps of history ρ reads (0: none)


def _check_history(policy: Policy, steps: int | None) -> None:
    """A clear error unless the history given (`steps`, None: none) is the one this policy's ρ reads."""
    if steps != policy.history_len:
        got = "none" if steps is None else f"{steps} steps"
        raise ValueError(f"this {policy.variant} policy reads a history of {policy.history_len} steps, got {got}: "
                         f"evaluate it in an env with task history_len = {policy.history_len}")


def act(policy: Policy, obs: jax.Array, window: jax.Array | None = None) -> jax.Array:
    """Deterministic action [..., 4] from obs (s_t, ā_{t−1}) [..., 20] and, for REFORMA, the history window
    [..., H, 24] (`tasks.history.window`)."""
    obs = jnp.asarray(obs, jnp.float32)
    if policy.rho is None:
        return networks.deterministic_action(policy.params, obs)
    _check_history(policy, None if window is None else window.shape[-2])
    z_hat = rma.adapted_latent(policy.params, policy.rho, window, policy.variant)
    return networks.deterministic_action(policy.params, obs, z_hat)


def act_fn(policy: Policy) -> rollout.Act:
    """Batched env state → action, reading only obs and the history window: what `rollout.episode_returns`,
    the training-time scoring and the attack take."""
    return lambda s: act(policy, s.obs, rollout.obs_window(s))


def carried_act(policy: Policy) -> rollout.Act | rollout.CarryAct:
    """The policy for a long rollout with it frozen (the learned attack's training): a memoryless policy is `act_fn`;
    one with ρ carries ρ's blocks from step to step (`rma.rho_step`: the same ẑ as `act` on the window, to float
    rounding, for about 40× fewer multiply-adds at H = 300). Scoring and deployment use `act_fn`."""
    if policy.rho is None:
        return act_fn(policy)

    def init(s: Any) -> rma.RhoCache:
        _check_history(policy, s.history.shape[-2])
        return jax.vmap(lambda h, t: rma.rho_cache(policy.params, policy.rho, history.window(h, t), t,
                                                   policy.variant))(s.history, s.t)

    def step(cache: rma.RhoCache, s: Any) -> tuple[jax.Array, rma.RhoCache]:
        _check_history(policy, s.history.shape[-2])
        z_hat, cache = jax.vmap(lambda c, h, t: rma.rho_step(policy.params, policy.rho, c, h, t, policy.variant))(
            cache, s.history, s.t)
        return networks.deterministic_action(policy.params, s.obs, z_hat), cache

    return rollout.CarryAct(init, step)


def _arrays(policy: Policy) -> dict[str, Any]:
    tree = {"actor": policy.params.actor, "obs_norm": policy.params.obs_norm}
    if policy.rho is not None:
        tree["rho"] = policy.rho
    return jax.tree.map(np.asarray, serialization.to_state_dict(jax.device_get(tree)))


def fingerprint(policy: Policy) -> str:
    """SHA-256 of what makes a (single, unstacked) policy act: its deployable arrays, the actor's architecture and
    ρ's variant and history. Two policies with one fingerprint act identically; results are stored under it."""
    cfg = policy.params.cfg
    how = json.dumps([list(cfg.actor_hidden), cfg.obs_clip, cfg.latent_dim, policy.variant, policy.history_len])
    return hashlib.sha256(how.encode() + serialization.msgpack_serialize(_arrays(policy))).hexdigest()


def export_policy(path: str | Path, policy: Policy, meta: dict[str, Any]) -> Path:
    """Write the deployable part of `policy` (actor, normalizer, ρ; not the critic or μ) and `meta` to one file
    (flax msgpack), atomically."""
    path = Path(path)
    params = policy.params
    cfg = params.cfg
    obs_dim = params.obs_norm.mean.shape[-1]
    act_dim = params.actor["params"]["log_std"].shape[-1]
    meta = {**meta, "obs_dim": obs_dim, "act_dim": act_dim, "variant": policy.variant,
            "history_len": policy.history_len,
            "network": {"actor_hidden": list(cfg.actor_hidden), "init_log_std": cfg.init_log_std,
                        "obs_clip": cfg.obs_clip, "obs_std_min": cfg.obs_std_min, "latent_dim": cfg.latent_dim}}
    params_bytes = serialization.msgpack_serialize(_arrays(policy))
    data = serialization.msgpack_serialize({"format": FORMAT, "meta": json.dumps(meta), "params": params_bytes,
                                            "sha256": hashlib.sha256(params_bytes).hexdigest()})
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)
    return path


def load_policy(path: str | Path) -> tuple[Policy, dict[str, Any]]:
    """Load an exported policy file → (`Policy`, meta)."""
    path = Path(path)
    if not path.is_file():
        raise checkpoint.CheckpointError(f"{path} is not an exported policy (no such file)")
    try:
        payload = serialization.msgpack_restore(path.read_bytes())
        if payload.get("format") != FORMAT:
            raise ValueError(f"format {payload.get('format')!r}, expected {FORMAT!r}")
        if hashlib.sha256(payload["params"]).hexdigest() != payload["sha256"]:
            raise ValueError("the arrays do not match their checksum (the file is damaged)")
        meta = json.loads(payload["meta"])
        net = meta["network"]
        cfg = NetworkConfig(actor_hidden=tuple(net["actor_hidden"]), init_log_std=net["init_log_std"],
                            obs_clip=net["obs_clip"], obs_std_min=net["obs_std_min"],
                            latent_dim=int(net.get("latent_dim", 0)))
        obs_dim, act_dim = int(meta["obs_dim"]), int(meta["act_dim"])
        variant, history_len = str(meta.get("variant") or ""), int(meta.get("history_len", 0))
        if variant and variant not in rma.VARIANTS:
            raise ValueError(f"unknown variant {variant!r}")
        template = networks.init_params(jax.random.PRNGKey(0), obs_dim, 0, act_dim, cfg)
        tree = {"actor": template.actor, "obs_norm": template.obs_norm}
        if variant:
            tree["rho"] = rma.init_adapt(jax.random.PRNGKey(0), history_len, cfg.latent_dim, variant, 1e-3).rho
        restored = serialization.from_state_dict(tree, serialization.msgpack_restore(payload["params"]))
        for want, got in zip(jax.tree.leaves(tree), jax.tree.leaves(restored), strict=True):
            if np.shape(want) != np.shape(got):
                raise ValueError(f"an array of shape {np.shape(got)} where the config gives {np.shape(want)}")
        tree = jax.tree.map(jnp.asarray, restored)
    except Exception as e:  # msgpack, JSON, a missing key or a shape that does not fit: all mean a bad file
        raise checkpoint.CheckpointError(f"{path} is not a valid exported policy: {type(e).__name__}: {e}") from None
    params = template.replace(actor=tree["actor"], obs_norm=tree["obs_norm"])
    return Policy(params=params, rho=tree.get("rho"), variant=variant, history_len=history_len), meta
