"""Reference policies for evaluation: uniform ``random`` and ``oracle``.

Both act on the environment *state* (the oracle is privileged: it sees the walls and
the goal), serve GridNav and the MiniGrid tasks (``envs.minigrid``), are pure and jittable,
and take a PRNG key so every policy shares one call signature
``policy(key, state, params) -> int32 action``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import layouts, minigrid
from envs.grid_nav import ACTION_DELTAS, NUM_ACTIONS, EnvParams, EnvState


def random_policy(key: jax.Array, state: EnvState, params: EnvParams) -> jax.Array:
    """Uniform over the env's actions (GridNav's four, MiniGrid's six)."""
    if isinstance(params, minigrid.MiniGridParams):
        return minigrid.random_policy(key, state, params)
    del state, params
    return jax.random.randint(key, (), 0, NUM_ACTIONS)


def goal_distance_map(state: EnvState, params: EnvParams) -> jax.Array:
    """int32[N, N] shortest-path distance of each cell to the goal (walls: N*N)."""
    n = params.size
    if params.layout == "empty":
        idx = jnp.arange(n)
        d = jnp.abs(idx - state.goal_pos[0])[:, None] + jnp.abs(idx - state.goal_pos[1])[None, :]
        return jnp.where(state.walls, n * n, d).astype(jnp.int32)
    return layouts.distance_map(state.walls, state.goal_pos)


def oracle_policy(key: jax.Array, state: EnvState, params: EnvParams) -> jax.Array:
    """Greedy on the BFS distance map: always a step along a shortest path.

    It re-plans from the current cell every step, so under slip it recovers.  Ties are
    broken by action order (up, down, left, right).  On a MiniGrid task:
    ``envs.minigrid.oracle_policy`` (a shortest path over cell and heading).
    """
    if isinstance(params, minigrid.MiniGridParams):
        return minigrid.oracle_policy(key, state, params)
    del key
    dist = goal_distance_map(state, params)
    nxt = state.agent_pos[None, :] + jnp.asarray(ACTION_DELTAS)
    nxt = jnp.clip(nxt, 0, params.size - 1)
    return jnp.argmin(dist[nxt[:, 0], nxt[:, 1]]).astype(jnp.int32)


REFERENCE_POLICIES = {"random": random_policy, "oracle": oracle_policy}
