"""Per-step α schedules (tasks.alpha_at, Env.step, Env.with_alpha): a staircase α changes the NR-MDP mixing at the
right episode steps, e_t follows it and auto-resets restart it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reforma_jax import latent, tasks
from reforma_jax.sim import params as P

ENV = tasks.make("hover", episode_s=0.25, alpha_norm=0.5)  # 12 steps per episode
A_P, A_ADV = 0.5 * jnp.ones(4), -0.5 * jnp.ones(4)  # ā = (1 − α) 0.5 − 0.5 α = 0.5 − α


@jax.jit
def _fly(key, alpha):
    """One env for 16 steps (an auto-reset after 12): the executed ā, α and e_α after each step, and t."""
    s = ENV.with_alpha(ENV.reset(key), alpha[0])

    def body(s, _):
        s2 = ENV.step(s, A_P, A_ADV, alpha)
        return s2, (s2.final_obs[tasks.STATE_DIM:], s2.alpha, s2.priv[-1], s2.t)  # ā before any reset

    return jax.lax.scan(body, s, None, length=16)[1]


def test_staircase_changes_the_mixing_at_the_right_steps():
    sched = latent.staircase([0.0, 0.1, 0.3], 4)  # α_t: 0 for t = 0..3, 0.1 for 4..7, 0.3 for 8..11
    np.testing.assert_array_equal(sched, np.repeat(np.float32([0.0, 0.1, 0.3]), 4))
    a_exec, alpha, e_alpha, t = (np.asarray(x) for x in _fly(jax.random.PRNGKey(0), jnp.asarray(sched)))
    step_t = np.r_[np.arange(12), np.arange(4)]  # the episode step each ā was mixed at (reset after 12)
    np.testing.assert_allclose(a_exec, (0.5 - sched[step_t])[:, None] * np.ones(4), atol=1e-6)
    np.testing.assert_array_equal(t, np.r_[np.arange(1, 12), 0, np.arange(1, 5)])
    # the state after a step holds α_{t+1} (the α that acts next), and e_t's α entry matches it
    np.testing.assert_allclose(alpha, sched[np.minimum(t, 11)], atol=0)
    np.testing.assert_allclose(e_alpha, 2 * alpha / 0.5 - 1, atol=1e-6)
    # (a scalar α keeps its meaning, tests/test_tasks.py: it mixes every step, e_t keeps the drawn α)


def test_alpha_at_and_with_alpha():
    sched = jnp.asarray([0.1, 0.2, 0.3])
    assert [float(tasks.alpha_at(sched, jnp.int32(t))) for t in (0, 2, 7)] == pytest.approx([0.1, 0.3, 0.3])
    assert float(tasks.alpha_at(0.25, jnp.int32(9))) == 0.25
    with pytest.raises(ValueError, match="schedule"):
        tasks.alpha_at(jnp.zeros((2, 3)), jnp.int32(0))
    s = ENV.with_alpha(jax.jit(ENV.reset)(jax.random.PRNGKey(1)), 0.4)
    np.testing.assert_allclose(np.asarray(s.priv), np.asarray(P.privileged_vector(s.params, 0.4, ENV.cfg.ranges,
                                                                                  0.5)))
    assert float(s.alpha) == pytest.approx(0.4)
