"""Tasks: reset/step API, auto-reset, rewards, NR-MDP mixing, disturbances, gate logic, batching."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reforma_jax import tasks
from reforma_jax.sim import params as P
from reforma_jax.tasks import disturbances as D
from reforma_jax.tasks import gate as G
from reforma_jax.tasks import oracle as O

ENV = tasks.make("hover")
NO_DIST = D.Disturbance.make("none")


def _step(state, a_p, a_adv, alpha, dist):
    return ENV.step(state, a_p, a_adv, alpha, dist)


# One compiled single-env step and one compiled batched rollout serve every test (CPU compile is the cost).
STEP = jax.jit(_step)


@jax.jit
def ROLLOUT(states, actions, a_adv, alpha, dist):
    """states [B], actions [T, B, 4] → per-step (reward, terminated, truncated, last_return, pos, last_action)."""

    def body(s, a):
        s = jax.vmap(_step, in_axes=(0, 0, 0, None, None))(s, a, a_adv, alpha, dist)
        return s, (s.reward, s.terminated, s.truncated, s.metrics["last_return"], s.obs[:, :3], s.last_action)

    return jax.lax.scan(body, states, actions)


B, T_CHUNK = 32, 48  # every batched rollout has this shape: one compile


def _rollout(states, actions, a_adv, alpha, dist):
    """Host loop over 48-step chunks (actions [T, B, 4] with T a multiple of 48); outputs concatenated."""
    outs = []
    for i in range(0, actions.shape[0], T_CHUNK):
        states, out = ROLLOUT(states, actions[i:i + T_CHUNK], a_adv, alpha, dist)
        outs.append(out)
    return states, jax.tree.map(lambda *x: jnp.concatenate(x), *outs)


def _reset(n=B, seed=0, env=ENV):
    return jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(seed), n))


def test_unknown_task_and_options():
    with pytest.raises(ValueError, match="hover, gate, hover-takeoff"):
        tasks.make("hovr")
    with pytest.raises(ValueError, match="unknown task option"):
        tasks.task_config("hover", wind=3)
    with pytest.raises(ValueError, match="alpha_range"):
        tasks.task_config("hover", alpha_range=(0.3, 0.1))
    cfg = tasks.task_config("gate", controller="cascade", ctrl_hz=30, ranges={"mass": (0.02, 0.03)})
    assert cfg.sim.controller == "cascade" and cfg.max_steps == 300 and cfg.ranges.mass == (0.02, 0.03)
    assert tasks.task_config("hover").max_steps == 480
    assert tasks.task_config("hover-takeoff").max_steps == 240


def test_reset_shapes_and_ranges():
    s = _reset(64)
    assert s.obs.shape == (64, tasks.OBS_DIM) and s.priv.shape == (64, P.PRIV_DIM)
    assert np.abs(np.array(s.obs[:, :3]) - np.array([0.0, 0.0, 1.0])).max() <= 0.3 + 1e-6
    assert np.all(np.array(s.obs[:, 16:]) == 0.0)  # ā_{-1} = 0
    assert np.ptp(np.array(s.params.mass)) > 0.02  # randomized per env


def test_batched_equals_unbatched_and_mixing():
    s0 = _reset(seed=1)
    a_p = jax.random.uniform(jax.random.PRNGKey(5), (B, 4), minval=-1, maxval=1).at[1].set(0.0)
    a_adv = jnp.ones((B, 4))
    acts = jnp.broadcast_to(a_p, (T_CHUNK, B, 4))
    sb, (_, _, _, _, pos_b, abar) = ROLLOUT(s0, acts, a_adv, jnp.float32(0.2), NO_DIST)
    for i in range(3):
        si = jax.tree.map(lambda x, i=i: x[i], s0)
        for _ in range(T_CHUNK):
            si = STEP(si, a_p[i], a_adv[i], jnp.float32(0.2), NO_DIST)
        np.testing.assert_allclose(np.array(si.obs), np.array(sb.obs[i]), rtol=1e-5, atol=1e-6)
    # paper eq. 2: ā = (1 − α) a^p + α a^a is what is flown and observed
    np.testing.assert_allclose(np.array(abar[-1]), 0.8 * np.array(a_p) + 0.2 * np.array(a_adv), rtol=1e-6)
    np.testing.assert_allclose(np.array(sb.obs[:, 16:]), np.array(abar[-1]))
    np.testing.assert_allclose(np.array(sb.last_ap), np.array(a_p))


def test_zero_action_return_and_reward_range():
    """Hover with a = 0 for a whole episode: rewards in [0, 1], normalized return ≈ 0.7 (SPEC §5)."""
    s0 = _reset(seed=2)
    T = ENV.cfg.max_steps
    zeros = jnp.zeros((T, B, 4))
    s, (r, term, trunc, last_ret, _, _) = _rollout(s0, zeros, jnp.zeros((B, 4)), jnp.float32(0.0), NO_DIST)
    r = np.array(r)
    assert r.min() >= 0.0 and r.max() <= 1.0
    assert np.all(np.array(trunc[-1]))  # every episode is truncated at T_max
    assert not np.any(np.array(term))
    ret = np.array(last_ret[-1])
    np.testing.assert_allclose(ret, r.sum(0) / T, rtol=1e-5)
    assert 0.6 < ret.mean() < 0.8, ret.mean()
    # auto-reset: after the time limit every env restarts at t = 0 with a new drone
    assert np.all(np.array(s.t) == 0)
    assert not np.allclose(np.array(s.params.mass), np.array(s0.params.mass))
    # the pre-reset observation is kept for bootstrapping
    assert np.abs(np.array(s.final_obs[:, :3]) - np.array(s.obs[:, :3])).max() > 1e-3


def test_randomization_changes_trajectories_and_random_actions_finite():
    s0 = _reset(seed=3)
    acts = jax.random.uniform(jax.random.PRNGKey(4), (96, B, 4), minval=-1, maxval=1)
    s, (r, term, _, _, pos, _) = _rollout(s0, acts, jnp.zeros((B, 4)), jnp.float32(0.0), NO_DIST)
    assert all(np.isfinite(np.array(x)).all() for x in jax.tree.leaves(s) if jnp.issubdtype(x.dtype, jnp.floating))
    # identical start and actions, different drones → different paths
    same = s0.replace(sim=jax.tree.map(lambda x: jnp.broadcast_to(x[:1], x.shape), s0.sim),
                      obs=jnp.broadcast_to(s0.obs[:1], s0.obs.shape))
    up = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0, 1.0]), (T_CHUNK, B, 4))
    _, (_, _, _, _, pos, _) = ROLLOUT(same, up, jnp.zeros((B, 4)), jnp.float32(0.0), NO_DIST)
    z = np.array(pos[-1, :, 2])
    assert np.ptp(z) > 0.05  # speed limits of 10–30 km/h: 0.083–0.25 m/s climbs


@pytest.mark.parametrize("name", ["noiseX", "randomY", "noiseZ"])
def test_disturbance_touches_only_its_axis(name):
    dist = D.Disturbance.parse(name)
    a = jnp.array([0.3, -0.4, 0.5, 0.7])
    out = np.array(jax.vmap(lambda k: D.disturb(a, dist, k))(jax.random.split(jax.random.PRNGKey(0), 2000)))
    axis = int(dist.axis)
    other = [i for i in range(4) if i != axis]
    np.testing.assert_array_equal(out[:, other], np.broadcast_to(np.array(a)[other], (2000, 3)))
    if name.startswith("noise"):
        assert np.std(out[:, axis]) == pytest.approx(0.5, rel=0.1)
    else:
        assert out[:, axis].min() >= -1 and out[:, axis].max() <= 1 and np.std(out[:, axis]) > 0.5
    with pytest.raises(ValueError, match="noiseX"):
        D.Disturbance.parse("noiseW")


def test_gate_geometry_from_model_and_failure_logic():
    geo = G.gate_geometry()
    assert float(geo.plane_y) == pytest.approx(-0.5)
    np.testing.assert_allclose(np.array(geo.opening_lo)[[0, 2]], [-0.2, 0.15], atol=1e-6)
    np.testing.assert_allclose(np.array(geo.opening_hi)[[0, 2]], [0.2, 0.45], atol=1e-6)
    arm = jnp.float32(0.0397)
    fail = jax.jit(lambda a, b: G.gate_failure(a, b, arm, geo))
    # through the centre of the opening: fine
    assert not bool(fail(jnp.array([0.0, -0.49, 0.3]), jnp.array([0.0, -0.51, 0.3])))
    # crossing beside the gate (outside the opening and the frame): failure
    assert bool(fail(jnp.array([0.6, -0.49, 0.3]), jnp.array([0.6, -0.51, 0.3])))
    # crossing below the opening: failure
    assert bool(fail(jnp.array([0.0, -0.49, 0.05]), jnp.array([0.0, -0.51, 0.05])))
    # inside the opening but close enough to the left post to touch it (sphere radius arm + 0.023)
    assert bool(fail(jnp.array([-0.17, -0.49, 0.3]), jnp.array([-0.17, -0.51, 0.3])))
    # far from the plane: nothing
    assert not bool(fail(jnp.array([0.6, -0.1, 0.3]), jnp.array([0.6, -0.12, 0.3])))


def test_gate_env_flies_through_and_fails_outside():
    env = tasks.make("gate", randomize=False, start_halfwidth=0.0)
    step = jax.jit(jax.vmap(lambda s, a: env.step(s, a)))
    s = _reset(2, env=env)
    # env 0 flies straight at the gate centre; env 1 first climbs above the opening, then flies to the gate
    term = np.zeros(2, bool)
    for i in range(240):
        climb = i < 60
        a = jnp.array([[0.0, -1.0, 0.0, 1.0], [0.0, 0.0 if climb else -1.0, 1.0 if climb else 0.0, 1.0]])
        s = step(s, a)
        term |= np.array(s.terminated)
    assert not term[0] and term[1]


def test_oracle_return_closed_form_equals_the_sum():
    """R* in closed form against the brute-force sum (1/T) Σ_t max(0, 1 − max(0, d_0 − v·t/f)), over path lengths
    below, at and above 1 m and speeds that arrive within, at and after the episode's end."""
    rng = np.random.default_rng(0)
    d0 = np.concatenate([rng.uniform(0, 3, 200), [0.0, 1.0, 0.25 * 10, 2.0]])
    v = np.concatenate([rng.uniform(0.05, 0.5, 200), [0.25, 0.25, 0.25, 0.1]])
    T, f = 480, 48.0
    t = np.arange(1, T + 1)
    brute = np.maximum(0, 1 - np.maximum(0, d0[:, None] - v[:, None] * t / f)).mean(1)
    np.testing.assert_allclose(O.oracle_return(d0, v, T, f), brute, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="speed limits > 0"):
        O.oracle_return(d0[:1], np.zeros(1), T, f)


@pytest.mark.parametrize("task", ["hover", "gate"])
def test_a_scripted_straight_flight_of_the_nominal_drone_nears_the_oracle(task):
    """The nominal drone commanded straight at the target (gate: at the opening's centre, then at the target) at
    its speed limit, slowing for the last step, earns close to R*: the oracle is reachable, not a loose bound. The
    gap is the controller's lag from rest. Measured on 4 episodes (2-core AMD EPYC, jax 0.10.2): R* − R was
    0.027–0.034 on hover and 0.031–0.047 on gate; the test asks for −0.01 ≤ R* − R ≤ 0.07."""
    env = tasks.make(task, randomize=False, episode_s=4.0)
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    r_star = O.episode_oracle(env, keys)
    g = G.gate_geometry()
    via = (g.opening_lo + g.opening_hi) / 2.0
    v, f = P.speed_limit(P.MAX_SPEED_KMH0), env.cfg.sim.ctrl_hz

    def act(s):
        pos = s.sim.body.pos
        aim = jnp.where(env.cfg.gate & (pos[1] > via[1]), via, env.target) if env.cfg.gate else env.target
        d = aim - pos
        dist = jnp.linalg.norm(d)
        return jnp.concatenate([d, jnp.minimum(1.0, dist * f / v)[None]])

    def episode(key):
        def body(s, _):
            s = env.step(s, act(s))
            return s, s.reward
        return jax.lax.scan(body, env.reset(key), None, length=env.cfg.max_steps)[1].mean()

    ret = np.asarray(jax.jit(jax.vmap(episode))(keys))
    print(f"\n{task}: scripted {np.round(ret, 4).tolist()}, R* {np.round(r_star, 4).tolist()}")
    assert np.all(ret <= r_star + 0.01) and np.all(ret >= r_star - 0.07)
