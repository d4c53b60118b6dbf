"""The deployed protagonist (paper Fig. 1, testing stage): `Policy` and how it acts.

A memoryless policy (PPO, RARL, ROLAH, ROLAH-DR) is the actor plus its obs normalizer: a = π(s_t, ā_{t−1}). A
REFORMA policy adds the adaptation module ρ: a = π(s_t, ā_{t−1}, ρ(history)). `act` takes only the observation and
the history window — never e_t, the critic or the factor encoder μ — so a deployed policy cannot use privileged
information. Evaluation, the learned attack and rendering act through this module; the export format
(`reforma_jax.policy`) stores and loads a `Policy`.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from reforma_jax.rl import networks, rma, rollout
from reforma_jax.rl.networks import ACParams, Params
from reforma_jax.tasks import history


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
