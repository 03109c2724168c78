"""Episode runner and reference-policy evaluation (docs/design.md §5).

``run_episodes`` plays ``num_episodes`` episodes in parallel for exactly ``max_steps`` steps in
one ``lax.scan`` with an "alive" mask (no auto-reset; a finished episode's state, observation
and carry are frozen); a pure function of its key.  A policy is a per-episode step
``act_fn(carry, key, obs[N, N, C], env_state, first) -> (action, carry, aux)`` (vmapped over
episodes; ``aux``: float scalars averaged over the alive steps), started from ``carry_init``.
Conventions: undiscounted return; ``length`` = the step limit for failures; ``optimal_length``
= the shortest path start -> goal; ``path_efficiency`` = optimal / length for successes, else
0; success = ``env.is_success`` on the ending step; on GridNav ``success_rate + timeout_rate == 1``
(MiniGrid's Memory also ends, unsuccessfully, at the wrong object).  ``evaluate_agent`` runs the agent
(``agent.act_fn``) greedily (argmax of pi, no epsilon: ``eval``) or sampled from pi
(``eval_sampled``); ``evaluate_reference`` the random and oracle policies.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs.grid_nav import EnvParams, EnvState, GridNav
from envs.minigrid import MiniGrid, MiniGridParams
from shwm_jax.core import agent

ActFn = Callable[
    [Any, jax.Array, jax.Array, EnvState, jax.Array], tuple[jax.Array, Any, dict[str, jax.Array]]
]


class EpisodeMetrics(NamedTuple):
    """Per-episode results; every field has shape ``[num_episodes]``."""

    episode_return: jax.Array  # float32, undiscounted
    success: jax.Array  # bool, reached the goal within the step limit (``env.is_success``)
    length: jax.Array  # int32, steps taken (the step limit for failures)
    optimal_length: jax.Array  # int32, BFS shortest-path length from the start
    path_efficiency: jax.Array  # float32, optimal/length for successes, 0 for failures
    timed_out: jax.Array  # bool, truncated at the step limit without reaching the goal


def _select(mask: jax.Array, new: Any, old: Any) -> Any:
    """Per-episode ``where(mask, new, old)`` over pytrees with a leading episode axis."""

    def sel(a, b):
        m = mask.reshape(mask.shape + (1,) * (a.ndim - 1))
        return jnp.where(m, a, b)

    return jax.tree.map(sel, new, old)


class Step(NamedTuple):
    """One step of ``scan_episodes`` as its ``observe`` sees it (before finished episodes are frozen)."""

    obs: jax.Array  # the observation the action responds to
    state: EnvState  # the env state before the step
    action: jax.Array
    new_carry: Any  # the policy's carry after the step (not yet frozen for finished episodes)
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    alive: jax.Array  # the episode was still running at this step
    aux: dict[str, jax.Array]


def scan_episodes(policy, step, env_params, obs, state, carry, keys, split_key, observe, acc):
    """The masked episode scan of ``run_episodes`` and ``trajectory.record_episodes``.

    ``policy(carry, k_act, obs, state, first) -> (action, new_carry, aux)`` and ``step(k_env, state,
    action, env_params)`` (``env.step_env``) act on one episode or, vmapped, on a batch; ``obs``,
    ``state`` and ``carry`` start the episodes (alive, first step).  One step per key of ``keys``;
    ``split_key(k) -> (k_act, k_env)``.  After an episode ends its observation, env state and carry
    are frozen.  ``observe(acc, Step) -> (acc, y)`` folds every step into ``acc`` and emits ``y``
    (stacked over steps).  Returns ``(final env state, acc, ys)``.
    """
    alive0 = jnp.ones(jnp.shape(state.time), jnp.bool_)

    def body(c, k):
        obs, state, carry, alive, first, acc = c
        k_act, k_env = split_key(k)
        action, new_carry, aux = policy(carry, k_act, obs, state, first)
        new_obs, new_state, reward, terminated, truncated, _ = step(k_env, state, action, env_params)
        acc, y = observe(acc, Step(obs, state, action, new_carry, reward, terminated, truncated, alive, aux))
        obs = _select(alive, new_obs, obs)
        state = _select(alive, new_state, state)
        carry = _select(alive, new_carry, carry)
        alive = alive & ~(terminated | truncated)
        return (obs, state, carry, alive, jnp.zeros_like(first), acc), y

    (_, final, _, _, _, acc), ys = jax.lax.scan(body, (obs, state, carry, alive0, alive0, acc), keys)
    return final, acc, ys


def run_episodes(
    key: jax.Array,
    env: GridNav | MiniGrid,
    env_params: EnvParams | MiniGridParams,
    act_fn: ActFn,
    carry_init: Any,
    num_episodes: int,
) -> tuple[EpisodeMetrics, dict[str, jax.Array]]:
    """Run ``num_episodes`` episodes in parallel for ``env_params.max_steps`` steps.

    Returns ``(metrics, aux)``: ``EpisodeMetrics`` with ``[num_episodes]`` arrays and a dict
    mapping each key of ``act_fn``'s aux output to its per-episode mean over alive steps
    (shape ``[num_episodes]``).
    """
    if not isinstance(num_episodes, int) or num_episodes < 1:
        raise ValueError(f"num_episodes={num_episodes!r} is invalid; allowed: an integer >= 1")
    e = num_episodes
    k_reset, k_run = jax.random.split(key)
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, e), env_params)
    carry = jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x), (e, *jnp.shape(x))), carry_init)
    policy = jax.vmap(act_fn)
    step = jax.vmap(env.step_env, in_axes=(0, 0, 0, None))

    first0 = jnp.ones((e,), jnp.bool_)
    keys0 = jax.random.split(k_run, (e, 2))[:, 0]
    _, _, aux_shape = jax.eval_shape(policy, carry, keys0, obs, state, first0)
    aux0 = jax.tree.map(lambda s: jnp.zeros((e,), jnp.float32), aux_shape)
    for name, s in aux_shape.items():
        if s.shape != (e,):
            raise ValueError(f"act_fn aux[{name!r}] must be a scalar per episode; got shape {s.shape[1:]}")

    def split_key(k):
        ks = jax.random.split(k, (e, 2))
        return ks[:, 0], ks[:, 1]

    def observe(acc, s: Step):
        ret, success, timed_out, aux_sum = acc
        alive_f = s.alive.astype(jnp.float32)
        ret = ret + s.reward * alive_f
        success = success | (env.is_success(s.terminated, s.reward) & s.alive)
        timed_out = timed_out | (s.truncated & s.alive)
        aux_sum = jax.tree.map(lambda t, a: t + a.astype(jnp.float32) * alive_f, aux_sum, s.aux)
        return (ret, success, timed_out, aux_sum), None

    zeros_f, zeros_b = jnp.zeros((e,), jnp.float32), jnp.zeros((e,), jnp.bool_)
    step_keys = jax.random.split(k_run, env_params.max_steps)
    final, (ret, success, timed_out, aux_sum), _ = scan_episodes(
        policy, step, env_params, obs, state, carry, step_keys, split_key, observe,
        (zeros_f, zeros_b, zeros_b, aux0),
    )  # fmt: skip
    # Every episode has ended: truncation fires at time == max_steps, so time is the length.
    length = final.time.astype(jnp.int32)
    optimal = final.episode_optimal_steps.astype(jnp.int32)
    efficiency = jnp.where(success, optimal / jnp.maximum(length, 1), 0.0).astype(jnp.float32)
    metrics = EpisodeMetrics(ret, success, length, optimal, efficiency, timed_out)
    aux = jax.tree.map(lambda s: s / jnp.maximum(length, 1).astype(jnp.float32), aux_sum)
    return metrics, aux


run_episodes_jit = jax.jit(run_episodes, static_argnames=("env", "act_fn", "num_episodes"))
run_episodes_jit.__doc__ = "``jax.jit(run_episodes)`` with ``env``, ``act_fn`` and ``num_episodes`` static."


# docs/design.md §5's name of each per-episode mean -> the ``EpisodeMetrics`` field it averages.
SUMMARY_FIELDS = {
    "avg_reward": "episode_return",
    "success_rate": "success",
    "trajectory_length": "length",
    "optimal_length": "optimal_length",
    "path_efficiency": "path_efficiency",
    "timeout_rate": "timed_out",
}


def _means(metrics: EpisodeMetrics, mean: Callable) -> dict:
    return {name: mean(getattr(metrics, field)) for name, field in SUMMARY_FIELDS.items()}


def summarize(metrics: EpisodeMetrics, aux: dict[str, jax.Array] | None = None) -> dict[str, float]:
    """Means over episodes with docs/design.md §5's names (plus the mean of every aux key, if given).

    ``avg_reward`` (undiscounted return), ``success_rate`` (fraction in [0, 1]),
    ``trajectory_length``, ``optimal_length``, ``path_efficiency``, ``timeout_rate`` (fraction
    of episodes truncated at the step limit without success).  Host numpy means (of bools and
    integers in float64); ``summarize_jnp`` is the traceable float32 twin.
    """
    out = _means(jax.device_get(metrics), lambda x: float(np.mean(x)))
    for name, value in (jax.device_get(aux) or {}).items():
        out[name] = float(np.mean(value))
    return out


@functools.lru_cache(maxsize=16)
def _reference_runner(policy: str, num_episodes: int, env: GridNav | MiniGrid):
    """A jitted ``(key, params) -> EpisodeMetrics`` for a reference policy on ``env``.

    The params are a traced argument, so one compile serves every value of the traceable
    fields (slip, rewards, density) of one static configuration.
    """
    policy_fn = envs.REFERENCE_POLICIES[policy]

    def run(key, params):
        def act_fn(carry, key, obs, state, first):
            del obs, first
            return policy_fn(key, state, params), carry, {}

        return run_episodes(key, env, params, act_fn, (), num_episodes)[0]

    return jax.jit(run)


def evaluate_reference(
    key: jax.Array | int, env_id: str, policy: str, num_episodes: int = 1000, **param_overrides
) -> dict[str, float]:
    """Evaluate a reference policy (``"random"`` or ``"oracle"``) on a preset; returns ``summarize``'s dict.

    ``key`` is a PRNG key or an int seed; ``param_overrides`` replace fields of the
    preset's ``EnvParams`` (e.g. ``slip_prob=0.0``).
    """
    if policy not in envs.REFERENCE_POLICIES:
        raise ValueError(f"unknown policy {policy!r}; allowed: {', '.join(envs.REFERENCE_POLICIES)}")
    if not isinstance(num_episodes, int) or num_episodes < 1:
        raise ValueError(f"num_episodes={num_episodes!r} is invalid; allowed: an integer >= 1")
    env, params = envs.make(env_id, **param_overrides)
    if isinstance(key, int | np.integer):
        key = jax.random.key(int(key))
    return summarize(_reference_runner(policy, num_episodes, env)(key, params))


__all__ = [
    "EpisodeMetrics",
    "evaluate_agent",
    "evaluate_reference",
    "run_episodes",
    "run_episodes_jit",
    "scan_episodes",
    "summarize",
    "summarize_jnp",
]


def evaluate_agent(
    key, agent_params, wm_params, config, num_episodes: int | None = None, sampled: bool = False
) -> dict:
    """Evaluation on ``config.eval_episodes`` fresh episodes (jittable, vmappable over seeds):
    greedy by default, actions drawn from pi with ``sampled=True`` (``agent.act_fn``).

    Returns jnp scalars: avg_reward, success_rate, trajectory_length, optimal_length,
    path_efficiency, timeout_rate and the mean (over each episode's steps, then episodes) of
    u_enc, u_dyn, u_map, u_total and map_norm.
    """
    env, params = config.make_env()
    n = config.eval_episodes if num_episodes is None else num_episodes
    act = agent.act_fn(agent_params, wm_params, config, sampled=sampled)
    metrics, aux = run_episodes(key, env, params, act, agent.carry_init(config, slots=True), n)
    return {
        **summarize_jnp(metrics),
        **{k: jnp.mean(v) for k, v in aux.items()},
    }


def summarize_jnp(metrics: EpisodeMetrics) -> dict:
    """``summarize`` in jnp (traceable; float32 means, without aux)."""
    return _means(metrics, lambda x: jnp.mean(x.astype(jnp.float32)))
