"""One name, one meaning (issue 69, items 3–4): seed i of a vmapped run is a run with `--seed i`, its final evaluation
included; `train` and `reproduce` share one preset table and one `auto`; the brax and gymnasium adapters take one set
of `privileged` names; `--set` keys mean the same with `-` or `_`."""

import numpy as np
import pytest

from reforma_jax import config, reproduce, train
from reforma_jax.config import build_config
from reforma_jax.envs import core as K


# --- seeds ----------------------------------------------------------------------------------------------------
def test_seed_1_of_a_2_seed_run_is_a_1_seed_run_with_seed_1_final_evaluation_included(tmp_path):
    """The summaries' final returns agree to float tolerance (vmapping batches float32 sums differently: see
    tests/test_train.py::test_vmapped_seeds_differ_and_equal_single_seed_runs), because each seed is evaluated on the
    episodes of its own seed. The tolerance is far below what other episodes give the same policy.

    1-s episodes (reproduce's tiny plan's): the flight is chaotic, and over the tiny preset's 10-s episodes the
    parameters' float gap (4e-5 here) moved one failure of 8 episodes, 0.003 of the mean, as much as other episodes
    moved it. Measured (2-core CPU): 5e-7 between the two runs' returns; seed 1's policy on seed 0's episodes (what the
    2-seed run evaluated it on before), 0.022 from them."""
    over = {"method": "ppo", "total_steps": 256, "task.episode_s": 1.0, "eval_episodes": 32}  # one chunk of tiny
    cfg2, cfg1 = build_config("tiny", {**over, "seeds": 2}), build_config("tiny", {**over, "seeds": 1, "seed": 1})
    two = train.run(cfg2, tmp_path / "two", progress=False)
    one = train.run(cfg1, tmp_path / "one", progress=False)
    r2, r1 = two["normalized_return_per_seed"], one["normalized_return_per_seed"]
    assert len(r2) == 2 and len(r1) == 1
    assert r2[1] == pytest.approx(r1[0], abs=1e-4), (r2, r1)
    # the episodes are seed 1's own: a 1-seed run's keys, and not seed 0's
    np.testing.assert_array_equal(np.asarray(train.seeds_eval_keys_for(cfg2)[1]), np.asarray(train.eval_keys_for(cfg1)))
    np.testing.assert_array_equal(np.asarray(train.eval_keys_for(cfg2, 1)), np.asarray(train.eval_keys_for(cfg1)))
    assert not np.array_equal(np.asarray(train.eval_keys_for(cfg2, 0)), np.asarray(train.eval_keys_for(cfg2, 1)))
    with pytest.raises(ValueError, match=r"seed_index must be in 0 \.\. 1"):
        train.eval_keys_for(cfg2, 2)


# --- presets --------------------------------------------------------------------------------------------------
def test_reproduce_presets_are_the_training_presets_under_their_names():
    assert tuple(reproduce.PRESETS) == tuple(config.PRESETS)
    for name, p in reproduce.PRESETS.items():
        t = config.PRESETS[name]
        assert (p.name, p.train_preset, p.steps, p.adapt_steps) == (name, name, t["total_steps"], t["adapt_steps"])
        for method in ("ppo", "reforma"):  # a reproduction's run is the training preset's run, bar its overrides
            got = reproduce.train_config(p, "hover", method, "parity")
            want = build_config(name, {"method": method, "seeds": p.seeds, **dict(p.train_overrides)})
            assert got == want, (name, method)
    # what each means, per seed (gpu and tiny as before; cpu's reproduction now trains the cpu preset's 8M + 1M)
    steps = {n: (p.steps, p.adapt_steps) for n, p in reproduce.PRESETS.items()}
    assert steps == {"gpu": (30_000_000, 10_000_000), "cpu": (8_000_000, 1_000_000), "tiny": (1024, 256)}
    with pytest.raises(ValueError, match="unknown training preset 'laptop'; valid: gpu, cpu, tiny"):
        reproduce.Preset("laptop", seeds=1, episodes=1, budget=reproduce.PRESETS["tiny"].budget)


@pytest.mark.parametrize("backend, device, want", [("cpu", "cpu", "cpu"), ("gpu", "h100", "gpu"),
                                                   ("cuda", "h200", "gpu")])
def test_auto_is_one_choice_for_train_and_reproduce(backend, device, want):
    assert config.auto_preset(backend) == config.resolve_preset("auto", backend) == want
    assert reproduce.preset_for("auto", device) is reproduce.PRESETS[want]
    assert reproduce.preset_for("tiny", device) is reproduce.PRESETS["tiny"]  # a name is itself on every device


def test_an_unknown_preset_is_one_clear_error(capsys):
    for bad in (lambda: config.resolve_preset("huge"), lambda: build_config("huge", {}),
                lambda: reproduce.preset_for("huge", "cpu")):
        with pytest.raises(ValueError, match=r"^unknown preset 'huge'; valid: auto, gpu, cpu, tiny$"):
            bad()
    with pytest.raises(SystemExit) as e:
        train.main(["hover", "--preset", "huge"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "unknown preset 'huge'; valid: auto, gpu, cpu, tiny" in err and "Traceback" not in err


# --- --set keys -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("key", ["num_envs", "num-envs"])
def test_set_keys_with_hyphens_or_underscores_behave_the_same(key, capsys):
    """An explicit env count that ROLAH's k = 3 does not divide is refused under either spelling (a hyphen once made
    it a preset's count, silently rounded down); only the preset's own count is rounded."""
    msg = "num-envs = 256 must be divisible by worst-k = 3"
    with pytest.raises(ValueError, match=msg):
        build_config("tiny", {"method": "rolah", key: 256})
    with pytest.raises(SystemExit) as e:
        train.main(["hover", "--method", "rolah", "--preset", "tiny", "--set", f"{key}=256"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and msg in err and "Traceback" not in err
    assert build_config("tiny", {"method": "rolah", key: 240}).num_envs == 240  # one k divides: kept as given
    assert build_config("tiny", {"method": "rolah"}).num_envs == 15  # the preset's 16, rounded down to k's multiple


def test_one_field_under_two_spellings_is_refused_and_every_key_normalizes():
    for a, b, v in (("num-envs", "num_envs", 32), ("lr", "ppo.lr", 1e-3), ("num-minibatches", "ppo.num_minibatches", 4),
                    ("task.episode-s", "task.episode_s", 2.0)):
        assert build_config("tiny", {a: v}) == build_config("tiny", {b: v}) != build_config("tiny", {}), (a, b)
        with pytest.raises(ValueError, match=f"options '{a}' and '{b}' both set"):
            build_config("tiny", {a: v, b: v})


# --- privileged -----------------------------------------------------------------------------------------------
def test_one_set_of_privileged_names_for_brax_and_gymnasium():
    from reforma_jax.envs import BraxQuadrotor, QuadrotorVectorEnv

    assert K.PRIVILEGED == ("none", "obs", "critic")
    for name in K.PRIVILEGED:
        brax_env, gym_env = BraxQuadrotor(privileged=name), QuadrotorVectorEnv(2, privileged=name)
        assert brax_env.privileged == gym_env.privileged == name
        size = brax_env.observation_size  # critic: the actor's 20, the critic's 27 elsewhere (dict / info)
        assert gym_env.single_observation_space.shape == ((size["state"][0],) if name == "critic" else (size,))
    for adapter in (lambda p: BraxQuadrotor(privileged=p), lambda p: QuadrotorVectorEnv(2, privileged=p)):
        with pytest.raises(ValueError, match=r"^privileged='info' is now called 'critic' .*valid: none, obs, critic$"):
            adapter("info")
        with pytest.raises(ValueError, match=r"^unknown privileged option None; valid: none, obs, critic$"):
            adapter(None)
