"""REFORMA (rl/rma.py, tasks/history.py, train phase 2): shapes, the history ring buffer, ρ's fit, REFORMA-n's
blindness to ā, the deployment policy's inputs, and a tiny two-phase run with resume from either phase."""

import inspect

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reforma_jax import checkpoint, latent, runlog, tasks, train
from reforma_jax.config import build_config
from reforma_jax.policy import Policy, act, act_fn, carried_act, load_policy
from reforma_jax.rl import networks, ppo, rma, rollout
from reforma_jax.rundir import RunDir
from reforma_jax.sim.params import PRIV_DIM
from reforma_jax.tasks import history

NET = ppo.PPOConfig(actor_hidden=(16, 16), critic_hidden=(16, 16))
ENC = rma.factor_encoder(8, (32, 16))  # μ as the PPO core's encoder


def _prot(key=0):
    return ppo.init_train_state(jax.random.PRNGKey(key), tasks.OBS_DIM, PRIV_DIM, tasks.ACT_DIM, NET, ENC).params


def test_shapes():
    prot = _prot()
    assert prot.encoder is not None and prot.actor["params"]["mlp"]["Dense_0"]["kernel"].shape == (28, 16)
    obs, priv, side = jnp.ones((5, tasks.OBS_DIM)), jnp.ones((5, PRIV_DIM)), jnp.ones((5, rma.SIDE_DIM))
    z = rma.factor_latent(prot, obs, priv, side)
    assert z.shape == (5, 8) and np.all(np.abs(np.asarray(z)) < 1)
    a, raw, lp = networks.sample_action(prot, obs, jax.random.PRNGKey(1), z)
    assert a.shape == (5, 4) and lp.shape == (5,)
    with pytest.raises(ValueError, match="takes a latent z"):
        networks.deterministic_action(prot, obs)
    for H in (rma.MIN_HISTORY, 300):
        st = rma.init_adapt(jax.random.PRNGKey(2), H, 8, "reforma", 1e-3)
        w = jnp.ones((3, H, history.HIST_DIM))
        assert rma.adapted_latent(prot, st.rho, w, "reforma").shape == (3, 8)
    with pytest.raises(ValueError, match="history_len must be >= 40"):
        rma.init_adapt(jax.random.PRNGKey(2), 39, 8, "reforma", 1e-3)
    assert history.bytes_per_env(300) == 300 * 24 * 4  # 28.8 kB per env


def test_factor_encoder_is_trained_through_the_policy_loss():
    """Phase 1 is end to end: one PPO update on a REFORMA rollout moves μ's weights (eq. 4)."""
    cfg = NET.replace(num_minibatches=2, num_epochs=1)
    ts = ppo.init_train_state(jax.random.PRNGKey(0), tasks.OBS_DIM, PRIV_DIM, tasks.ACT_DIM, cfg, ENC)
    k = jax.random.split(jax.random.PRNGKey(1), 4)
    T, B = 4, 8
    obs = jax.random.normal(k[0], (T, B, tasks.OBS_DIM))
    priv_side = jax.random.normal(k[1], (T, B, PRIV_DIM + rma.SIDE_DIM))
    priv, side = priv_side[..., :PRIV_DIM], priv_side[..., PRIV_DIM:]
    z = rma.factor_latent(ts.params, obs, priv, side)
    _, raw, lp = networks.sample_action(ts.params, obs, k[2], z)
    tr = ppo.Transition(obs=obs, priv=priv, side=side, raw_action=raw, log_prob=lp, value=jnp.zeros((T, B)),
                        reward=jax.random.uniform(k[3], (T, B)), next_value=jnp.zeros((T, B)),
                        terminated=jnp.zeros((T, B), bool), done=jnp.zeros((T, B), bool))
    new, _ = jax.jit(lambda s, t: ppo.update(s, t, jax.random.PRNGKey(2), cfg))(ts, tr)
    moved = [not np.allclose(a, b) for a, b in zip(jax.tree.leaves(ts.params.encoder),
                                                    jax.tree.leaves(new.params.encoder), strict=True)]
    assert all(moved)


def test_temporal_conv_is_a_convolution():
    conv = rma.TemporalConv(5, 8, 4)
    x = jax.random.normal(jax.random.PRNGKey(0), (2, 40, 3))
    v = conv.init(jax.random.PRNGKey(1), x)
    y = conv.apply(v, x)
    k = v["params"]["kernel"]["kernel"].reshape(8, 3, 5)  # patches are [kernel, channel]-major
    ref = jax.lax.conv_general_dilated(x, k, (4,), "VALID", dimension_numbers=("NWC", "WIO", "NWC"))
    np.testing.assert_allclose(np.asarray(y), np.asarray(ref + v["params"]["kernel"]["bias"]), rtol=1e-5, atol=1e-5)


def test_ring_buffer_order_padding_and_reset():
    H = 6
    buf = jnp.zeros((H, 2))
    entries = [jnp.array([i + 1.0, -(i + 1.0)]) for i in range(9)]
    for t in range(3):
        buf = history.write(buf, jnp.int32(t), entries[t])
    w = np.asarray(history.window(buf, jnp.int32(2)))
    np.testing.assert_array_equal(w[:3], 0.0)  # zero padding before the episode start
    np.testing.assert_array_equal(w[3:, 0], [1, 2, 3])  # oldest first, newest last
    for t in range(3, 9):  # wraps around: the last H entries remain, in order
        buf = history.write(buf, jnp.int32(t), entries[t])
    np.testing.assert_array_equal(np.asarray(history.window(buf, jnp.int32(8)))[:, 0], [4, 5, 6, 7, 8, 9])
    # a reset writes at index 0 with t = 0: only that entry is visible, the stale rest is masked
    buf = history.write(buf, jnp.int32(0), jnp.array([42.0, 0.0]))
    w = np.asarray(history.window(buf, jnp.int32(0)))
    np.testing.assert_array_equal(w[:-1], 0.0)
    np.testing.assert_array_equal(w[-1], [42.0, 0.0])


def test_env_history_matches_observations_and_resets():
    """The env writes h_t = (s_t, ā_{t−1}, a^p_{t−1}) every step and forgets the old episode after an auto-reset."""
    env = tasks.make("hover", history_len=40, episode_s=0.5)  # 24 steps per episode
    T = env.cfg.max_steps

    def run(key):
        s0 = jax.vmap(env.reset)(jax.random.split(key, 2))

        def body(s, i):
            a = jnp.stack([jnp.sin(0.3 * i), jnp.cos(0.2 * i), 0.1, 0.8]) * jnp.ones((2, 1))
            s = jax.vmap(env.step)(s, a)
            return s, (history.entry(s.obs, s.last_ap), s.done, rollout.obs_window(s))

        return jax.lax.scan(body, s0, jnp.arange(T + 3, dtype=jnp.float32))

    s, (entries, done, windows) = jax.jit(run)(jax.random.PRNGKey(0))
    entries, windows = np.asarray(entries), np.asarray(windows)
    t = T - 2  # step index (0-based) before the reset: window ends with the entries of steps ..t
    np.testing.assert_allclose(windows[t, 0, -5:], entries[t - 4:t + 1, 0], atol=0)
    assert np.asarray(done)[T - 1].all()  # time limit at step T
    w_after = windows[T - 1, 0]  # right after the auto-reset: only the fresh episode's first entry
    assert np.count_nonzero(np.any(w_after != 0, axis=-1)) == 1
    np.testing.assert_array_equal(w_after[-1, 20:], 0.0)  # a reset entry has zero previous actions
    np.testing.assert_allclose(windows[T + 2, 0, -3:], entries[T:T + 3, 0])


def _synthetic(key, n, H=40):
    k1, k2 = jax.random.split(key)
    w = jax.random.normal(k1, (n, H, history.HIST_DIM))
    proj = jax.random.normal(jax.random.PRNGKey(99), (history.HIST_DIM, 8)) * 0.5
    return w, jnp.tanh(jnp.mean(w[:, -10:], axis=1) @ proj)  # z: a function of the recent history


def test_rho_fits_z_on_synthetic_history():
    """ρ fits a z that is a function of the history. Margin, measured over 5 seeds of ρ's init, the training and the
    held-out data (2-core AMD EPYC, jax 0.10.2): held-out MSE fell to 0.020–0.025 of its initial value; the test
    asks for < 0.3."""
    prot = _prot()
    st = rma.init_adapt(jax.random.PRNGKey(3), 40, 8, "reforma", 3e-3)
    w_test, z_test = _synthetic(jax.random.PRNGKey(123), 256)
    loss0 = float(rma.adapt_loss(st.rho, prot, w_test, z_test, "reforma")[0])

    @jax.jit
    def fit(st):
        def body(st, key):
            w, z = _synthetic(key, 128)
            st, loss, _ = rma.adapt_step(st, prot, w, z, "reforma", 3e-3)
            return st, loss

        return jax.lax.scan(body, st, jax.random.split(jax.random.PRNGKey(4), 300))

    st, _ = fit(st)
    loss1 = float(rma.adapt_loss(st.rho, prot, w_test, z_test, "reforma")[0])
    print(f"\nheld-out MSE {loss0:.3f} → {loss1:.3f}")
    assert loss1 < 0.3 * loss0


def test_reforma_n_ignores_attacked_actions():
    prot = _prot()
    w, _ = _synthetic(jax.random.PRNGKey(5), 4)
    w2 = w.at[..., 16:20].set(jax.random.normal(jax.random.PRNGKey(6), w[..., 16:20].shape))  # another ā
    for variant, same in (("reforma-n", True), ("reforma", False)):
        rho = rma.init_adapt(jax.random.PRNGKey(7), 40, 8, variant, 1e-3).rho
        z1, z2 = (np.asarray(rma.adapted_latent(prot, rho, x, variant)) for x in (w, w2))
        assert np.array_equal(z1, z2) == same, variant


def test_deployment_policy_sees_no_privileged_input():
    assert list(inspect.signature(act).parameters) == ["policy", "obs", "window"]
    prot = _prot()
    rho = rma.init_adapt(jax.random.PRNGKey(8), 40, 8, "reforma", 1e-3).rho
    policy = Policy(prot.replace(encoder=None, critic=None), rho, "reforma", 40)  # μ and the critic are gone
    env = tasks.make("hover", history_len=40)
    s = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(9), 3))
    a = act_fn(policy)(s)
    garbage = s.replace(priv=jnp.full_like(s.priv, 123.0), params=jax.tree.map(lambda x: x * 7.0, s.params))
    np.testing.assert_array_equal(np.asarray(act_fn(policy)(garbage)), np.asarray(a))  # e_t changes nothing
    with pytest.raises(ValueError, match="history of 40 steps"):
        act(policy, s.obs, None)


def _rf(**over):
    return build_config("tiny", {"method": "reforma", "herd_size": 2, "worst_k": 1, "num_envs": 16,
                                 "total_steps": 16 * 8 * 2 * 2, "adapt_steps": 16 * 8 * 2 * 3,
                                 "task.episode_s": 1.0, **over})


def test_two_phase_run_resumes_from_either_phase_and_lowers_mse(tmp_path):
    """Phase 2 resumes bit for bit and lowers ρ's MSE. Margin of the MSE check, measured over 5 seeds of this
    config (2-core AMD EPYC, jax 0.10.2): the mean of the last two iterations' MSE was 0.40–0.60 of the first two's;
    the test asks for < 1."""
    cfg = _rf()
    d = tmp_path / "rf"
    # max_chunks counts per phase: phase 1 (2 chunks) completes, phase 2 (3 chunks) stops after 2: no policy yet
    assert cfg.num_chunks == 2 and cfg.adapt_iters == 3 * cfg.iters_per_chunk
    train.precompile(cfg)  # both phases' programs, as reproduce compiles a run while the one before it trains:
    s = train.run(cfg, d, progress=False, max_chunks=2)
    assert s["phase1"]["compile_s"] < 0.5 and s["phase2"]["compile_s"] < 0.5  # the run compiles nothing itself
    assert s["interrupted"] and not s["phase1"]["interrupted"]
    assert s["phase2"]["env_steps_per_seed"] == 2 * cfg.steps_per_iter * cfg.iters_per_chunk
    assert checkpoint.latest_step(d / "checkpoints_phase2") == 2 * cfg.iters_per_chunk
    s = train.run(cfg, d, progress=False, resume=True)  # continues phase 2 to the end (phase 1 resume: test_train)
    assert not s["interrupted"] and s["deployed"] and "phase1" not in s
    assert s["resumed_in_phase"] == "phase2" and s["resumed_from_iteration"] == 2 * cfg.iters_per_chunk
    # the summary still counts phase 1's steps (from its checkpoint) and all of phase 2's
    assert s["env_steps_per_seed"] == cfg.num_chunks * cfg.iters_per_chunk * cfg.steps_per_iter
    assert s["adapt_env_steps_per_seed"] == cfg.adapt_iters * cfg.steps_per_iter
    rows = runlog.read_jsonl(d / "metrics_phase2.jsonl")
    assert [r["iteration"] for r in rows] == list(range(1, cfg.adapt_iters + 1))
    mse = [r["mse"] for r in rows]
    print(f"\nphase-2 MSE per iteration: {np.round(mse, 4).tolist()}")
    assert np.mean(mse[-2:]) < np.mean(mse[:2])
    # a phase-2 resume continues the same run: bit for bit what one uninterrupted process gives
    full = train.run(cfg, tmp_path / "full", progress=False)
    assert full["normalized_return_per_seed"] == s["normalized_return_per_seed"]
    assert [r["mse"] for r in runlog.read_jsonl(tmp_path / "full" / "metrics_phase2.jsonl")] == mse
    policy, meta = load_policy(RunDir(d).policy(0))
    assert meta["variant"] == "reforma" and policy.history_len == 40 and policy.rho is not None
    # the export reproduces the run's final (deployed) evaluation
    env = train.make_adapt(cfg).env
    keys = train.eval_keys_for(cfg)
    ret = jax.jit(lambda k: rollout.episode_returns(env, act_fn(policy), k))(keys)
    assert float(jnp.mean(ret)) == pytest.approx(s["normalized_return_per_seed"][0], abs=1e-5)
    # the phase-2 diagnostics the tables print (latent.latent_diagnostics): one row per seed, on held-out episodes
    lat = latent.latent_diagnostics(cfg, d, episodes=16, warmup=5)
    assert len(lat["per_seed"]) == cfg.seeds and lat["episodes"] == 16
    for r in lat["per_seed"]:
        assert np.isfinite(r["mse"]) and r["mse"] > 0 and r["z_var"] > 0, r
        assert all(np.isnan(r[k]) or -1 <= r[k] <= 1 for k in ("spearman", "spearman_privileged_z")), r
    assert lat["mse_mean"] == pytest.approx(np.mean([r["mse"] for r in lat["per_seed"]]))


def test_phase2_acts_with_z_hat_from_rho():
    """In phase 2 the acting policy reads ẑ = ρ(history), not the privileged z = μ(e_t, …): the same phase-2
    chunk (the program a run compiles) from the same state, once with ρ as initialized and once with ρ's weights
    scaled by 3, flies different trajectories. Were the policy acting with z, ρ could only change its own loss, and
    the drones would fly the same."""
    from reforma_jax import sharding as shd

    cfg = _rf()
    keys = train.seed_keys_for(cfg)
    prog = train.make_adapt(cfg)
    carry = prog.init_seeds(train.make_train(cfg).init_seeds(keys), keys)
    louder = carry.replace(adapt=carry.adapt.replace(rho=jax.tree.map(lambda x: 3.0 * x, carry.adapt.rho)))
    mesh = shd.single_device_mesh()
    chunk, _, _ = train.compile_phase(prog, shd.place(mesh, carry))
    fly = lambda c: np.asarray(chunk(shd.place(mesh, jax.tree.map(jnp.copy, c)))[0].env_state.sim.body.qpos)  # noqa: E731
    a, b, a_again = fly(carry), fly(louder), fly(carry)
    np.testing.assert_array_equal(a, a_again)  # the program is deterministic: the difference below is ρ's
    assert np.abs(a - b).max() > 1e-4


def test_reforma_n_trains_reforma_s_phase_1_program_on_the_same_seeds():
    """What lets REFORMA-n start phase 2 from REFORMA's phase-1 checkpoint (SPEC §7, `train.run(phase1_from=)`):
    the two configs build the same phase-1 program and the same seed keys."""
    a, b = _rf(), _rf(method="reforma-n")
    ta, tb = train.make_train(a), train.make_train(b)
    carry = ta.init(train.seed_keys_for(a)[0])
    assert str(jax.make_jaxpr(ta.chunk)(carry)) == str(jax.make_jaxpr(tb.chunk)(carry))
    assert np.array_equal(train.seed_keys_for(a), train.seed_keys_for(b))


def test_phase1_from_names_what_does_not_match(tmp_path):
    def twin(name, cfg):
        runlog.write_json(RunDir(tmp_path / name).config, cfg.to_dict())
        return tmp_path / name

    cfg = _rf(method="reforma-n")
    with pytest.raises(ValueError, match="cannot share the phase 1 of a ppo run.*twin is reforma"):
        train.run(cfg, tmp_path / "a", progress=False, phase1_from=twin("ppo", build_config("tiny", {"method": "ppo"})))
    with pytest.raises(ValueError, match="differs from this run in seed: seed 3 there, 0 here"):
        train.run(cfg, tmp_path / "b", progress=False, phase1_from=twin("seed", _rf(seed=3)))
    with pytest.raises(checkpoint.CheckpointError, match="has not finished phase 1"):
        train.run(cfg, tmp_path / "c", progress=False, phase1_from=twin("rf", _rf()))
    assert not (tmp_path / "a").exists() and not (tmp_path / "c" / "checkpoints_phase2").exists()


@pytest.mark.parametrize("H, variant", [(40, "reforma"), (43, "reforma-n")])
def test_carried_rho_equals_rho_on_the_window(H, variant):
    """`rma.rho_step` (ρ frozen, one new block per layer per step) gives ρ's ẑ of the window at every step of
    episodes of 57, 3 and 130 steps written into the env's ring buffer, and so does a cache built mid-episode from
    the window alone (`rma.rho_cache`, what a rollout starts from). H = 43: ρ's last position ends before the newest
    row, as (H − 8) is no multiple of 4."""
    prot = _prot()
    rho = rma.init_adapt(jax.random.PRNGKey(11), H, 8, variant, 1e-3).rho
    full = jax.jit(lambda hist, t: rma.adapted_latent(prot, rho, history.window(hist, t), variant))
    step = jax.jit(lambda c, hist, t: rma.rho_step(prot, rho, c, hist, t, variant))
    start = jax.jit(lambda hist, t: rma.rho_cache(prot, rho, history.window(hist, t), t, variant))
    hist = jnp.zeros((H, history.HIST_DIM))
    cache = rma.RhoCache(tuple(jnp.full((H, 32), 7.0) for _ in rma.CONVS))  # stale: the first t = 0 resets it
    late = None
    rows = jax.random.normal(jax.random.PRNGKey(12), (190, history.HIST_DIM)) + 3.0  # never an all-zero row
    ts = [t for n in (57, 3, 130) for t in range(n)]
    for i, t in enumerate(ts):
        t = jnp.int32(t)
        hist = history.write(hist, t, rows[i])
        z_full = np.asarray(full(hist, t))
        z, cache = step(cache, hist, t)
        np.testing.assert_allclose(np.asarray(z), z_full, atol=2e-5, err_msg=f"step {i}, t = {int(t)}")
        if int(t) == 100:
            late = start(hist, t)
        if late is not None:
            z_late, late = step(late, hist, t)
            np.testing.assert_allclose(np.asarray(z_late), z_full, atol=2e-5, err_msg=f"from the window, t = {int(t)}")
    assert late is not None


def test_an_attack_rollout_carries_rho_and_flies_as_the_window_policy():
    """`deploy.carried_act` in `rollout.collect` (the learned attack's rollout): started mid-episode (t > H) from the
    states alone, it flies 12 steps as `act_fn` does (ρ on the whole window every step), to float rounding."""
    prot = _prot()
    rho = rma.init_adapt(jax.random.PRNGKey(8), 40, 8, "reforma", 1e-3).rho
    policy = Policy(prot.replace(encoder=None, critic=None), rho, "reforma", 40)
    env = tasks.make("hover", history_len=40)

    def program(frozen_act):
        return jax.jit(lambda s, k: rollout.collect(env, None, s, k, 12, frozen_act=frozen_act)[0])

    window, carried = program(act_fn(policy)), program(carried_act(policy))
    s = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(9), 4))
    for i in range(5):
        s = window(s, jax.random.PRNGKey(i))
    assert int(jnp.max(s.t)) > 40  # mid-episode, past a whole window
    a, b = window(s, jax.random.PRNGKey(7)), carried(s, jax.random.PRNGKey(7))
    np.testing.assert_array_equal(np.asarray(a.t), np.asarray(b.t))
    np.testing.assert_allclose(np.asarray(b.obs), np.asarray(a.obs), atol=1e-4)
    assert not np.allclose(np.asarray(a.obs), np.asarray(s.obs), atol=1e-3)  # the 12 steps moved the drones
