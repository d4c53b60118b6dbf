"""The notebooks under experiments/notebooks run end to end (nbclient, not skipped): the latent-z notebook on a tiny
REFORMA run made here, and the results notebook on a results folder holding what experiments/fig4_latent.py writes
for that run, Table IV and Fig. 3 outputs of tiny smoke runs (tests/data) and the committed results."""

import json
import os
import shutil
import sys
from pathlib import Path

import jax
import nbformat
import pytest
from nbclient import NotebookClient

from reforma_jax import checkpoint, reproduce, train
from reforma_jax.config import build_config
from reforma_jax.policy import export_policy
from reforma_jax.rundir import RunDir
from reforma_jax.store import Store
from reforma_jax.treeutil import index

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ROOT / "experiments" / "notebooks"
# The staircase of the test: 6 levels × 16 steps, 2 + 6 drones (the notebook and the script fly the same shapes,
# so the kernel finds the script's compiled trace in the persistent XLA cache).
STAIR = {"REFORMA_NB_EVERY": "16", "REFORMA_NB_STAIR": "2", "REFORMA_NB_CALIB": "6"}


@pytest.fixture(scope="module")
def tiny_reforma_run(tmp_path_factory):
    """An untrained REFORMA gate run as a finished run leaves it: config, phase-2 checkpoint, exported policy."""
    cfg = build_config("tiny", {"method": "reforma", "task": "gate", "herd_size": 2, "worst_k": 1,
                                "task.episode_s": 1.0})
    d = tmp_path_factory.mktemp("runs") / "gate_reforma"
    d.mkdir()
    keys = train.seed_keys_for(cfg)
    carry = train.make_adapt(cfg).init_seeds(train.make_train(cfg).init_seeds(keys), keys)
    checkpoint.save(d / "checkpoints_phase2", cfg.adapt_iters, carry, cfg.to_dict())
    (d / "config.json").write_text(json.dumps(cfg.to_dict()))
    export_policy(RunDir(d).policy(0), index(train.deployment_policy(cfg, carry), 0),
                  {"task": cfg.task, "method": cfg.method, "seed_index": 0})
    RunDir(d).summary.write_text(json.dumps({"deployed": True, "interrupted": False}))
    return d


def test_the_reproduce_fig4_stage_on_a_gate_reforma_run(tiny_reforma_run, tmp_path):
    """reproduce's fig4 stage (tests/test_reproduce.py runs the plan on hover): the figure and its data, kept in the
    store under the policy's fingerprint, so a second call computes nothing."""
    ctx = reproduce.Context(out=tmp_path, preset=reproduce.PRESETS["tiny"], controllers=("parity",),
                            tasks=("gate",), store=Store(tmp_path / "store"), methods=("reforma",), backend="cpu")
    assert reproduce._fig4_data(ctx, tiny_reforma_run, compute=False) is None
    res = reproduce.write_fig4(ctx, tiny_reforma_run)
    p = ctx.preset
    assert len(res["z_hat"]) == len(p.fig4_levels) * p.fig4_every and len(res["z_hat"][0]) == 8
    assert (tmp_path / "figures" / "fig4_latent_gate.png").stat().st_size > 1000
    assert json.loads((tmp_path / "figures" / "fig4_latent_gate.json").read_text())["task"] == "gate"
    assert reproduce._fig4_data(ctx, tiny_reforma_run, compute=False)["z_hat"] == res["z_hat"]


def _execute(name: str, env: dict[str, str], monkeypatch) -> nbformat.NotebookNode:
    cache = jax.config.jax_compilation_cache_dir
    for k, v in {**env, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
                 "JAX_PLATFORMS": "cpu", "MPLBACKEND": "Agg", "PYDEVD_DISABLE_FILE_VALIDATION": "1",
                 **({"JAX_COMPILATION_CACHE_DIR": cache, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0.5",
                     "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"} if cache else {})}.items():
        monkeypatch.setenv(k, v)
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    NotebookClient(nb, timeout=180, kernel_name="python3", resources={"metadata": {"path": str(NOTEBOOKS)}}).execute()
    return nb


def _text(nb) -> str:
    return "\n".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))


def _images(nb) -> int:
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    return sum("image/png" in o.get("data", {}) for o in outputs)


def test_fig4_script_and_both_notebooks(tiny_reforma_run, tmp_path, monkeypatch):
    sys.path.insert(0, str(ROOT / "experiments"))
    try:
        import fig4_latent
    finally:
        sys.path.remove(str(ROOT / "experiments"))
    results = tmp_path / "results"  # laid out as experiments/results: tables/, figures/, bench/
    figures = results / "figures"
    res = fig4_latent.main(["--run", str(tiny_reforma_run), "--adversary", "herd", "--preset", "tiny",
                            "--every", STAIR["REFORMA_NB_EVERY"], "--stair-episodes", STAIR["REFORMA_NB_STAIR"],
                            "--calib-episodes", STAIR["REFORMA_NB_CALIB"], "--out", str(figures)])
    assert res["steps"] == 96 and len(res["z_hat"]) == 96 and len(res["z_hat"][0]) == 8 and res["has_z"]
    assert res["schedule"][15] == 0.0 and res["schedule"][16] == pytest.approx(0.1)
    assert (figures / "fig4_latent_gate.png").stat().st_size > 1000
    assert json.loads((figures / "fig4_latent_gate.json").read_text())["per_level"][1]["alpha"] == pytest.approx(0.1)

    out = tmp_path / "nb_out"
    nb = _execute("latent_z.ipynb", {"REFORMA_RUN_DIR": str(tiny_reforma_run), "REFORMA_NB_OUT": str(out), **STAIR},
                  monkeypatch)
    text = _text(nb)
    assert "gate / reforma, seed 0: 96 steps" in text and "read-out from ẑ" in text and _images(nb) == 1

    # the results notebook: this run's Fig. 4, tiny Table IV / Fig. 3 outputs, and whatever is committed
    committed = ROOT / "experiments" / "results"
    for p in committed.glob("**/*.json"):
        (results / p.relative_to(committed)).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(p, results / p.relative_to(committed))
    for p in results.glob("tables/table[23]_*.json"):  # the missing-file path is what this test checks
        p.unlink()
    for name in ("tables/table4_hover.json", "figures/fig3_alpha_sweep.json"):
        (results / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / "tests" / "data" / f"tiny_{Path(name).name}", results / name)
    nb = _execute("results.ipynb", {"REFORMA_RESULTS_DIR": str(results), "REFORMA_NB_OUT": str(out)}, monkeypatch)
    text = _text(nb)
    assert "note: no tables/table[23]_*.json" in text  # a missing result is a note, not an error
    assert "| m | k |" in str([c.get("outputs") for c in nb.cells])  # Table IV was redrawn
    assert (out / "fig3_alpha_sweep.png").is_file() and (out / "fig4_latent_gate.png").is_file()
    assert _images(nb) >= 2
