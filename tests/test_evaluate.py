"""Tests of the generic episode runner and reference-policy evaluation (shwm_jax/evaluate.py)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from shwm_jax.evaluate import EpisodeMetrics, evaluate_reference, run_episodes_jit, summarize

KEYS = ("avg_reward", "success_rate", "trajectory_length", "optimal_length", "path_efficiency")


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


def test_random_policy_partially_succeeds(paper_random, paper_oracle):
    r = paper_random
    assert 0.0 < r["success_rate"] < 1.0
    assert r["trajectory_length"] > paper_oracle["trajectory_length"]
    assert 0.0 < r["path_efficiency"] < r["success_rate"]
    # Same key -> same episodes' starts and goals as the oracle run.
    assert r["optimal_length"] == paper_oracle["optimal_length"]
    assert r["avg_reward"] < paper_oracle["avg_reward"]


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
