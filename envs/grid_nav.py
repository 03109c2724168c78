"""GridNav: the paper's partially observable grid-navigation task in pure JAX.

Paper §3.1 (Eq. 1-4) and §3.3.1; docs/design.md §2 pins the details.  The API follows gymnax: an
environment object without state, explicit ``EnvParams`` and ``step = step_env + reset_env +
select``::

    env, params = envs.make("GridNav-Paper-8x8")
    obs, state = env.reset(key, params)
    obs, state, reward, terminated, truncated, info = env.step(key, state, action, params)

Everything is jittable and vmappable; no Python control flow depends on traced values.
Observation noise (channel 2, ``U(0, noise_scale)``) is one field per ``step`` call, shared by
``info["final_obs"]`` and the next episode's first observation on an episode-ending step, from a
counter-based hash of one ``jax.random`` seed; slip uses one uniform ``u`` (action replaced when
``u < slip_prob``, by ``floor(4 u / slip_prob)``); ``optimal_steps`` is the BFS distance.  Why:
docs/design-choices.md, "envs.grid_nav".
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import layouts

NUM_ACTIONS = 4
# 0 up (row-1), 1 down (row+1), 2 left (col-1), 3 right (col+1)
ACTION_DELTAS = np.array([[-1, 0], [1, 0], [0, -1], [0, 1]], dtype=np.int32)
ACTION_NAMES = ("up", "down", "left", "right")
CHANNEL_NAMES = ("agent", "goal", "noise", "walls")  # obs channels; walls only with inner walls


@struct.dataclass
class EnvState:
    """State of one episode (a pytree; vmap adds a leading axis to every field)."""

    agent_pos: jax.Array  # int32[2] (row, col)
    goal_pos: jax.Array  # int32[2]
    start_pos: jax.Array  # int32[2]
    walls: jax.Array  # bool[N, N]
    time: jax.Array  # int32, steps taken in this episode
    episode_return: jax.Array  # float32, undiscounted return so far
    episode_optimal_steps: jax.Array  # int32, BFS distance start -> goal of this episode


def _is_concrete_number(x: Any) -> bool:
    return isinstance(x, int | float | np.integer | np.floating) and not isinstance(x, bool)


@struct.dataclass
class EnvParams:
    """Environment parameters.

    Static fields (``pytree_node=False``) change shapes or Python control flow and
    trigger recompilation; traceable fields are leaves, so they can be vmapped
    (a sweep over ``slip_prob`` compiles once).
    """

    size: int = struct.field(pytree_node=False, default=8)
    max_steps: int = struct.field(pytree_node=False, default=50)
    view_radius: int | None = struct.field(pytree_node=False, default=None)
    layout: str = struct.field(pytree_node=False, default="empty")
    goal_reward: float = 10.0
    step_penalty: float = -0.01
    noise_scale: float = 0.1
    slip_prob: float = 0.0
    obstacle_density: float = 0.0

    def __post_init__(self):
        # Static fields are always Python values; traceable ones are checked only when
        # concrete (unflattening inside jit/vmap passes tracers).
        if not isinstance(self.size, int) or self.size < 5:
            raise ValueError(f"EnvParams.size={self.size!r} is invalid; allowed: an integer >= 5")
        if not isinstance(self.max_steps, int) or self.max_steps < 1:
            raise ValueError(f"EnvParams.max_steps={self.max_steps!r} is invalid; allowed: an integer >= 1")
        if self.view_radius is not None and (not isinstance(self.view_radius, int) or self.view_radius < 0):
            raise ValueError(
                f"EnvParams.view_radius={self.view_radius!r} is invalid; allowed: None (full view) "
                "or an integer >= 0"
            )
        if self.layout not in layouts.LAYOUTS:
            raise ValueError(
                f"EnvParams.layout={self.layout!r} is not a layout; allowed: {', '.join(layouts.LAYOUTS)}"
            )
        for name in ("slip_prob", "obstacle_density"):
            v = getattr(self, name)
            if _is_concrete_number(v) and not (0.0 <= v <= 1.0):
                raise ValueError(f"EnvParams.{name}={v!r} is out of range; allowed: [0, 1]")
        if _is_concrete_number(self.noise_scale) and self.noise_scale < 0:
            raise ValueError(f"EnvParams.noise_scale={self.noise_scale!r} is out of range; allowed: >= 0")

    @property
    def num_channels(self) -> int:
        return 4 if layouts.has_inner_walls(self.layout) else 3

    @property
    def obs_shape(self) -> tuple[int, int, int]:
        return (self.size, self.size, self.num_channels)

    @property
    def channel_names(self) -> tuple[str, ...]:
        """The observation's channels in order (Fig. 7's legend): agent, goal, noise[, walls]."""
        return CHANNEL_NAMES[: self.num_channels]

    @property
    def num_actions(self) -> int:
        return NUM_ACTIONS

    @property
    def action_names(self) -> tuple[str, ...]:
        return ACTION_NAMES

    @property
    def obs_high(self) -> float:
        """Upper bound of every observation entry (the gymnasium Box): the noise lies in [0, noise_scale)."""
        return max(1.0, float(self.noise_scale))


def _one_hot_cell(pos: jax.Array, size: int) -> jax.Array:
    idx = jnp.arange(size)
    return ((idx == pos[0])[:, None] & (idx == pos[1])[None, :]).astype(jnp.float32)


def _view_mask(pos: jax.Array, size: int, radius: int) -> jax.Array:
    """bool[N, N]: the (2k+1)^2 window of radius ``k`` around ``pos`` (cells outside the grid cut)."""
    idx = jnp.arange(size)
    rows = jnp.abs(idx - pos[0]) <= radius
    cols = jnp.abs(idx - pos[1]) <= radius
    return rows[:, None] & cols[None, :]


def _sample_cell(key: jax.Array, mask: jax.Array) -> jax.Array:
    """Uniform cell among ``mask`` (bool[N, N], at least one True) -> int32[2]."""
    n = mask.shape[0]
    flat = mask.reshape(-1)
    count = jnp.sum(flat, dtype=jnp.int32)
    i = jax.random.randint(key, (), 0, jnp.maximum(count, 1))
    cell = jnp.argmax(jnp.cumsum(flat, dtype=jnp.int32) > i).astype(jnp.int32)
    return jnp.stack([cell // n, cell % n])


class GridNav:
    """The GridNav environment family (one object serves every ``EnvParams``)."""

    num_actions: int = NUM_ACTIONS

    # The object holds no state, so all instances are interchangeable: equal and equally
    # hashed, so a jit with the env as a static argument compiles once, not once per
    # ``envs.make`` call.
    def __eq__(self, other: object) -> bool:
        return type(other) is type(self)

    def __hash__(self) -> int:
        return hash(type(self))

    @staticmethod
    def default_params() -> EnvParams:
        return EnvParams()

    # ------------------------------------------------------------------ reset
    def reset_env(self, key: jax.Array, params: EnvParams) -> EnvState:
        """A fresh episode's state (no observation): walls, distinct start and goal."""
        n = params.size
        k_walls, k_cells = jax.random.split(key)
        if params.layout == "empty":
            walls = layouts.border_walls(n)
            m = n - 2
            f = m * m
            ij = jax.random.randint(k_cells, (2,), 0, jnp.array([f, f - 1]))
            i, j = ij[0], ij[1] + (ij[1] >= ij[0])
            start = jnp.stack([1 + i // m, 1 + i % m]).astype(jnp.int32)
            goal = jnp.stack([1 + j // m, 1 + j % m]).astype(jnp.int32)
            opt = jnp.sum(jnp.abs(start - goal)).astype(jnp.int32)
        elif params.layout == "four_rooms":  # every free cell is reachable; the distance in closed form
            walls = layouts.four_rooms_walls(k_walls, n)
            k_start, k_goal = jax.random.split(k_cells)
            start = _sample_cell(k_start, ~walls)
            goal = _sample_cell(k_goal, ~walls & ~(_one_hot_cell(start, n) > 0))
            opt = layouts.four_rooms_distance(walls, start, goal)
        else:
            walls = layouts.make_walls(k_walls, n, params.layout, params.obstacle_density)
            border = layouts.border_walls(n)
            # Fewer than two free cells cannot hold a distinct start and goal.
            walls = jnp.where(jnp.sum(~walls) < 2, border, walls)
            k_start, k_goal = jax.random.split(k_cells)
            start = _sample_cell(k_start, ~walls)
            dist = layouts.distance_map(walls, start)
            reach = (dist < n * n) & (dist > 0)
            # An isolated start (only possible with obstacles) falls back to the empty room.
            isolated = ~jnp.any(reach)
            walls = jnp.where(isolated, border, walls)
            reach = jnp.where(isolated, ~border & ~(_one_hot_cell(start, n) > 0), reach)
            goal = _sample_cell(k_goal, reach)
            manhattan = jnp.sum(jnp.abs(start - goal))
            opt = jnp.where(isolated, manhattan, dist[goal[0], goal[1]]).astype(jnp.int32)
        return EnvState(
            agent_pos=start,
            goal_pos=goal,
            start_pos=start,
            walls=walls,
            time=jnp.int32(0),
            episode_return=jnp.float32(0.0),
            episode_optimal_steps=opt,
        )

    def reset(self, key: jax.Array, params: EnvParams | None = None) -> tuple[jax.Array, EnvState]:
        params = self.default_params() if params is None else params
        k_reset, k_noise = jax.random.split(key)
        state = self.reset_env(k_reset, params)
        return self.get_obs(state, self.noise(k_noise, params), params), state

    # ------------------------------------------------------------ observation
    def noise(self, key: jax.Array, params: EnvParams) -> jax.Array:
        """Channel 2 of the observation: U[0, noise_scale), float32[N, N] (docs/design-choices.md)."""
        n = params.size
        seed = jax.random.bits(key, (), jnp.uint32)
        x = seed + jnp.arange(n * n, dtype=jnp.uint32) * jnp.uint32(0x9E3779B9)
        # lowbias32 (C. Wellons, "Prospecting for hash functions"): a bijective 32-bit mixer.
        x = (x ^ (x >> 16)) * jnp.uint32(0x7FEB352D)
        x = (x ^ (x >> 15)) * jnp.uint32(0x846CA68B)
        x = x ^ (x >> 16)
        u = (x >> 8).astype(jnp.float32) * jnp.float32(1.0 / (1 << 24))
        scale = jnp.asarray(params.noise_scale, jnp.float32)
        # Keep the upper bound open even where u * scale would round up to scale.
        noise = jnp.minimum(u * scale, jnp.nextafter(scale, jnp.float32(0)))
        return noise.reshape(n, n)

    def get_obs(self, state: EnvState, noise: jax.Array, params: EnvParams) -> jax.Array:
        """float32[N, N, C]: agent, goal, noise (+ walls when the layout has inner walls).

        With ``view_radius = k`` the goal and wall channels are zero outside the
        (2k+1)^2 window around the agent; the agent channel and noise are not masked.
        """
        n = params.size
        agent = _one_hot_cell(state.agent_pos, n)
        goal = _one_hot_cell(state.goal_pos, n)
        walls = state.walls.astype(jnp.float32)
        if params.view_radius is not None:
            visible = _view_mask(state.agent_pos, n, params.view_radius).astype(jnp.float32)
            goal = goal * visible
            walls = walls * visible
        chans = [agent, goal, noise.astype(jnp.float32)]
        if layouts.has_inner_walls(params.layout):
            chans.append(walls)
        return jnp.stack(chans, axis=-1)

    # ------------------------------------------------------------------- step
    def transition(
        self, key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams
    ) -> tuple[EnvState, jax.Array, jax.Array, jax.Array]:
        """Dynamics and reward (Eq. 2, 4) without an observation or a reset."""
        action = jnp.asarray(action, jnp.int32)
        u = jax.random.uniform(key)
        slip = u < params.slip_prob
        rand_action = jnp.floor(4.0 * u / jnp.maximum(params.slip_prob, 1e-12)).astype(jnp.int32)
        action = jnp.where(slip, jnp.clip(rand_action, 0, 3), action)
        valid = (action >= 0) & (action < NUM_ACTIONS)
        delta = jnp.asarray(ACTION_DELTAS)[jnp.clip(action, 0, NUM_ACTIONS - 1)] * valid
        proposed = state.agent_pos + delta
        blocked = state.walls[proposed[0], proposed[1]]
        pos = jnp.where(blocked, state.agent_pos, proposed)
        time = state.time + 1
        terminated = jnp.all(pos == state.goal_pos)
        reward = jnp.where(terminated, params.goal_reward, params.step_penalty).astype(jnp.float32)
        truncated = (time >= params.max_steps) & ~terminated
        new_state = state.replace(agent_pos=pos, time=time, episode_return=state.episode_return + reward)
        return new_state, reward, terminated, truncated

    @staticmethod
    def is_success(terminated: jax.Array, reward: jax.Array) -> jax.Array:
        """Whether an episode-ending step succeeded: GridNav terminates only at the goal."""
        del reward
        return terminated

    @staticmethod
    def _info(state: EnvState) -> dict[str, jax.Array]:
        return {
            "optimal_steps": state.episode_optimal_steps,
            "episode_return": state.episode_return,
            "episode_length": state.time,
            "agent_pos": state.agent_pos,  # of the step's state, before an auto-reset
        }

    def step_env(self, key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams | None = None):
        """One step without auto-reset.  Returns (obs, state, reward, terminated, truncated, info)."""
        params = self.default_params() if params is None else params
        k_move, k_noise = jax.random.split(key)
        state, reward, terminated, truncated = self.transition(k_move, state, action, params)
        obs = self.get_obs(state, self.noise(k_noise, params), params)
        info = self._info(state)
        info["final_obs"] = obs
        return obs, state, reward, terminated, truncated, info

    def step(self, key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams | None = None):
        """One step with auto-reset: step_env + reset_env + select.

        On the step that ends an episode the returned ``obs``/``state`` belong to the
        next episode; ``info["final_obs"]`` is the last observation of the ended one,
        and ``info`` carries its ``episode_return``, ``episode_length`` and
        ``optimal_steps``.
        """
        params = self.default_params() if params is None else params
        k_move, k_noise, k_reset = jax.random.split(key, 3)
        stepped, reward, terminated, truncated = self.transition(k_move, state, action, params)
        noise = self.noise(k_noise, params)
        final_obs = self.get_obs(stepped, noise, params)
        fresh = self.reset_env(k_reset, params)
        done = terminated | truncated
        new_state = jax.tree.map(lambda a, b: jnp.where(done, a, b), fresh, stepped)
        obs = jax.tree.map(lambda a, b: jnp.where(done, a, b), self.get_obs(fresh, noise, params), final_obs)
        info = self._info(stepped)
        info["final_obs"] = final_obs
        return obs, new_state, reward, terminated, truncated, info

    # ---------------------------------------------------------------- helpers
    def optimal_steps(self, state: EnvState, params: EnvParams | None = None) -> jax.Array:
        """BFS shortest-path length (int32) from the agent to the goal; jittable."""
        params = self.default_params() if params is None else params
        if params.layout == "empty":
            return jnp.sum(jnp.abs(state.agent_pos - state.goal_pos)).astype(jnp.int32)
        dist = layouts.distance_map(state.walls, state.goal_pos)
        return dist[state.agent_pos[0], state.agent_pos[1]]

    def render(self, state: EnvState, params: EnvParams | None = None, tile: int = 16) -> jax.Array:
        """uint8 RGB image of shape (N*tile, N*tile, 3).

        Walls dark grey, free cells white (light grey outside the partial view), start
        light blue, goal green, agent red.
        """
        params = self.default_params() if params is None else params
        n = params.size
        img = jnp.ones((n, n, 3), jnp.float32)
        if params.view_radius is not None:
            img = jnp.where(_view_mask(state.agent_pos, n, params.view_radius)[..., None], img, 0.85)
        img = jnp.where(state.walls[..., None], jnp.array([0.25, 0.25, 0.25]), img)
        for pos, colour in (
            (state.start_pos, (0.6, 0.8, 1.0)),
            (state.goal_pos, (0.1, 0.7, 0.2)),
            (state.agent_pos, (0.85, 0.1, 0.1)),
        ):
            img = jnp.where(_one_hot_cell(pos, n)[..., None] > 0, jnp.array(colour), img)
        img = jnp.repeat(jnp.repeat(img, tile, axis=0), tile, axis=1)
        return (img * 255).astype(jnp.uint8)
