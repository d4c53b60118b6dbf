"""Simulator and controller: constants, hover, climb, both controller modes, settling, the cascade mixer; the flight
tests on both physics backends (SPEC §12; their agreement is tests/test_rigid.py)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reforma_jax.sim import control as C
from reforma_jax.sim import params as P
from reforma_jax.sim import quadrotor as Q
from reforma_jax.sim import rigid

HOVER_POS = jnp.array([0.0, 0.0, 1.0])


def test_constants():
    assert P.HOVER_RPM == pytest.approx(14468.429183500699, abs=1e-9)
    assert P.MAX_RPM == pytest.approx(21702.64377525, rel=1e-9)
    assert C.MIN_RPM == pytest.approx(9440.3, abs=1e-9)
    assert C.MAX_CTRL_RPM == pytest.approx(21666.4475, abs=1e-9)
    assert P.speed_limit(30.0) == pytest.approx(0.25)


@pytest.mark.parametrize("mode", C.CONTROLLER_MODES)
def test_hover_rpm_exact_at_rest(mode):
    R = jnp.eye(3)
    ctrl = C.init_controller(jnp.zeros(3))
    if mode == "parity":
        rpm, _ = C.dsl_pid(ctrl, R, jnp.zeros(3), jnp.zeros(3), P.MASS0, 1 / 48)
    else:
        pwm, R_d, ctrl = C.position_stage(ctrl, R, jnp.zeros(3), jnp.zeros(3), 0.0, P.MASS0, 1 / 48)
        rpm, _ = C.attitude_stage(ctrl, pwm, R_d, R, 1 / 240, C.torque_scale(P.nominal_params()), True)
    np.testing.assert_allclose(np.array(rpm), P.HOVER_RPM, rtol=2e-7)  # float32: one ulp


def test_rpm_range():
    """Extreme commands saturate at exactly the PWM limits, [9440.3, 21666.45] RPM."""
    ctrl = C.init_controller(jnp.zeros(3))
    R_tilt = C.quat_to_rotmat(jnp.array([math.cos(0.4), math.sin(0.4), 0.0, 0.0]))
    rpm_hi, _ = C.attitude_stage(ctrl, jnp.float32(1e6), jnp.eye(3), R_tilt, 1 / 48)
    rpm_lo, _ = C.attitude_stage(ctrl, jnp.float32(-1e6), jnp.eye(3), R_tilt, 1 / 48)
    np.testing.assert_allclose(np.array(rpm_hi), C.MAX_CTRL_RPM, rtol=1e-6)
    np.testing.assert_allclose(np.array(rpm_lo), C.MIN_RPM, rtol=1e-6)


def _flight(mode, params, actions, hz=48, physics="rigid"):
    """Fly one drone from rest at (0, 0, 1) through a sequence of actions; returns per-step kinematics."""
    cfg = Q.SimConfig(controller=mode, ctrl_hz=hz, physics=physics)

    def body(carry, a):
        b, c, _ = Q.fly(cfg, *carry, params, a)
        return (b, c), Q.kinematics(b)

    return jax.lax.scan(body, (rigid.at_rest(HOVER_POS), C.init_controller(jnp.zeros(3))), actions)[1]


_flight_jit = jax.jit(_flight, static_argnums=(0, 3, 4))
_flight_batch = jax.jit(jax.vmap(_flight, in_axes=(None, 0, None, None, None)), static_argnums=(0, 3, 4))


@pytest.mark.parametrize("physics", Q.PHYSICS)
@pytest.mark.parametrize("mode", C.CONTROLLER_MODES)
def test_hover_holds_and_climb_reaches_speed(mode, physics):
    """a = 0 holds the nominal drone to < 1 mm for 240 steps; a climb reaches v_z ≈ 0.25 m/s within 1 s."""
    acts = jnp.concatenate([jnp.zeros((240, 4)), jnp.tile(jnp.array([0.0, 0.0, 1.0, 1.0]), (48, 1))])
    kin = _flight_jit(mode, P.nominal_params(), acts, 48, physics)
    drift = np.abs(np.array(kin.pos[:240]) - np.array(HOVER_POS)).max()
    assert drift < 1e-3, drift
    assert abs(float(kin.vel[-1, 2]) - 0.25) < 0.01, kin.vel[-1]


@pytest.mark.parametrize("physics", Q.PHYSICS)
def test_hover_rpm_holds_the_body_at_rest(physics):
    """HOVER_RPM on all four motors holds the nominal drone at rest: gravity and thrust cancel in either physics."""
    cfg = Q.SimConfig(physics=physics)
    rpm = jnp.full(4, P.HOVER_RPM, jnp.float32)
    to, step, back, _ = Q.stepper(cfg, P.nominal_params())
    b = back(jax.jit(lambda x: jax.lax.fori_loop(0, 240, lambda i, y: step(y, rpm), x))(to(rigid.at_rest(HOVER_POS))))
    assert np.abs(np.array(b.pos) - np.array(HOVER_POS)).max() < 1e-5
    assert np.abs(np.array(b.qvel)).max() < 1e-5
    np.testing.assert_array_equal(np.array(b.ang_vel), 0.0)  # equal RPMs: exactly zero torque


def test_30hz_also_flies():
    kin = _flight_jit("parity", P.nominal_params(), jnp.tile(jnp.array([0.0, 0.0, 1.0, 1.0]), (30, 1)), 30, "rigid")
    assert abs(float(kin.vel[-1, 2]) - 0.25) < 0.01


@pytest.mark.parametrize("physics", Q.PHYSICS)
def test_jit_equals_nojit(physics):
    """The controller, the rotor wrench and one policy step of either physics, compiled vs op by op."""
    p = P.nominal_params()
    q = jnp.array([0.99, 0.1, -0.05, 0.02]) / jnp.linalg.norm(jnp.array([0.99, 0.1, -0.05, 0.02]))
    R = C.quat_to_rotmat(q)
    c0 = C.init_controller(jnp.array([0.01, -0.02, 0.0]))
    a = jnp.array([0.3, -0.2, 0.5, 0.8])
    body = rigid.BodyState(pos=HOVER_POS, quat=q, vel=jnp.array([0.1, -0.1, 0.05]), ang_vel=jnp.array([0.2, 0.1, -0.3]))

    def one(c):
        rpm, c = C.dsl_pid(c, R, jnp.array([0.1, -0.1, 0.05]), C.vel_target(a, 0.25), p.mass, 1 / 48)
        # one physics step per policy step (ctrl_hz = physics_hz): op by op, mjx.step is hundreds of dispatches
        return rpm, c, Q.rotor_wrench(rpm, p.arm), Q.fly(Q.SimConfig(physics=physics, ctrl_hz=240), body, c0, p, a)

    out_j = jax.jit(one)(c0)
    with jax.disable_jit():
        out_n = one(c0)
    for x, y in zip(jax.tree.leaves(out_j), jax.tree.leaves(out_n), strict=True):
        np.testing.assert_allclose(np.array(x), np.array(y), rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("physics", Q.PHYSICS)
def test_physics_matches_native_mujoco(physics):
    """Either physics' step with the rotor wrench equals native MuJoCo (float64) stepping the same MJCF with the
    wrench in xfrc_applied."""
    import mujoco

    m = Q.load_mj_model()
    d = mujoco.MjData(m)
    d.qpos[:3] = [0.0, 0.0, 1.0]
    p = P.nominal_params()
    rpm = jnp.array([15000.0, 14000.0, 14600.0, 14300.0])
    f_b, t_b = (np.array(x, np.float64) for x in Q.rotor_wrench(rpm, p.arm))
    b = Q.drone_body_id()
    for _ in range(10):
        Rm = np.zeros(9)
        mujoco.mju_quat2Mat(Rm, d.qpos[3:7])
        Rm = Rm.reshape(3, 3)
        d.xfrc_applied[b] = np.concatenate([Rm @ f_b, Rm @ t_b])
        mujoco.mj_step(m, d)
    to, step, back, _ = Q.stepper(Q.SimConfig(physics=physics), p)
    x = to(rigid.at_rest(HOVER_POS))
    step = jax.jit(step)
    for _ in range(10):
        x = step(x, rpm)
    np.testing.assert_allclose(np.array(back(x).qpos), d.qpos, atol=1e-5)
    np.testing.assert_allclose(np.array(back(x).qvel), d.qvel, rtol=1e-3, atol=1e-4)


def _table1(n, seed=1):
    return jax.vmap(lambda k: P.sample_params(k, P.Ranges()))(jax.random.split(jax.random.PRNGKey(seed), n))


def _step_response(mode, n=200, hz=48):
    """Velocity step (x at full speed, 1 s) then stop (3 s) for `n` Table I drones."""
    acts = jnp.concatenate([jnp.tile(jnp.array([1.0, 0.0, 0.0, 1.0]), (hz, 1)), jnp.zeros((3 * hz, 4))])
    prm = _table1(n)
    kin = _flight_batch(mode, prm, acts, hz, "rigid")
    w = np.linalg.norm(np.array(kin.ang_vel), axis=-1)  # [n, T]
    residual = w[:, -hz:].max(axis=1)  # max |ω| over the last second
    return prm, residual, np.abs(np.array(kin.rpy[..., :2])).max(axis=(1, 2))


def test_cascade_settles_parity_keeps_oscillating():
    """SPEC §3: the cascade settles for ≥ 90 % of Table I drones; parity keeps the reference's oscillation."""
    prm, res_c, tilt_c = _step_response("cascade")
    settled = res_c < 0.1
    print(f"\ncascade: {settled.mean():.1%} of 200 Table I drones settle (max |ω| < 0.1 rad/s in the last 1 s); "
          f"tilt > 0.4 rad: {(tilt_c > 0.4).mean():.1%}")
    for name in P.PARAM_NAMES:
        v = np.array(getattr(prm, name))
        if (~settled).any():
            print(f"  {name:14s} settled mean {v[settled].mean():.3g}  unsettled mean {v[~settled].mean():.3g}")
    assert settled.mean() >= 0.9
    _, res_p, tilt_p = _step_response("parity")
    print(f"parity: {(res_p < 0.1).mean():.1%} settle; tilt > 0.4 rad: {(tilt_p > 0.4).mean():.1%}")
    assert (res_p < 0.1).mean() < 0.7  # a port, not a fix: most drones keep oscillating
    # Nominal drone: the reference keeps ~0.7 rad/s of residual oscillation at 48 Hz; the cascade settles.
    acts = jnp.concatenate([jnp.tile(jnp.array([1.0, 0.0, 0.0, 1.0]), (48, 1)), jnp.zeros((144, 4))])
    for mode, lo, hi in (("parity", 0.3, 3.0), ("cascade", 0.0, 0.05)):
        kin = _flight_jit(mode, P.nominal_params(), acts, 48, "rigid")
        r = np.linalg.norm(np.array(kin.ang_vel[-48:]), axis=-1).max()
        assert lo <= r <= hi, (mode, r)


def test_cascade_mixer_keeps_collective_thrust():
    """A saturating correction is scaled down so all motors fit; the collective PWM is unchanged."""
    ctrl = C.init_controller(jnp.zeros(3))
    thrust_pwm = jnp.float32(60000.0)
    R = C.quat_to_rotmat(jnp.array([math.cos(0.3), math.sin(0.3), 0.0, 0.0]))  # 0.6 rad roll error
    scale = jnp.full(3, 20.0)  # a heavy-inertia airframe: large scheduled gains and clip
    rpm_d, _ = C.attitude_stage(ctrl, thrust_pwm, jnp.eye(3), R, 1 / 240, scale, desaturate=True)
    rpm_c, _ = C.attitude_stage(ctrl, thrust_pwm, jnp.eye(3), R, 1 / 240, scale, desaturate=False)
    pwm_d = (np.array(rpm_d) - C.PWM2RPM_CONST) / C.PWM2RPM_SCALE
    pwm_c = (np.array(rpm_c) - C.PWM2RPM_CONST) / C.PWM2RPM_SCALE
    assert pwm_d.max() <= C.MAX_PWM + 1e-2 and pwm_d.min() >= C.MIN_PWM - 1e-2
    assert pwm_d.mean() == pytest.approx(60000.0, rel=1e-5)  # collective kept
    assert pwm_c.mean() < 59000.0  # per-motor clipping throws thrust away
    assert np.ptp(pwm_d) > 1000.0  # and a correction is still applied


def test_extreme_params_random_actions_finite():
    corners = [P.DroneParams(*(jnp.float32(getattr(P.Ranges(), n)[i]) for n in P.PARAM_NAMES)) for i in (0, 1)]
    prm = jax.tree.map(lambda *x: jnp.stack(x), *corners)
    acts = jax.random.uniform(jax.random.PRNGKey(0), (96, 4), minval=-1, maxval=1)
    for mode in C.CONTROLLER_MODES:
        kin = _flight_batch(mode, prm, acts, 48, "rigid")
        assert all(np.isfinite(np.array(x)).all() for x in jax.tree.leaves(kin))


def test_vel_map_zero_guard_and_gradients():
    assert np.all(np.array(C.vel_target(jnp.zeros(4), 0.25)) == 0.0)
    g = jax.grad(lambda a: jnp.sum(C.vel_target(a, 0.25)))(jnp.zeros(4))
    assert np.isfinite(np.array(g)).all()
    np.testing.assert_allclose(np.array(C.vel_target(jnp.array([3.0, 0.0, 4.0, -0.5]), 0.25)),
                               [0.075, 0.0, 0.1], rtol=1e-6)  # direction normalized, |a[3]| magnitude

    # Finite gradients through a whole policy step (the controller and the closed form, the default physics), at
    # a = 0 (the body at rest: ω = 0, where a plain norm's gradient is NaN) and a random action.
    p = P.nominal_params()

    def loss(a):
        b, _, _ = Q.fly(Q.SimConfig(), rigid.at_rest(HOVER_POS), C.init_controller(jnp.zeros(3)), p, a)
        return jnp.sum(b.pos**2) + jnp.sum(b.qvel**2)

    grad = jax.jit(jax.grad(loss))
    for a in (jnp.zeros(4), jnp.array([0.4, -0.7, 0.2, 0.9])):
        assert np.isfinite(np.array(grad(a))).all()


def test_ranges_validation():
    with pytest.raises(ValueError, match="mass"):
        P.Ranges(mass=(0.06, 0.02))
    with pytest.raises(ValueError, match="drag"):
        P.Ranges(drag=(-0.1, 0.5))
    with pytest.raises(ValueError, match="ixx"):
        P.Ranges(ixx=(float("nan"), 1e-3))
    with pytest.raises(ValueError, match="controller"):
        Q.SimConfig(controller="pid")
    with pytest.raises(ValueError, match="multiple"):
        Q.SimConfig(ctrl_hz=50)
    with pytest.raises(ValueError, match="physics 'bullet'; valid: rigid, mjx"):
        Q.SimConfig(physics="bullet")


def test_randomization_in_range_and_log_uniform():
    prm = _table1(4000, seed=3)
    r = P.Ranges()
    for n in P.PARAM_NAMES:
        v = np.array(getattr(prm, n))
        lo, hi = getattr(r, n)
        assert v.min() >= lo * (1 - 1e-6) and v.max() <= hi * (1 + 1e-6), n
        assert np.ptp(v) > 0.8 * (hi - lo), n
    # log-uniform inertia: the median sits at the geometric mean of the range
    assert np.median(np.array(prm.ixx)) == pytest.approx(math.sqrt(r.ixx[0] * r.ixx[1]), rel=0.15)
    e = np.array(P.privileged_vector(prm, jnp.zeros(4000), r, 1.0))
    assert e.shape == (4000, P.PRIV_DIM) and np.abs(e[:, :6]).max() <= 1.0 + 1e-5
