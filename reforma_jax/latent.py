"""How good is the adaptation module? Diagnostics of a trained REFORMA run's phase 2 (paper §III-C, eq. 6).

`latent_diagnostics(cfg, run_dir)` flies held-out episodes with the deployed policy (acting with ẑ = ρ(history))
under the run's worst adversary at each episode's α ~ U[0, 1.2 α_train], and reports per seed:

- the MSE Σ_8 (z − ẑ)² per step (z = μ(e_t, …) is what the privileged encoder says), next to var(z), the MSE of
  predicting z by its mean, so the fraction of z's variance that ρ explains can be read off;
- how well the latent tracks α: the Spearman correlation between α and the least-squares linear read-out of the
  episode-mean ẑ (steps ≥ `warmup`), fitted on half the episodes and tested on the other half; the same for the
  privileged z, which is the ceiling (ρ can only recover what μ put into z).
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import jax
import numpy as np
from scipy import stats

from reforma_jax import checkpoint, train
from reforma_jax.config import TrainConfig
from reforma_jax.treeutil import index


def alpha_readout_spearman(latent: np.ndarray, alive: np.ndarray, alpha: np.ndarray, warmup: int) -> float:
    """latent [T, N, D], alive [T, N], alpha [N] → Spearman(α, linear read-out of the episode-mean latent) on the
    held-out half of the episodes that lived past `warmup` + 20 steps (NaN if fewer than 20 such episodes)."""
    late = alive & (np.arange(alive.shape[0])[:, None] >= warmup)
    ok = late.sum(0) >= 20
    if ok.sum() < 20:
        return float("nan")
    mean = (latent * late[..., None]).sum(0)[ok] / late.sum(0)[ok][:, None]
    a = alpha[ok]
    n = len(a) // 2
    X = np.c_[mean, np.ones(len(a))]
    w, *_ = np.linalg.lstsq(X[:n], a[:n], rcond=None)
    return float(stats.spearmanr(X[n:] @ w, a[n:]).statistic)


def latent_diagnostics(cfg: TrainConfig, run_dir: str | Path, episodes: int = 256, warmup: int = 100,
                       seed: int = 4242) -> dict[str, Any]:
    """Phase-2 diagnostics of a finished REFORMA run (its `checkpoints_phase2/`), per seed and averaged."""
    if not cfg.is_reforma:
        raise ValueError(f"latent diagnostics need a REFORMA run; {run_dir} is {cfg.method}")
    k = train.seed_keys_for(cfg)
    template = jax.eval_shape(lambda: train.make_adapt(cfg).init_seeds(train.make_train(cfg).init_seeds(k), k))
    carry, _, _ = checkpoint.restore(Path(run_dir) / "checkpoints_phase2", template)
    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)  # held out: not the training episodes
    trace = jax.jit(functools.partial(train.trace_latents, cfg))
    rows = []
    for i in range(cfg.seeds):
        out = jax.device_get(trace(index(carry, i), keys))
        alive, alpha = out["alive"], out["alpha"][0]
        se = np.sum((out["z"] - out["z_hat"]) ** 2, axis=-1)
        rows.append({"mse": float(se[alive].mean()),
                     "z_var": float(np.sum(np.var(out["z"][alive], axis=0))),
                     "spearman": alpha_readout_spearman(out["z_hat"], alive, alpha, warmup),
                     "spearman_privileged_z": alpha_readout_spearman(out["z"], alive, alpha, warmup)})
    mean = {f"{k}_mean": float(np.nanmean([r[k] for r in rows])) for k in rows[0]}
    return {"per_seed": rows, **mean, "episodes": episodes, "warmup_steps": warmup}
