"""REFORMA's rapid motor adaptation (paper §III-C, eq. 4–6): the factor encoder μ and the adaptation module ρ.

Phase 1 (eq. 4): z_t = μ(e_t, s_t, s_{t−1}, a^p_{t−1}, ā_{t−1}) ∈ R^8, trained end to end with the protagonist
π_θ(s_t, ā_{t−1}, z_t) by the shared PPO core (μ's parameters live in `ACParams.encoder`).
Phase 2 (eq. 5–6): π and μ frozen; ρ maps the last H steps of (s, ā, a^p) to ẑ_t, trained by MSE to z_t.
Deployment: π(s_t, ā_{t−1}, ρ(history)), which sees no privileged input.

Data layout. μ's side input (`networks.Encoder.side`, `Transition.side`) is side_t = (s_{t−1} [16], a^p_{t−1} [4]):
what μ needs besides obs_t = (s_t, ā_{t−1}) and e_t [7]. The env keeps a ring buffer of H entries
h_j = (s_j, ā_{j−1}, a^p_{j−1}) [24] (`EnvState.history`, `tasks.history`), whose `window` orders it oldest → newest,
zero-padded before the episode start.
"""

from __future__ import annotations

import dataclasses
import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from reforma_jax.rl import networks
from reforma_jax.rl.networks import MLP, ACParams, Params
from reforma_jax.sim.params import PRIV_DIM
from reforma_jax.tasks import ACT_DIM, OBS_DIM, STATE_DIM
from reforma_jax.tasks.history import HIST_DIM

SIDE_DIM = STATE_DIM + ACT_DIM  # μ's side input (s_{t−1}, a^p_{t−1})
VARIANTS = ("reforma", "reforma-n")  # reforma-n: ρ sees no attacked action ā (only s and a^p)
# ρ's temporal convolutions (RMA): (kernel, stride) per layer; a window needs at least MIN_HISTORY steps.
CONVS = ((8, 4), (5, 1), (5, 1))
MIN_HISTORY = 8 + 4 * (5 - 1 + 5 - 1)  # = 40: the last layer still sees one output position


# --- phase 1: the factor encoder μ (eq. 4) ------------------------------------------------------------------
class FactorEncoder(nn.Module):
    """(e_t, normalized s_t, ā_{t−1}, s_{t−1}, a^p_{t−1}) [..., 47] → z_t [..., latent_dim] in (−1, 1)."""

    hidden: tuple[int, ...]
    latent_dim: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        return jnp.tanh(MLP(self.hidden, self.latent_dim, out_scale=1.0, name="mlp")(x))


def side_input(prev_state: jax.Array, last_ap: jax.Array) -> jax.Array:
    """side_t = (s_{t−1}, a^p_{t−1}) [..., SIDE_DIM]."""
    return jnp.concatenate([prev_state, last_ap], axis=-1)


def factor_latent(params: ACParams, obs: jax.Array, priv: jax.Array, side: jax.Array) -> jax.Array:
    """z_t = μ(e_t, s_t, s_{t−1}, a^p_{t−1}, ā_{t−1}) [..., latent_dim]; obs [..., 20], priv e_t [..., 7],
    side [..., 20].

    s_{t−1} and a^p_{t−1} are normalized with the statistics of s_t and ā_{t−1} (same quantities one step apart);
    e_t is already in [−1, 1]."""
    x = jnp.concatenate([priv, networks.normalize_obs(params, obs), networks.normalize_obs(params, side)], axis=-1)
    enc = FactorEncoder(tuple(params.cfg.encoder.hidden), params.cfg.latent_dim)
    return enc.apply(params.encoder, x)


@dataclasses.dataclass(frozen=True)
class FactorEncoderSpec(networks.Encoder):
    """μ as the PPO core's `networks.Encoder`: (e_t, s_t, ā_{t−1}, s_{t−1}, a^p_{t−1}) → z_t."""

    hidden: tuple[int, ...] = (256, 128)


@functools.cache
def factor_encoder(latent_dim: int = 8, hidden: tuple[int, ...] = (256, 128)) -> FactorEncoderSpec:
    """REFORMA's μ (eq. 4), one object per architecture (hashable: equal configs share compiled programs)."""
    enc = FactorEncoder(tuple(hidden), latent_dim)
    return FactorEncoderSpec(latent_dim=latent_dim, side_dim=SIDE_DIM,
                             init=lambda key: enc.init(key, jnp.zeros((PRIV_DIM + 2 * OBS_DIM,))),
                             apply=factor_latent, side=side_input, hidden=tuple(hidden))


# --- phase 2: the adaptation module ρ (eq. 5) ---------------------------------------------------------------
class TemporalConv(nn.Module):
    """1-D 'valid' convolution over time as patches @ kernel: [..., L, C] → [..., (L − k) // s + 1, features].

    Written as strided slices and one matmul rather than `nn.Conv`: identical maths, but the gradient of XLA:CPU's
    convolution inside the vmapped, scanned phase-2 program ran ~17x slower than the whole rest of the step."""

    features: int
    kernel: int
    stride: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        n = (x.shape[-2] - self.kernel) // self.stride + 1
        span = self.stride * (n - 1) + 1
        patches = jnp.concatenate([x[..., j:j + span:self.stride, :] for j in range(self.kernel)], axis=-1)
        return nn.Dense(self.features, name="kernel")(patches)  # [..., n, kernel · C] @ [kernel · C, features]


class AdaptationModule(nn.Module):
    """ρ: history window [..., H, d] → ẑ [..., latent_dim]. RMA's architecture: per-step MLP embedding to 32,
    three 1-D convolutions over time (32 channels; kernel/stride 8/4, 5/1, 5/1), flatten, linear, tanh."""

    latent_dim: int
    embed: int = 32
    channels: int = 32

    @nn.compact
    def __call__(self, w: jax.Array) -> jax.Array:
        x = jnp.tanh(nn.Dense(self.embed, name="embed")(w))
        for i, (k, s) in enumerate(CONVS):
            x = jnp.tanh(TemporalConv(self.channels, k, s, name=f"conv{i}")(x))
        x = x.reshape(x.shape[:-2] + (-1,))
        return jnp.tanh(nn.Dense(self.latent_dim, name="out")(x))


def rho_input(prot: ACParams, w: jax.Array, variant: str) -> jax.Array:
    """Normalize a raw window [..., H, 24] with the protagonist's frozen obs statistics (zero padding stays zero);
    REFORMA-n keeps only (s, a^p): the attacked action ā is dropped, so ρ cannot depend on it."""
    valid = jnp.any(w != 0.0, axis=-1, keepdims=True)  # padding rows (see tasks.history.window)
    obs = jnp.where(valid, networks.normalize_obs(prot, w[..., :OBS_DIM]), 0.0)
    if variant == "reforma-n":
        return jnp.concatenate([obs[..., :STATE_DIM], w[..., OBS_DIM:]], axis=-1)
    if variant != "reforma":
        raise ValueError(f"unknown REFORMA variant {variant!r}; valid: {', '.join(VARIANTS)}")
    return jnp.concatenate([obs, w[..., OBS_DIM:]], axis=-1)


def rho_in_dim(variant: str) -> int:
    return HIST_DIM - (ACT_DIM if variant == "reforma-n" else 0)


def adapted_latent(prot: ACParams, rho: Params, w: jax.Array, variant: str) -> jax.Array:
    """ẑ_t = ρ(history) [..., latent_dim] from a raw window [..., H, 24]."""
    return AdaptationModule(prot.cfg.latent_dim).apply(rho, rho_input(prot, w, variant))


@struct.dataclass
class AdaptState:
    """ρ's parameters and Adam state (phase 2's learner)."""

    rho: Params
    opt_state: optax.OptState
    step: jax.Array


def adapt_optimizer(lr: float) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(1.0), optax.adam(lr))


def init_adapt(key: jax.Array, history_len: int, latent_dim: int, variant: str, lr: float) -> AdaptState:
    """Fresh ρ for windows of `history_len` steps (one compiled init; not vmapped, see herd.init_herd)."""
    if history_len < MIN_HISTORY:
        raise ValueError(f"history_len must be >= {MIN_HISTORY} for ρ's convolutions, got {history_len}")
    if variant not in VARIANTS:
        raise ValueError(f"unknown REFORMA variant {variant!r}; valid: {', '.join(VARIANTS)}")
    return _init_adapt(key, history_len, latent_dim, variant, lr)


@functools.partial(jax.jit, static_argnums=(1, 2, 3, 4))
def _init_adapt(key: jax.Array, history_len: int, latent_dim: int, variant: str, lr: float) -> AdaptState:
    rho = AdaptationModule(latent_dim).init(key, jnp.zeros((history_len, rho_in_dim(variant))))
    return AdaptState(rho=rho, opt_state=adapt_optimizer(lr).init(rho), step=jnp.zeros((), jnp.int32))


def adapt_loss(rho: Params, prot: ACParams, w: jax.Array, z: jax.Array, variant: str) -> tuple[jax.Array, jax.Array]:
    """MSE(ẑ, z) (eq. 6) over a batch: windows [B, H, 24], targets z [B, latent] → (loss, ẑ [B, latent])."""
    z_hat = adapted_latent(prot, rho, w, variant)
    return jnp.mean(jnp.sum(jnp.square(z_hat - jax.lax.stop_gradient(z)), axis=-1)), z_hat


def adapt_step(state: AdaptState, prot: ACParams, w: jax.Array, z: jax.Array, variant: str,
               lr: float) -> tuple[AdaptState, jax.Array, jax.Array]:
    """One Adam step on MSE(ρ(w), z) → (new state, loss before the step, ẑ before the step [B, latent])."""
    (loss, z_hat), grads = jax.value_and_grad(adapt_loss, has_aux=True)(state.rho, prot, w, z, variant)
    updates, opt_state = adapt_optimizer(lr).update(grads, state.opt_state, state.rho)
    return AdaptState(optax.apply_updates(state.rho, updates), opt_state, state.step + 1), loss, z_hat


