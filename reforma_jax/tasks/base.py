"""The quadrotor task env: pure `reset(key) → state` and `step(state, a^p, …) → state` (brax/Playground style).

`EnvState` carries the simulator's state (`SimState`: the free body, the controller's memory, the RPMs), the
episode's drone and α, the executed action ā_{t−1}, counters and metrics; one env is unbatched — vmap it. The
step is an ordered pipeline of pure stages (crazyflow's `step_pipeline`):

    executed action → fly → observe → failure → reward → auto-reset → history

Episodes end in termination (failure: no bootstrap, remaining steps earn 0) or truncation (time limit:
bootstrap); the step then auto-resets with a newly drawn drone, and keeps the pre-reset observation in
`final_obs`/`final_priv` so a learner can bootstrap it.
"""

from __future__ import annotations

import dataclasses

import flax.struct
import jax
import jax.numpy as jnp

from reforma_jax.sim import control as C
from reforma_jax.sim import params as P
from reforma_jax.sim import quadrotor as Q
from reforma_jax.sim import rigid
from reforma_jax.tasks import disturbances as D
from reforma_jax.tasks import gate as G
from reforma_jax.tasks import history as Hist
from reforma_jax.tasks.hover import REWARDS

STATE_DIM = 16  # pos 3, quat 4 (w x y z), rpy 3, vel 3 (world), ang vel 3 (world): paper §IV-A
ACT_DIM = 4
OBS_DIM = STATE_DIM + ACT_DIM  # the policy sees (s_t, ā_{t−1})


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    """A task as data. Use `reforma_jax.tasks.make(name, **overrides)`; fields are validated here."""

    name: str
    target: tuple[float, float, float]
    start_center: tuple[float, float, float]
    start_halfwidth: float  # start = start_center + U(−h, h)³, at rest
    episode_s: float = 10.0
    reward: str = "distance"  # key of tasks.hover.REWARDS
    gate: bool = False
    sim: Q.SimConfig = Q.SimConfig()
    ranges: P.Ranges = P.Ranges()
    randomize: bool = True  # False: every episode flies the nominal CF2X
    alpha_range: tuple[float, float] = (0.0, 0.0)  # per-episode α ~ U(range) (REFORMA); fixed α: (a, a)
    alpha_norm: float = 1.0  # α scale of the privileged vector e_t (e_α = 2 α / alpha_norm − 1)
    xy_limit: float = 1.5  # |x|, |y| > 1.5 m fails
    z_max: float = 2.0
    z_min: float = 0.02  # ground
    tilt_limit: float = 1.0  # |roll|, |pitch| > 1 rad fails
    history_len: int = 0  # REFORMA: steps in the env's ring buffer for ρ (tasks/history.py); 0 = none

    def __post_init__(self):
        if self.reward not in REWARDS:
            raise ValueError(f"unknown reward {self.reward!r}; valid: {', '.join(REWARDS)}")
        if not self.episode_s > 0:
            raise ValueError(f"episode_s must be > 0, got {self.episode_s}")
        lo, hi = self.alpha_range
        if not (0.0 <= lo <= hi <= 1.0):
            raise ValueError(f"alpha_range must satisfy 0 <= min <= max <= 1, got {self.alpha_range}")
        if not self.alpha_norm > 0:
            raise ValueError(f"alpha_norm must be > 0, got {self.alpha_norm}")
        if not (isinstance(self.history_len, int) and self.history_len >= 0):
            raise ValueError(f"history_len must be an integer >= 0, got {self.history_len!r}")
        if not self.start_halfwidth >= 0:
            raise ValueError(f"start_halfwidth must be >= 0, got {self.start_halfwidth}")

    @property
    def max_steps(self) -> int:
        """T_max: policy steps per episode (10 s at 48 Hz = 480)."""
        return int(round(self.episode_s * self.sim.ctrl_hz))


@flax.struct.dataclass
class SimState:
    """What the simulator carries from one policy step to the next."""

    body: Q.BodyState  # the free body (pos, quat, velocities): MuJoCo's qpos / qvel
    ctrl: C.ControllerState  # DSLPIDControl's integrals and last attitude
    rpm: jax.Array  # [4] the last motor command


@flax.struct.dataclass
class EnvState:
    sim: SimState
    params: P.DroneParams  # this episode's drone
    alpha: jax.Array  # this episode's adversary strength (used when the step gets an adversary action)
    key: jax.Array  # for the next reset and for disturbance noise
    t: jax.Array  # policy steps taken in this episode
    obs: jax.Array  # [OBS_DIM] (s_t, ā_{t−1})
    priv: jax.Array  # [PRIV_DIM] e_t, privileged (critic and factor encoder only)
    prev_state: jax.Array  # [STATE_DIM] s_{t−1} (= s_t at the episode start)
    last_ap: jax.Array  # [4] a^p_{t−1} (the protagonist's own, undisturbed action)
    last_action: jax.Array  # [4] ā_{t−1}, the executed (attacked) action
    reward: jax.Array
    terminated: jax.Array  # failure this step
    truncated: jax.Array  # time limit this step
    final_obs: jax.Array  # obs before the auto-reset (= obs when not done)
    final_priv: jax.Array
    metrics: dict[str, jax.Array]  # episode_return (running), last_return (normalized, of the last finished)
    history: jax.Array  # [history_len, 24] ring buffer of (s_j, ā_{j−1}, a^p_{j−1}) for REFORMA's ρ

    @property
    def done(self) -> jax.Array:
        return self.terminated | self.truncated


def alpha_at(alpha: jax.Array, t: jax.Array) -> jax.Array:
    """α at episode step t: `alpha` itself if it is a scalar, or a schedule [T] indexed by the episode's step
    counter t (held at its last entry past T): e.g. a staircase that steps α up every 200 steps."""
    alpha = jnp.asarray(alpha, jnp.float32)
    if alpha.ndim == 0:
        return alpha
    if alpha.ndim != 1:
        raise ValueError(f"alpha must be a scalar or a per-step schedule [T], got shape {alpha.shape}")
    return alpha[jnp.clip(t, 0, alpha.shape[0] - 1)]


def state_vector(kin: Q.Kinematics) -> jax.Array:
    """s_t ∈ R^16 of the paper (§IV-A)."""
    return jnp.concatenate([kin.pos, kin.quat, kin.rpy, kin.vel, kin.ang_vel]).astype(jnp.float32)


class Env:
    """A task as an env. Methods are pure; vmap them over envs."""

    def __init__(self, cfg: TaskConfig):
        self.cfg = cfg
        self.target = jnp.asarray(cfg.target, jnp.float32)
        self.gate = G.gate_geometry() if cfg.gate else None
        self.reward_fn = REWARDS[cfg.reward]
        # Each program of a run (training chunk, evaluation, attack, scoring) steps the env, often under vmaps and
        # scans that batch their bodies more than once. As jitted functions, reset and step are traced once per env
        # and argument shapes, and their batched forms are cached: the physics is not traced again at every use.
        self._reset = jax.jit(self._reset_impl)
        self._step = jax.jit(self._step_impl, static_argnames="auto_reset")

    # An env is its config (everything above follows from it): equal configs are one env to the memoized program
    # builders (the learned attack, the trainers), so runs of one task share their compiled programs.
    def __eq__(self, other: object) -> bool:
        return type(other) is type(self) and other.cfg == self.cfg

    def __hash__(self) -> int:
        return hash((type(self), self.cfg))

    # --- reset ------------------------------------------------------------------------------------------
    def reset(self, key: jax.Array) -> EnvState:
        """A fresh episode: a drone drawn from Table I's ranges, a start, an α from `alpha_range`."""
        return self._reset(key)

    def _reset_impl(self, key: jax.Array) -> EnvState:
        cfg = self.cfg
        k_par, k_pos, k_alpha, k_next = jax.random.split(key, 4)
        params = P.sample_params(k_par, cfg.ranges if cfg.randomize else P.Ranges.nominal())
        alpha = jax.random.uniform(k_alpha, (), minval=cfg.alpha_range[0], maxval=cfg.alpha_range[1])
        h = cfg.start_halfwidth
        pos = jnp.asarray(cfg.start_center, jnp.float32) + jax.random.uniform(k_pos, (3,), minval=-h, maxval=h)
        body = rigid.at_rest(pos)
        kin = Q.kinematics(body)
        s = state_vector(kin)
        zero4 = jnp.zeros(ACT_DIM, jnp.float32)
        obs = jnp.concatenate([s, zero4])
        priv = P.privileged_vector(params, alpha, cfg.ranges, cfg.alpha_norm)
        f0 = jnp.float32(0.0)
        return EnvState(
            sim=SimState(body=body, ctrl=C.init_controller(kin.rpy), rpm=jnp.zeros(4, jnp.float32)),
            params=params, alpha=alpha, key=k_next, t=jnp.int32(0), obs=obs, priv=priv, prev_state=s,
            last_ap=zero4, last_action=zero4, reward=f0, terminated=jnp.bool_(False), truncated=jnp.bool_(False),
            final_obs=obs, final_priv=priv, metrics={"episode_return": f0, "last_return": f0},
            history=Hist.write(jnp.zeros((cfg.history_len, Hist.HIST_DIM), jnp.float32), jnp.int32(0),
                               Hist.entry(obs, zero4)),
        )

    def with_alpha(self, state: EnvState, alpha: jax.Array) -> EnvState:
        """The state with adversary strength `alpha`, and e_t's α entry to match (what μ and the critics read)."""
        alpha = jnp.asarray(alpha, jnp.float32)
        return state.replace(alpha=alpha, priv=P.privileged_vector(state.params, alpha, self.cfg.ranges,
                                                                   self.cfg.alpha_norm))

    # --- step -------------------------------------------------------------------------------------------
    def step(
        self, state: EnvState, action: jax.Array, adv_action: jax.Array | None = None,
        alpha: jax.Array | None = None, disturbance: D.Disturbance | None = None, auto_reset: bool = True,
    ) -> EnvState:
        """One policy step with the protagonist action a^p ∈ [−1, 1]^4.

        adv_action: the adversary's a^a (mixed with α by eq. 2; α = `alpha` or, if None, the episode's α).
        alpha: a scalar overrides the episode's α (e_t keeps the drawn one); a schedule [T] gives α_t =
          alpha[t] at episode step t (`alpha_at`), and the returned state's `alpha` and e_t follow it (the next
          step's α_{t+1}, also after an auto-reset), so e_t tells μ the α that acts. Apply `with_alpha(state,
          alpha[0])` after `reset` for e_0 as well.
        disturbance: an evaluation disturbance applied to a^p before mixing (none by default).
        auto_reset: False leaves a finished episode as it is (the flags, reward and obs of its last step; the
          caller resets, as brax's AutoResetWrapper or gymnasium's disabled autoreset do). Stepping on past the
          end keeps flying the same drone, `t` counting on (truncated stays set past T_max).
        """
        return self._step(state, action, adv_action, alpha, disturbance, auto_reset=auto_reset)

    def _step_impl(self, state: EnvState, action: jax.Array, adv_action: jax.Array | None, alpha: jax.Array | None,
                   disturbance: D.Disturbance | None, auto_reset: bool) -> EnvState:
        cfg = self.cfg
        key, k_dist = jax.random.split(state.key)
        a_p = jnp.asarray(action, jnp.float32)
        a_exec = executed_action(state, a_p, adv_action, alpha, disturbance, k_dist)
        sim = fly(cfg.sim, state.sim, state.params, a_exec)
        kin, s = observe(sim)
        failed = failure(cfg, self.gate, state.sim.body.pos, kin, s, state.params)
        reward = jnp.where(failed, 0.0, self.reward_fn(kin.pos, self.target))
        out = record(cfg, state, sim, key, s, a_p, a_exec, reward, failed)
        if auto_reset:
            out = reset_done(out, self.reset(key))
        if alpha is not None and jnp.ndim(alpha) == 1:  # a schedule: the next step's α, in e_t too
            out = self.with_alpha(out, alpha_at(alpha, out.t))
        return out.replace(history=Hist.write(state.history, out.t, Hist.entry(out.obs, out.last_ap)))


# --- the step's stages (pure; one env) -------------------------------------------------------------------------
def executed_action(state: EnvState, a_p: jax.Array, adv_action: jax.Array | None, alpha: jax.Array | None,
                    disturbance: D.Disturbance | None, key: jax.Array) -> jax.Array:
    """ā: a^p, disturbed (evaluation), then mixed with the adversary's a^a by eq. 2 (SPEC §6)."""
    a_exec = a_p if disturbance is None else D.disturb(a_p, disturbance, key)
    if adv_action is not None:
        a_exec = D.nr_mdp_mix(a_exec, adv_action, state.alpha if alpha is None else alpha_at(alpha, state.t))
    return a_exec


def fly(cfg: Q.SimConfig, sim: SimState, params: P.DroneParams, a_exec: jax.Array) -> SimState:
    """ā → VEL target → controller → `substeps` physics steps (sim/quadrotor.py)."""
    body, ctrl, rpm = Q.fly(cfg, sim.body, sim.ctrl, params, a_exec)
    return SimState(body=body, ctrl=ctrl, rpm=rpm)


def observe(sim: SimState) -> tuple[Q.Kinematics, jax.Array]:
    """The body's kinematics and s_t [16]."""
    kin = Q.kinematics(sim.body)
    return kin, state_vector(kin)


def failure(cfg: TaskConfig, gate: G.GateGeometry | None, prev_pos: jax.Array, kin: Q.Kinematics, s: jax.Array,
            params: P.DroneParams) -> jax.Array:
    """Out of the box, too tilted, non-finite, or (gate task) through the frame or around the opening."""
    failed = (jnp.abs(kin.pos[0]) > cfg.xy_limit) | (jnp.abs(kin.pos[1]) > cfg.xy_limit)
    failed |= (kin.pos[2] > cfg.z_max) | (kin.pos[2] < cfg.z_min)
    failed |= (jnp.abs(kin.rpy[0]) > cfg.tilt_limit) | (jnp.abs(kin.rpy[1]) > cfg.tilt_limit)
    failed |= ~jnp.all(jnp.isfinite(s))
    if gate is not None:
        failed |= G.gate_failure(prev_pos, kin.pos, params.arm, gate)
    return failed


def record(cfg: TaskConfig, state: EnvState, sim: SimState, key: jax.Array, s: jax.Array, a_p: jax.Array,
           a_exec: jax.Array, reward: jax.Array, failed: jax.Array) -> EnvState:
    """The stepped state: counters, flags, observation (s_t, ā_{t−1}) and the running return."""
    t = state.t + 1
    truncated = (t >= cfg.max_steps) & ~failed
    ep_return = state.metrics["episode_return"] + reward
    obs = jnp.concatenate([s, a_exec])
    return state.replace(
        sim=sim, key=key, t=t, obs=obs, prev_state=state.obs[:STATE_DIM], last_ap=a_p, last_action=a_exec,
        reward=reward, terminated=failed, truncated=truncated, final_obs=obs, final_priv=state.priv,
        metrics={"episode_return": ep_return,
                 "last_return": jnp.where(failed | truncated, ep_return / cfg.max_steps,
                                          state.metrics["last_return"])},
    )


def reset_done(stepped: EnvState, fresh: EnvState) -> EnvState:
    """Auto-reset: where the episode ended, a fresh episode (new drone, start and α) that keeps this step's reward,
    flags and pre-reset observation; elsewhere the stepped state. The history is left out of the select (it would
    copy the whole buffer every step): the caller writes the new entry at index t mod H of the old buffer, and after
    a reset (t = 0) `history.window` masks the rest."""
    fresh = fresh.replace(
        reward=stepped.reward, terminated=stepped.terminated, truncated=stepped.truncated,
        final_obs=stepped.final_obs, final_priv=stepped.final_priv,
        metrics={"episode_return": jnp.float32(0.0), "last_return": stepped.metrics["last_return"]},
    )
    return jax.tree.map(lambda a, b: jnp.where(stepped.done, a, b), fresh.replace(history=None),
                        stepped.replace(history=None))
