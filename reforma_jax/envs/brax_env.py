"""The quadrotor task as a brax `Env`, for brax's training functions (`brax.training.agents.ppo.train`, SAC, …).

brax's convention: the env's own `step` does not reset and sets `done` on failure only; the time limit, the step
counter, `info['truncation']` and the reset belong to the wrappers `ppo.train` applies (`VmapWrapper`,
`EpisodeWrapper(episode_length)`, `AutoResetWrapper`). So `BraxQuadrotor.step` is the task env's step with
`auto_reset=False`, and `done` = the task's failure (the drone left the box, tilted past 1 rad, or hit the gate).

brax's `AutoResetWrapper` restores, when an episode ends, the `pipeline_state` and `obs` it saved at the first
reset (`info['first_pipeline_state']`, `info['first_obs']`): every episode of an env would fly the same drone from
the same start. Where those keys are present, `step` therefore writes a freshly drawn episode start into them
(`tasks.Env.reset` with the state's next key, the draw the task env's own auto-reset makes), so the wrapper's
restore starts a new episode with a new Table I drone, start and α. Trained with `episode_length=env.episode_length`
the wrapped env flies exactly the task env's episodes.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from reforma_jax import tasks
from reforma_jax.envs import core as K


class BraxQuadrotor(Env):
    """A quadrotor task (hover, gate, hover-takeoff) behind brax's `Env` interface; one env, unbatched.

    `BraxQuadrotor(task="hover", controller="parity", **task_overrides)`; `task_overrides` go to `tasks.make`
    (e.g. `episode_s=5.0`, `randomize=False`, `alpha_range=(0.0, 0.5)`). Per-episode Table I randomization is the
    task env's own, inside `reset`.

    privileged: what the agent sees (`envs.core.PRIVILEGED`, the names the gymnasium adapter takes too).
      'none': obs = (s_t, ā_{t−1}) [20];
      'obs': obs = (s_t, ā_{t−1}, e_t) [27], the policy sees the privileged e_t too;
      'critic': obs = {'state': (s_t, ā_{t−1}) [20], 'privileged_state': (s_t, ā_{t−1}, e_t) [27]}, brax's
        asymmetric actor-critic convention (the project's PPO: a privileged critic); train with
        `network_factory=functools.partial(ppo_networks.make_ppo_networks, value_obs_key='privileged_state')`.
    disturbance, alpha, adversary, clip_actions: fixed for the env's life, see `reforma_jax.envs.core.Core.make`.

    action: a^p [4] in [−1, 1] (the VEL action: direction [3], speed fraction [1]). reward: per step in [0, 1].
    metrics (per step; brax's wrappers sum them over an episode): `normalized_return` = reward / T_max (its
    episode sum is the task's normalized return, 1 = perfect), `distance_per_step` = ‖p − p*‖ [m] (brax's
    evaluator reports its episode mean), `failure` (1 on the step that failed).
    """

    def __init__(
        self,
        task: str = "hover",
        controller: str = "parity",
        *,
        privileged: str = "none",
        disturbance: str | tasks.Disturbance | None = None,
        alpha: float | None = None,
        adversary: str | K.Adversary | None = None,
        clip_actions: bool = True,
        **task_overrides: Any,
    ):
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

    # --- what brax's training functions read -----------------------------------------------------------------
    @property
    def observation_size(self) -> int | dict[str, tuple[int, ...]]:
        """20, 27, or {'state': (20,), 'privileged_state': (27,)} (see `privileged`)."""
        full = tasks.OBS_DIM + K.PRIV_DIM
        if self.privileged == "critic":
            return {"state": (tasks.OBS_DIM,), "privileged_state": (full,)}
        return full if self.privileged == "obs" else tasks.OBS_DIM

    @property
    def action_size(self) -> int:
        return tasks.ACT_DIM

    @property
    def backend(self) -> str:
        """The physics that steps the drone: "rigid" (closed form) or "mjx" (SPEC §12)."""
        return self.core.env.cfg.sim.physics

    # --- extras ----------------------------------------------------------------------------------------------
    @property
    def task_env(self) -> tasks.Env:
        """The underlying pure task env (`tasks.Env`)."""
        return self.core.env

    @property
    def episode_length(self) -> int:
        """T_max in policy steps (hover: 480); pass it as `ppo.train(..., episode_length=env.episode_length)`."""
        return self.core.max_steps

    @property
    def dt(self) -> float:
        """Seconds per policy step (1 / ctrl_hz)."""
        return self.core.env.cfg.sim.dt_ctrl

    def observe(self, es: tasks.EnvState) -> jax.Array | dict[str, jax.Array]:
        """The agent's observation of a task state (see `privileged`)."""
        if self.privileged == "none":
            return es.obs
        full = K.with_privileged(es.obs, es.priv)
        return full if self.privileged == "obs" else {"state": es.obs, "privileged_state": full}

    # --- the env ---------------------------------------------------------------------------------------------
    def reset(self, rng: jax.Array) -> State:
        """A new episode; rng: a PRNG key [2] (brax's `VmapWrapper` maps over a batch of them)."""
        es = self.core.reset(rng)
        zero = jnp.float32(0.0)
        metrics = {"normalized_return": zero, "distance_per_step": self.core.distance(es.obs), "failure": zero}
        return State(pipeline_state=es, obs=self.observe(es), reward=zero, done=zero, metrics=metrics, info={})

    def step(self, state: State, action: jax.Array) -> State:
        """One policy step with a^p [4], no reset: `done` = failure, as a float32 (brax's convention)."""
        es = self.core.step(state.pipeline_state, action, auto_reset=False)
        info = dict(state.info)
        if "first_pipeline_state" in info:  # brax's AutoResetWrapper restores these when done: a new episode
            fresh = self.core.reset(es.key)
            info["first_pipeline_state"] = fresh
            info["first_obs"] = self.observe(fresh)
        done = es.terminated.astype(jnp.float32)
        metrics = {
            **state.metrics,
            "normalized_return": es.reward / self.core.max_steps,  # keep wrappers' keys
            "distance_per_step": self.core.distance(es.obs),
            "failure": done,
        }
        return state.replace(
            pipeline_state=es, obs=self.observe(es), reward=es.reward, done=done, metrics=metrics, info=info
        )


def _device_put_replicated(x: Any, devices: Sequence[jax.Device]) -> Any:
    """JAX's drop-in replacement for the removed `jax.device_put_replicated` (JAX's pmap migration guide):
    each leaf stacked len(devices) times along a new leading axis, sharded one slice per device. The mesh axis is
    'i', the axis brax's trainers pmap over, so the replicated state has the type the pmapped training epoch
    returns (another name compiles the epoch twice)."""
    sharding = NamedSharding(Mesh(np.array(devices), ("i",)), PartitionSpec("i"))
    return jax.tree.map(lambda y: jax.device_put(jnp.stack([jnp.asarray(y)] * len(devices)), sharding), x)


@contextlib.contextmanager
def brax_training_compat() -> Iterator[None]:
    """Run brax 0.14's trainers on JAX >= 0.10: while active, `jax.device_put_replicated` (removed in JAX 0.10,
    still called by brax 0.14.2's `ppo.train`, `sac.train`, `apg.train` and `brax.training.pmap`) is JAX's
    documented replacement. Does nothing on a JAX that still has it. `with brax_training_compat(): ppo.train(...)`.
    """
    if hasattr(jax, "device_put_replicated"):  # JAX < 0.10 (or already inside this context)
        yield
        return
    jax.device_put_replicated = _device_put_replicated
    try:
        yield
    finally:
        del jax.device_put_replicated
