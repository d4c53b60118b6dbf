"""REFORMA's rapid motor adaptation (paper §III-C, eq. 4–6): the factor encoder μ and the adaptation module ρ.

Phase 1 (eq. 4): z_t = μ(e_t, s_t, s_{t−1}, a^p_{t−1}, ā_{t−1}) ∈ R^8, trained end to end with the protagonist
π_θ(s_t, ā_{t−1}, z_t) by the shared PPO core (μ's parameters live in `ACParams.encoder`).
Phase 2 (eq. 5–6): π and μ frozen; ρ maps the last H steps of (s, ā, a^p) to ẑ_t. ρ is not trained by the PPO core:
its training is supervised regression, MSE(ẑ_t, z_t) with μ's z_t as the target (no reward, no value, no policy
gradient), by its own optimizer (`adapt_optimizer`: Adam, gradient clip 1.0), one step per env step of an online
rollout in which the policy acts with ẑ_t (DAgger; `adapt_step`, called by `train.make_adapt`), as the paper
specifies.
Deployment: π(s_t, ā_{t−1}, ρ(history)), which sees no privileged input. With ρ frozen, a long rollout (the
learned attack's) carries ρ's blocks from step to step instead (`rho_step`): the same ẑ, far fewer operations.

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


# --- ρ frozen, carried step by step (attack rollouts) ---------------------------------------------------------
# Each layer of ρ is a set of causal blocks of the history: conv0's output at window position p is the block of rows
# [a, a + 8) with a = t − H + 1 + 4p, and each later layer (stride 1) joins blocks 4 rows apart. With ρ frozen, a block
# never changes once its last row exists. A rollout can keep every block of the episode so far (one ring of H blocks
# per layer, the block that starts at row a at index a mod H) and compute one new block per layer per step: for
# H = 300, about 36k multiply-adds per env step instead of ρ's 1.55M, with the same maths (`rho_step` equals
# `adapted_latent` on the window, to float rounding; tests/test_rma.py).


@struct.dataclass
class RhoCache:
    """Per env: for each of ρ's convolutions, its blocks [H, channels] of the episode so far (the block that starts at
    history row a is at index a mod H; rows before the episode start are padding, as in `tasks.history.window`)."""

    rings: tuple[jax.Array, ...]


def _lags() -> tuple[int, ...]:
    """Per convolution, how many rows before its last row a block starts (7, 23 and 39 for `CONVS`)."""
    k0, s0 = CONVS[0]
    lags = [k0 - 1]
    for k, s in CONVS[1:]:
        if s != 1:
            raise NotImplementedError("a carried ρ needs stride 1 after the first convolution")
        lags.append(lags[-1] + (k - 1) * s0)
    return tuple(lags)


def _dense(p: Params, x: jax.Array) -> jax.Array:
    return x @ p["kernel"] + p["bias"]


def _embedded(prot: ACParams, rho: Params, rows: jax.Array, variant: str) -> jax.Array:
    """Raw history rows [..., 24] (all-zero rows: padding) → ρ's per-row embedding [..., embed]."""
    return jnp.tanh(_dense(rho["params"]["embed"], rho_input(prot, rows, variant)))


def _padding_blocks(prot: ACParams, rho: Params, variant: str) -> list[jax.Array]:
    """Per convolution, the block [channels] whose rows are all padding (what every block before an episode is)."""
    x = _embedded(prot, rho, jnp.zeros((1, HIST_DIM), jnp.float32), variant)[0]
    out = []
    for i, (k, _) in enumerate(CONVS):
        x = jnp.tanh(_dense(rho["params"][f"conv{i}"]["kernel"], jnp.tile(x, k)))
        out.append(x)
    return out


def rho_cache(prot: ACParams, rho: Params, w: jax.Array, t: jax.Array, variant: str) -> RhoCache:
    """Every block of the episode so far from the window [H, 24] at episode step t (`tasks.history.window`): what a
    rollout starting mid-episode carries from. Each convolution runs over every start (stride 1, dilation 4 after the
    first), not only the window's positions, as a sum over its taps (no [n, k · C] patches: at 61k envs those would be
    18 GB for the first convolution)."""
    H, s0 = w.shape[-2], CONVS[0][1]
    x, dilation, rings = _embedded(prot, rho, w, variant), 1, []  # row i of x: history row t − H + 1 + i
    for i, (k, _) in enumerate(CONVS):
        n, d = x.shape[0] - (k - 1) * dilation, rho["params"][f"conv{i}"]["kernel"]
        taps = d["kernel"].reshape(k, x.shape[-1], -1)  # the kernel per tap: patches @ kernel without the patches
        x = jnp.tanh(sum(x[j * dilation:j * dilation + n] @ taps[j] for j in range(k)) + d["bias"])  # [n, C]
        rings.append(jnp.zeros((H, x.shape[-1]), x.dtype).at[(t - H + 1 + jnp.arange(n)) % H].set(x))
        dilation = s0
    return RhoCache(tuple(rings))


def rho_step(prot: ACParams, rho: Params, cache: RhoCache, history: jax.Array, t: jax.Array,
             variant: str) -> tuple[jax.Array, RhoCache]:
    """ẑ_t [latent] and the cache with the blocks that end at row t, from the env's ring buffer `history` [H, 24] at
    episode step t. Equals `adapted_latent` on the window. A block whose last row is before the episode start is
    padding: it is read as the padding block, so a new episode (t = 0) needs no reset of the cache, and a step
    touches one block per layer and the few it reads, never a whole ring."""
    H, (k0, s0), lags = history.shape[-2], CONVS[0], _lags()
    pads, rings = _padding_blocks(prot, rho, variant), list(cache.rings)

    def read(i: int, starts: jax.Array) -> jax.Array:  # layer i's blocks that start at these rows [len, C]
        return jnp.where((starts + lags[i] < 0)[:, None], pads[i], rings[i][starts % H])

    rows = t - (k0 - 1) + jnp.arange(k0)
    x = _embedded(prot, rho, jnp.where((rows >= 0)[:, None], history[rows % H], 0.0), variant)  # [k0, embed]
    for i, (k, _) in enumerate(CONVS):
        a = t - lags[i]  # the new block's first row
        if i:
            x = read(i - 1, a + s0 * jnp.arange(k))  # [k, C]: the previous layer's blocks it joins
        rings[i] = rings[i].at[a % H].set(jnp.tanh(_dense(rho["params"][f"conv{i}"]["kernel"], x.reshape(-1))))
    n = (H - k0) // s0 + 1 - sum(k - 1 for k, _ in CONVS[1:])  # ρ's output positions
    flat = read(len(CONVS) - 1, t - H + 1 + s0 * jnp.arange(n)).reshape(-1)
    return jnp.tanh(_dense(rho["params"]["out"], flat)), RhoCache(tuple(rings))


@struct.dataclass
class AdaptState:
    """ρ's parameters and its own Adam state (phase 2's learner: supervised, outside the PPO core)."""

    rho: Params
    opt_state: optax.OptState
    step: jax.Array


def adapt_optimizer(lr: float) -> optax.GradientTransformation:
    """ρ's optimizer, separate from PPO's: Adam at `lr` (`TrainConfig.adapt_lr`) after clipping the gradient's global
    norm to 1.0."""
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
    """One supervised Adam step on MSE(ρ(w), z), z the fixed target → (new state, loss before the step, ẑ before the
    step [B, latent])."""
    (loss, z_hat), grads = jax.value_and_grad(adapt_loss, has_aux=True)(state.rho, prot, w, z, variant)
    updates, opt_state = adapt_optimizer(lr).update(grads, state.opt_state, state.rho)
    return AdaptState(optax.apply_updates(state.rho, updates), opt_state, state.step + 1), loss, z_hat


