"""The quadrotor tasks behind the ecosystem's env interfaces, for learners other than ours.

- `BraxQuadrotor`: a brax `Env` (`reset(rng)`, `step(state, action)`, `observation_size`, `action_size`,
  `backend`) for brax's training functions, e.g. `brax.training.agents.ppo.train(environment=BraxQuadrotor())`.
- `QuadrotorVectorEnv`: a `gymnasium.vector.VectorEnv` (numpy in and out, jitted inside); needs the optional extra
  `.[gym]` and is imported on first use.

Both carry one protagonist against fixed conditions (a disturbance, or a fixed or per-episode α with a given
adversary). REFORMA's adversary herd and the history its adaptation module ρ reads are not part of these interfaces:
README, "Other learners".
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from reforma_jax.envs.brax_env import BraxQuadrotor, brax_training_compat
from reforma_jax.envs.core import ADVERSARIES, PRIV_DIM, PRIVILEGED, Core, random_adversary

if TYPE_CHECKING:
    from reforma_jax.envs.gym_env import QuadrotorVectorEnv


def __getattr__(name: str) -> Any:
    if name == "QuadrotorVectorEnv":  # gymnasium is optional: import it only when asked for
        try:
            from reforma_jax.envs.gym_env import QuadrotorVectorEnv
        except ModuleNotFoundError as e:
            if e.name != "gymnasium":
                raise
            raise ImportError("QuadrotorVectorEnv needs gymnasium >= 1.1: pip install 'reforma_jax[gym]'") from e
        return QuadrotorVectorEnv
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "ADVERSARIES",
    "PRIV_DIM",
    "PRIVILEGED",
    "BraxQuadrotor",
    "Core",
    "QuadrotorVectorEnv",
    "brax_training_compat",
    "random_adversary",
]
