"""Generic episode runner and reference-policy evaluation (DESIGN §5).

``run_episodes`` plays ``num_episodes`` independent episodes in parallel with any policy
written as a per-episode step function, for exactly ``params.max_steps`` steps inside one
``lax.scan`` with an "alive" mask (``env.reset`` + ``env.step_env``, no auto-reset).  It is
a pure function of its key, so it can be jitted (``env``, ``act_fn`` and ``num_episodes``
static, see ``run_episodes_jit``) or traced inside a larger jitted program.

The policy step ``act_fn(carry, key, obs, env_state, first) -> (action, new_carry, aux)``
sees one episode (it is vmapped over episodes):

* ``carry`` -- the policy's per-episode recurrent state (e.g. a neural map), any pytree;
* ``key``   -- a fresh PRNG key for this episode and step;
* ``obs``   -- float32[N, N, C], the observation the action responds to;
* ``env_state`` -- the ``EnvState`` (privileged; reference policies use it);
* ``first`` -- bool scalar, True on the episode's first step;
* ``aux``   -- dict of float scalars (may be empty) averaged over the episode's alive steps.

``carry_init`` is a single episode's initial carry, broadcast to every episode
(``jnp.broadcast_to``); a policy that needs per-episode random initialisation can do it in
``act_fn`` when ``first`` is True.  After an episode ends its env state, observation and
carry are frozen, so ``act_fn`` never sees a finished episode's successor states change.

Conventions (DESIGN §5): the return is undiscounted; ``length`` counts steps and equals the
step limit for failures; ``optimal_length`` is the BFS distance start -> goal;
``path_efficiency`` is ``optimal_length / length`` for successes and 0 for failures;
``timed_out`` marks the episodes the env truncated at the step limit without reaching the goal;
``timeout_rate`` (``summarize``) is their fraction.  GridNav episodes end only at the goal or
at the step limit, so there ``success_rate + timeout_rate == 1``.

The agent (``agent_act_fn``, ``evaluate_agent``) is evaluated two ways: greedy (the default:
argmax of pi, no epsilon; DESIGN §5's ``eval``) and sampled (``sampled=True``: actions drawn
from pi, no epsilon; ``eval_sampled``).  Both use the latent of ``config.policy_latent``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import distrax
import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs.grid_nav import EnvParams, EnvState, GridNav

ActFn = Callable[
    [Any, jax.Array, jax.Array, EnvState, jax.Array], tuple[jax.Array, Any, dict[str, jax.Array]]
]


class EpisodeMetrics(NamedTuple):
    """Per-episode results; every field has shape ``[num_episodes]``."""

    episode_return: jax.Array  # float32, undiscounted
    success: jax.Array  # bool, reached the goal within the step limit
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
    env: GridNav,
    env_params: EnvParams,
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
        success = success | (s.terminated & s.alive)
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


# DESIGN §5's name of each per-episode mean -> the ``EpisodeMetrics`` field it averages.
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
    """Means over episodes with DESIGN §5's names (plus the mean of every aux key, if given).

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
def _reference_runner(policy: str, num_episodes: int):
    """A jitted ``(key, params) -> EpisodeMetrics`` for a reference policy.

    The params are a traced argument, so one compile serves every value of the traceable
    fields (slip, rewards, density) of one static configuration.
    """
    env = GridNav()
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
    _, params = envs.make(env_id, **param_overrides)
    if isinstance(key, int | np.integer):
        key = jax.random.key(int(key))
    return summarize(_reference_runner(policy, num_episodes)(key, params))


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


# --------------------------------------------------------------------- the agent
def agent_act_fn(agent_params, wm_params, config, sampled: bool = False):
    """SHWM-NM policy step for ``run_episodes``, no epsilon, the latent of ``config.policy_latent``
    (the mean by default, as in training).

    Greedy (``sampled=False``, DESIGN §5's ``eval``): the argmax of pi; the step's key goes to
    ``ppo.agent_forward`` as is (it is used only for a sampled latent).  Sampled
    (``sampled=True``, ``eval_sampled``): the key is split in two, one for the latent and one
    for the action, drawn from ``distrax.Categorical(logits)`` (pi itself, not the
    epsilon-mixture of training).

    The carry is (map state, previous latent, previous action); aux holds the
    uncertainty components of each step and the map's mean feature norm.
    """
    from shwm_jax.core import ppo

    def act(carry, key, obs, env_state, first):
        map_state, prev_z, prev_action = carry
        c = ppo.ActorCarry(env_state, obs, map_state, prev_z, prev_action, first, jnp.float32(0))
        if sampled:
            k_z, k_act = jax.random.split(key)
        else:
            k_z, k_act = key, None  # greedy: the key exactly as before (the latent's only)
        z, u_enc, u_dyn, _, map_after, out = ppo.agent_forward(
            agent_params, wm_params, c, k_z, jnp.int32(0), config
        )
        if sampled:
            action = distrax.Categorical(logits=out.logits).sample(seed=k_act).astype(jnp.int32)
        else:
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


def agent_carry_init(config, slots: bool = False):
    """(empty map, previous latent, previous action) of an episode's start; ``slots`` holds the map as
    a ``neural_map.SlotMap`` (its written cells only: the same numbers, far less memory per episode),
    else as the dense ``MapState`` that ``trajectory`` and ``policy`` show."""
    from shwm_jax.core import neural_map, ppo

    m = ppo.map_size_for(config)
    if slots:
        empty = neural_map.init_slots(m, config.feature_dim, ppo.max_init_cells(config))
    else:
        empty = neural_map.init(m, config.feature_dim)
    return (empty, jnp.zeros((config.latent_dim,)), jnp.int32(0))


def evaluate_agent(
    key, agent_params, wm_params, config, num_episodes: int | None = None, sampled: bool = False
) -> dict:
    """Evaluation on ``config.eval_episodes`` fresh episodes (jittable, vmappable over seeds):
    greedy by default, actions drawn from pi with ``sampled=True`` (``agent_act_fn``).

    Returns jnp scalars: avg_reward, success_rate, trajectory_length, optimal_length,
    path_efficiency, timeout_rate and the mean (over each episode's steps, then episodes) of
    u_enc, u_dyn, u_map, u_total and map_norm.
    """
    env, params = envs.make(config.env_id)
    n = config.eval_episodes if num_episodes is None else num_episodes
    act = agent_act_fn(agent_params, wm_params, config, sampled=sampled)
    metrics, aux = run_episodes(key, env, params, act, agent_carry_init(config, slots=True), n)
    return {
        **summarize_jnp(metrics),
        **{k: jnp.mean(v) for k, v in aux.items()},
    }


def summarize_jnp(metrics: EpisodeMetrics) -> dict:
    """``summarize`` in jnp (traceable; float32 means, without aux)."""
    return _means(metrics, lambda x: jnp.mean(x.astype(jnp.float32)))

