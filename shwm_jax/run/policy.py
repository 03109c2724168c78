"""A trained agent as a policy object: ``load_policy(run_dir, seed=0)`` (a full gymnasium loop is in
docs/cli.md)::

    policy = load_policy("runs/full-shwm-nm-GridNav-Paper-8x8", seed=0)   # greedy; sampled=True: a ~ pi
    state = policy.reset(jax.random.key(0))
    action, state = policy.act(key, obs, state)          # obs [N, N, C] or [B, N, N, C]
    action, state = policy.act(key, obs, state, cell=info["agent_pos"])   # MiniGrid's egocentric view

``reset(key) -> PolicyState`` and ``act(key, obs, state) -> (action, state)`` are pure and jittable
(``act`` is jitted); a batch ``[B, N, N, C]`` needs ``reset(key, num_envs=B)`` (``act`` splits
``key`` per row), and with ``GridNavVectorEnv``'s same-step autoreset ``state = policy.reset_done(state,
terminated | truncated)`` after every step.  The step is ``agent.act_fn``'s (docs/design.md §3
order, no epsilon, ``config.policy_latent``): greedy = ``eval``, sampled = ``eval_sampled``.  It
needs only observations: the agent's cell is the argmax of channel 0, the map's start cell the one
at the episode's first observation.  On a MiniGrid task's egocentric view the observation does not
hold the agent's cell: ``act`` then needs ``cell`` (int32[2] (row, col), or [B, 2]), which the
gymnasium env gives as ``info["agent_pos"]`` (the functional env: ``state.agent_pos``); ``obs`` may
be MiniGrid's own observation, the gymnasium dict ``{"image", "direction"}``, or the float planes
``env.get_obs`` returns.  ``PolicyState``: map, previous latent and action, start cell,
first-observation flag, latest U_enc, U_dyn, U_map, U_total; for a baseline (``ppo-mlp``,
``ppo-gru``, ``ppo-gru-rnd``: its saved agent is the GRU net, RND's networks only train) ``map`` holds
the GRU state and the U's are NaN.  Works on any env with the trained
``Policy.obs_shape``.  Notes: docs/design-choices.md, "shwm_jax.run.policy".
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

import envs
from shwm_jax.core import agent, neural_map
from shwm_jax.core.config import Config

__all__ = ["Policy", "PolicyState", "agent_cell", "from_params", "load_policy"]


@struct.dataclass
class PolicyState:
    """The policy's per-episode recurrent state (a pytree; a leading axis for batches)."""

    map: neural_map.MapState  # a baseline's memory instead: ppo-gru's hidden state [H] (ppo-mlp: unused)
    prev_z: jax.Array  # float32[latent_dim], z of the previous step (a baseline: unused [1])
    prev_action: jax.Array  # int32, the previous action
    start: jax.Array  # int32[2], the agent's cell at the episode's first observation
    first: jax.Array  # bool, the next observation is an episode's first
    u_enc: jax.Array  # float32, uncertainty components of the latest step (0 before the first; NaN
    # after it for a baseline, which has none)
    u_dyn: jax.Array
    u_map: jax.Array
    u_total: jax.Array


def agent_cell(obs: jax.Array) -> jax.Array:
    """int32[2] (row, col) of the agent in one observation ``[N, N, C]``: the argmax of channel 0."""
    n = obs.shape[-2]
    flat = jnp.argmax(obs[..., 0].reshape(-1))
    return jnp.stack([flat // n, flat % n]).astype(jnp.int32)


def _fake_env_state(pos, start, n: int) -> envs.EnvState:
    """An ``EnvState`` with the two fields the agent's step reads (``agent_pos``, ``start_pos``: the
    map cell, ``agent.forward``); the others are zeros and never read (the policy is not privileged)."""
    zero_i = jnp.int32(0)
    return envs.EnvState(
        agent_pos=pos,
        goal_pos=jnp.zeros((2,), jnp.int32),
        start_pos=start,
        walls=jnp.zeros((n, n), jnp.bool_),
        time=zero_i,
        episode_return=jnp.float32(0.0),
        episode_optimal_steps=zero_i,
    )


def _fresh(config: Config) -> PolicyState:

    map_state, prev_z, prev_action = agent.carry_init(config)
    zero = jnp.float32(0.0)
    return PolicyState(
        map=map_state,
        prev_z=prev_z.astype(jnp.float32),
        prev_action=prev_action,
        start=jnp.zeros((2,), jnp.int32),
        first=jnp.bool_(True),
        u_enc=zero,
        u_dyn=zero,
        u_map=zero,
        u_total=zero,
    )


def _act_one(policy: Policy, key, obs, state: PolicyState, cell=None):

    obs = jnp.asarray(obs, jnp.float32)
    pos = agent_cell(obs) if cell is None else jnp.asarray(cell, jnp.int32)
    start = jnp.where(state.first, pos, state.start)
    env_state = _fake_env_state(pos, start, obs.shape[-2])
    act = agent.act_fn(policy.agent_params, policy.wm_params, policy.config, sampled=policy.sampled)
    carry = (state.map, state.prev_z, state.prev_action)
    action, (map_after, z, _), aux = act(carry, key, obs, env_state, state.first)
    nan = jnp.float32(jnp.nan)  # a baseline's step has no uncertainty (no aux)
    new = PolicyState(
        map=map_after,
        prev_z=z,
        prev_action=action,
        start=start,
        first=jnp.bool_(False),
        u_enc=aux.get("u_enc", nan),
        u_dyn=aux.get("u_dyn", nan),
        u_map=aux.get("u_map", nan),
        u_total=aux.get("u_total", nan),
    )
    return action, new


def _act(policy: Policy, key, obs, state: PolicyState, cell=None):
    if isinstance(obs, dict):  # MiniGrid's own observation (the gymnasium dict)
        obs = envs.minigrid.planes_from_minigrid(obs["image"], obs["direction"], policy.config.env_params)
    obs = jnp.asarray(obs)
    if obs.shape[-3:] != tuple(policy.obs_shape) or obs.ndim not in (3, 4):
        raise ValueError(
            f"observation shape {tuple(obs.shape)} does not fit this policy; allowed: "
            f"{tuple(policy.obs_shape)} (one observation) or [B, *{tuple(policy.obs_shape)}] (a batch)"
        )
    if cell is None and policy.config.observation_kind.startswith("egocentric"):
        raise ValueError(
            "this policy sees MiniGrid's egocentric view, which does not show the agent's cell that its "
            "map writes at; allowed: act(key, obs, state, cell=info['agent_pos']) with the cell "
            "int32[2] (row, col), or [B, 2] for a batch (the functional env: state.agent_pos)"
        )
    if cell is not None and jnp.shape(cell) != obs.shape[:-3] + (2,):
        raise ValueError(
            f"cell of shape {tuple(jnp.shape(cell))} does not fit observations of shape {tuple(obs.shape)}; "
            f"allowed: {obs.shape[:-3] + (2,)} (row, col)"
        )
    if obs.ndim == 3:
        return _act_one(policy, key, obs, state, cell)
    keys = jax.random.split(key, obs.shape[0])
    if cell is None:
        return jax.vmap(lambda k, o, s: _act_one(policy, k, o, s))(keys, obs, state)
    return jax.vmap(lambda k, o, s, c: _act_one(policy, k, o, s, c))(keys, obs, state, jnp.asarray(cell))


_act_jit = jax.jit(_act)


@struct.dataclass
class Policy:
    """A trained SHWM-NM agent of one seed (module docstring).  A pytree: ``jax.jit`` takes it as an
    argument (the numeric config leaves stay traced, as in training)."""

    agent_params: Any
    wm_params: Any
    config: Config
    sampled: bool = struct.field(pytree_node=False, default=False)
    seed: int = struct.field(pytree_node=False, default=0)
    obs_shape: tuple = struct.field(pytree_node=False, default=(8, 8, 3))

    def reset(self, key: jax.Array | None = None, num_envs: int | None = None) -> PolicyState:
        """The state at an episode's start (``num_envs``: a batch of them).  ``key`` is accepted for the
        gymnax-style signature; the initial state is deterministic."""
        del key
        one = _fresh(self.config)
        if num_envs is None:
            return one
        return jax.tree.map(lambda x: jnp.broadcast_to(x, (int(num_envs), *jnp.shape(x))), one)

    def act(self, key: jax.Array, obs, state: PolicyState, cell=None) -> tuple[jax.Array, PolicyState]:
        """``(action int32, new state)`` for one observation ``[N, N, C]`` or a batch ``[B, N, N, C]``
        (or MiniGrid's dict observation); ``cell``: the agent's (row, col), required on MiniGrid's
        egocentric view (module docstring)."""
        return _act_jit(self, key, obs, state, cell)

    def reset_done(self, state: PolicyState, done) -> PolicyState:
        """``state`` with the rows where ``done`` (bool ``[B]``, or a scalar) back at an episode's start."""
        done = jnp.asarray(done, jnp.bool_)
        fresh = self.reset(num_envs=done.shape[0] if done.ndim else None)

        def sel(a, b):
            m = done.reshape(done.shape + (1,) * (a.ndim - done.ndim))
            return jnp.where(m, a, b)

        return jax.tree.map(sel, fresh, state)

    @property
    def greedy(self) -> bool:
        return not self.sampled


def from_params(agent_params, wm_params, config: Config, *, sampled: bool = False, seed: int = 0) -> Policy:
    """A ``Policy`` from one seed's parameters (e.g. ``TrainOutput`` rows, or ``SavedRun.params``)."""
    obs_shape = tuple(int(s) for s in config.env_params.obs_shape)
    return Policy(agent_params, wm_params, config, sampled=bool(sampled), seed=int(seed), obs_shape=obs_shape)


def load_policy(run_dir, seed: int = 0, sampled: bool = False) -> Policy:
    """The saved agent of ``seed`` in a run directory (``saved_agent.load_run``), greedy by default,
    actions drawn from pi with ``sampled=True``.  Raises ``saved_agent.AgentLoadError`` (one line)."""
    from shwm_jax.run import saved_agent

    run = saved_agent.load_run(run_dir)
    agent_params, wm_params = run.params(seed)
    return from_params(agent_params, wm_params, run.config, sampled=sampled, seed=seed)
