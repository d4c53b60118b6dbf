"""Actor-critic networks for PPO: tanh-squashed Gaussian actor, asymmetric critic, obs normalizer.

Everything is a pure function of an `ACParams` pytree so that a herd of learners is just a stacked
`ACParams` (``jax.vmap(lambda k: init_params(k, ...))(keys)``).

Shapes: ``obs`` is ``[..., obs_dim]``, ``priv`` is ``[..., priv_dim]`` (``priv_dim`` may be 0), actions and
raw (pre-tanh) samples are ``[..., act_dim]``; any number of leading batch dims is allowed.

A learner may form a latent z that its actor reads besides obs (an `Encoder`, supplied by the method that needs it,
the way brax's trainers take a `network_factory`): this module only calls it.
"""

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from brax.training.acme import running_statistics
from flax import struct

Params = Any  # a flax variables dict: {'params': {...}}
_LOG_2PI = math.log(2.0 * math.pi)
_LOG_2 = math.log(2.0)


@struct.dataclass
class NetworkConfig:
    """Static (hashable, leafless) architecture config; safe as a jit/vmap argument."""

    actor_hidden: tuple[int, ...] = struct.field(pytree_node=False, default=(64, 64))
    critic_hidden: tuple[int, ...] = struct.field(pytree_node=False, default=(128, 128))
    init_log_std: float = struct.field(pytree_node=False, default=-0.5)
    # Normalized obs are clipped to +-obs_clip so rare outliers cannot blow up the tanh MLPs.
    obs_clip: float = struct.field(pytree_node=False, default=10.0)
    # Floor on the normalizer std: a (near-)constant obs feature would otherwise get std=1e-6 (brax's
    # default floor) and float rounding in its mean would be amplified by 1e6.
    obs_std_min: float = struct.field(pytree_node=False, default=1e-2)
    # The actor also reads a latent z [latent_dim] (0: a policy of obs only). While training, `encoder` forms z;
    # a deployed policy may get z from elsewhere (its params then hold no encoder).
    latent_dim: int = struct.field(pytree_node=False, default=0)
    encoder: "Encoder | None" = struct.field(pytree_node=False, default=None)


@dataclasses.dataclass(frozen=True)
class Encoder:
    """A latent z [latent_dim] = apply(params, obs, priv, side) that the actor reads besides obs, trained through the
    actor's loss. `side(prev_state, last_action)` → [..., side_dim] is the per-step input it needs besides obs and
    priv, formed from the previous step's state and the learner's own previous action (the critic sees it too).
    Static and hashable: build one per architecture (a cached factory), so equal configs share compiled programs."""

    latent_dim: int
    side_dim: int
    init: Callable[[jax.Array], Any]  # key → the encoder's parameters (ACParams.encoder)
    apply: Callable[..., jax.Array]  # (ACParams, obs [..., obs_dim], priv [..., priv_dim], side) → z [..., latent]
    side: Callable[[jax.Array, jax.Array], jax.Array]  # (s_{t−1} [..., S], a_{t−1} [..., A]) → [..., side_dim]


class MLP(nn.Module):
    """tanh MLP; orthogonal init (gain sqrt 2 hidden, `out_scale` on the last layer), zero biases."""

    hidden: Sequence[int]
    out_dim: int
    out_scale: float

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for h in self.hidden:
            x = nn.Dense(h, kernel_init=nn.initializers.orthogonal(math.sqrt(2.0)),
                         bias_init=nn.initializers.zeros_init())(x)
            x = jnp.tanh(x)
        return nn.Dense(self.out_dim, kernel_init=nn.initializers.orthogonal(self.out_scale),
                        bias_init=nn.initializers.zeros_init())(x)


class Actor(nn.Module):
    """obs [..., obs_dim] -> (mean [..., act_dim], log_std [act_dim]); log_std is state independent."""

    hidden: Sequence[int]
    act_dim: int
    init_log_std: float

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        # Small output gain: the initial policy is ~N(0, std) in every state, i.e. unbiased actions.
        mean = MLP(self.hidden, self.act_dim, out_scale=0.01, name="mlp")(obs)
        log_std = self.param("log_std", nn.initializers.constant(self.init_log_std), (self.act_dim,))
        return mean, log_std


class Critic(nn.Module):
    """concat(obs, priv) [..., obs_dim + priv_dim] -> value [...]."""

    hidden: Sequence[int]

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        return MLP(self.hidden, 1, out_scale=1.0, name="mlp")(x)[..., 0]


@struct.dataclass
class ACParams:
    """Actor/critic variables plus the actor-obs normalizer state (the latter is not trained by SGD)."""

    actor: Params
    critic: Params
    obs_norm: running_statistics.RunningStatisticsState
    encoder: Params | None  # the `Encoder`'s parameters (NetworkConfig.encoder); None without one
    # Static: the architecture travels with the params so the apply functions need no config argument.
    cfg: NetworkConfig = struct.field(pytree_node=False)


def with_encoder(cfg: NetworkConfig, encoder: Encoder | None) -> NetworkConfig:
    """`cfg` whose actor reads `encoder`'s latent (None: `cfg` unchanged)."""
    return cfg if encoder is None else cfg.replace(latent_dim=encoder.latent_dim, encoder=encoder)


def _actor(cfg: NetworkConfig, act_dim: int) -> Actor:
    return Actor(tuple(cfg.actor_hidden), act_dim, cfg.init_log_std)


def _critic(cfg: NetworkConfig) -> Critic:
    return Critic(tuple(cfg.critic_hidden))


def init_params(key: jax.Array, obs_dim: int, priv_dim: int, act_dim: int,
                cfg: NetworkConfig | None = None) -> ACParams:
    """Fresh parameters (and the encoder's, if `cfg` has one) and an identity obs normalizer (mean 0, std 1).
    Vmappable over `key`."""
    cfg = NetworkConfig() if cfg is None else cfg
    if cfg.encoder is not None and cfg.encoder.latent_dim != cfg.latent_dim:
        raise ValueError(f"the encoder's latent_dim {cfg.encoder.latent_dim} != the actor's {cfg.latent_dim}")
    k_net, k_enc = jax.random.split(key)
    k_actor, k_critic = jax.random.split(k_net if cfg.encoder is not None else key)
    side_dim = 0 if cfg.encoder is None else cfg.encoder.side_dim
    actor = _actor(cfg, act_dim).init(k_actor, jnp.zeros((obs_dim + cfg.latent_dim,)))
    critic = _critic(cfg).init(k_critic, jnp.zeros((obs_dim + priv_dim + side_dim,)))
    obs_norm = running_statistics.init_state(jnp.zeros((obs_dim,), jnp.float32))
    # brax leaves `std_eps` a float64 scalar outside jit; make every float leaf float32, as after `update`.
    obs_norm = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32) if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)
                            else x, obs_norm)
    encoder = None if cfg.encoder is None else cfg.encoder.init(k_enc)
    return ACParams(actor=actor, critic=critic, obs_norm=obs_norm, encoder=encoder, cfg=cfg)


def normalize_obs(params: ACParams, obs: jax.Array) -> jax.Array:
    """obs [..., obs_dim] -> normalized, clipped obs [..., obs_dim]."""
    return running_statistics.normalize(obs, params.obs_norm, max_abs_value=params.cfg.obs_clip)


def update_obs_norm(params: ACParams, obs: jax.Array) -> ACParams:
    """Welford update of the normalizer with a batch obs [..., obs_dim] (all leading dims are batch)."""
    obs_norm = running_statistics.update(params.obs_norm, obs, std_min_value=params.cfg.obs_std_min)
    return params.replace(obs_norm=obs_norm)


def side_input(params: ACParams, prev_state: jax.Array, last_action: jax.Array) -> jax.Array:
    """The encoder's per-step side input [..., side_dim] (zero-width for a learner without an encoder)."""
    if params.cfg.encoder is None:
        return jnp.zeros(prev_state.shape[:-1] + (0,), prev_state.dtype)
    return params.cfg.encoder.side(prev_state, last_action)


def latent(params: ACParams, obs: jax.Array, priv: jax.Array, side: jax.Array) -> jax.Array | None:
    """z [..., latent_dim] from the learner's encoder, None for a learner without one."""
    return None if params.encoder is None else params.cfg.encoder.apply(params, obs, priv, side)


def _dist(params: ACParams, obs: jax.Array, z: jax.Array | None) -> tuple[jax.Array, jax.Array]:
    act_dim = params.actor["params"]["log_std"].shape[-1]
    x = normalize_obs(params, obs)
    if params.cfg.latent_dim:
        if z is None:
            raise ValueError(f"this policy takes a latent z [{params.cfg.latent_dim}] besides obs")
        x = jnp.concatenate([x, z.astype(x.dtype)], axis=-1)
    elif z is not None:
        raise ValueError("this policy has no latent input (latent_dim = 0) but got z")
    mean, log_std = _actor(params.cfg, act_dim).apply(params.actor, x)
    return mean, jnp.broadcast_to(log_std, mean.shape)


def _log_prob_from_dist(mean: jax.Array, log_std: jax.Array, raw: jax.Array) -> jax.Array:
    z = (raw - mean) * jnp.exp(-log_std)
    base = jnp.sum(-0.5 * jnp.square(z) - log_std - 0.5 * _LOG_2PI, axis=-1)
    # log|d tanh(u)/du| = log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)); exact and finite for any u,
    # unlike log(1 - tanh(u)^2 + eps) which saturates for |u| >~ 9 (float32).
    log_det = jnp.sum(2.0 * (_LOG_2 - raw - jax.nn.softplus(-2.0 * raw)), axis=-1)
    return base - log_det


def sample_action(params: ACParams, obs: jax.Array, key: jax.Array,
                  z: jax.Array | None = None) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Sample from the tanh-Gaussian policy.

    Args:
      params: actor-critic parameters (unstacked; vmap for a herd).
      obs: [..., obs_dim] raw (unnormalized) actor observation.
      key: PRNG key.
      z: [..., latent_dim] latent for a policy that reads one (None otherwise).

    Returns:
      action [..., act_dim] in [-1, 1], raw pre-tanh sample [..., act_dim], log_prob [...] of `action`
      under the squashed distribution (tanh Jacobian included). Store `raw` for PPO: recomputing the
      log-prob from atanh(action) is ill-conditioned near +-1.
    """
    mean, log_std = _dist(params, obs, z)
    # Drawn flat and reshaped: same distribution, but XLA:CPU compiles threefry over a small odd minor dim
    # (e.g. [B, 3]) many times slower than over a flat vector.
    noise = jax.random.normal(key, (math.prod(mean.shape),), mean.dtype).reshape(mean.shape)
    raw = mean + jnp.exp(log_std) * noise
    return jnp.tanh(raw), raw, _log_prob_from_dist(mean, log_std, raw)


def deterministic_action(params: ACParams, obs: jax.Array, z: jax.Array | None = None) -> jax.Array:
    """obs [..., obs_dim] (and z if the actor reads one) -> tanh(mean) [..., act_dim] (the base Gaussian's mode,
    squashed)."""
    mean, _ = _dist(params, obs, z)
    return jnp.tanh(mean)


def log_prob(params: ACParams, obs: jax.Array, raw: jax.Array, z: jax.Array | None = None) -> jax.Array:
    """Squashed-distribution log-prob [...] of tanh(raw), raw [..., act_dim] the pre-tanh sample."""
    mean, log_std = _dist(params, obs, z)
    return _log_prob_from_dist(mean, log_std, raw)


def entropy(params: ACParams, obs: jax.Array) -> jax.Array:
    """Entropy [...] of the *base* (pre-tanh) Gaussian.

    The tanh-Gaussian entropy has no closed form; the base entropy (which only depends on log_std) is
    the usual surrogate for the entropy bonus and for monitoring the exploration noise.
    """
    log_std = params.actor["params"]["log_std"]
    return jnp.broadcast_to(jnp.sum(log_std + 0.5 * (1.0 + _LOG_2PI)), obs.shape[:-1])


def value(params: ACParams, obs: jax.Array, priv: jax.Array, side: jax.Array | None = None) -> jax.Array:
    """V(obs, priv, side) [...]: obs [..., obs_dim] is normalized, priv [..., priv_dim] and the encoder's side input
    [..., side_dim] (None without an encoder) are used as is."""
    parts = [normalize_obs(params, obs), priv.astype(obs.dtype)] + ([] if side is None else [side.astype(obs.dtype)])
    return _critic(params.cfg).apply(params.critic, jnp.concatenate(parts, axis=-1))
