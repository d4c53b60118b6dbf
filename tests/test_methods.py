"""The methods table (reforma_jax/methods.py): every method is one record, a new one is one entry, and the PPO core
knows none of them."""

import re
from pathlib import Path

import numpy as np
import pytest

from reforma_jax import methods, train
from reforma_jax.config import ALPHA_TRAIN, build_config
from reforma_jax.rundir import RunDir

CORE = [Path(train.__file__).parent / "rl" / f for f in ("ppo.py", "rollout.py", "networks.py")]


def test_the_paper_methods_as_records():
    assert methods.names()[:6] == ("ppo", "rarl", "rolah", "rolah-dr", "reforma", "reforma-n")
    for name, (m, k, phases, latent) in {"ppo": (0, 0, 1, 0), "rarl": (1, 1, 1, 0), "rolah": (10, 3, 1, 0),
                                         "rolah-dr": (10, 3, 1, 0), "reforma": (10, 3, 2, 8),
                                         "reforma-n": (10, 3, 2, 8)}.items():
        cfg = build_config("tiny", {"method": name})
        assert (cfg.herd_size, cfg.worst_k, len(cfg.spec.phases), cfg.spec.latent_dim) == (m, k, phases, latent), name
    alpha_range = {m: build_config("tiny", {"method": m}).task_config().alpha_range
                   for m in ("reforma", "rolah", "rolah-dr")}
    assert alpha_range["reforma"] == alpha_range["rolah-dr"] == pytest.approx((0, 1.2 * ALPHA_TRAIN))
    assert alpha_range["rolah"] == pytest.approx((ALPHA_TRAIN,) * 2)
    with pytest.raises(ValueError, match="adaptation needs an encoder"):
        methods.Method("bad", "ρ without μ", herd_size=1, worst_k=1, alpha=(1, 1), adaptation="reforma")


@pytest.mark.parametrize("path", CORE, ids=lambda p: p.name)
def test_the_ppo_core_imports_and_names_no_method(path):
    src = path.read_text()
    assert not re.search(r"import .*\b(rma|methods)\b|from reforma_jax(\.rl)? import .*\b(rma|methods)\b", src)
    named = re.findall(r"\b(reforma(?:-n)?|rolah(?:-dr)?|rarl|μ|ρ)\b", src.replace("reforma_jax", ""),
                       flags=re.IGNORECASE)
    assert not named, named


TOY = methods.Method("toy-dr", "a toy: two adversaries, the worse one attacks, α ~ U[0.5, 1] α_train per episode",
                     herd_size=2, worst_k=1, alpha=(0.5, 1.0))


def test_a_new_method_is_one_entry_and_trains(tmp_path):
    methods.register(TOY)
    try:
        cfg = build_config("tiny", {"method": "toy-dr", "task.episode_s": 1.0})
        assert (cfg.herd_size, cfg.worst_k, cfg.alpha) == (2, 1, ALPHA_TRAIN)
        assert cfg.task_config().alpha_range == pytest.approx((0.5 * ALPHA_TRAIN, ALPHA_TRAIN))
        s = train.run(cfg, tmp_path / "toy", progress=False)
        assert s["method"] == "toy-dr" and s["deployed"] and np.isfinite(s["normalized_return_mean"])
        assert RunDir(tmp_path / "toy").policy(0).is_file()
    finally:
        methods.METHODS.pop("toy-dr")
