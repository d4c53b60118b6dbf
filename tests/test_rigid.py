"""The free body in closed form (physics="rigid") against MuJoCo: native MuJoCo in float64, mjx.step in float32, on
the open loop and with either controller in the loop, and a trained policy's returns under both (SPEC §12)."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from reforma_jax import tasks
from reforma_jax.config import build_config
from reforma_jax.rl import rollout
from reforma_jax.rl.deploy import act_fn
from reforma_jax.sim import control as C
from reforma_jax.sim import params as P
from reforma_jax.sim import quadrotor as Q
from reforma_jax.sim import rigid

FIELDS = ("pos", "quat", "vel", "ang_vel")


def _random_bodies(key, n):
    """Random states near hover: ±0.3 m, attitude noise (0.15 per quaternion entry), ω and v ~ 0.3 per axis."""
    k1, k2, k3, k4 = jax.random.split(key, 4)
    pos = jnp.array([0.0, 0.0, 1.0]) + jax.random.uniform(k1, (n, 3), minval=-0.3, maxval=0.3)
    q = jnp.concatenate([jnp.ones((n, 1)), 0.15 * jax.random.normal(k2, (n, 3))], axis=1)
    q = q / jnp.linalg.norm(q, axis=1, keepdims=True)
    return rigid.BodyState(pos=pos, quat=q, vel=0.3 * jax.random.normal(k3, (n, 3)),
                           ang_vel=0.3 * jax.random.normal(k4, (n, 3)))


def _case(n, seed=0):
    """n random states, Table I drones, and each drone's hover RPM ± 2 % per motor."""
    k_body, k_prm, k_rpm = jax.random.split(jax.random.PRNGKey(seed), 3)
    bodies = _random_bodies(k_body, n)
    prm = jax.vmap(lambda k: P.sample_params(k, P.Ranges()))(jax.random.split(k_prm, n))
    hover = jnp.sqrt(prm.mass * P.GRAVITY / (4 * P.KF))
    rpm = hover[:, None] * (1 + 0.02 * jax.random.uniform(k_rpm, (n, 4), minval=-1, maxval=1))
    return bodies, prm, rpm


def _open_loop(physics, bodies, prm, rpm, substeps=240):
    cfg = Q.SimConfig(physics=physics)

    def one(b, p, r):
        to, step, back, _ = Q.stepper(cfg, p)
        return back(jax.lax.fori_loop(0, substeps, lambda i, x: step(x, r), to(b)))

    return jax.jit(jax.vmap(one))(bodies, prm, rpm)


def _native(bodies, prm, rpm, substeps=240):
    """Native MuJoCo (float64) on the MJCF with each drone's mass and inertia, the wrench in xfrc_applied."""
    m = mujoco.MjModel.from_xml_path(str(Q.ASSET))
    m.opt.timestep = 1.0 / 240
    b = Q.drone_body_id()
    out = []
    for i in range(bodies.pos.shape[0]):
        m.body_mass[b] = float(prm.mass[i])
        m.body_inertia[b] = [float(prm.ixx[i]), float(prm.ixx[i]), float(prm.izz[i])]
        d = mujoco.MjData(m)
        mujoco.mj_setConst(m, d)  # the subtree masses follow the new body mass
        d.qpos[:] = np.asarray(bodies.qpos[i], np.float64)
        d.qvel[:] = np.asarray(bodies.qvel[i], np.float64)
        sq = np.asarray(rpm[i], np.float64) ** 2
        lever = float(prm.arm[i]) / np.sqrt(2.0)
        f_b = np.array([0.0, 0.0, P.KF * sq.sum()])
        t_b = np.array([P.KF * lever * ((sq[2] + sq[3]) - (sq[0] + sq[1])),
                        P.KF * lever * ((sq[1] + sq[2]) - (sq[0] + sq[3])), P.KM * ((sq[1] + sq[3]) - (sq[0] + sq[2]))])
        for _ in range(substeps):
            R = np.zeros(9)
            mujoco.mju_quat2Mat(R, d.qpos[3:7])
            R = R.reshape(3, 3)
            drag = float(prm.drag[i]) * float(prm.mass[i]) * d.qvel[:3]
            d.xfrc_applied[b] = np.concatenate([R @ f_b - drag, R @ t_b])
            mujoco.mj_step(m, d)
        out.append(np.concatenate([d.qpos, d.qvel]))
    return np.stack(out)


def _q(body):
    return np.concatenate([np.asarray(body.qpos, np.float64), np.asarray(body.qvel, np.float64)], axis=-1)


def test_rigid_in_float64_is_mujocos_free_joint():
    """The closed form in float64 reproduces native MuJoCo's Euler step of the free joint (float64) over 240
    substeps from random states, Table I drones and RPMs: the same semantics, not an approximation of them. The gap
    (1.9e-7 measured) is 100× below either float32 integration's own error (below)."""
    bodies, prm, rpm = _case(16)
    ref = _native(bodies, prm, rpm)
    with jax.enable_x64(True):
        f64 = lambda x: jnp.asarray(np.asarray(x), jnp.float64)  # noqa: E731
        b64, p64, r64 = jax.tree.map(f64, bodies), jax.tree.map(f64, prm), f64(rpm)
        out = jax.jit(jax.vmap(lambda b, p, r: jax.lax.fori_loop(0, 240, lambda i, x: Q.rigid_step(x, r, p, 1 / 240),
                                                                 b)))(b64, p64, r64)
        assert out.pos.dtype == jnp.float64
        gap = np.abs(_q(out) - ref).max()
    print(f"\nrigid (float64) vs native MuJoCo (float64), 240 substeps, 16 drones: max |Δ(qpos, qvel)| = {gap:.2e}")
    assert gap < 1e-6


def test_rigid_agrees_with_mjx_within_float32():
    """Open loop (held RPMs), 240 substeps from 256 random states and Table I drones: rigid and mjx.step agree within
    float32's reach. Each float32 integration is compared with native MuJoCo in float64 (the truth for both): the
    closed form is at least as close to it as mjx.step (measured 5.2e-5 against 1.4e-4 in qpos and qvel), and
    rigid − mjx is bounded by those float32 errors (measured pos 7.6e-6 m, quat 2.3e-5, vel 6.8e-5 m/s, ω 3.4e-4
    rad/s)."""
    bodies, prm, rpm = _case(256, seed=1)
    r, m = _open_loop("rigid", bodies, prm, rpm), _open_loop("mjx", bodies, prm, rpm)
    n = 16
    ref = _native(jax.tree.map(lambda x: x[:n], bodies), jax.tree.map(lambda x: x[:n], prm), rpm[:n])
    err_rigid, err_mjx = np.abs(_q(r)[:n] - ref).max(), np.abs(_q(m)[:n] - ref).max()
    gaps = {f: float(jnp.abs(getattr(r, f) - getattr(m, f)).max()) for f in FIELDS}
    print(f"\nvs native float64 (16 drones): rigid {err_rigid:.2e}, mjx {err_mjx:.2e}; rigid − mjx over 256: " +
          ", ".join(f"{f} {v:.2e}" for f, v in gaps.items()))
    assert err_rigid <= max(err_mjx, 1e-5)
    # Bounds: position, attitude and linear velocity within 4× mjx.step's own float32 error against float64; body
    # rates within 4× that error scaled by the largest ω̇ sensitivity (1/h = 240 per unit of attitude error).
    bound = 4 * max(err_mjx, 1e-6)
    assert gaps["pos"] <= bound and gaps["quat"] <= bound and gaps["vel"] <= bound, gaps
    assert gaps["ang_vel"] <= 240 * bound, gaps


@pytest.mark.parametrize("mode", C.CONTROLLER_MODES)
def test_rigid_and_mjx_agree_in_closed_loop_as_mjx_agrees_with_itself(mode):
    """With the controller in the loop (48 policy steps = 240 substeps, random actions, 256 random states and Table I
    drones) small differences grow: the loop amplifies float32 rounding itself. The bound that follows from float32
    is mjx.step against itself started one ulp away in position: rigid − mjx stays within a few times that at the
    median and at the worst drone (measured, position: parity median 2.6e-7 vs 1.5e-7 m, worst 2.2e-2 vs 1.6e-2 m;
    cascade median 2.4e-7 vs 1.2e-7 m, worst 4.3e-5 vs 5.4e-5 m)."""
    n = 256
    bodies, prm, _ = _case(n, seed=2)
    acts = jax.random.uniform(jax.random.PRNGKey(3), (48, n, 4), minval=-1, maxval=1)

    def closed(physics, bodies):
        cfg = Q.SimConfig(physics=physics, controller=mode)

        def one(b, p, a):
            def body(carry, at):
                b, c, _ = Q.fly(cfg, *carry, p, at)
                return (b, c), None

            return jax.lax.scan(body, (b, C.init_controller(Q.kinematics(b).rpy)), a)[0][0]

        return jax.jit(jax.vmap(one, in_axes=(0, 0, 1)))(bodies, prm, acts)

    r, m = closed("rigid", bodies), closed("mjx", bodies)
    m_ulp = closed("mjx", bodies.replace(pos=jnp.nextafter(bodies.pos, jnp.inf)))
    for f in FIELDS:
        d = np.abs(np.asarray(getattr(r, f) - getattr(m, f))).max(-1)
        d_ulp = np.abs(np.asarray(getattr(m_ulp, f) - getattr(m, f))).max(-1)
        print(f"{mode} {f}: rigid − mjx median {np.median(d):.1e} max {d.max():.1e}; "
              f"mjx one ulp apart median {np.median(d_ulp):.1e} max {d_ulp.max():.1e}")
        assert np.isfinite(d).all()
        assert np.median(d) <= 10 * np.median(d_ulp) + 1e-6, f
        assert d.max() <= 5 * d_ulp.max() + 1e-5, f


def test_a_trained_policy_returns_the_same_under_both_physics(tmp_path):
    """A tiny PPO policy trained under rigid: its deterministic returns on the same 64 hover episodes (Table I drones)
    under rigid and mjx agree per episode to 0.02 and in the mean to 0.005 (measured: 0.7234 and 0.7236, the
    largest per-episode gap 4.4e-3)."""
    from reforma_jax import train
    from reforma_jax.policy import load_policy
    from reforma_jax.rundir import RunDir

    cfg = build_config("tiny", {"total_steps": 60_000, "num_envs": 64, "unroll": 16, "iters_per_chunk": 10,
                                "task.episode_s": 2.0})
    train.run(cfg, tmp_path / "run", progress=False)
    policy = load_policy(RunDir(tmp_path / "run").policy(0))[0]
    keys = jax.random.split(jax.random.PRNGKey(7), 64)
    out = {}
    for physics in Q.PHYSICS:
        env = tasks.make("hover", physics=physics, episode_s=2.0)
        out[physics] = np.asarray(jax.jit(lambda k, env=env: rollout.episode_returns(env, act_fn(policy), k))(keys))
    gap = np.abs(out["rigid"] - out["mjx"])
    print(f"\nreturns rigid {out['rigid'].mean():.4f}, mjx {out['mjx'].mean():.4f}; largest gap {gap.max():.1e}")
    assert out["rigid"].mean() > 0.3  # it learned something: an untrained policy falls
    assert gap.max() < 0.02 and abs(out["rigid"].mean() - out["mjx"].mean()) < 0.005
