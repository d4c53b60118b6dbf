"""What ẑ knows (paper §III-C, §IV-D3, Fig. 4): diagnostics of a trained REFORMA run's adaptation module ρ.

- `latent_diagnostics(cfg, run_dir)`: held-out episodes flown by the deployed policy (acting with ẑ = ρ(history))
  under the run's worst herd adversary at each episode's α ~ U[0, 1.2 α_train]. Per seed: the MSE Σ_8 (z − ẑ)² per
  step next to var(z) (the MSE of predicting z by its mean), and the Spearman correlation between α and the
  least-squares linear read-out of the episode-mean ẑ (fitted on half the episodes, tested on the other half) —
  and the same for the privileged z = μ(e_t, …), the ceiling: ρ can only recover what μ put into z.
- Fig. 4: fly the deployed policy through long episodes whose α follows a per-step schedule (a staircase), record
  ẑ_t and — from the phase-2 checkpoint, where μ lives — z_t whose e_t carries the scheduled α, and read α out of
  ẑ linearly. That read-out is fitted on separate calibration episodes flown in the same batch, each at one
  constant α spread over the staircase's range, on the alive steps past a warm-up (ρ needs history); the
  staircase episodes are not used to fit it. Used by `experiments/fig4_latent.py` and
  `experiments/notebooks/latent_z.ipynb`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from scipy import stats

from reforma_jax import checkpoint, prng, rundir, tasks
from reforma_jax import policy as pol
from reforma_jax.config import TrainConfig
from reforma_jax.rl import attack, networks, rma, rollout
from reforma_jax.rl.networks import ACParams
from reforma_jax.treeutil import index, stack


def staircase(levels: list[float] | np.ndarray, every: int) -> np.ndarray:
    """α schedule [len(levels) · every]: levels[0] for the first `every` steps, then levels[1], …"""
    if every < 1 or len(levels) < 1:
        raise ValueError(f"need every >= 1 and at least one level, got every={every}, levels={list(levels)}")
    return np.repeat(np.asarray(levels, np.float32), every)


def long_task(cfg: TrainConfig, steps: int) -> tasks.TaskConfig:
    """The run's deployment env (with ρ's history) with episodes of exactly `steps` policy steps."""
    tc = cfg.task_config(history=True)
    return dataclasses.replace(tc, episode_s=steps / tc.sim.ctrl_hz)


def load_phase2(run_dir: str | Path) -> tuple[TrainConfig, Any]:
    """A REFORMA run's config and its phase-2 carry (`train.AdaptCarry`, stacked over seeds): π, μ, ρ and the
    frozen herd attackers. CheckpointError if the run has no phase-2 checkpoint."""
    from reforma_jax import train

    rd, cfg = rundir.open_run(run_dir)
    if not cfg.has_adaptation:
        raise checkpoint.CheckpointError(f"{run_dir} is a {cfg.method} run, not REFORMA (no ρ, no μ)")
    rd.require_current_sim()  # its checkpoints hold this simulator's env state
    k = train.seed_keys_for(cfg)
    # the (memoized) programs are built outside eval_shape, so their envs hold concrete constants
    phase1, phase2 = train.make_train(cfg), train.make_adapt(cfg)
    template = jax.eval_shape(lambda: phase2.init_seeds(phase1.init_seeds(k), k))
    carry, _, _ = checkpoint.restore(rd.phase("phase2").checkpoints, template)
    return cfg, carry


def seed_parts(cfg: TrainConfig, carry: Any, i: int) -> tuple[pol.Policy, ACParams, ACParams]:
    """Seed i's deployed policy (as exported), its protagonist with μ, and its strongest herd attacker (the first of
    the worst k at the end of phase 1, what attacked in phase 2)."""
    from reforma_jax import train

    c = index(carry, i)
    return train.deployment_policy(cfg, c), c.protagonist, index(c.attackers, 0)


def trace(env: tasks.Env, policy: pol.Policy, adversary: ACParams, keys: jax.Array, alpha: jax.Array,
          prot: ACParams | None = None) -> dict[str, jax.Array]:
    """Deterministic episodes [N] of the deployed `policy` (`rl.deploy.act` on obs and the history window) attacked by
    the deterministic `adversary` with α following `alpha` [N, T] per episode step (`Env.step`); T steps.

    → z_hat [T, N, L], alpha [T, N] (what acted), alive [T, N] (before the first termination), reward [T, N],
    and z [T, N, L] = μ(e_t, …) when `prot` (the protagonist with its factor encoder) is given. Jittable."""
    alpha = jnp.asarray(alpha, jnp.float32)
    n, T = alpha.shape
    step = jax.vmap(lambda s, a, aa, al: env.step(s, a, aa, al))

    def body(c, _):
        s, alive = c
        w = rollout.obs_window(s)
        out = {"z_hat": rma.adapted_latent(policy.params, policy.rho, w, policy.variant), "alpha": s.alpha,
               "alive": alive}
        if prot is not None:
            out["z"] = networks.latent(prot, s.obs, s.priv, networks.side_input(prot, s.prev_state, s.last_ap))
        a_adv = networks.deterministic_action(adversary, s.obs[:, :tasks.STATE_DIM])
        s2 = step(s, pol.act(policy, s.obs, w), a_adv, alpha)
        out["reward"] = jnp.where(alive, s2.reward, 0.0)
        return (s2, alive & ~s2.done), out

    s0 = jax.vmap(env.reset)(keys)
    s0 = jax.vmap(env.with_alpha)(s0, alpha[:, 0])
    _, out = jax.lax.scan(body, (s0, jnp.ones(n, bool)), None, length=T)
    return out


def fresh_adversary(task_cfg: tasks.TaskConfig, policy: pol.Policy, alpha: float, budget: attack.AttackBudget, *,
                    episodes: int = 64, seed: int = 0) -> tuple[ACParams, list[float]]:
    """The strongest fresh adversary of `budget` trained (the one learned attack, `rl.attack.learned_attack`)
    against the frozen deployed `policy` at a fixed α on `task_cfg`'s episodes → (its params, each adversary's mean
    attacked return on `episodes` episodes)."""
    env = tasks.Env(dataclasses.replace(task_cfg, alpha_range=(0.0, 0.0), alpha_norm=1.0,
                                        history_len=policy.history_len))
    key = jax.random.PRNGKey(seed)
    keys = jax.random.split(prng.stream(key, "latent/attack-episodes"), episodes)
    res = attack.learned_attack(env, stack([policy]), alpha, budget, key[None], keys)
    return index(index(res.adversaries, 0), int(res.strongest[0])), res.per_adversary()[0]


def fit_readout(z: np.ndarray, alpha: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Least-squares α ≈ [z, 1] · w over the masked rows; z [..., L], alpha and mask [...] → w [L + 1]."""
    X = np.c_[z[mask], np.ones(int(mask.sum()))]
    w, *_ = np.linalg.lstsq(X, alpha[mask], rcond=None)
    return w


def apply_readout(w: np.ndarray, z: np.ndarray) -> np.ndarray:
    return np.asarray(z) @ w[:-1] + w[-1]


def _readout_quality(z, alpha, mask, n_fit: int) -> dict[str, Any]:
    """Fit on the first n_fit calibration episodes, score on the rest (R², Spearman of per-episode means)."""
    fit, test = mask.copy(), mask.copy()
    fit[:, n_fit:] = False
    test[:, :n_fit] = False
    if fit.sum() < z.shape[-1] + 2 or test.sum() < 2:
        return {"r2_heldout": float("nan"), "spearman_heldout": float("nan")}
    w = fit_readout(z, alpha, fit)
    pred, a = apply_readout(w, z[test]), alpha[test]
    r2 = 1.0 - float(np.sum((pred - a) ** 2) / max(np.sum((a - a.mean()) ** 2), 1e-12))
    ep = test.any(0)
    ep_pred = np.array([apply_readout(w, z[test[:, j], j]).mean() for j in np.flatnonzero(ep)])
    sp = stats.spearmanr(ep_pred, alpha[0, ep]).statistic if ep.sum() >= 3 else float("nan")
    return {"r2_heldout": r2, "spearman_heldout": float(sp)}


def figure4_data(env: tasks.Env, policy: pol.Policy, adversary: ACParams, schedule: np.ndarray, *,
                 prot: ACParams | None = None, stair_episodes: int = 16, calib_episodes: int = 64,
                 warmup: int | None = None, seed: int = 0) -> dict[str, Any]:
    """Fly `stair_episodes` randomized drones through the α `schedule` [T] and `calib_episodes` at constant α
    (evenly spread over [0, max(schedule)]) in one batch; fit the α read-out on the calibration episodes (alive
    steps ≥ warmup, default min(history, T/2)) and apply it to the staircase. → JSON-able dict (see `plot`)."""
    schedule = np.asarray(schedule, np.float32)
    T = schedule.shape[0]
    if env.cfg.max_steps < T:
        raise ValueError(f"the env's episodes have {env.cfg.max_steps} steps, the schedule {T}: use long_task")
    const = np.linspace(0.0, float(schedule.max()), calib_episodes, dtype=np.float32)
    rng = np.random.default_rng(seed)
    const = rng.permutation(const)  # the held-out half spans the range too
    sched = np.concatenate([np.broadcast_to(schedule, (stair_episodes, T)), np.repeat(const[:, None], T, 1)])
    keys = jax.random.split(jax.random.PRNGKey(seed), sched.shape[0])
    out = jax.device_get(jax.jit(trace, static_argnums=0)(env, policy, adversary, keys, jnp.asarray(sched), prot))
    S = stair_episodes
    warmup = min(policy.history_len, T // 2) if warmup is None else warmup
    late = np.arange(T)[:, None] >= warmup
    alive = np.asarray(out["alive"])
    calib_mask = alive[:, S:] & late
    res: dict[str, Any] = {"steps": T, "schedule": schedule.tolist(), "stair_episodes": S,
                           "calib_episodes": calib_episodes, "warmup": int(warmup),
                           "stair_returns": (out["reward"][:, :S].sum(0) / T).tolist(),
                           "stair_alive_steps": alive[:, :S].sum(0).tolist(), "has_z": prot is not None}
    shown = int(np.argmax(alive[:, :S].sum(0)))
    res["shown_episode"] = shown
    res["alive"] = alive[:, shown].tolist()
    latents = {"z_hat": out["z_hat"]} | ({"z": out["z"]} if prot is not None else {})
    levels = list(dict.fromkeys(schedule.tolist()))
    res["levels"] = levels
    res["per_level"] = [{"alpha": a} for a in levels]
    for name, z in latents.items():
        z = np.asarray(z)
        w = fit_readout(z[:, S:], np.asarray(out["alpha"])[:, S:], calib_mask)
        q = _readout_quality(z[:, S:], np.asarray(out["alpha"])[:, S:], calib_mask, calib_episodes // 2)
        res[f"readout_{name}"] = {"weights": w.tolist(), **q}
        res[name] = np.round(z[:, shown], 4).tolist()
        res[f"alpha_hat_{name}"] = np.round(apply_readout(w, z[:, shown]), 4).tolist()
        stair = alive[:, :S]
        with np.errstate(invalid="ignore"):
            mean = (z[:, :S] * stair[..., None]).sum(1) / stair.sum(1)[:, None]
        res[f"{name}_mean"] = [None if not np.isfinite(r).all() else np.round(r, 4).tolist() for r in mean]
        for lv in res["per_level"]:
            m = stair & (schedule == lv["alpha"])[:, None]
            lv[f"alpha_hat_{name}"] = float(apply_readout(w, z[:, :S][m]).mean()) if m.any() else float("nan")
            lv[f"mean_{name}"] = (z[:, :S][m].mean(0).round(4).tolist() if m.any() else None)
    for lv in res["per_level"]:
        m = alive[:, :S] & (schedule == lv["alpha"])[:, None]
        lv["alive_episodes"] = int(m.any(0).sum())
    return res


def plot(data: dict[str, Any], path: str | Path, title: str | None = None) -> None:
    """Fig. 4: the scheduled α and its read-out from ẑ (and z), then the L components of ẑ_t (solid) with μ's z_t
    (dashed) over the shown staircase episode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    T = data["steps"]
    t = np.arange(T)
    alive = np.asarray(data["alive"], bool)
    zh = np.asarray(data["z_hat"], float)
    L = zh.shape[1]
    fig, axes = plt.subplots(2, 1, figsize=(10, 6.5), sharex=True, gridspec_kw={"height_ratios": [1, 2]})
    ax = axes[0]
    ax.step(t, data["schedule"], where="post", color="k", lw=1.5, label="α (scheduled)")
    ah = np.where(alive, np.asarray(data["alpha_hat_z_hat"], float), np.nan)
    ax.plot(t, ah, color="C3", lw=0.8, label="α read-out from ẑ")
    if data.get("has_z"):
        ax.plot(t, np.where(alive, np.asarray(data["alpha_hat_z"], float), np.nan), color="C2", lw=0.8, ls="--",
                label="α read-out from z = μ(e_t, …)")
    ax.set_ylabel("α")
    ax.legend(fontsize=8, loc="upper left")
    ax.grid(alpha=0.3)
    ax = axes[1]
    colors = plt.cm.tab10(np.arange(L) % 10)
    for i in range(L):
        ax.plot(t, np.where(alive, zh[:, i], np.nan), color=colors[i], lw=1.0, label=f"c{i + 1}")
        if data.get("has_z"):
            ax.plot(t, np.where(alive, np.asarray(data["z"], float)[:, i], np.nan), color=colors[i], lw=0.6,
                    ls="--", alpha=0.6)
    for x in np.flatnonzero(np.diff(np.asarray(data["schedule"])) != 0) + 1:
        for a in axes:
            a.axvline(x, color="gray", lw=0.6, ls=":")
    if not alive.all():
        axes[1].axvline(int(alive.sum()), color="C3", lw=1.0, label="failure")
    ax.set_xlabel("policy step")
    ax.set_ylabel("latent component")
    ax.legend(fontsize=7, ncol=L + 1, loc="lower left")
    ax.grid(alpha=0.3)
    extra = " (dashed: privileged z from μ)" if data.get("has_z") else ""
    axes[0].set_title(title or f"ẑ_t under an α staircase{extra}")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# --- phase-2 diagnostics ------------------------------------------------------------------------------------------
def alpha_readout_spearman(latent: np.ndarray, alive: np.ndarray, alpha: np.ndarray, warmup: int) -> float:
    """latent [T, N, D], alive [T, N], alpha [N] → Spearman(α, linear read-out of the episode-mean latent) on the
    held-out half of the episodes that lived ≥ 20 steps past `warmup` (NaN if fewer than 20 such episodes)."""
    late = alive & (np.arange(alive.shape[0])[:, None] >= warmup)
    ok = late.sum(0) >= 20
    if ok.sum() < 20:
        return float("nan")
    mean = (latent * late[..., None]).sum(0)[ok] / late.sum(0)[ok][:, None]
    a = alpha[ok]
    n = len(a) // 2
    X = np.c_[mean, np.ones(len(a))]
    return float(stats.spearmanr(X[n:] @ fit_readout(mean[:n], a[:n], np.ones(n, bool)), a[n:]).statistic)


def latent_diagnostics(cfg: TrainConfig, run_dir: str | Path, episodes: int = 256, warmup: int = 100,
                       seed: int = 4242) -> dict[str, Any]:
    """Phase-2 diagnostics of a finished REFORMA run (its `checkpoints_phase2/`), per seed and averaged: its deployed
    policy flies held-out episodes, each at the α it drew, attacked by the run's strongest herd adversary."""
    _, carry = load_phase2(run_dir)
    env = tasks.Env(cfg.task_config(history=True))
    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)  # held out: not the training episodes
    drawn = jax.vmap(env.reset)(keys).alpha  # each episode keeps the α it draws at reset
    alpha_sched = jnp.broadcast_to(drawn[:, None], (episodes, env.cfg.max_steps))
    traced = jax.jit(trace, static_argnums=0)
    rows = []
    for i in range(cfg.seeds):
        policy, prot, adversary = seed_parts(cfg, carry, i)
        out = jax.device_get(traced(env, policy, adversary, keys, alpha_sched, prot))
        alive, alpha = out["alive"], out["alpha"][0]
        se = np.sum((out["z"] - out["z_hat"]) ** 2, axis=-1)
        rows.append({"mse": float(se[alive].mean()),
                     "z_var": float(np.sum(np.var(out["z"][alive], axis=0))),
                     "spearman": alpha_readout_spearman(out["z_hat"], alive, alpha, warmup),
                     "spearman_privileged_z": alpha_readout_spearman(out["z"], alive, alpha, warmup)})
    # a Spearman is NaN where too few episodes survive the warm-up (tiny runs): the mean skips those seeds
    vals = {k: np.asarray([r[k] for r in rows], dtype=float) for k in rows[0]}
    mean = {f"{k}_mean": float(np.nanmean(v)) if np.isfinite(v).any() else float("nan") for k, v in vals.items()}
    return {"per_seed": rows, **mean, "episodes": episodes, "warmup_steps": warmup}


def title(res: dict[str, Any]) -> str:
    """Fig. 4's title: the run, the staircase and who attacks."""
    adv = res["adversary"]
    who = (f"fresh adversary trained at α_train = {adv['alpha']:g}" if adv["kind"] == "fresh"
           else "the run's strongest herd adversary")
    how = [x for x, default in ((res.get("controller"), "parity"), (res.get("physics"), "rigid"))
           if x not in (None, default)]
    run = f"{res['task']} / {res['method']}" + (f" ({', '.join(how)})" if how else "")
    return f"{run}: ẑ_t under an α staircase ({who})" + ("; dashed: z_t = μ(e_t, …)" if res.get("has_z") else "")


def table(res: dict[str, Any]) -> str:
    """What Fig. 4 shows, per level (markdown), after a line naming the run and the read-out's held-out quality."""
    rz = res["readout_z_hat"]
    lines = [f"{res['task']} / {res['method']} ({res['run_dir']}, seed {res['seed_index']}); adversary "
             f"{res['adversary']['kind']}; {res['steps']} steps, α steps every {res['every']}; staircase returns "
             f"{np.mean(res['stair_returns']):.3f} over {res['stair_episodes']} drones; read-out from ẑ on held-out "
             f"calibration episodes: R² {rz['r2_heldout']:.2f}, Spearman {rz['spearman_heldout']:.2f}"
             + (f"; from z: R² {res['readout_z']['r2_heldout']:.2f}" if res.get("has_z") else ""), "",
             "| α | α / α_train | mean α̂ (ẑ) | mean α̂ (z) | ‖Δ mean ẑ‖ vs previous level | drones alive |",
             "|---|---|---|---|---|---|"]
    prev = None
    for lv in res["per_level"]:
        m = None if lv.get("mean_z_hat") is None else np.asarray(lv["mean_z_hat"])
        d = "–" if prev is None or m is None else f"{np.linalg.norm(m - prev):.3f}"
        az = f"{lv['alpha_hat_z']:.3f}" if "alpha_hat_z" in lv else "–"
        lines.append(f"| {lv['alpha']:.3f} | {lv['alpha'] / res['alpha_train']:.2f} | {lv['alpha_hat_z_hat']:.3f} | "
                     f"{az} | {d} | {lv['alive_episodes']} |")
        prev = m if m is not None else prev
    return "\n".join(lines) + "\n"
