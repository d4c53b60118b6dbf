"""Training configuration as locked data: presets by backend, `key=value` overrides, validation, JSON."""

from __future__ import annotations

import dataclasses
import json
from typing import Any

import jax

from reforma_jax import methods, tasks
from reforma_jax.fields import coerce
from reforma_jax.rl.herd import parse_worst_k
from reforma_jax.rl.ppo import PPOConfig
from reforma_jax.sim.quadrotor import SIM_VERSION

# α_train (SPEC §6), from experiments/results/figures/alpha_calibration.json (H200, `experiments/calibrate_alpha.py
# --adv-seeds 3 --adv-iters 60`): no α of the grid {0.01 … 0.4} let the strongest of 3 fresh learned adversaries
# (3.9M env steps each) cut trained PPO's hover return by a third (0.4: −13 %), so the rule's fallback applies.
ALPHA_TRAIN = 0.4
PPO_FIELDS = tuple(f.name for f in dataclasses.fields(PPOConfig))
_PPO_DEFAULTS = {f.name: f.default for f in dataclasses.fields(PPOConfig)}


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    task: str = "hover"
    method: str = "ppo"
    controller: str = "parity"  # SPEC §3: "parity" (the paper's environment) or "cascade"
    physics: str = "rigid"  # SPEC §12: "rigid" (the free body in closed form) or "mjx" (mjx.step, the reference)
    seeds: int = 1  # independent runs, vmapped in one program
    seed: int = 0  # base PRNG seed
    total_steps: int = 10_000_000  # env steps per seed (rounded up to whole chunks)
    num_envs: int = 256  # per seed
    unroll: int = 32  # rollout length per iteration
    iters_per_chunk: int = 10  # PPO iterations per compiled chunk (one host round-trip per chunk)
    eval_every: int = 0  # chunks between deterministic evaluations (0: only at the end)
    eval_episodes: int = 256
    checkpoint_every: int = 10  # chunks between checkpoints
    herd_size: int = 0  # m adversaries (0: none; rarl 1, rolah 10)
    worst_k: int = 0  # k worst adversaries attack each iteration (paper eq. 3)
    alpha: float = 0.0  # NR-MDP adversary strength (eq. 2): fixed for rarl/rolah; reforma draws U[0, 1.2 alpha]
    score_every: int = 10  # iterations between re-scoring the herd (must divide iters_per_chunk)
    score_episodes: int = 32  # deterministic common-random-number episodes per adversary and scoring
    adapt_steps: int = 0  # REFORMA phase 2: env steps per seed that train ρ (one Adam step per env step)
    adapt_lr: float = 1e-3  # phase-2 Adam learning rate for ρ
    history_len: int = 300  # REFORMA: steps of (s, ā, a^p) history that ρ reads
    latent_dim: int = 0  # z_t's size for a method with an encoder (REFORMA: 8, paper §III-C); else 0
    encoder_hidden: tuple[int, ...] = (256, 128)  # the factor encoder μ's MLP (RMA's architecture)
    ppo: PPOConfig = PPOConfig()
    task_overrides: tuple[tuple[str, Any], ...] = ()  # extra TaskConfig fields, e.g. (("ctrl_hz", 30),)

    def __post_init__(self):
        spec = methods.get(self.method)  # a clear ValueError for an unknown method
        if spec.encoder is not None and self.latent_dim < 1:
            raise ValueError(f"method {self.method} needs latent_dim >= 1, got {self.latent_dim}")
        if spec.encoder is None and self.latent_dim:
            users = ", ".join(m.name for m in methods.METHODS.values() if m.encoder is not None)
            raise ValueError(f"latent_dim is REFORMA's (a method with an encoder: {users}), not {self.method}'s")
        if spec.adaptation is not None:
            from reforma_jax.rl.rma import MIN_HISTORY

            if int(self.adapt_steps) < 1:
                raise ValueError(f"adapt-steps (phase 2) must be >= 1 for {self.method}, got {self.adapt_steps}")
            if int(self.history_len) < MIN_HISTORY:
                raise ValueError(f"history-len must be >= {MIN_HISTORY} (ρ's convolutions), got {self.history_len}")
            if not self.adapt_lr > 0:
                raise ValueError(f"adapt-lr must be > 0, got {self.adapt_lr}")
        for name in ("seeds", "total_steps", "num_envs", "unroll", "iters_per_chunk", "eval_episodes",
                     "checkpoint_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if spec.herd_size == 0 and self.herd_size:
            raise ValueError(f"method {self.method} has no adversaries: use --method rarl or rolah for a herd")
        if spec.herd_size:
            if self.herd_size < 1:
                raise ValueError(f"herd-size must be >= 1, got {self.herd_size}")
            if not 1 <= self.worst_k <= self.herd_size:
                raise ValueError(f"worst-k must satisfy 1 <= k <= herd-size = {self.herd_size}, got {self.worst_k}")
            if self.num_envs % self.worst_k:
                raise ValueError(f"num-envs = {self.num_envs} must be divisible by worst-k = {self.worst_k} "
                                 "(each of the k attacking adversaries gets an equal group of envs)")
            if self.iters_per_chunk % self.score_every:
                raise ValueError(f"score-every = {self.score_every} must divide iters-per-chunk = "
                                 f"{self.iters_per_chunk}")
            if self.score_episodes < 1 or self.score_every < 1:
                raise ValueError("score-every and score-episodes must be >= 1")
        if not 0.0 <= self.alpha <= 1.0:
            raise ValueError(f"alpha must be in [0, 1], got {self.alpha}")
        if self.eval_every < 0:
            raise ValueError(f"eval-every must be >= 0, got {self.eval_every}")
        batch = self.num_envs * self.unroll
        if batch % self.ppo.num_minibatches:
            raise ValueError(f"num_envs x unroll = {self.num_envs} x {self.unroll} = {batch} is not divisible by "
                             f"num_minibatches = {self.ppo.num_minibatches}")
        if not 0 < self.ppo.gamma <= 1 or not 0 <= self.ppo.gae_lambda <= 1:
            raise ValueError(f"need 0 < gamma <= 1 and 0 <= gae_lambda <= 1, got {self.ppo.gamma}, "
                             f"{self.ppo.gae_lambda}")
        if not self.ppo.lr > 0 or self.ppo.num_epochs < 1 or self.ppo.num_minibatches < 1:
            raise ValueError("need lr > 0, num_epochs >= 1 and num_minibatches >= 1")
        self.task_config()  # validates task, controller and overrides (clear ValueErrors)

    def task_config(self, history: bool = False) -> tasks.TaskConfig:
        """The training env; `history`: with REFORMA's ring buffer for ρ (phase 2 and deployment)."""
        over = dict(self.task_overrides)
        if self.spec.herd_size:  # α per episode from the method's range (SPEC §6); e_α spans that range
            lo, hi = self.spec.alpha_range(self.alpha)
            over.setdefault("alpha_range", (lo, hi))
            over.setdefault("alpha_norm", max(hi, 1e-6))
        if history and self.has_adaptation:
            over.setdefault("history_len", int(self.history_len))
        return tasks.task_config(self.task, controller=self.controller, physics=self.physics, **over)

    @property
    def spec(self) -> methods.Method:
        """This run's method record (reforma_jax/methods.py)."""
        return methods.get(self.method)

    @property
    def has_adaptation(self) -> bool:
        """A second phase trains the adaptation module ρ (REFORMA, REFORMA-n)."""
        return self.spec.adaptation is not None

    @property
    def adapt_iters(self) -> int:
        """Phase-2 iterations (of `unroll` env steps each), rounded up to whole chunks."""
        per_chunk = self.steps_per_iter * self.iters_per_chunk
        return -(-int(self.adapt_steps) // per_chunk) * self.iters_per_chunk

    @property
    def has_herd(self) -> bool:
        return self.herd_size > 0

    @property
    def steps_per_iter(self) -> int:
        return self.num_envs * self.unroll

    @property
    def num_chunks(self) -> int:
        per_chunk = self.steps_per_iter * self.iters_per_chunk
        return -(-self.total_steps // per_chunk)

    def to_dict(self) -> dict[str, Any]:
        """The config as JSON data, with the `sim_version` of the simulator it runs on (sim/quadrotor.py)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["ppo"] = {n: getattr(self.ppo, n) for n in PPO_FIELDS}
        d["task_overrides"] = dict(self.task_overrides)
        d["sim_version"] = SIM_VERSION
        return json.loads(json.dumps(d))  # tuples → lists: what a JSON round-trip gives

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        """`to_dict`'s inverse. A dict without `sim_version` is version 1's (written before the field), whose runs
        all flew mjx.step: its missing `physics` is "mjx". A version newer than this simulator's is a ValueError."""
        d = dict(d)
        version = sim_version_of(d)
        d.pop("sim_version", None)
        if version > SIM_VERSION:
            raise ValueError(f"sim_version {version} is newer than this reforma_jax's simulator (version "
                             f"{SIM_VERSION}): update reforma_jax to read it")
        if version < 2:
            d.setdefault("physics", "mjx")
        ppo = {k: tuple(v) if isinstance(v, list) else v for k, v in d.pop("ppo", {}).items()}
        d["task_overrides"] = tuple(sorted(_tuplify(d.get("task_overrides", {})).items()))
        if "encoder_hidden" in d:
            d["encoder_hidden"] = tuple(d["encoder_hidden"])
        return cls(ppo=PPOConfig(**ppo), **d)


_TOP_DEFAULTS = {f.name: f.default for f in dataclasses.fields(TrainConfig)}


def sim_version_of(d: dict[str, Any]) -> int:
    """The simulator version a config dict (`TrainConfig.to_dict`, a run's config.json) was written under: its
    `sim_version`, 1 where it has none (written before the field)."""
    v = d.get("sim_version", 1)
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise ValueError(f"sim_version must be a whole number >= 1, got {v!r}")
    return v


def _tuplify(d: dict) -> dict:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}


# Presets: the shape of the learner matters more than the physics on a GPU (SPEC §9). The one table of preset names:
# `train --preset NAME` trains one run of NAME's per-seed config (envs, steps of both phases, PPO shape), and
# `reproduce --preset NAME` trains every run of its plan with the same per-seed config (reproduce.PRESETS adds only
# what a reproduction needs besides: how many seeds, the evaluation episodes, the attack budget, the ablation grids).
# `--preset auto` is `auto_preset()` in both.
PRESETS: dict[str, dict[str, Any]] = {
    # One GPU: thousands of envs, large minibatches.
    "gpu": dict(num_envs=4096, unroll=32, total_steps=30_000_000, iters_per_chunk=10, eval_episodes=1024,
                adapt_steps=10_000_000,
                ppo=dict(num_minibatches=8, num_epochs=4)),
    # A 2-core CPU: REFORMA finishes in about 11 min, PPO in about 3, and both hover (BENCHMARKS.md).
    "cpu": dict(num_envs=256, unroll=32, total_steps=8_000_000, iters_per_chunk=10, eval_episodes=256,
                adapt_steps=1_000_000, score_episodes=16,
                ppo=dict(num_minibatches=4, num_epochs=4)),
    # Tests and smoke runs.
    "tiny": dict(num_envs=16, unroll=8, total_steps=1024, iters_per_chunk=2, eval_episodes=8,
                 checkpoint_every=1, score_every=1, score_episodes=4, adapt_steps=256, history_len=40,
                 ppo=dict(num_minibatches=2, num_epochs=1, actor_hidden=(16, 16), critic_hidden=(16, 16))),
}


def auto_preset(backend: str | None = None) -> str:
    """What `--preset auto` means, in `train` and `reproduce` alike: "cpu" on a CPU backend, "gpu" on any other.
    `backend`: a JAX backend name ("cpu", "gpu", "cuda", "tpu", ...); None: this process's (`jax.default_backend()`)."""
    return "cpu" if (jax.default_backend() if backend is None else backend) == "cpu" else "gpu"


def resolve_preset(name: str, backend: str | None = None) -> str:
    """A `--preset` value → the name of a training preset (a key of PRESETS): "auto" is `auto_preset(backend)`; an
    unknown name is a ValueError that lists the valid ones."""
    if name == "auto":
        return auto_preset(backend)
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; valid: auto, {', '.join(PRESETS)}")
    return name


def parse_value(text: str) -> Any:
    """'3e-4' → 3e-4, '64,64' → (64, 64), 'true' → True, else the string."""
    low = text.lower()
    if low in ("true", "false"):
        return low == "true"
    if "," in text:
        return tuple(parse_value(t) for t in text.split(",") if t)
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text


def parse_sets(items: list[str]) -> dict[str, Any]:
    """`--set KEY=VALUE` items → {KEY: parse_value(VALUE)}; an item without "=" is a ValueError that names it."""
    bad = [kv for kv in items if "=" not in kv]
    if bad:
        raise ValueError(f"--set takes KEY=VALUE, got {bad[0]!r}")
    return {k.strip(): parse_value(v.strip()) for k, v in (kv.split("=", 1) for kv in items)}


# SimConfig fields that a TrainConfig holds itself: `task.physics` / `task.controller` set those, not an override
_RUN_SIM_FIELDS = ("physics", "controller")


def build_config(preset: str, overrides: dict[str, Any], env_shards: int = 1) -> TrainConfig:
    """Preset + overrides → validated TrainConfig. Override keys: TrainConfig fields, PPO fields
    (`lr`, `ppo.lr`), or task fields (`task.ctrl_hz`, `task.episode_s`, ...), with `-` for `_` alike (`num-envs` is
    `num_envs` everywhere below); an unknown key, or one field given under two spellings, is a ValueError. `preset`: a
    key of PRESETS or "auto" (`resolve_preset`).
    `env_shards`: the devices each seed's envs will be split over (reforma_jax/sharding.py); a preset's env count
    is rounded down to fit them (an explicit `num_envs` is not: the mesh refuses it with a clear error)."""
    base = dict(PRESETS[resolve_preset(preset)])
    ppo = dict(base.pop("ppo", {}))
    preset_adapt_steps = base.pop("adapt_steps", None)  # a preset's phase-2 budget applies to REFORMA only
    task_over: dict[str, Any] = {}
    top = {f.name for f in dataclasses.fields(TrainConfig)} - {"ppo", "task_overrides"}
    given: dict[tuple[str, str], str] = {}  # (where, field) → the key that set it: one field, one key
    for key, val in overrides.items():
        k = key.replace("-", "_")  # `num-envs` and `num_envs` are one key, in every check below
        if k.startswith("ppo.") or (k in PPO_FIELDS and k not in top):
            k = k.removeprefix("ppo.")
            if k not in PPO_FIELDS:
                raise ValueError(f"unknown PPO option {key!r}; valid: {', '.join(PPO_FIELDS)}")
            where = "ppo"
        elif k.startswith("task.") and k[5:] in _RUN_SIM_FIELDS:
            k, where = k[5:], "top"  # the run's own fields (`--physics`, `--controller`): one place for each
        elif k.startswith("task."):
            k, where = k[5:], "task"  # checked against the task's own fields by tasks.task_config
        elif k in top:
            where = "top"
        else:
            raise ValueError(f"unknown option {key!r}; valid: {', '.join(sorted(top))}, PPO fields "
                             f"({', '.join(PPO_FIELDS)}) or task.<field>")
        if (where, k) in given:
            raise ValueError(f"options {given[where, k]!r} and {key!r} both set {k}: give it once")
        given[where, k] = key
        if where == "ppo":
            ppo[k] = coerce(key, val, _PPO_DEFAULTS[k])
        elif where == "task":
            task_over[k] = val
        else:
            base[k] = val if k == "worst_k" else coerce(key, val, _TOP_DEFAULTS[k])  # worst_k may be "30%"
    spec = methods.get(base.get("method", "ppo"))
    base.setdefault("herd_size", spec.herd_size)
    base.setdefault("worst_k", spec.worst_k)
    if spec.herd_size:
        base.setdefault("alpha", ALPHA_TRAIN)
    if spec.encoder is not None:
        base.setdefault("latent_dim", spec.latent_dim)
    if spec.adaptation is not None and preset_adapt_steps is not None:  # a preset's phase-2 budget
        base.setdefault("adapt_steps", preset_adapt_steps)
    base["worst_k"] = parse_worst_k(base.get("worst_k", 0), int(base.get("herd_size", 0)))
    k, mb = base["worst_k"], int(ppo.get("num_minibatches", PPOConfig().num_minibatches))
    step = max(k, 1) * int(env_shards)
    if step > 1 and ("top", "num_envs") not in given and "num_envs" in base:
        # A preset's env count that k (and each attacker group the env shards) does not divide is rounded down
        # (each attacker gets an equal group, split evenly over the devices).
        n = int(base["num_envs"])
        while n > step and (n % step or (n * int(base.get("unroll", 1))) % mb):
            n -= 1
        base["num_envs"] = n
    return TrainConfig(ppo=PPOConfig(**ppo), task_overrides=tuple(sorted(task_over.items())), **base)
