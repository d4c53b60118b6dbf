"""The ecosystem adapters (reforma_jax.envs): brax's Env under brax's own wrappers and trainer, gymnasium's vector API.

Episodes are shortened to 24 steps (episode_s = 0.5) so that a few dozen steps cross several resets."""

import functools
import warnings

import gymnasium as gym  # the optional extra .[gym], also in .[dev]: CI runs these tests
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers import training as brax_wrappers
from gymnasium.utils.env_checker import data_equivalence
from gymnasium.utils.passive_env_checker import check_obs, data_shares_objects
from gymnasium.vector import AutoresetMode

from reforma_jax import tasks
from reforma_jax.envs import BraxQuadrotor, QuadrotorVectorEnv, brax_training_compat
from reforma_jax.sim import params as P

EPISODE_S = 0.5  # 24 policy steps at 48 Hz
T_EP = 24
B, T = 4, 60  # envs, steps: 2+ resets per env (truncations, and failures under random actions)


def _actions(seed: int, t: int = T, b: int = B) -> np.ndarray:
    return np.asarray(jax.random.uniform(jax.random.PRNGKey(seed), (t, b, 4), minval=-1.0, maxval=1.0))


@functools.cache
def _reference(seed: int, privileged_obs: bool = False):
    """The task env's own vmapped rollout from keys split(PRNGKey(seed), B) under `_actions(seed)`: per step
    (obs after the auto-reset, final_obs, final_priv, reward, terminated, truncated, drone mass), numpy."""
    env = tasks.make("hover", episode_s=EPISODE_S)
    s0 = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(seed), B))

    @jax.jit
    def roll(s, acts):
        def body(s, a):
            s = jax.vmap(env.step)(s, a)
            return s, (s.obs, s.final_obs, s.final_priv, s.reward, s.terminated, s.truncated, s.params.mass)

        return jax.lax.scan(body, s, acts)

    _, out = roll(s0, jnp.asarray(_actions(seed)))
    return (np.asarray(s0.obs), np.asarray(s0.priv)), jax.tree.map(np.asarray, out)


# --- brax ---------------------------------------------------------------------------------------------------------


def test_brax_env_under_brax_wrappers_flies_the_task_envs_episodes():
    """brax's VmapWrapper + EpisodeWrapper(T_max) + AutoResetWrapper on BraxQuadrotor give exactly the task env's
    episodes on the same keys: its rewards, flags and observations, and a new Table I drone every episode."""
    env = BraxQuadrotor("hover", episode_s=EPISODE_S, privileged="critic")
    assert env.episode_length == T_EP and env.action_size == 4 and env.backend == "rigid"
    assert env.observation_size == {"state": (20,), "privileged_state": (20 + P.PRIV_DIM,)}
    wrapped = brax_wrappers.wrap(env, episode_length=env.episode_length)
    (obs0, priv0), (obs, _, _, reward, term, trunc, mass) = _reference(0)

    @jax.jit
    def roll(keys, acts):
        s = wrapped.reset(keys)

        def body(s, a):
            s = wrapped.step(s, a)
            return s, (s.obs, s.reward, s.done, s.info["truncation"], s.pipeline_state.params.mass)

        return s.obs, jax.lax.scan(body, s, acts)[1]

    o0, (b_obs, b_rew, b_done, b_trunc, b_mass) = roll(
        jax.random.split(jax.random.PRNGKey(0), B), jnp.asarray(_actions(0))
    )
    close = functools.partial(np.testing.assert_allclose, rtol=1e-5, atol=1e-6)  # jitted apart: fusion may differ
    close(o0["state"], obs0)
    close(o0["privileged_state"], np.concatenate([obs0, priv0], -1))
    done = term | trunc
    assert done.sum() >= 2 * B and trunc.any()  # the rollout crosses resets, time limits among them
    np.testing.assert_array_equal(b_done, done.astype(np.float32))
    np.testing.assert_array_equal(b_trunc, trunc.astype(np.float32))  # brax's truncation = the task's time limit
    np.testing.assert_allclose(b_rew, reward, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(b_obs["state"], obs, rtol=1e-5, atol=1e-6)  # after AutoResetWrapper: the new start
    np.testing.assert_array_equal(b_mass, mass)
    first_reset = np.argmax(done, axis=0)
    for i in range(B):  # a new drone after the first reset (not brax's saved first state)
        assert b_mass[first_reset[i] + 1, i] != b_mass[0, i]


def test_brax_step_alone_does_not_reset():
    """brax's convention: the env's step never resets; done is failure only, the time limit is EpisodeWrapper's."""
    env = BraxQuadrotor("hover", episode_s=EPISODE_S)
    step = jax.jit(env.step)
    s = jax.jit(env.reset)(jax.random.PRNGKey(1))
    mass = float(s.pipeline_state.params.mass)
    for _ in range(T_EP + 3):
        s = step(s, jnp.zeros(4))  # zero action: hold position, no failure
    assert int(s.pipeline_state.t) == T_EP + 3 and float(s.done) == 0.0
    assert float(s.pipeline_state.params.mass) == mass and s.info == {}
    assert set(s.metrics) == {"normalized_return", "distance_per_step", "failure"}


class _CountingBrax(BraxQuadrotor):
    """Counts how often its step is traced: once per compiled program that contains it."""

    traces = 0

    def step(self, state, action):
        type(self).traces += 1
        return super().step(state, action)


def test_brax_ppo_trains_on_the_hover_task_and_compiles_once():
    """brax's own PPO (`ppo.train`, its default wrappers) on BraxQuadrotor, a tiny config: two training epochs of one
    training step each. The training episodes' returns (brax's training metrics; its evaluator, a second compiled
    rollout, is left off to keep the test short) are finite and in range, and the training epoch compiled once (its
    env traced once)."""
    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as ppo

    train_env = _CountingBrax("hover", episode_s=EPISODE_S, privileged="critic")
    progress = []
    had_it = hasattr(jax, "device_put_replicated")
    with brax_training_compat():
        _, params, metrics = ppo.train(
            environment=train_env,
            eval_env=BraxQuadrotor("hover", episode_s=EPISODE_S, privileged="critic"),
            num_timesteps=2 * 128,
            episode_length=T_EP,
            num_envs=8,
            batch_size=8,
            num_minibatches=2,
            unroll_length=8,
            num_updates_per_batch=1,
            num_evals=3,
            run_evals=False,
            log_training_metrics=True,
            num_eval_envs=4,
            normalize_observations=True,
            seed=0,
            network_factory=functools.partial(
                ppo_networks.make_ppo_networks,
                value_obs_key="privileged_state",
                policy_hidden_layer_sizes=(32,),
                value_hidden_layer_sizes=(32,),
            ),
            progress_fn=lambda step, m: progress.append((step, m)),
        )
    assert hasattr(jax, "device_put_replicated") == had_it  # the shim is gone again
    epochs = [s for s, m in progress if "training/total_loss" in m]
    assert epochs == [128, 256]  # 128 env steps per training step (8 envs × 8 steps × 2 minibatches)
    episodes = [m for _, m in progress if "episode/sum_reward" in m]
    assert episodes, "no training episode finished"  # 32 steps per env, episodes of 24
    for m in episodes:
        ret, norm = float(m["episode/sum_reward"]), float(m["episode/normalized_return"])
        assert np.isfinite(ret) and 0.0 <= ret <= T_EP and np.isclose(norm, ret / T_EP, rtol=1e-5)
        assert 0.0 <= float(m["episode/distance_per_step"]) < 3.0 and 0.0 <= float(m["episode/failure"]) <= 1.0
    assert np.isfinite(float(metrics["training/total_loss"]))
    assert _CountingBrax.traces == 1, f"the training epoch was traced {_CountingBrax.traces} times"
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(params))


def test_brax_options():
    with pytest.raises(ValueError, match=r"unknown privileged option 'critics'; valid: none, obs, critic"):
        BraxQuadrotor(privileged="critics")
    with pytest.raises(ValueError, match=r"privileged='info' is now called 'critic'"):  # one set for brax and gym
        BraxQuadrotor(privileged="info")
    with pytest.raises(ValueError, match="no effect"):
        BraxQuadrotor(adversary="random")
    with pytest.raises(ValueError, match="unknown adversary"):
        BraxQuadrotor(alpha=0.2, adversary="strong")
    with pytest.raises(ValueError, match="not both"):
        BraxQuadrotor(alpha=0.2, alpha_range=(0.0, 0.3))
    with pytest.raises(ValueError, match="unknown disturbance"):
        BraxQuadrotor(disturbance="windX")
    env = BraxQuadrotor("gate", "cascade", privileged="obs", alpha=0.3, disturbance="noiseZ")
    assert env.observation_size == 27 and env.task_env.cfg.alpha_range == (0.3, 0.3)
    assert env.task_env.cfg.sim.controller == "cascade" and env.core.disturbance is not None


# --- gymnasium ----------------------------------------------------------------------------------------------------


def _vec(mode, **kw):
    return QuadrotorVectorEnv(B, "hover", autoreset_mode=mode, episode_s=EPISODE_S, **kw)


def _check_step(env, out, prev=None):
    """gymnasium's env_checker invariants on one vector step: the obs in the space (its passive checker warns
    otherwise), the dtypes and shapes of the rest, and no array shared with the previous step's data."""
    obs, rew, term, trunc, info = out
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_obs(obs, env.observation_space, "step")
    assert obs in env.observation_space and obs.dtype == np.float32 and obs.shape == env.observation_space.shape
    assert prev is None or not data_shares_objects(out[:4], prev[:4])
    assert rew.dtype == np.float64 and rew.shape == (B,) and np.all((rew >= 0) & (rew <= 1))
    assert term.dtype == np.bool_ and trunc.dtype == np.bool_ and term.shape == trunc.shape == (B,)
    assert isinstance(info, dict)


def test_gym_vector_env_spaces_seeding_and_same_step_autoreset_match_the_task_env():
    env = _vec(AutoresetMode.SAME_STEP, privileged="critic")  # e_t for the critic: info['privileged']
    assert isinstance(env, gym.vector.VectorEnv) and env.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    assert env.single_observation_space == gym.spaces.Box(-np.inf, np.inf, (20,), np.float32)
    assert env.action_space.shape == (B, 4) and env.action_space.dtype == np.float32
    assert env.single_action_space.low.min() == -1.0 and env.single_action_space.high.max() == 1.0
    (obs0, priv0), (obs, final_obs, final_priv, reward, term, trunc, _) = _reference(0)

    o, info = env.reset(seed=0)
    assert o in env.observation_space and o.dtype == np.float32 and o.flags.writeable
    np.testing.assert_allclose(o, obs0, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(info["privileged"], priv0, rtol=1e-5, atol=1e-6)
    acts = _actions(0)
    rows = []
    for t in range(T):
        out = env.step(acts[t])
        _check_step(env, out, rows[-1] if rows else None)
        rows.append(out)
    rew = np.stack([r[1] for r in rows])
    np.testing.assert_allclose(rew, reward, rtol=1e-6, atol=1e-7)  # the task env's returns on the same keys
    np.testing.assert_allclose(rew.sum(0), reward.sum(0), rtol=1e-5)
    np.testing.assert_array_equal(np.stack([r[2] for r in rows]), term)
    np.testing.assert_array_equal(np.stack([r[3] for r in rows]), trunc)
    # Another program than the reference's scan: float rounding differs, and the angular rates drift by up to
    # ~2e-5 rad/s over an episode.
    np.testing.assert_allclose(np.stack([r[0] for r in rows]), obs, rtol=1e-4, atol=1e-4)
    done = term | trunc
    assert done.sum() >= 2 * B
    for t, (_, _, _, _, info) in enumerate(rows):  # SAME_STEP: the finished episode's last obs in final_obs
        if not done[t].any():
            assert "final_obs" not in info
            continue
        np.testing.assert_array_equal(info["_final_obs"], done[t])
        for i in range(B):
            if done[t, i]:
                np.testing.assert_allclose(info["final_obs"][i], final_obs[t, i], rtol=1e-4, atol=1e-4)
                np.testing.assert_allclose(info["final_info"]["privileged"][i], final_priv[t, i], rtol=1e-5, atol=1e-6)
            else:
                assert info["final_obs"][i] is None

    # Seeding: the same seed and actions give the same data; another seed other data; reset() continues.
    o2, _ = env.reset(seed=0)
    assert data_equivalence(o2, o, exact=True)
    again = env.step(acts[0])
    assert data_equivalence(again[:4], rows[0][:4], exact=True)
    o3, _ = env.reset(seed=1)
    assert not np.array_equal(o3, o)
    env.reset(seed=5)
    a, _ = env.reset()
    env.reset(seed=5)
    b, _ = env.reset()
    np.testing.assert_array_equal(a, b)


def test_gym_next_step_autoreset_matches_the_task_env():
    """NEXT_STEP (gymnasium's default): the step after an episode's end ignores its action and returns the new start
    with reward 0; with those steps left out, rewards and observations are the task env's on the same keys."""
    env = _vec(AutoresetMode.NEXT_STEP, privileged="obs")
    assert env.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP and env.observation_space.shape == (B, 27)
    (obs0, priv0), (obs, final_obs, final_priv, reward, term, trunc, _) = _reference(0)
    done = term | trunc
    # Per env, the task env's actions with one ignored (NaN) action after each episode end.
    per_env = []
    for i in range(B):
        seq = []
        for t in range(T):
            seq.append(_actions(0)[t, i])
            if done[t, i]:
                seq.append(np.full(4, np.nan, np.float32))
        per_env.append(seq)
    n = min(len(s) for s in per_env)
    acts = np.stack([np.stack(s[:n]) for s in per_env], axis=1)  # [n, B, 4]

    o, _ = env.reset(seed=0)
    np.testing.assert_allclose(o, np.concatenate([obs0, priv0], -1), rtol=1e-5, atol=1e-6)
    got = {k: [[] for _ in range(B)] for k in ("obs", "rew", "term", "trunc")}
    pending = np.zeros(B, bool)
    for t in range(n):
        out = env.step(np.nan_to_num(acts[t]))
        _check_step(env, out)
        ob, rew, te, tr, _ = out
        assert np.all(np.isnan(acts[t, :, 0]) == pending)  # the ignored steps are where the NaNs were put
        assert np.all(rew[pending] == 0.0) and not (te[pending] | tr[pending]).any()
        assert np.all(ob[pending, 16:20] == 0.0)  # a new episode's start: ā_{−1} = 0
        for i in np.flatnonzero(~pending):
            got["obs"][i].append(ob[i])
            got["rew"][i].append(rew[i])
            got["term"][i].append(te[i])
            got["trunc"][i].append(tr[i])
        pending = te | tr
    for i in range(B):
        m = len(got["rew"][i])
        assert m >= T // 2
        np.testing.assert_allclose(got["rew"][i], reward[:m, i], rtol=1e-6, atol=1e-7)
        np.testing.assert_array_equal(got["term"][i], term[:m, i])
        np.testing.assert_array_equal(got["trunc"][i], trunc[:m, i])
        ref = np.concatenate([final_obs[:m, i], final_priv[:m, i]], -1)  # NEXT_STEP reports the pre-reset obs
        # Another program than the reference's scan: float rounding differs (as above).
        np.testing.assert_allclose(np.stack(got["obs"][i]), ref, rtol=1e-4, atol=1e-4)


def test_gym_disabled_autoreset_and_reset_mask():
    with pytest.raises(ValueError, match="num_envs"):
        QuadrotorVectorEnv(0)
    with pytest.raises(ValueError, match="autoreset_mode"):
        QuadrotorVectorEnv(B, autoreset_mode="Always")
    with pytest.raises(ValueError, match=r"privileged='info' is now called 'critic'.*valid: none, obs, critic"):
        QuadrotorVectorEnv(B, privileged="info")  # gymnasium's former name
    with pytest.raises(ValueError, match=r"unknown privileged option 'critics'; valid: none, obs, critic"):
        QuadrotorVectorEnv(B, privileged="critics")
    env = _vec("Disabled")
    assert env.metadata["autoreset_mode"] == AutoresetMode.DISABLED
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros((B, 4), np.float32))
    env.reset(seed=2)
    zero = np.zeros((B, 4), np.float32)  # hold position: every episode reaches its time limit
    for _ in range(T_EP):
        ob, _, te, tr, _ = env.step(zero)
    assert tr.all() and not te.any()
    with pytest.raises(RuntimeError, match="reset_mask"):
        env.step(zero)
    with pytest.raises(ValueError, match="reset_mask"):
        env.reset(options={"reset_mask": np.ones(B, int)})
    mask = np.arange(B) % 2 == 0
    o2, _ = env.reset(options={"reset_mask": mask})
    np.testing.assert_array_equal(o2[~mask], ob[~mask])  # not reset: their current observation
    assert np.all(o2[mask, 16:] == 0.0) and np.abs(o2[mask, :3] - [0, 0, 1]).max() <= 0.3 + 1e-6
    with pytest.raises(RuntimeError, match=r"\[1, 3\]"):
        env.step(zero)
    env.reset(options={"reset_mask": ~mask})
    _check_step(env, env.step(zero))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros((B + 1, 4)))
