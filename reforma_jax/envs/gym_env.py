"""The quadrotor task as a gymnasium vector env: numpy in and out, one jitted program per call inside.

Needs the optional extra `.[gym]` (gymnasium >= 1.1). The batch is one vmapped task env on the default JAX
device; `step` moves the actions [num_envs, 4] to it and the results back (a few hundred bytes per env).

Autoreset as gymnasium defines it (https://farama.org/Vector-Autoreset-Mode), `metadata['autoreset_mode']`:
- NEXT_STEP (default): the step that ends an episode returns its last observation; the next `step` ignores that
  sub-env's action and returns the new episode's first observation, reward 0, terminated = truncated = False.
- SAME_STEP: the step that ends an episode returns the new episode's first observation, with the last one in
  `info['final_obs']` (an object array, None where the episode went on) and `info['final_info']`.
- DISABLED: no reset in `step`; reset finished sub-envs with `reset(options={'reset_mask': mask})`.
Whichever mode, each new episode draws a new Table I drone, start and α.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from reforma_jax import tasks
from reforma_jax.envs import core as K


class QuadrotorVectorEnv(gym.vector.VectorEnv):
    """`num_envs` quadrotor task envs as a `gymnasium.vector.VectorEnv`.

    `QuadrotorVectorEnv(num_envs, task="hover", controller="parity", autoreset_mode="NextStep", **task_overrides)`;
    `task_overrides` go to `tasks.make` (e.g. `episode_s=5.0`).

    privileged (`envs.core.PRIVILEGED`, the names the brax adapter takes too): 'none': obs = (s_t, ā_{t−1})
      [num_envs, 20]; 'obs': (s_t, ā_{t−1}, e_t) [num_envs, 27]; 'critic': obs [num_envs, 20] and e_t in
      `info['privileged']` [num_envs, 7], for an asymmetric critic (formerly 'info', now a ValueError naming 'critic').
    disturbance, alpha, adversary, clip_actions: fixed for the env's life, see `reforma_jax.envs.core.Core.make`.

    Spaces: observations Box(−inf, inf, float32), actions Box(−1, 1, (num_envs, 4), float32). step returns
    obs float32 [num_envs, D], rewards float64 [num_envs] (per step in [0, 1]), terminations (failure) and
    truncations (the task's time limit T_max) bool [num_envs], infos.

    Seeding: `reset(seed=s)` starts sub-env i from `jax.random.split(jax.random.PRNGKey(s), num_envs)[i]`, the
    keys `tasks.Env.reset` takes, so the episodes are the task env's own; later episodes follow from the env
    state's key chain, and `reset()` without a seed draws its key from `np_random`.
    """

    def __init__(
        self,
        num_envs: int,
        task: str = "hover",
        controller: str = "parity",
        *,
        autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP,
        privileged: str = "none",
        disturbance: str | tasks.Disturbance | None = None,
        alpha: float | None = None,
        adversary: str | K.Adversary | None = None,
        clip_actions: bool = True,
        **task_overrides: Any,
    ):
        super().__init__()
        if not (isinstance(num_envs, int | np.integer) and num_envs >= 1):
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        self.num_envs = int(num_envs)
        self.autoreset_mode = _autoreset_mode(autoreset_mode)
        self.metadata = {"autoreset_mode": self.autoreset_mode}
        self.privileged = K.check_privileged(privileged)
        self.core = K.Core.make(
            task,
            controller,
            disturbance=disturbance,
            alpha=alpha,
            adversary=adversary,
            clip_actions=clip_actions,
            **task_overrides,
        )
        obs_dim = tasks.OBS_DIM + (K.PRIV_DIM if self.privileged == "obs" else 0)
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (tasks.ACT_DIM,), np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)

        core = self.core
        self._reset_fn = jax.jit(jax.vmap(core.reset))
        self._step_fn = jax.jit(lambda s, hold, a: _step_batch(core, s, hold, a))  # one program for every mode
        self._select_fn = jax.jit(_select)
        self._state: tasks.EnvState | None = None
        self._done = np.zeros(self.num_envs, bool)  # the sub-envs whose episode ended on the last step
        self._last_obs = np.zeros(self.observation_space.shape, np.float32)  # what the last call returned
        self._last_priv = np.zeros((self.num_envs, K.PRIV_DIM), np.float32)

    @property
    def task_env(self) -> tasks.Env:
        """The underlying pure task env (`tasks.Env`), unbatched."""
        return self.core.env

    @property
    def episode_length(self) -> int:
        """T_max in policy steps (hover: 480)."""
        return self.core.max_steps

    def _obs(self, obs: jax.Array | np.ndarray, priv: jax.Array | np.ndarray) -> np.ndarray:
        """What the agent sees [..., D] (a fresh, writable array)."""
        obs = np.asarray(obs, np.float32)
        if self.privileged == "obs":
            return np.concatenate([obs, np.asarray(priv, np.float32)], axis=-1)
        return obs.copy()

    def _info(self, priv: jax.Array, mask: np.ndarray | None = None) -> dict[str, Any]:
        if self.privileged != "critic":
            return {}
        mask = np.ones(self.num_envs, bool) if mask is None else mask
        return {"privileged": np.array(priv, dtype=np.float32), "_privileged": mask.copy()}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset all sub-envs, or those in `options['reset_mask']` (bool [num_envs]) once reset was called.

        Returns obs [num_envs, D] (for sub-envs not reset, what the last call returned) and infos."""
        super().reset(seed=seed)
        mask = None if options is None else options.get("reset_mask")
        if mask is not None:
            mask = np.asarray(mask)
            if mask.shape != (self.num_envs,) or mask.dtype != np.bool_:
                raise ValueError(
                    f"options['reset_mask'] must be a bool array of shape ({self.num_envs},), got "
                    f"{mask.dtype} {mask.shape}"
                )
        key = jax.random.PRNGKey(seed if seed is not None else int(self.np_random.integers(0, 2**31 - 1)))
        fresh = self._reset_fn(jax.random.split(key, self.num_envs))
        if mask is None or self._state is None:
            mask = np.ones(self.num_envs, bool)
            self._state = fresh
        else:
            self._state = self._select_fn(jnp.asarray(mask), fresh, self._state)
        obs, priv = jax.device_get((fresh.obs, fresh.priv))
        self._last_obs = np.where(mask[:, None], self._obs(obs, priv), self._last_obs)
        self._last_priv = np.where(mask[:, None], np.asarray(priv, np.float32), self._last_priv)
        self._done &= ~mask
        return self._last_obs.copy(), self._info(self._last_priv, mask)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """actions [num_envs, 4] → (obs, rewards, terminations, truncations, infos)."""
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions, dtype=np.float32)
        if actions.shape != self.action_space.shape:
            raise ValueError(f"actions must have shape {self.action_space.shape}, got {actions.shape}")
        mode = self.autoreset_mode
        if mode == AutoresetMode.DISABLED and self._done.any():
            raise RuntimeError(
                f"sub-envs {np.flatnonzero(self._done).tolist()} finished their episode: reset "
                "them with reset(options={'reset_mask': mask}) before stepping (autoreset disabled)"
            )
        hold = self._done if mode == AutoresetMode.NEXT_STEP else np.zeros(self.num_envs, bool)
        self._state, out = self._step_fn(self._state, jnp.asarray(hold), jnp.asarray(actions))
        start_obs, start_priv, end_obs, end_priv, reward, term, trunc = jax.device_get(out)
        term, trunc = np.asarray(term, bool), np.asarray(trunc, bool)
        done = term | trunc
        if mode == AutoresetMode.SAME_STEP:  # the new episode's start; the finished episode's end in info
            obs, priv = start_obs, start_priv
        else:  # NEXT_STEP: the held sub-envs report their new start; DISABLED: nothing is held
            obs = np.where(hold[:, None], start_obs, end_obs)
            priv = np.where(hold[:, None], start_priv, end_priv)
        infos = self._info(priv)
        if mode == AutoresetMode.SAME_STEP and done.any():
            fo = np.full(self.num_envs, None, dtype=object)
            for i in np.flatnonzero(done):
                fo[i] = self._obs(end_obs[i], end_priv[i])
            infos.update(
                final_obs=fo, _final_obs=done.copy(), final_info=self._info(end_priv, done), _final_info=done.copy()
            )
        self._done = done
        self._last_obs, self._last_priv = self._obs(obs, priv), np.asarray(priv, np.float32)
        return self._last_obs.copy(), np.asarray(reward, np.float64), term, trunc, infos


def _autoreset_mode(mode: str | AutoresetMode) -> AutoresetMode:
    try:
        return AutoresetMode(mode)
    except ValueError:
        valid = ", ".join(m.value for m in AutoresetMode)
        raise ValueError(f"unknown autoreset_mode {mode!r}; valid: {valid}") from None


def _select(mask: jax.Array, a: tasks.EnvState, b: tasks.EnvState) -> tasks.EnvState:
    """Per sub-env: a where mask [B], else b."""
    return jax.tree.map(lambda x, y: jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - 1)), x, y), a, b)


def _step_batch(
    core: K.Core, state: tasks.EnvState, hold: jax.Array, actions: jax.Array
) -> tuple[tasks.EnvState, tuple[jax.Array, ...]]:
    """One vector step, the same program for every autoreset mode: the sub-envs in `hold` [B] (NEXT_STEP: their
    episode ended on the last step, the task env's auto-reset has put them at the new start) keep their state and
    report reward 0 and no flags; the others take the task env's step with its auto-reset. Returns the new state
    and (obs [B, 20] and e_t [B, 7] after the auto-reset, obs and e_t before it, reward [B], terminated [B],
    truncated [B])."""
    s = _select(hold, state, jax.vmap(core.step)(state, actions))
    go = ~hold
    return s, (
        s.obs,
        s.priv,
        s.final_obs,
        s.final_priv,
        jnp.where(go, s.reward, 0.0),
        go & s.terminated,
        go & s.truncated,
    )
