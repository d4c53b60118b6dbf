"""What the brax and gymnasium adapters share: the task env, what the agent sees, what is done to its action.

`Core.step` is the task env's step with the adapter's fixed options applied: the protagonist action a^p [4] is
clipped to the action space, then (`tasks.Env.step`) an evaluation disturbance and NR-MDP mixing with an
adversary action a^a at the episode's α. Everything here acts on one unbatched env; the adapters vmap it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Literal

import jax
import jax.numpy as jnp

from reforma_jax import tasks
from reforma_jax.sim import params as P
from reforma_jax.tasks import disturbances as D

PRIV_DIM = P.PRIV_DIM  # e_t: the Table I parameters normalized to [-1, 1], then α
Adversary = Callable[[jax.Array, jax.Array], jax.Array]  # (obs [OBS_DIM], key) → a^a [ACT_DIM] in [-1, 1]
ADVERSARY_STREAM = 0xAD5  # folded into the env state's key for the random adversary (the env's own stream untouched)


def random_adversary(obs: jax.Array, key: jax.Array) -> jax.Array:
    """a^a ~ U(−1, 1)^4 each step, independent of the observation."""
    del obs
    return jax.random.uniform(key, (tasks.ACT_DIM,), minval=-1.0, maxval=1.0)


ADVERSARIES: dict[str, Adversary] = {"random": random_adversary}


@dataclasses.dataclass(frozen=True, eq=False)
class Core:
    """A task env with the adapter's fixed options. Build it with `Core.make`."""

    env: tasks.Env
    disturbance: D.Disturbance | None
    adversary: Adversary | None
    clip_actions: bool

    @classmethod
    def make(
        cls,
        task: str,
        controller: str,
        *,
        disturbance: str | D.Disturbance | None = None,
        alpha: float | None = None,
        adversary: str | Adversary | None = None,
        clip_actions: bool = True,
        **task_overrides,
    ) -> Core:
        """The task `tasks.make(task, controller=controller, **task_overrides)` and what is done to its actions.

        disturbance: an evaluation disturbance on a^p ('noiseX', …, 'randomZ', or a `tasks.Disturbance`).
        alpha: a fixed NR-MDP strength α ∈ [0, 1] for every episode (the task's `alpha_range=(α, α)`, so e_t's α
          entry tells it); without it the task's `alpha_range` draws α per episode (default (0, 0): no effect).
        adversary: what plays a^a: 'random' (U(−1, 1)^4 each step; the default when `alpha` is given) or a jax
          function (obs [20], key) → a^a [4], e.g. a frozen trained adversary. None: no mixing.
        clip_actions: clip a^p to [−1, 1]^4 (the action space) before the task sees it.
        """
        if alpha is not None:
            if "alpha_range" in task_overrides:
                raise ValueError("give either alpha (fixed) or alpha_range (drawn per episode), not both")
            if not 0.0 <= float(alpha) <= 1.0:
                raise ValueError(f"alpha must be in [0, 1], got {alpha}")
            task_overrides["alpha_range"] = (float(alpha), float(alpha))
            adversary = "random" if adversary is None else adversary
        if isinstance(adversary, str):
            if adversary not in ADVERSARIES:
                raise ValueError(f"unknown adversary {adversary!r}; valid: {', '.join(ADVERSARIES)} or a function")
            adversary = ADVERSARIES[adversary]
        if isinstance(disturbance, str):
            disturbance = D.Disturbance.parse(disturbance)
        env = tasks.make(task, controller=controller, **task_overrides)
        if adversary is not None and env.cfg.alpha_range == (0.0, 0.0):
            raise ValueError("an adversary at α = 0 has no effect: give alpha= or alpha_range=")
        return cls(env, disturbance, adversary, bool(clip_actions))

    @property
    def max_steps(self) -> int:
        """T_max: the task's episode length in policy steps (hover: 480 = 10 s at 48 Hz)."""
        return self.env.cfg.max_steps

    def reset(self, key: jax.Array) -> tasks.EnvState:
        """A new episode (Table I drone, start, α drawn from `key`)."""
        return self.env.reset(key)

    def step(self, state: tasks.EnvState, action: jax.Array, auto_reset: bool = True) -> tasks.EnvState:
        """`tasks.Env.step` with this adapter's options; action: a^p [4]."""
        action = jnp.asarray(action, jnp.float32)
        if self.clip_actions:
            action = jnp.clip(action, -1.0, 1.0)
        adv = None
        if self.adversary is not None:
            adv = self.adversary(state.obs, jax.random.fold_in(state.key, ADVERSARY_STREAM))
        return self.env.step(state, action, adv, None, self.disturbance, auto_reset=auto_reset)

    def distance(self, obs: jax.Array) -> jax.Array:
        """‖p_t − p*‖ [m] from obs [..., OBS_DIM]."""
        return jnp.linalg.norm(obs[..., :3] - self.env.target, axis=-1)


def with_privileged(obs: jax.Array, priv: jax.Array) -> jax.Array:
    """(s_t, ā_{t−1}, e_t) [..., OBS_DIM + PRIV_DIM = 27] from obs [..., 20] and e_t [..., 7]."""
    return jnp.concatenate([obs, priv], axis=-1)


Privileged = Literal["none", "obs", "critic"]
# What the agent sees besides (s_t, ā_{t−1}), one set of names for the brax and the gymnasium adapter alike: nothing;
# e_t appended to the observation; e_t for the critic only (brax: obs['privileged_state']; gymnasium:
# info['privileged']).
PRIVILEGED: tuple[str, ...] = ("none", "obs", "critic")
RENAMED = {"info": "critic"}  # gymnasium's name for 'critic' before the two adapters shared one set


def check_privileged(privileged: str) -> str:
    """`privileged` if it is one of PRIVILEGED, else a ValueError that names the valid ones (and, for a former name,
    the one it became)."""
    if isinstance(privileged, str) and privileged in RENAMED:
        raise ValueError(f"privileged={privileged!r} is now called {RENAMED[privileged]!r} (e_t for the critic only; "
                         f"the same for brax and gymnasium); valid: {', '.join(PRIVILEGED)}")
    if not isinstance(privileged, str) or privileged not in PRIVILEGED:
        raise ValueError(f"unknown privileged option {privileged!r}; valid: {', '.join(PRIVILEGED)}")
    return privileged
