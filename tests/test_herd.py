"""The adversary herd (RARL / ROLAH): selection, shapes, zero-sum rewards, common-random-number scoring, attacks."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reforma_jax import tasks, train, xla_cache
from reforma_jax.config import build_config
from reforma_jax.policy import Policy
from reforma_jax.rl import attack, herd, networks, ppo, rollout
from reforma_jax.sim.params import PRIV_DIM
from reforma_jax.treeutil import stack

SMALL = ppo.PPOConfig(num_minibatches=2, num_epochs=2, actor_hidden=(16, 16), critic_hidden=(16, 16), lr=1e-3)


def test_worst_k_on_synthetic_scores():
    scores = jnp.array([0.9, 0.2, 0.5, 0.2, 0.1, 0.7])
    np.testing.assert_array_equal(np.asarray(herd.worst_k(scores, 3)), [4, 1, 3])  # ties: lower index first
    np.testing.assert_array_equal(np.asarray(herd.worst_k(scores, 1)), [4])
    assert herd.parse_worst_k("30%", 10) == 3 and herd.parse_worst_k("10%", 5) == 1
    assert herd.parse_worst_k("50%", 20) == 10 and herd.parse_worst_k(4, 10) == 4
    with pytest.raises(ValueError, match="percentage"):
        herd.parse_worst_k("three", 10)


@pytest.mark.parametrize("argv, msg", [
    (["hover", "--method", "rolah", "--herd-size", "3", "--worst-k", "4"], "worst-k must satisfy 1 <= k <= herd-size"),
    (["hover", "--method", "rolah", "--worst-k", "0"], "worst-k must satisfy"),
    (["hover", "--method", "rolah", "--herd-size", "0"], "herd-size must be >= 1"),
    (["hover", "--method", "rarl", "--alpha", "1.5"], "alpha must be in [0, 1]"),
    (["hover", "--method", "rolah", "--alpha", "-0.1"], "alpha must be in [0, 1]"),
    (["hover", "--method", "ppo", "--herd-size", "3"], "no adversaries"),
])
def test_bad_herd_options(argv, msg, capsys):
    with pytest.raises(SystemExit) as e:
        train.main(argv)
    assert e.value.code == 2 and msg in capsys.readouterr().err


def test_method_defaults():
    rarl, rolah = build_config("tiny", {"method": "rarl"}), build_config("tiny", {"method": "rolah"})
    assert (rarl.herd_size, rarl.worst_k) == (1, 1) and (rolah.herd_size, rolah.worst_k) == (10, 3)
    assert rarl.alpha == rolah.alpha > 0 and build_config("tiny", {}).herd_size == 0
    # fixed α in every training episode
    assert rolah.task_config().alpha_range == (rolah.alpha, rolah.alpha)
    # a preset env count that k does not divide is rounded down to a multiple of k
    assert build_config("gpu", {"method": "rolah"}).num_envs % 3 == 0


def test_herd_shapes_gather_scatter():
    h = herd.init_herd(jax.random.PRNGKey(0), 5, tasks.STATE_DIM, PRIV_DIM, tasks.ACT_DIM, SMALL)
    assert all(x.shape[0] == 5 for x in jax.tree.leaves(h))
    assert h.params.actor["params"]["mlp"]["Dense_0"]["kernel"].shape == (5, tasks.STATE_DIM, 16)
    idx = jnp.array([3, 1])
    sub = herd.gather(h, idx)
    assert all(x.shape[0] == 2 for x in jax.tree.leaves(sub))
    bumped = jax.tree.map(lambda x: x + 1 if jnp.issubdtype(x.dtype, jnp.floating) else x, sub)
    h2 = herd.scatter(h, idx, bumped)
    k0 = h.params.actor["params"]["mlp"]["Dense_0"]["kernel"]
    k2 = h2.params.actor["params"]["mlp"]["Dense_0"]["kernel"]
    np.testing.assert_array_equal(np.asarray(k2)[[0, 2, 4]], np.asarray(k0)[[0, 2, 4]])
    np.testing.assert_allclose(np.asarray(k2)[[3, 1]], np.asarray(k0)[[3, 1]] + 1)


ENV = tasks.make("hover", alpha_range=(0.3, 0.3), alpha_norm=0.3)


def test_adversary_reward_is_exactly_minus_protagonist():
    prot = networks.init_params(jax.random.PRNGKey(1), tasks.OBS_DIM, PRIV_DIM, tasks.ACT_DIM, SMALL.network)
    adv = herd.init_herd(jax.random.PRNGKey(2), 2, tasks.STATE_DIM, PRIV_DIM, tasks.ACT_DIM, SMALL).params
    states = jax.vmap(ENV.reset)(jax.random.split(jax.random.PRNGKey(3), 8))
    _, tr, tr_adv, _ = jax.jit(lambda s: rollout.collect(ENV, prot, s, jax.random.PRNGKey(4), 6, adv))(states)
    assert tr.reward.shape == (6, 8) and tr_adv.reward.shape == (2, 6, 4)
    grouped = np.asarray(tr.reward).reshape(6, 4, 2).transpose(2, 0, 1)  # adversary j attacks envs j, j + 2, ...
    np.testing.assert_array_equal(np.asarray(tr_adv.reward), -grouped)
    np.testing.assert_array_equal(np.asarray(tr_adv.obs), np.asarray(tr.obs[..., :16]).reshape(6, 4, 2, 16)
                                  .transpose(2, 0, 1, 3))
    np.testing.assert_array_equal(np.asarray(rollout.ungroup(rollout.group(tr.obs[0], 2))), np.asarray(tr.obs[0]))


def test_rarl_is_the_m1_case_and_crn_scoring():
    """One chunk of RARL through the shared herd code; then scoring with equal adversaries gives equal scores."""
    cfg = build_config("tiny", {"method": "rarl", "alpha": 0.3})
    tr = train.make_train(cfg)
    carry = tr.init(jax.random.PRNGKey(0))
    assert jax.tree.leaves(carry.herd)[0].shape[0] == 1 and carry.worst.tolist() == [0]
    before = carry.herd.params.actor["params"]["mlp"]["Dense_0"]["kernel"]
    carry, m = jax.jit(tr.chunk)(carry)
    after = carry.herd.params.actor["params"]["mlp"]["Dense_0"]["kernel"]
    assert not np.allclose(np.asarray(before), np.asarray(after))  # the adversary was updated
    assert m["adv_scores"].shape == (cfg.iters_per_chunk, 1) and np.isfinite(np.asarray(m["adv_value_loss"])).all()
    # common random numbers: a herd of identical adversaries scores identically, episode by episode
    same = jax.tree.map(lambda x: jnp.broadcast_to(x[:1], (3,) + x.shape[1:]), carry.herd.params)
    keys = jax.random.split(jax.random.PRNGKey(9), 4)
    act = rollout.training_act(carry.learner.params)
    per_ep = jax.jit(jax.vmap(lambda p: rollout.episode_returns(
        tr.env, act, keys, adversary=functools.partial(networks.deterministic_action, p))))(same)
    per_ep = np.asarray(per_ep)
    np.testing.assert_array_equal(per_ep[0], per_ep[1])
    np.testing.assert_array_equal(per_ep[0], per_ep[2])
    assert np.ptp(per_ep[0]) > 0  # the episodes themselves differ (different drones and starts)


def test_learned_adversary_lowers_frozen_protagonist_return():
    """A fresh adversary trained briefly against a frozen policy lowers its deterministic return. (CPU-sized:
    2 s episodes starting at the target, nominal drone, α = 0.8.) Margin, measured over 6 seeds of the protagonist,
    adversary and episodes (2-core AMD EPYC, jax 0.10.2): the drop was 0.093–0.146 (mean 0.128, sd 0.020); the
    test asks for 0.05."""
    env = tasks.make("hover", randomize=False, episode_s=2.0, start_halfwidth=0.0)
    cfg = ppo.PPOConfig(num_minibatches=2, num_epochs=4, actor_hidden=(16, 16), critic_hidden=(16, 16), lr=3e-3)
    prot = Policy(networks.init_params(jax.random.PRNGKey(1), tasks.OBS_DIM, 0, tasks.ACT_DIM, cfg.network))
    fn = attack.make_attack(env, cfg, num_envs=256, unroll=16, iterations=40)
    fresh_state = ppo.init_train_state(jax.random.PRNGKey(5), tasks.STATE_DIM, PRIV_DIM, tasks.ACT_DIM, cfg)
    adv, train_ret = jax.jit(fn)(prot, fresh_state, jax.random.PRNGKey(5), jnp.float32(0.8))
    keys = jax.random.split(jax.random.PRNGKey(6), 16)
    ev = jax.jit(lambda a: jnp.mean(attack.attacked_returns(env, prot, a, keys, jnp.float32(0.8))))
    r_fresh, r_trained = float(ev(fresh_state.params)), float(ev(adv.params))
    print(f"\nprotagonist return: fresh adversary {r_fresh:.3f}, trained adversary {r_trained:.3f}")
    assert r_trained < r_fresh - 0.05


def _tiny_attack():
    """A short hover env, 2 untrained policies, a 3-adversary budget of 2 iterations, 8 scoring and 8 selection
    episodes: the learned attack's tests share this one program shape."""
    env = tasks.make("hover", randomize=False, episode_s=0.5, start_halfwidth=0.1)
    cfg = ppo.PPOConfig(actor_hidden=(16, 16), critic_hidden=(16, 16))
    policies = stack([Policy(networks.init_params(jax.random.PRNGKey(i), tasks.OBS_DIM, 0, tasks.ACT_DIM,
                                                  cfg.network)) for i in range(2)])
    budget = attack.AttackBudget(seeds=3, iterations=2, envs=16, unroll=8, minibatches=2)
    score, select = (jax.random.split(jax.random.PRNGKey(k), 8) for k in (1, 2))
    return env, policies, budget, score, select


def test_one_learned_attack_over_policy_and_adversary_seeds():
    """`attack.learned_attack`: n fresh adversaries per policy seed in one program, α traced (a second α reuses the
    compiled program), the strongest picked on the selection episodes and scored on the scoring ones."""
    env, policies, budget, score, select = _tiny_attack()
    res = attack.learned_attack(env, policies, 0.5, budget, jax.random.split(jax.random.PRNGKey(3), 2), score, select)
    assert res.returns.shape == res.selection.shape == (2, 3) and res.strongest.shape == (2,)
    np.testing.assert_array_equal(np.asarray(res.strongest), np.argmin(np.asarray(res.selection), axis=1))
    np.testing.assert_array_equal(np.asarray(res.strongest_return),
                                  np.asarray(res.returns)[np.arange(2), np.asarray(res.strongest)])
    assert not np.array_equal(np.asarray(res.returns), np.asarray(res.selection))  # two episode sets
    program = attack.make_learned_attack(env, budget, 8, 8)
    before = program.cache_size()
    again = attack.learned_attack(env, policies, 0.9, budget, jax.random.split(jax.random.PRNGKey(3), 2), score,
                                   select)
    assert program.cache_size() == before == 1  # α is data: no recompile
    assert xla_cache._out_recipe(jax.tree.structure(res), []) is not None  # an attack's result tree can be kept
    assert not np.array_equal(np.asarray(again.returns), np.asarray(res.returns))


def test_only_the_worst_k_update_and_the_worst_k_are_reselected():
    """m = 4, k = 2, one iteration then a scoring: the two adversaries marked worst (set to 2 and 3 here, not the
    initial 0 and 1) take a PPO update and the other two are untouched, bit for bit; the scoring then re-selects
    the worst k as the k lowest protagonist returns of all m."""
    cfg = build_config("tiny", {"method": "rolah", "herd_size": 4, "worst_k": 2, "iters_per_chunk": 1,
                                "score_every": 1, "task.episode_s": 0.5})
    tr = train.make_train(cfg)
    carry = tr.init(jax.random.PRNGKey(0))
    carry = carry.replace(worst=jnp.array([2, 3], jnp.int32))
    kernel = lambda c: np.asarray(c.herd.params.actor["params"]["mlp"]["Dense_0"]["kernel"])  # noqa: E731
    before = kernel(carry)
    after_carry, m = jax.jit(tr.chunk)(carry)
    after = kernel(after_carry)
    np.testing.assert_array_equal(after[:2], before[:2])  # not attacking: no update
    assert all(not np.array_equal(after[i], before[i]) for i in (2, 3))
    scores = np.asarray(after_carry.scores)
    assert len(set(scores.round(6))) > 1  # the re-selection is not decided by ties
    np.testing.assert_array_equal(np.asarray(after_carry.worst), np.argsort(scores, kind="stable")[:2])
    np.testing.assert_array_equal(np.asarray(m["worst"])[0], np.asarray(after_carry.worst))


def test_the_budget_rule_of_a_convergence_curve():
    """SPEC §8: the smallest B whose last quarter (0.75 B → B) lowers the attacked return by less than 0.005, at
    B and every later point. On the probe's curve (PPO hover, α = 0.6; SPEC §8) the last quarter still lowers
    the return by 0.011 at 10.5M and 0.009 at 13.1M: not converged by the rule; a looser tolerance picks those."""
    steps = [2.6e6, 3.9e6, 5.2e6, 7.9e6, 10.5e6, 13.1e6]
    probe = [0.564, 0.351, 0.278, 0.233, 0.222, 0.216]
    assert attack.budget_from_curve(steps, probe) is None
    assert attack.budget_from_curve(steps, probe, tolerance=0.01) == 13_100_000
    assert attack.budget_from_curve(steps, probe, tolerance=0.012) == 10_500_000
    flat = [0.5, 0.3, 0.3, 0.3, 0.3, 0.3]
    assert attack.budget_from_curve(steps, flat) == 5_200_000  # 0.75 · 3.9M lies before the first point


def test_more_adversaries_where_their_spread_exceeds_the_limit():
    """SPEC §8: a policy whose adversaries' selection returns spread more than `spread_limit` gets `seeds` more,
    up to `rounds` rounds; round 0 is the single-round attack itself, a later round trains against the policies that
    call for it only (the same program when all do), a policy's extra adversaries are the same whichever others get
    theirs, and the strongest is picked among the adversaries that count."""
    env, policies, one, score, select = _tiny_attack()
    roots = jax.random.split(jax.random.PRNGKey(3), 2)
    base = attack.learned_attack(env, policies, 0.5, one, roots, score, select)
    spread = np.std(np.asarray(base.selection), axis=1, ddof=1)  # the sample std, as the rule reads it
    assert spread.min() > 0  # untrained adversaries differ: the limits below split the two policies
    program = attack.make_learned_attack(env, dataclasses.replace(one, rounds=3), 8, 8)  # one program per shape
    before = program.cache_size()

    never = attack.learned_attack(env, policies, 0.5, dataclasses.replace(one, rounds=3, spread_limit=1.0), roots,
                                  score, select)
    np.testing.assert_array_equal(np.asarray(never.returns), np.asarray(base.returns))  # no extra round ran
    always = attack.learned_attack(env, policies, 0.5, dataclasses.replace(one, rounds=3, spread_limit=0.0), roots,
                                   score, select)
    assert always.returns.shape == (2, 9) and np.asarray(always.valid).all()
    np.testing.assert_array_equal(np.asarray(always.returns)[:, :3], np.asarray(base.returns))  # round 0 unchanged
    assert program.cache_size() == before  # every round is the one program
    np.testing.assert_array_equal(np.asarray(always.strongest), np.argmin(np.asarray(always.selection), axis=1))

    limit = float(spread.mean())  # one policy above the limit, the other below
    split = attack.learned_attack(env, policies, 0.5, dataclasses.replace(one, rounds=2, spread_limit=limit), roots,
                                  score, select)
    more = spread > limit
    assert more.any() and not more.all()
    np.testing.assert_array_equal(np.asarray(split.valid)[:, 3:], np.repeat(more[:, None], 3, axis=1))
    assert [len(a) for a in split.per_adversary()] == [6 if m else 3 for m in more]
    # round 1 trained against the policy that called for it only: its adversaries are the ones it gets when both
    # policies get theirs (its own streams), and the other policy's round-1 entries hold nothing
    np.testing.assert_allclose(np.asarray(split.returns)[more, 3:], np.asarray(always.returns)[more, 3:6], atol=1e-6)
    assert np.isnan(np.asarray(split.returns)[~more, 3:]).all()
    sel = np.where(np.asarray(split.valid), np.asarray(split.selection), np.inf)
    np.testing.assert_array_equal(np.asarray(split.strongest), np.argmin(sel, axis=1))


def test_attack_budget_per_alpha():
    """`AttackBudget.at`: an α named in `per_alpha` gets its own iterations, any other the default; the per-α budget
    carries no `per_alpha`, so its result-store key is the same whatever the other α's budgets are."""
    b = attack.AttackBudget(iterations=400, per_alpha=((0.6, 220),))
    assert b.at(1.5 * 0.4).iterations == 220 and b.at(0.4).iterations == 400
    assert b.at(0.6).as_dict() == attack.AttackBudget(iterations=220).as_dict()
    assert attack.AttackBudget(iterations=400, per_alpha=((0.2, 100),)).at(0.4) == b.at(0.4)
    with pytest.raises(ValueError, match="per_alpha"):
        attack.AttackBudget(per_alpha=((0.6, 0),))
    with pytest.raises(ValueError, match="rounds"):
        attack.AttackBudget(rounds=0)


def test_merged_rounds_pick_the_strongest_among_the_adversaries_that_count():
    """`attack.merge_rounds`: a later round's adversaries count only for the policies that called for it, even where
    one of them is the strongest of all (policy 0 here: 0.1 in the new round, but only its own 0.4 counts)."""
    def result(sel):
        sel = jnp.asarray(sel)
        return attack.AttackResult(adversaries={"w": jnp.zeros(sel.shape + (1,))}, returns=sel + 1.0,
                                   selection=sel, strongest=jnp.argmin(sel, axis=1),
                                   valid=jnp.ones(sel.shape, bool))

    merged = attack.merge_rounds(result([[0.5, 0.4, 0.6], [0.5, 0.4, 0.6]]), result([[0.1, 0.2, 0.3]] * 2),
                                 np.array([False, True]))
    np.testing.assert_array_equal(np.asarray(merged.strongest), [1, 3])
    np.testing.assert_allclose(np.asarray(merged.strongest_return), [1.4, 1.1])
    assert merged.adversaries["w"].shape == (2, 6, 1)
    assert [len(a) for a in merged.per_adversary()] == [3, 6]

