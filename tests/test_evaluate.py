"""Tests of the generic episode runner and reference-policy evaluation (shwm_jax/core/evaluate.py)."""

from __future__ import annotations

import functools
import inspect
import types

import distrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from shwm_jax.core import agent, algorithm, evaluate, world_model
from shwm_jax.core.config import get_preset
from shwm_jax.core.evaluate import EpisodeMetrics, evaluate_reference, run_episodes_jit, summarize
from shwm_jax.run import row_fns

KEYS = (
    "avg_reward",
    "success_rate",
    "trajectory_length",
    "optimal_length",
    "path_efficiency",
    "timeout_rate",
)


@pytest.fixture(scope="module")
def paper_oracle():
    return evaluate_reference(jax.random.key(0), "GridNav-Paper-8x8", "oracle", num_episodes=1000)


@pytest.fixture(scope="module")
def paper_random():
    return evaluate_reference(jax.random.key(0), "GridNav-Paper-8x8", "random", num_episodes=1000)


def test_oracle_is_optimal_on_paper_env(paper_oracle):
    r = paper_oracle
    assert set(r) == set(KEYS)
    assert r["success_rate"] == 1.0
    assert r["trajectory_length"] == pytest.approx(r["optimal_length"])
    assert r["path_efficiency"] == pytest.approx(1.0)
    # Every episode: goal_reward + (L - 1) * step_penalty, so the mean is linear in the mean length.
    assert r["avg_reward"] == pytest.approx(10.0 - 0.01 * (r["trajectory_length"] - 1), abs=1e-4)
    # Mean Manhattan distance between distinct uniform cells of a 6x6 room is 4 (= 2 * 35/18 * 36/35).
    assert abs(r["optimal_length"] - 4.0) < 0.25
    assert r["timeout_rate"] == 0.0


def test_random_policy_partially_succeeds(paper_random, paper_oracle):
    r = paper_random
    assert 0.0 < r["success_rate"] < 1.0
    assert r["trajectory_length"] > paper_oracle["trajectory_length"]
    assert 0.0 < r["path_efficiency"] < r["success_rate"]
    # Same key -> same episodes' starts and goals as the oracle run.
    assert r["optimal_length"] == paper_oracle["optimal_length"]
    assert r["avg_reward"] < paper_oracle["avg_reward"]
    # GridNav episodes end at the goal or at the step limit: every failure is a timeout.
    assert 0.0 < r["timeout_rate"] < 1.0
    assert r["success_rate"] + r["timeout_rate"] == pytest.approx(1.0, abs=1e-9)


def test_determinism(paper_random):
    again = evaluate_reference(jax.random.key(0), "GridNav-Paper-8x8", "random", num_episodes=1000)
    assert again == paper_random
    other = evaluate_reference(jax.random.key(1), "GridNav-Paper-8x8", "random", num_episodes=1000)
    assert other != paper_random
    assert evaluate_reference(0, "GridNav-Paper-8x8", "random", num_episodes=1000) == paper_random


def test_oracle_under_slip_and_override():
    slip = evaluate_reference(jax.random.key(2), "GridNav-PO-8x8", "oracle", num_episodes=500)
    assert slip["success_rate"] == 1.0  # 50 steps are plenty even with 10% slip
    assert slip["trajectory_length"] > slip["optimal_length"]  # slips cost steps
    assert 0.5 < slip["path_efficiency"] < 1.0
    exact = evaluate_reference(jax.random.key(2), "GridNav-PO-8x8", "oracle", num_episodes=500, slip_prob=0.0)
    assert exact["trajectory_length"] == pytest.approx(exact["optimal_length"])


def _counting_act_fn(carry, key, obs, state, first):
    """Random actions; the carry counts steps, aux reports the counter and ``first``."""
    del obs, state
    action = jax.random.randint(key, (), 0, 4)
    count = jnp.where(first, 0, carry["count"]) + 1
    return action, {"count": count, "tag": carry["tag"]}, {"first": first, "count": count.astype(jnp.float32)}


def test_run_episodes_metrics_carry_and_aux():
    env, params = envs.make("GridNav-Paper-8x8")
    carry0 = {"count": jnp.int32(-5), "tag": jnp.ones((3,))}
    metrics, aux = run_episodes_jit(jax.random.key(3), env, params, _counting_act_fn, carry0, 256)
    assert isinstance(metrics, EpisodeMetrics)
    m = jax.tree.map(np.asarray, metrics)
    aux = jax.tree.map(np.asarray, aux)
    for field in m:
        assert field.shape == (256,)
    assert m.success.dtype == np.bool_ and m.length.dtype == np.int32 and m.optimal_length.dtype == np.int32
    length = m.length.astype(np.float64)
    succ = m.success
    assert succ.any() and (~succ).any()
    # Failures run to the step limit; successes stop at the goal, no sooner than the BFS length.
    assert np.all(m.length[~succ] == params.max_steps)
    assert np.all((m.length[succ] >= m.optimal_length[succ]) & (m.length[succ] <= params.max_steps))
    # timed_out, by hand: ran to the step limit and did not succeed (on GridNav: every failure)
    assert m.timed_out.dtype == np.bool_
    np.testing.assert_array_equal(m.timed_out, (m.length == params.max_steps) & ~succ)
    np.testing.assert_array_equal(m.timed_out, ~succ)
    expected_return = np.where(succ, 10.0 - 0.01 * (length - 1), -0.01 * length)
    np.testing.assert_allclose(m.episode_return, expected_return, atol=1e-4)
    np.testing.assert_allclose(m.path_efficiency, np.where(succ, m.optimal_length / length, 0.0), rtol=1e-6)
    # aux: averaged over alive steps -> first is 1/L, the counter 1..L averages to (L+1)/2.
    np.testing.assert_allclose(aux["first"], 1.0 / length, rtol=1e-6)
    np.testing.assert_allclose(aux["count"], (length + 1) / 2, rtol=1e-6)
    # A fresh env object from envs.make hits the same compiled function (GridNav is stateless).
    compiled = run_episodes_jit._cache_size()
    env2, _ = envs.make("GridNav-Paper-8x8")
    again, _ = run_episodes_jit(jax.random.key(3), env2, params, _counting_act_fn, carry0, 256)
    assert run_episodes_jit._cache_size() == compiled
    np.testing.assert_array_equal(np.asarray(again.length), m.length)
    s = summarize(metrics, aux)
    assert s["success_rate"] == pytest.approx(succ.mean())
    assert s["trajectory_length"] == pytest.approx(length.mean())
    assert s["timeout_rate"] == pytest.approx(np.mean(~succ))
    assert s["timeout_rate"] + s["success_rate"] == pytest.approx(1.0)
    assert s["first"] == pytest.approx(np.mean(1.0 / length), rel=1e-5)


def test_run_episodes_rejects_bad_aux_and_sizes():
    env, params = envs.make("GridNav-Paper-8x8")

    def vector_aux(carry, key, obs, state, first):
        return jnp.int32(0), carry, {"bad": jnp.zeros(2)}

    with pytest.raises(ValueError, match="bad"):
        run_episodes_jit(jax.random.key(0), env, params, vector_aux, (), 4)
    with pytest.raises(ValueError, match="num_episodes"):
        evaluate_reference(jax.random.key(0), "GridNav-Paper-8x8", "random", num_episodes=0)
    with pytest.raises(ValueError, match="oracle"):
        evaluate_reference(jax.random.key(0), "GridNav-Paper-8x8", "greedy")


def test_timeout_rate_on_a_short_step_limit():
    """max_steps = 2: the random policy succeeds only from a start next to the goal, the rest time out."""
    r = evaluate_reference(jax.random.key(5), "GridNav-Paper-8x8", "random", num_episodes=2000, max_steps=2)
    o = evaluate_reference(jax.random.key(5), "GridNav-Paper-8x8", "oracle", num_episodes=2000, max_steps=2)
    assert 0.0 < r["success_rate"] < o["success_rate"] < 1.0  # the oracle fails only if the goal is > 2 away
    for x in (r, o):
        assert x["timeout_rate"] == pytest.approx(1.0 - x["success_rate"], abs=1e-9)
    assert r["trajectory_length"] <= 2.0


# --------------------------------------------------------------------- the agent: greedy and sampled

AGENT_CFG = get_preset("smoke").validate()


def _agent(cfg=AGENT_CFG, logits=None, seed=0):
    """(agent_params, wm_params) at initialisation; with ``logits`` the policy head outputs exactly them."""
    env, params = envs.make(cfg.env_id)
    obs, _ = env.reset(jax.random.PRNGKey(0), params)
    k_wm, k_agent = jax.random.split(jax.random.PRNGKey(seed))
    wm = world_model.init_world_model(k_wm, cfg, obs.shape)
    ap = agent.init_agent_params(k_agent, cfg)
    if logits is not None:
        last = ap["policy"]["Dense_2"]
        ap["policy"]["Dense_2"] = {
            "kernel": jnp.zeros_like(last["kernel"]),
            "bias": jnp.asarray(logits, jnp.float32),
        }
    return ap, wm


@functools.lru_cache(maxsize=8)
def _eval_fn(cfg, sampled, num_episodes):
    return jax.jit(lambda k, ap, wm: evaluate.evaluate_agent(k, ap, wm, cfg, num_episodes, sampled=sampled))


def _old_greedy_act_fn(agent_params, wm_params, config):
    """``agent.act_fn`` as it was before ``sampled`` existed (the reference of 'unchanged')."""

    def act(carry, key, obs, env_state, first):
        map_state, prev_z, prev_action = carry
        c = agent.ActorCarry(env_state, obs, map_state, prev_z, prev_action, first, jnp.float32(0))
        z, u_enc, u_dyn, _, map_after, out = agent.forward(
            agent_params, wm_params, c, key, jnp.int32(0), config
        )
        action = jnp.argmax(out.logits).astype(jnp.int32)
        aux = {
            "u_enc": u_enc,
            "u_dyn": u_dyn,
            "u_map": out.u_map,
            "u_total": out.u_total,
            "map_norm": out.map_norm,
        }
        return action, (map_after, z, action), aux

    return act


@pytest.mark.parametrize("latent", ["mean", "sample"])
def test_greedy_evaluation_is_unchanged_by_the_sampled_argument(latent):
    """Greedy numbers, computed beside the sampled ones in one program (as ``row_fns.eval_row``
    does), are bit for bit those of the old greedy-only step compiled alone."""
    cfg = AGENT_CFG.replace(policy_latent=latent)
    ap, wm = _agent(cfg)
    key = jax.random.PRNGKey(7)
    env, params = envs.make(cfg.env_id)
    n = 64

    @functools.partial(jax.jit, static_argnums=3)
    def old(k, ap, wm, slots=True):  # evaluate_agent as it was (its map as slots, or dense)
        carry = agent.carry_init(cfg, slots=slots)
        m, aux = evaluate.run_episodes(k, env, params, _old_greedy_act_fn(ap, wm, cfg), carry, n)
        return {
            "avg_reward": jnp.mean(m.episode_return),
            "success_rate": jnp.mean(m.success.astype(jnp.float32)),
            "trajectory_length": jnp.mean(m.length.astype(jnp.float32)),
            "optimal_length": jnp.mean(m.optimal_length.astype(jnp.float32)),
            "path_efficiency": jnp.mean(m.path_efficiency),
            **{k: jnp.mean(v) for k, v in aux.items()},
        }

    @jax.jit
    def both(k, ap, wm):
        greedy = evaluate.evaluate_agent(k, ap, wm, cfg, n)
        return greedy, evaluate.evaluate_agent(k, ap, wm, cfg, n, sampled=True)

    want = jax.device_get(old(key, ap, wm))
    greedy, sampled = jax.device_get(both(key, ap, wm))
    assert {k: greedy[k] for k in want} == want  # bit for bit
    dense = jax.device_get(old(key, ap, wm, False))  # the dense map: the same numbers up to rounding
    for k in want:
        np.testing.assert_allclose(dense[k], want[k], rtol=1e-5, atol=1e-6, err_msg=k)
    assert set(greedy) == set(want) | {"timeout_rate"} and set(sampled) == set(greedy)
    assert sampled["optimal_length"] == greedy["optimal_length"]  # same key: the same starts and goals
    for f in (agent.act_fn, evaluate.evaluate_agent):
        assert inspect.signature(f).parameters["sampled"].default is False


def test_sampled_evaluation_of_a_certain_action_equals_greedy():
    ap, wm = _agent(logits=[-40.0, -40.0, 40.0, -40.0])  # pi(a = 2) = 1 to float precision
    key = jax.random.PRNGKey(3)
    greedy = jax.device_get(_eval_fn(AGENT_CFG, False, 64)(key, ap, wm))
    sampled = jax.device_get(_eval_fn(AGENT_CFG, True, 64)(key, ap, wm))
    assert sampled == greedy
    assert greedy["success_rate"] + greedy["timeout_rate"] == pytest.approx(1.0)


def test_sampled_evaluation_of_a_uniform_policy_is_a_random_walk():
    ap, wm = _agent(logits=[0.0, 0.0, 0.0, 0.0])
    act_s = agent.act_fn(ap, wm, AGENT_CFG, sampled=True)
    act_g = agent.act_fn(ap, wm, AGENT_CFG)
    env, params = envs.make(AGENT_CFG.env_id)
    obs, state = env.reset(jax.random.PRNGKey(1), params)
    carry = agent.carry_init(AGENT_CFG)
    keys = jax.random.split(jax.random.PRNGKey(2), 4000)

    def actions(act):
        return np.asarray(jax.jit(jax.vmap(lambda k: act(carry, k, obs, state, jnp.bool_(True))[0]))(keys))

    counts = np.bincount(actions(act_s), minlength=4)
    # 4000 draws of a uniform 4-way choice: each count is 1000 ± 27 (binomial std); allow > 4.5 std
    assert counts.sum() == 4000 and np.all(np.abs(counts - 1000) < 125), counts
    assert np.all(actions(act_g) == 0)  # greedy: argmax of equal logits is the first action, always
    # Whole episodes: the uniform sampled policy is the random reference policy in distribution
    # (same key: the same starts and goals), the greedy one walks into a wall.
    n = 1000
    key = jax.random.PRNGKey(11)
    sampled = jax.device_get(_eval_fn(AGENT_CFG, True, n)(key, ap, wm))
    greedy = jax.device_get(_eval_fn(AGENT_CFG, False, n)(key, ap, wm))
    rand = evaluate_reference(key, AGENT_CFG.env_id, "random", num_episodes=n)
    assert float(sampled["optimal_length"]) == pytest.approx(rand["optimal_length"])
    # success ~ 0.5 on either: the std of the difference of two 1000-episode rates is <= 0.023
    assert abs(float(sampled["success_rate"]) - rand["success_rate"]) < 0.1
    assert abs(float(sampled["trajectory_length"]) - rand["trajectory_length"]) < 4.0
    assert float(greedy["success_rate"]) < float(sampled["success_rate"]) - 0.2
    for ev in (sampled, greedy):
        assert float(ev["success_rate"]) + float(ev["timeout_rate"]) == pytest.approx(1.0)


def test_sampled_step_uses_independent_keys_for_latent_and_action():
    """policy_latent="sample": the latent comes from split(key)[0], the action from split(key)[1]."""
    cfg = AGENT_CFG.replace(policy_latent="sample")
    ap, wm = _agent(cfg, logits=[0.3, -0.2, 0.1, 0.0])
    env, params = envs.make(cfg.env_id)
    obs, state = env.reset(jax.random.PRNGKey(4), params)
    carry = agent.carry_init(cfg)
    act_s = jax.jit(agent.act_fn(ap, wm, cfg, sampled=True))
    act_g = jax.jit(agent.act_fn(ap, wm, cfg))
    for i in range(5):
        key = jax.random.PRNGKey(100 + i)
        k_z, k_act = jax.random.split(key)
        a_s, (_, z_s, _), _ = act_s(carry, key, obs, state, jnp.bool_(True))
        _, (_, z_g, _), _ = act_g(carry, k_z, obs, state, jnp.bool_(True))
        np.testing.assert_array_equal(np.asarray(z_s), np.asarray(z_g))  # the latent's key is k_z
        logits = jnp.asarray([0.3, -0.2, 0.1, 0.0])
        assert int(a_s) == int(distrax.Categorical(logits=logits).sample(seed=k_act))


def test_pipeline_evaluates_greedy_with_the_phase_key_and_sampled_with_a_folded_key():
    ap, wm = _agent()
    state = types.SimpleNamespace(agent_params=ap, wm_params=wm)
    key = jax.random.PRNGKey(9)
    cfg = AGENT_CFG.replace(eval_episodes=16)
    greedy, sampled = jax.device_get(jax.jit(lambda k: row_fns.eval_row(k, state, cfg))(key))
    # Two XLA programs may sum a diagnostic such as map_norm in another order (one ulp apart, seen
    # under load), so floats are compared to 1e-6; one episode of 16 more or less moves the success
    # rate by 0.0625, so another key cannot pass.
    _assert_same_metrics(greedy, jax.device_get(jax.jit(lambda k: algorithm.phase4(k, state, cfg))(key)))
    _assert_same_metrics(sampled, jax.device_get(_eval_fn(cfg, True, 16)(jax.random.fold_in(key, 1), ap, wm)))


def _assert_same_metrics(got: dict, want: dict) -> None:
    assert got.keys() == want.keys()
    for name in got:
        np.testing.assert_allclose(got[name], want[name], rtol=1e-6, atol=0, err_msg=name)
