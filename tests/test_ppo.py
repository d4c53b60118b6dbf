"""PPO core tests: GAE by hand, network math, probe environments driving `ppo.update`, herd vmap."""

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reforma_jax.rl import networks, ppo

# Tiny networks keep each probe's compile + run to a few seconds on CPU.
TINY = dict(actor_hidden=(16,), critic_hidden=(32,))


# --- GAE -------------------------------------------------------------------------------------------------


def _gae(reward, value, next_value, terminated, done, gamma, lam):
    f = lambda x: jnp.asarray(x, jnp.float32)[:, None]  # noqa: E731  (T,) -> (T, B=1)
    adv, ret = ppo.gae(f(reward), f(value), f(next_value), f(terminated), f(done), gamma, lam)
    return np.asarray(adv[:, 0]), np.asarray(ret[:, 0])


def test_gae_timeout_bootstraps_next_value():
    # t=1: delta = 1 + 0.9 * 2.0 - 0.5 = 2.3; t=0: delta = 1 + 0.9 * 0.5 - 0.5 = 0.95, A = 0.95 + 0.72 * 2.3.
    adv, ret = _gae([1, 1], [0.5, 0.5], [0.5, 2.0], [0, 0], [0, 1], gamma=0.9, lam=0.8)
    np.testing.assert_allclose(adv, [2.606, 2.3], rtol=1e-6)
    np.testing.assert_allclose(ret, [3.106, 2.8], rtol=1e-6)


def test_gae_termination_does_not_bootstrap():
    # Same data, but the episode fails at t=1: next_value=2.0 must be ignored. delta_1 = 1 - 0.5.
    adv, ret = _gae([1, 1], [0.5, 0.5], [0.5, 2.0], [0, 1], [0, 1], gamma=0.9, lam=0.8)
    np.testing.assert_allclose(adv, [0.95 + 0.72 * 0.5, 0.5], rtol=1e-6)
    np.testing.assert_allclose(ret, [1.81, 1.0], rtol=1e-6)


def test_gae_does_not_cross_done():
    # Episode boundary after t=0 (truncation: bootstrapped by next_value=4, but A_1 must not leak into A_0).
    # t=2: 3 + 0.5 * 1 = 3.5; t=1: 2 + 0.5 + 0.5 * 3.5 = 4.25; t=0: 1 + 0.5 * 4 = 3 (no + 0.5 * 4.25).
    adv, _ = _gae([1, 2, 3], [0, 0, 0], [4, 1, 1], [0, 0, 0], [1, 0, 0], gamma=0.5, lam=1.0)
    np.testing.assert_allclose(adv, [3.0, 4.25, 3.5], rtol=1e-6)
    # The same boundary as a termination drops the bootstrap too.
    adv, _ = _gae([1, 2, 3], [0, 0, 0], [4, 1, 1], [1, 0, 0], [1, 0, 0], gamma=0.5, lam=1.0)
    np.testing.assert_allclose(adv, [1.0, 4.25, 3.5], rtol=1e-6)


def test_gae_matches_python_loop():
    rng = np.random.default_rng(0)
    T, B, gamma, lam = 7, 3, 0.9, 0.7
    r, v, nv = rng.normal(size=(3, T, B))
    term = rng.random((T, B)) < 0.2
    done = term | (rng.random((T, B)) < 0.2)
    adv_ref = np.zeros((T, B))
    nxt = np.zeros(B)
    for t in reversed(range(T)):
        delta = r[t] + gamma * (1 - term[t]) * nv[t] - v[t]
        nxt = delta + gamma * lam * (1 - done[t]) * nxt
        adv_ref[t] = nxt
    f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    adv, ret = ppo.gae(f(r), f(v), f(nv), jnp.asarray(term), jnp.asarray(done), gamma, lam)
    np.testing.assert_allclose(adv, adv_ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret, adv_ref + v, rtol=1e-5, atol=1e-5)


# --- networks --------------------------------------------------------------------------------------------


def test_networks_shapes_and_log_prob():
    cfg = networks.NetworkConfig(actor_hidden=(8, 8), critic_hidden=(8,), init_log_std=-0.5)
    std = np.exp(-0.5)

    @jax.jit
    def run(key):
        k_init, k_obs, k_act = jax.random.split(key, 3)
        params = networks.init_params(k_init, 3, 2, 4, cfg)
        obs = jax.random.normal(k_obs, (30,)).reshape(2, 5, 3)  # flat draw: see _random_learners
        action, raw, lp = networks.sample_action(params, obs, k_act)
        mean = jnp.arctanh(networks.deterministic_action(params, obs))
        # Change of variables: log p(a) = log N(u; mu, sigma) - sum log(1 - tanh(u)^2), a = tanh(u).
        ref = jnp.sum(jax.scipy.stats.norm.logpdf(raw, mean, std) - jnp.log(1 - jnp.tanh(raw) ** 2), axis=-1)
        far = [networks.log_prob(params, obs[0, :1], jnp.full((1, 4), u))[0] for u in (29.0, 30.0)]
        return dict(action=action, raw=raw, lp=lp, ref=ref, lp_again=networks.log_prob(params, obs, raw),
                    value=networks.value(params, obs, jnp.zeros((2, 5, 2))), mean=mean,
                    entropy=networks.entropy(params, obs), far=jnp.stack(far))

    out = jax.tree.map(np.asarray, run(jax.random.key(0)))
    assert out["action"].shape == out["raw"].shape == out["mean"].shape == (2, 5, 4)
    assert out["lp"].shape == out["value"].shape == out["entropy"].shape == (2, 5)
    np.testing.assert_allclose(out["action"], np.tanh(out["raw"]), rtol=1e-6)
    np.testing.assert_allclose(out["lp_again"], out["lp"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(out["lp"], out["ref"], rtol=1e-4, atol=1e-4)
    # Saturated samples: finite, and the Jacobian term is exact there (log(1 - tanh(u)^2) -> 2 log 2 - 2u),
    # where log(1 - tanh^2 + eps) would have flattened out.
    assert np.all(np.isfinite(out["far"]))
    mu = out["mean"][0, 0]
    expected = np.sum(-((30.0 - mu) ** 2 - (29.0 - mu) ** 2) / (2 * std**2) + 2.0)
    np.testing.assert_allclose(out["far"][1] - out["far"][0], expected, rtol=1e-3)
    np.testing.assert_allclose(out["entropy"], 4 * (-0.5 + 0.5 * (1 + np.log(2 * np.pi))), rtol=1e-6)


def test_obs_normalizer():
    cfg = networks.NetworkConfig(actor_hidden=(4,), critic_hidden=(4,))

    @jax.jit
    def run(key):
        params = networks.init_params(key, 2, 0, 1, cfg)
        x = jnp.array([3.0, -1.0]) + jnp.array([2.0, 0.5]) * jax.random.normal(key, (8192,)).reshape(4096, 2)
        params = networks.update_obs_norm(params, x.reshape(64, 64, 2))  # all leading dims are batch
        z = networks.normalize_obs(params, x)
        return jnp.mean(z, 0), jnp.std(z, 0), params.obs_norm.std

    z_mean, z_std, std = run(jax.random.key(1))
    np.testing.assert_allclose(z_mean, 0.0, atol=1e-4)
    np.testing.assert_allclose(z_std, 1.0, atol=1e-3)
    np.testing.assert_allclose(std, [2.0, 0.5], rtol=0.05)


# --- probe environments ----------------------------------------------------------------------------------
# One parametrized single-env probe (obs_dim = priv_dim = act_dim = 1). State: step t, a sign s in {-1, +1}
# and noise n ~ N(0, 1), both redrawn every step. Episodes last `length` steps and end by termination if
# `failure` else by truncation. All variants train in ONE jitted, vmapped call (XLA compiles are the cost
# of this file; the run itself takes a second), and the tests below only assert on the results.

PROBE_CFG = ppo.PPOConfig(gamma=0.9, lr=1e-3, **TINY)
PROBE_ITERS, PROBE_T, PROBE_B = 150, 16, 16

# name: (length, failure, obs = a*s + b*n + c, priv = d*s, reward = e + f*s - g*(action - 0.5)^2,
#        eval obs [2], eval priv [2])
PROBES = {
    # Constant reward, time-outs only: V = 0.1 / (1 - 0.9) = 1.0 for every obs (noise). Without the
    # bootstrap, V(t=0) would be 0.1 * (1 - 0.9^5) / 0.1 = 0.41, and lower for later t.
    "const_truncated": (5, False, (0, 1, 0), 0, (1, 0, 0), (-1, 1), (0, 0)),
    # One-step terminated episodes, reward = s: V(s) = 0.1 s, s seen by the actor obs...
    "signal_obs": (1, True, (1, 0, 0), 0, (0, 1, 0), (1, -1), (0, 0)),
    # ... or only by the privileged critic input (the actor obs is noise).
    "signal_priv": (1, True, (0, 1, 0), 1, (0, 1, 0), (0, 0), (1, -1)),
    # reward = -(a - 0.5)^2, one fixed obs: tanh(mean) must move from ~0 to 0.5.
    "action": (1, True, (0, 0, 1), 0, (0, 0, 1), (1, 1), (0, 0)),
    # Two-step episodes, reward 1, one fixed obs. Timeout: V = 1.0. Termination: the targets are the
    # lambda-returns 0.1 + 0.9 V + 0.855 (0.1 - V) (t=0) and 0.1 (t=1), so V = 0.14275 / 0.9775 = 0.146.
    "two_step_truncated": (2, False, (0, 0, 1), 0, (1, 0, 0), (1, 1), (0, 0)),
    "two_step_terminated": (2, True, (0, 0, 1), 0, (1, 0, 0), (1, 1), (0, 0)),
}


class ProbeEnv(NamedTuple):
    reset: Callable  # key -> state
    step: Callable  # (state, action [1], key) -> (next_state, reward, terminated, truncated)
    obs: Callable  # state -> [1]
    priv: Callable  # state -> [1]


def _probe_env(p: dict) -> ProbeEnv:
    def draw(key, t):
        k1, k2 = jax.random.split(key)
        return {"t": t, "s": jnp.where(jax.random.bernoulli(k1), 1.0, -1.0), "n": jax.random.normal(k2)}

    def step(state, action, key):
        reward = p["reward"][0] + p["reward"][1] * state["s"] - p["reward"][2] * jnp.sum((action - 0.5) ** 2)
        end = state["t"] + 1 >= p["length"]
        return draw(key, state["t"] + 1), reward, end & p["failure"], end & ~p["failure"]

    return ProbeEnv(
        reset=lambda key: draw(key, jnp.zeros((), jnp.int32)),
        step=step,
        obs=lambda st: (p["obs"][0] * st["s"] + p["obs"][1] * st["n"] + p["obs"][2])[None],
        priv=lambda st: (p["priv"] * st["s"])[None],
    )


def _rollout(params, env: ProbeEnv, env_state, key, T):
    B = env_state["t"].shape[0]
    obs_fn, priv_fn = jax.vmap(env.obs), jax.vmap(env.priv)

    def one(state, key):
        k_act, k_step, k_reset = jax.random.split(key, 3)
        obs, priv = obs_fn(state), priv_fn(state)
        _, raw, logp = networks.sample_action(params, obs, k_act)
        nxt, reward, term, trunc = jax.vmap(env.step)(state, jnp.tanh(raw), jax.random.split(k_step, B))
        # V of the true next state, before the auto-reset below.
        next_value = networks.value(params, obs_fn(nxt), priv_fn(nxt))
        done = term | trunc
        fresh = jax.vmap(env.reset)(jax.random.split(k_reset, B))
        state = jax.tree.map(lambda f, n: jnp.where(done, f, n), fresh, nxt)  # every leaf is [B]
        tr = ppo.Transition(obs=obs, priv=priv, raw_action=raw, log_prob=logp,
                            value=networks.value(params, obs, priv), reward=reward, next_value=next_value,
                            terminated=term, done=done)
        return state, tr

    return jax.lax.scan(one, env_state, jax.random.split(key, T))


def _train_probe(p: dict, key):
    env = _probe_env(p)
    k_init, k_env, k_loop = jax.random.split(key, 3)
    ts0 = ppo.init_train_state(k_init, 1, 1, 1, PROBE_CFG)
    state = jax.vmap(env.reset)(jax.random.split(k_env, PROBE_B))

    def it(carry, key):
        ts, state = carry
        k_roll, k_upd = jax.random.split(key)
        state, tr = _rollout(ts.params, env, state, k_roll, PROBE_T)
        ts, metrics = ppo.update(ts, tr, k_upd, PROBE_CFG)
        return (ts, state), metrics

    (ts, _), metrics = jax.lax.scan(it, (ts0, state), jax.random.split(k_loop, PROBE_ITERS))
    eval_obs, eval_priv = p["eval_obs"][:, None], p["eval_priv"][:, None]
    return {
        "value": networks.value(ts.params, eval_obs, eval_priv),
        "action": networks.deterministic_action(ts.params, eval_obs)[:, 0],
        "action0": networks.deterministic_action(ts0.params, eval_obs)[:, 0],
        "value_loss": metrics["value_loss"],
    }


@pytest.fixture(scope="module")
def probes() -> dict:
    f = lambda *xs: jnp.asarray(xs, jnp.float32)  # noqa: E731
    rows = [dict(length=jnp.int32(L), failure=jnp.bool_(fail), obs=f(*o), priv=jnp.float32(d), reward=f(*r),
                 eval_obs=f(*eo), eval_priv=f(*ep)) for L, fail, o, d, r, eo, ep in PROBES.values()]
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *rows)
    keys = jax.random.split(jax.random.key(0), len(rows))
    out = jax.jit(jax.vmap(_train_probe))(stacked, keys)
    out = jax.tree.map(np.asarray, out)
    return {name: jax.tree.map(lambda x, i=i: x[i], out) for i, name in enumerate(PROBES)}


def test_probe_constant_reward_truncated_bootstraps_to_fixed_point(probes):
    r = probes["const_truncated"]
    np.testing.assert_allclose(r["value"], [1.0, 1.0], atol=0.05)
    assert r["value_loss"][-1] < 1e-3 < r["value_loss"][0], r["value_loss"][[0, -1]]


@pytest.mark.parametrize("name", ["signal_obs", "signal_priv"])
def test_probe_value_tracks_state(probes, name):
    v = probes[name]["value"]  # at s = +1, -1
    np.testing.assert_allclose(v, [0.1, -0.1], atol=0.02)
    assert v[0] - v[1] > 0.15


def test_probe_action_reward_moves_policy(probes):
    r = probes["action"]
    assert abs(r["action0"][0]) < 0.1, r["action0"]
    assert abs(r["action"][0] - 0.5) < 0.05, r["action"]


def test_probe_termination_vs_timeout(probes):
    v_trunc = probes["two_step_truncated"]["value"][0]
    v_term = probes["two_step_terminated"]["value"][0]
    assert abs(v_term - 0.146) < 0.015, v_term
    assert abs(v_trunc - 1.0) < 0.05, v_trunc
    assert v_trunc - v_term > 0.7


# --- update mechanics ------------------------------------------------------------------------------------

UPD_CFG = ppo.PPOConfig(num_epochs=2, num_minibatches=2, **TINY)
OBS, PRIV, ACT, T, B = 3, 0, 2, 4, 8  # priv_dim = 0 must work end to end
_update = jax.jit(ppo.update)  # shared by the tests below: one compile for the single-learner update


@jax.jit
def _random_learners(key):
    """Two learners with their own random [T, B] rollouts, stacked on a leading axis."""

    def one(key):
        k_init, k_data, k_flag = jax.random.split(key, 3)
        # Flat draws: XLA:CPU compiles threefry over an odd minor dim ([T, B, 11]) very slowly.
        x = jax.random.normal(k_data, (T * B * (OBS + PRIV + ACT + 4),)).reshape(T, B, -1)
        flags = jax.random.uniform(k_flag, (T * B,)).reshape(T, B)
        tr = ppo.Transition(obs=2.0 * x[..., :OBS] + 1.0, priv=jnp.tanh(x[..., OBS:OBS + PRIV]),
                            raw_action=x[..., OBS + PRIV:OBS + PRIV + ACT], log_prob=-1.0 - jnp.abs(x[..., -4]),
                            value=0.1 * x[..., -3], reward=x[..., -2], next_value=0.1 * x[..., -1],
                            terminated=flags < 0.1, done=flags < 0.2)
        return ppo.init_train_state(k_init, OBS, PRIV, ACT, UPD_CFG), tr

    return jax.vmap(one)(jax.random.split(key, 2))


def test_vmapped_update_matches_separate_updates():
    herd, trs = _random_learners(jax.random.key(0))
    # vmapped init_train_state gives a stacked herd of distinct learners.
    assert herd.params.actor["params"]["log_std"].shape == (2, ACT) and herd.step.shape == (2,)
    kernel = np.asarray(herd.params.critic["params"]["mlp"]["Dense_0"]["kernel"])
    assert kernel.shape == (2, OBS + PRIV, TINY["critic_hidden"][0]) and not np.allclose(kernel[0], kernel[1])
    upd_keys = jax.random.split(jax.random.key(1), 2)
    herd_new, herd_metrics = jax.jit(jax.vmap(ppo.update, in_axes=(0, 0, 0, None)))(herd, trs, upd_keys, UPD_CFG)
    close = lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)  # noqa: E731
    for i in range(2):
        take = lambda x, i=i: x[i]  # noqa: E731
        ts_i, metrics_i = _update(jax.tree.map(take, herd), jax.tree.map(take, trs), upd_keys[i], UPD_CFG)
        jax.tree.map(close, jax.tree.map(take, herd_new), ts_i)
        jax.tree.map(close, jax.tree.map(take, herd_metrics), metrics_i)
        assert int(ts_i.step) == 1
    # The two learners really differ (different init and data), so the comparison is not vacuous.
    value_loss = np.asarray(herd_metrics["value_loss"])
    assert abs(value_loss[0] - value_loss[1]) > 1e-3 * value_loss.max(), value_loss


def test_update_changes_params_and_normalizer():
    herd, trs = _random_learners(jax.random.key(2))
    ts, tr = jax.tree.map(lambda x: x[0], herd), jax.tree.map(lambda x: x[0], trs)
    new, metrics = _update(ts, tr, jax.random.key(3), UPD_CFG)
    np.testing.assert_allclose(new.params.obs_norm.mean, np.asarray(tr.obs).mean((0, 1)), rtol=1e-5, atol=1e-5)
    for net in ("actor", "critic"):
        delta = jax.tree.map(lambda a, b: np.abs(np.asarray(a) - np.asarray(b)).max(),
                             getattr(new.params, net), getattr(ts.params, net))
        assert max(jax.tree.leaves(delta)) > 1e-4, net
    for name in ("loss", "policy_loss", "value_loss", "entropy", "approx_kl", "clip_frac", "grad_norm"):
        assert metrics[name].shape == () and np.isfinite(metrics[name]), name
    assert float(metrics["approx_kl"]) >= 0.0 and float(metrics["grad_norm"]) > 0.0


def test_update_rejects_indivisible_minibatches():
    herd, trs = _random_learners(jax.random.key(0))
    ts, tr = jax.tree.map(lambda x: x[0], herd), jax.tree.map(lambda x: x[0], trs)
    with pytest.raises(ValueError, match="num_minibatches"):
        ppo.update(ts, tr, jax.random.key(2), ppo.PPOConfig(num_minibatches=3, **TINY))  # 32 % 3 != 0


def test_joint_update_equals_updates_one_after_the_other():
    """A protagonist and a herd updated as one sequence of Adam steps (`update_jointly`, what training runs) compute
    what their own updates compute: the protagonist as `update` alone, the herd as vmapped `update`."""
    herd, trs = _random_learners(jax.random.key(4))
    solo, solo_tr = jax.tree.map(lambda x: x[0], herd), jax.tree.map(lambda x: x[0], trs)
    k_solo, k_herd = jax.random.key(5), jax.random.split(jax.random.key(6), 2)

    @jax.jit
    def joint(solo, solo_tr, herd, trs):
        return ppo.update_jointly([ppo.UpdateJob(solo, solo_tr, k_solo, UPD_CFG),
                                   ppo.UpdateJob(herd, trs, k_herd, UPD_CFG, herd=True)])

    (solo_new, solo_m), (herd_new, herd_m) = joint(solo, solo_tr, herd, trs)
    want_solo = _update(solo, solo_tr, k_solo, UPD_CFG)
    want_herd = jax.jit(jax.vmap(ppo.update, in_axes=(0, 0, 0, None)))(herd, trs, k_herd, UPD_CFG)
    same = lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)  # noqa: E731
    jax.tree.map(same, (solo_new, solo_m), want_solo)
    jax.tree.map(same, (herd_new, herd_m), want_herd)
    assert herd_m["value_loss"].shape == (2,) and int(solo_new.step) == 1
    with pytest.raises(ValueError, match="same .num_epochs, num_minibatches."):
        ppo.update_jointly([ppo.UpdateJob(solo, solo_tr, k_solo, UPD_CFG),
                            ppo.UpdateJob(solo, solo_tr, k_solo, UPD_CFG.replace(num_epochs=1))])
