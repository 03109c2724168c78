"""Tests of the functional GridNav environment (envs/grid_nav.py, envs/layouts.py; docs/design.md §2).

Every jitted function is module-level so each static ``EnvParams`` configuration compiles
once for the whole file; traceable parameters (slip, density, rewards) are arguments.
"""

from __future__ import annotations

from collections import deque

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import envs
from envs import layouts
from envs.grid_nav import ACTION_DELTAS, EnvParams, EnvState, GridNav

ENV = GridNav()
PAPER = envs.PRESETS["GridNav-Paper-8x8"]
GRIDNAV = [name for name, p in envs.PRESETS.items() if isinstance(p, EnvParams)]  # MiniGrid: test_minigrid
UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3

transition_j = jax.jit(ENV.transition)
step_env_j = jax.jit(ENV.step_env)
step_j = jax.jit(ENV.step)
vtransition = jax.jit(jax.vmap(ENV.transition, in_axes=(0, 0, 0, None)))
vreset = jax.jit(jax.vmap(ENV.reset, in_axes=(0, None)))
voptimal = jax.jit(jax.vmap(ENV.optimal_steps, in_axes=(0, None)))
render_j = jax.jit(ENV.render)


# ----------------------------------------------------------------------- helpers
def np_bfs(walls: np.ndarray, target) -> np.ndarray:
    """Reference BFS distance of every cell to ``target`` (walls / unreachable: N*N)."""
    n = walls.shape[0]
    dist = np.full((n, n), n * n, dtype=np.int64)
    dist[target[0], target[1]] = 0
    q = deque([tuple(target)])
    while q:
        r, c = q.popleft()
        for dr, dc in ACTION_DELTAS:
            rr, cc = r + dr, c + dc
            if 0 <= rr < n and 0 <= cc < n and not walls[rr, cc] and dist[rr, cc] == n * n:
                dist[rr, cc] = dist[r, c] + 1
                q.append((rr, cc))
    return dist


def np_move(walls: np.ndarray, pos, action: int) -> np.ndarray:
    """Reference deterministic move: invalid actions and moves into walls keep the cell."""
    pos = np.asarray(pos)
    if not 0 <= action < 4:
        return pos
    nxt = pos + ACTION_DELTAS[action]
    return pos if walls[nxt[0], nxt[1]] else nxt


def make_state(agent, goal, walls=None, time=0, size=8) -> EnvState:
    walls = np.asarray(layouts.border_walls(size)) if walls is None else np.asarray(walls)
    start = np.asarray(agent)
    return EnvState(
        agent_pos=jnp.asarray(agent, jnp.int32),
        goal_pos=jnp.asarray(goal, jnp.int32),
        start_pos=jnp.asarray(start, jnp.int32),
        walls=jnp.asarray(walls, jnp.bool_),
        time=jnp.int32(time),
        episode_return=jnp.float32(0.0),
        episode_optimal_steps=jnp.int32(np_bfs(walls, goal)[start[0], start[1]]),
    )


def batch_states(agents: np.ndarray, goal, walls: np.ndarray, time=0) -> EnvState:
    b = len(agents)
    return EnvState(
        agent_pos=jnp.asarray(agents, jnp.int32),
        goal_pos=jnp.broadcast_to(jnp.asarray(goal, jnp.int32), (b, 2)),
        start_pos=jnp.asarray(agents, jnp.int32),
        walls=jnp.broadcast_to(jnp.asarray(walls, jnp.bool_), (b, *walls.shape)),
        time=jnp.full((b,), time, jnp.int32),
        episode_return=jnp.zeros((b,), jnp.float32),
        episode_optimal_steps=jnp.zeros((b,), jnp.int32),
    )


def keys(n: int, seed: int = 0) -> jax.Array:
    return jax.random.split(jax.random.key(seed), n)


def one_hot(pos, n) -> np.ndarray:
    out = np.zeros((n, n), np.float32)
    out[pos[0], pos[1]] = 1.0
    return out


def window(pos, n, k) -> np.ndarray:
    idx = np.arange(n)
    return ((np.abs(idx - pos[0]) <= k)[:, None] & (np.abs(idx - pos[1]) <= k)[None, :]).astype(np.float32)


KEY = jax.random.key(0)


# -------------------------------------------------------------------- dynamics
@pytest.mark.parametrize(
    ("agent", "into_wall", "away"),
    [((1, 4), UP, DOWN), ((6, 3), DOWN, UP), ((2, 1), LEFT, RIGHT), ((5, 6), RIGHT, LEFT)],
)
def test_border_blocks_and_opposite_move_moves(agent, into_wall, away):
    state = make_state(agent, goal=(4, 4) if agent != (4, 4) else (3, 3))
    new, reward, term, trunc = transition_j(KEY, state, into_wall, PAPER)
    np.testing.assert_array_equal(new.agent_pos, agent)
    assert float(reward) == pytest.approx(PAPER.step_penalty)
    assert not bool(term) and not bool(trunc)
    assert int(new.time) == 1
    new, *_ = transition_j(KEY, state, away, PAPER)
    np.testing.assert_array_equal(new.agent_pos, np.asarray(agent) + ACTION_DELTAS[away])


def test_corner_blocks_two_directions():
    state = make_state((1, 1), goal=(6, 6))
    for a in (UP, LEFT):
        np.testing.assert_array_equal(transition_j(KEY, state, a, PAPER)[0].agent_pos, (1, 1))
    np.testing.assert_array_equal(transition_j(KEY, state, DOWN, PAPER)[0].agent_pos, (2, 1))
    np.testing.assert_array_equal(transition_j(KEY, state, RIGHT, PAPER)[0].agent_pos, (1, 2))


def _check_all_moves(walls: np.ndarray, params: EnvParams):
    """Every free cell x every action (plus two invalid ones) against the NumPy reference."""
    n = walls.shape[0]
    free = np.argwhere(~walls)
    actions = np.array([-1, 0, 1, 2, 3, 4])
    agents = np.repeat(free, len(actions), axis=0)
    acts = np.tile(actions, len(free))
    # Pad to a fixed batch per grid size so every layout of that size shares one compile.
    pad = n * n * len(actions) - len(agents)
    agents = np.concatenate([agents, np.repeat(agents[:1], pad, axis=0)])
    acts = np.concatenate([acts, np.repeat(acts[:1], pad)])
    goal = free[0]
    states = batch_states(agents, goal, walls)
    new, reward, term, _ = vtransition(keys(len(agents)), states, jnp.asarray(acts, jnp.int32), params)
    expected = np.stack([np_move(walls, p, int(a)) for p, a in zip(agents, acts, strict=True)])
    np.testing.assert_array_equal(np.asarray(new.agent_pos), expected)
    assert not np.any(walls[expected[:, 0], expected[:, 1]])
    on_goal = np.all(expected == goal, axis=1)
    np.testing.assert_array_equal(np.asarray(term), on_goal)
    np.testing.assert_allclose(np.asarray(reward), np.where(on_goal, params.goal_reward, params.step_penalty))


def test_every_move_empty_layout():
    _check_all_moves(np.asarray(layouts.border_walls(8)), PAPER)


def test_every_move_four_rooms_and_obstacles():
    rooms = envs.PRESETS["GridNav-Rooms-13x13"].replace(slip_prob=0.0)
    for seed in range(3):
        _check_all_moves(np.asarray(layouts.four_rooms_walls(jax.random.key(seed), 13)), rooms)
    obstacles = PAPER.replace(layout="obstacles", obstacle_density=0.3)
    _check_all_moves(np.asarray(layouts.obstacle_walls(jax.random.key(5), 8, 0.3)), obstacles)


def test_four_rooms_inner_wall_blocks_and_door_passes():
    n, mid = 13, 13 // 2
    walls = np.asarray(layouts.four_rooms_walls(jax.random.key(3), n))
    params = envs.PRESETS["GridNav-Rooms-13x13"].replace(slip_prob=0.0)
    # The cross is wall except exactly one door per segment.
    assert walls[mid, 1:mid].sum() == mid - 2 and walls[mid, mid + 1 : n - 1].sum() == n - mid - 3
    assert walls[1:mid, mid].sum() == mid - 2 and walls[mid + 1 : n - 1, mid].sum() == n - mid - 3
    door_col = int(np.flatnonzero(~walls[mid, 1:mid])[0]) + 1
    blocked_col = 1 if door_col != 1 else 2
    # From above the horizontal wall: down is blocked away from the door and passes at it.
    state = make_state((mid - 1, blocked_col), goal=(1, 1), walls=walls, size=n)
    np.testing.assert_array_equal(transition_j(KEY, state, DOWN, params)[0].agent_pos, (mid - 1, blocked_col))
    state = make_state((mid - 1, door_col), goal=(1, 1), walls=walls, size=n)
    np.testing.assert_array_equal(transition_j(KEY, state, DOWN, params)[0].agent_pos, (mid, door_col))
    # Left of the vertical wall (upper segment), away from its door: right is blocked.
    door_row = int(np.flatnonzero(~walls[1:mid, mid])[0]) + 1
    row = 1 if door_row != 1 else 2
    state = make_state((row, mid - 1), goal=(1, 1), walls=walls, size=n)
    np.testing.assert_array_equal(transition_j(KEY, state, RIGHT, params)[0].agent_pos, (row, mid - 1))


@pytest.mark.parametrize("action", [-1, 4, 7, -100])
def test_invalid_action_is_noop(action):
    state = make_state((3, 3), goal=(6, 6), time=5)
    new, reward, term, trunc = transition_j(KEY, state, action, PAPER)
    np.testing.assert_array_equal(new.agent_pos, (3, 3))
    assert int(new.time) == 6
    assert float(reward) == pytest.approx(PAPER.step_penalty)
    assert not bool(term) and not bool(trunc)


def test_goal_reward_terminates_and_step_penalty_otherwise():
    # The paper's reward (§3.3.1): +10 on reaching the goal, -0.01 otherwise.
    assert PAPER.goal_reward == 10.0 and PAPER.step_penalty == -0.01
    state = make_state((3, 3), goal=(3, 4))
    obs, new, reward, term, trunc, info = step_env_j(KEY, state, RIGHT, PAPER)
    assert float(reward) == pytest.approx(10.0) and bool(term) and not bool(trunc)
    np.testing.assert_array_equal(new.agent_pos, (3, 4))
    np.testing.assert_array_equal(np.asarray(obs[..., 0]), one_hot((3, 4), 8))
    assert float(info["episode_return"]) == pytest.approx(10.0)
    for a in (UP, DOWN, LEFT):
        _, new, reward, term, trunc, _ = step_env_j(KEY, state, a, PAPER)
        assert float(reward) == pytest.approx(-0.01) and not bool(term) and not bool(trunc)
    # Reward parameters are traceable: a changed value is used without recompiling semantics.
    custom = PAPER.replace(goal_reward=3.0, step_penalty=-0.5)
    assert float(step_env_j(KEY, state, RIGHT, custom)[2]) == pytest.approx(3.0)
    assert float(step_env_j(KEY, state, LEFT, custom)[2]) == pytest.approx(-0.5)


def test_truncation_at_step_limit():
    assert PAPER.max_steps == 50
    state = make_state((3, 3), goal=(6, 6), time=49)
    _, new, _, term, trunc, info = step_env_j(KEY, state, UP, PAPER)
    assert bool(trunc) and not bool(term)
    assert int(new.time) == 50 and int(info["episode_length"]) == 50
    _, _, _, term, trunc, _ = step_env_j(KEY, make_state((3, 3), goal=(6, 6), time=48), UP, PAPER)
    assert not bool(trunc) and not bool(term)
    # Reaching the goal on step 50 terminates and is not a truncation.
    _, _, reward, term, trunc, _ = step_env_j(KEY, make_state((3, 3), goal=(2, 3), time=49), UP, PAPER)
    assert bool(term) and not bool(trunc) and float(reward) == pytest.approx(10.0)
    # A shorter limit is respected too.
    short = PAPER.replace(max_steps=7)
    assert bool(step_env_j(KEY, make_state((3, 3), goal=(6, 6), time=6), UP, short)[4])
    assert not bool(step_env_j(KEY, make_state((3, 3), goal=(6, 6), time=5), UP, short)[4])


def test_autoreset_on_termination():
    state = make_state((3, 3), goal=(3, 4), time=7).replace(episode_return=jnp.float32(7 * -0.01))
    obs, new, reward, term, trunc, info = step_j(KEY, state, RIGHT, PAPER)
    assert bool(term) and not bool(trunc)
    final = np.asarray(info["final_obs"])
    # The final observation shows the agent on the goal ...
    np.testing.assert_array_equal(final[..., 0], one_hot((3, 4), 8))
    np.testing.assert_array_equal(final[..., 1], one_hot((3, 4), 8))
    assert int(info["episode_length"]) == 8
    assert float(info["episode_return"]) == pytest.approx(10.0 + 7 * -0.01, abs=1e-5)
    assert int(info["optimal_steps"]) == int(state.episode_optimal_steps)
    # ... while obs and state are a fresh episode's.
    assert int(new.time) == 0 and float(new.episode_return) == 0.0
    assert not np.array_equal(np.asarray(new.agent_pos), np.asarray(new.goal_pos))
    np.testing.assert_array_equal(np.asarray(new.agent_pos), np.asarray(new.start_pos))
    np.testing.assert_array_equal(np.asarray(obs[..., 0]), one_hot(np.asarray(new.agent_pos), 8))
    np.testing.assert_array_equal(np.asarray(obs[..., 1]), one_hot(np.asarray(new.goal_pos), 8))
    assert int(new.episode_optimal_steps) == int(np.abs(np.asarray(new.agent_pos - new.goal_pos)).sum())


def test_autoreset_on_truncation_and_not_before():
    state = make_state((3, 3), goal=(6, 6), time=49).replace(episode_return=jnp.float32(49 * -0.01))
    obs, new, _, term, trunc, info = step_j(KEY, state, UP, PAPER)
    assert bool(trunc) and not bool(term)
    np.testing.assert_array_equal(np.asarray(info["final_obs"])[..., 0], one_hot((2, 3), 8))
    assert int(info["episode_length"]) == 50
    assert float(info["episode_return"]) == pytest.approx(50 * -0.01, abs=1e-5)
    assert int(new.time) == 0
    np.testing.assert_array_equal(np.asarray(obs[..., 0]), one_hot(np.asarray(new.agent_pos), 8))
    # Mid-episode, step == step_env (same key, same result) and nothing resets.
    mid = make_state((3, 3), goal=(6, 6), time=10)
    a = step_j(KEY, mid, UP, PAPER)
    assert int(a[1].time) == 11
    np.testing.assert_array_equal(np.asarray(a[1].agent_pos), (2, 3))
    np.testing.assert_array_equal(np.asarray(a[0]), np.asarray(a[5]["final_obs"]))


def test_slip_frequency_within_binomial_bound():
    n, p = 10_000, 0.1
    agents = np.tile([[3, 3]], (n, 1))  # the four moves from (3, 3) reach four distinct cells
    walls = np.asarray(layouts.border_walls(8))
    rng = np.random.default_rng(0)
    acts = rng.integers(0, 4, n)
    states = batch_states(agents, (6, 6), walls)
    params = PAPER.replace(slip_prob=p)
    new, *_ = vtransition(keys(n, 1), states, jnp.asarray(acts, jnp.int32), params)
    moved = np.asarray(new.agent_pos) - agents
    taken = np.array([np.flatnonzero((ACTION_DELTAS == m).all(1))[0] for m in moved])
    differs = taken != acts
    expected = p * 3 / 4
    sigma = np.sqrt(expected * (1 - expected) / n)
    assert abs(differs.mean() - expected) < 5 * sigma, differs.mean()
    # Each of the three other outcomes is equally likely (p/4 each).
    for k in range(1, 4):
        frac = np.mean(taken == (acts + k) % 4)
        s = np.sqrt(p / 4 * (1 - p / 4) / n)
        assert abs(frac - p / 4) < 5 * s, (k, frac)
    # Without slip the commanded action is always taken (same keys).
    new, *_ = vtransition(keys(n, 1), states, jnp.asarray(acts, jnp.int32), PAPER)
    np.testing.assert_array_equal(np.asarray(new.agent_pos), agents + ACTION_DELTAS[acts])


# ----------------------------------------------------------------- observation
def test_observation_channels_and_noise_range():
    obs, state = vreset(keys(1000, 2), PAPER)
    obs = np.asarray(obs)
    assert obs.shape == (1000, 8, 8, 3) and obs.dtype == np.float32
    agents, goals = np.asarray(state.agent_pos), np.asarray(state.goal_pos)
    for i in range(0, 1000, 97):
        np.testing.assert_array_equal(obs[i, ..., 0], one_hot(agents[i], 8))
        np.testing.assert_array_equal(obs[i, ..., 1], one_hot(goals[i], 8))
    noise = obs[..., 2]
    assert noise.min() >= 0.0 and noise.max() < 0.1
    # U(0, 0.1): mean 0.05, spread over the whole range.
    assert abs(noise.mean() - 0.05) < 0.001 and noise.max() > 0.099 and noise.min() < 0.001
    # Fresh noise every step (same state, consecutive steps).
    s0 = jax.tree.map(lambda x: x[0], state)
    k1, k2 = jax.random.split(jax.random.key(9))
    o1, s1, *_ = step_env_j(k1, s0, UP, PAPER)
    o2, *_ = step_env_j(k2, s1, DOWN, PAPER)
    assert not np.allclose(np.asarray(o1[..., 2]), np.asarray(o2[..., 2]))
    # noise_scale is honoured.
    o_zero, *_ = step_env_j(k1, s0, UP, PAPER.replace(noise_scale=0.0))
    assert float(jnp.max(o_zero[..., 2])) == 0.0


def test_noise_uniform_and_independent():
    n_fields = 2000
    noise = np.asarray(jax.jit(jax.vmap(ENV.noise, in_axes=(0, None)))(keys(n_fields, 8), PAPER))
    assert noise.shape == (n_fields, 8, 8) and noise.dtype == np.float32
    u = noise.reshape(n_fields, 64) / PAPER.noise_scale
    # Chi-square goodness of fit to U(0, 1) with 20 bins (dof 19: mean 19, sd 6.2).
    counts = np.histogram(u.ravel(), bins=20, range=(0.0, 1.0))[0]
    expected = u.size / 20
    assert ((counts - expected) ** 2 / expected).sum() < 19 + 5 * np.sqrt(2 * 19)
    bound = 5 / np.sqrt(n_fields * 63)
    # Neighbouring cells of one field, and the same cell in fields from different keys, uncorrelated.
    assert abs(np.corrcoef(u[:, :-1].ravel(), u[:, 1:].ravel())[0, 1]) < bound
    assert abs(np.corrcoef(u[:-1].ravel(), u[1:].ravel())[0, 1]) < 5 / np.sqrt((n_fields - 1) * 64)
    # No two fields identical, and a field has (nearly) no repeated values.
    assert len({row.tobytes() for row in u}) == n_fields
    assert np.mean([len(np.unique(row)) for row in u[:100]]) > 63.5


def test_view_masking_radius_one():
    po = envs.PRESETS["GridNav-PO-8x8"]
    assert po.view_radius == 1
    noise = jnp.zeros((8, 8))
    far = make_state((2, 2), goal=(5, 5))
    obs = np.asarray(ENV.get_obs(far, noise, po))
    assert obs[..., 1].sum() == 0.0  # goal outside the 3x3 window is hidden
    np.testing.assert_array_equal(obs[..., 0], one_hot((2, 2), 8))  # agent channel intact
    near = make_state((2, 2), goal=(3, 3))
    np.testing.assert_array_equal(np.asarray(ENV.get_obs(near, noise, po))[..., 1], one_hot((3, 3), 8))
    edge = make_state((2, 2), goal=(4, 2))  # two rows away: hidden
    assert np.asarray(ENV.get_obs(edge, noise, po))[..., 1].sum() == 0.0
    # Full view shows it.
    np.testing.assert_array_equal(np.asarray(ENV.get_obs(far, noise, PAPER))[..., 1], one_hot((5, 5), 8))
    # Over many resets the goal channel is exactly the one-hot times the window.
    obs, state = vreset(keys(300, 3), po)
    obs, agents, goals = np.asarray(obs), np.asarray(state.agent_pos), np.asarray(state.goal_pos)
    for i in range(300):
        np.testing.assert_array_equal(obs[i, ..., 1], one_hot(goals[i], 8) * window(agents[i], 8, 1))
        np.testing.assert_array_equal(obs[i, ..., 0], one_hot(agents[i], 8))
    assert 0 < obs[..., 1].sum() < 300  # some goals visible, not all


def test_view_masking_walls_channel_rooms():
    rooms = envs.PRESETS["GridNav-Rooms-13x13"]
    obs, state = vreset(keys(50, 4), rooms)
    assert obs.shape == (50, 13, 13, 4)
    obs, agents, walls = np.asarray(obs), np.asarray(state.agent_pos), np.asarray(state.walls)
    for i in range(50):
        np.testing.assert_array_equal(obs[i, ..., 3], walls[i] * window(agents[i], 13, 2))


def test_render_uint8_image():
    state = make_state((2, 3), goal=(5, 6))
    img = np.asarray(render_j(state, PAPER))
    assert img.shape == (8 * 16, 8 * 16, 3) and img.dtype == np.uint8
    agent_px = img[2 * 16 + 8, 3 * 16 + 8]
    goal_px = img[5 * 16 + 8, 6 * 16 + 8]
    wall_px = img[8, 8]
    free_px = img[4 * 16 + 8, 2 * 16 + 8]
    assert agent_px[0] > 200 and agent_px[1] < 60  # red
    assert goal_px[1] > 150 and goal_px[0] < 60  # green
    assert wall_px.max() < 100 and free_px.min() == 255


# ----------------------------------------------------------- jit / vmap / keys
@jax.jit
def _rollout(key, actions, params):
    """Auto-reset rollout of a fixed action sequence: positions, rewards, done flags."""
    k0, k_steps = jax.random.split(key)
    obs, state = ENV.reset(k0, params)

    def body(carry, x):
        state = carry
        k, a = x
        obs, state, reward, term, trunc, info = ENV.step(k, state, a, params)
        out = (
            state.agent_pos,
            state.walls[state.agent_pos[0], state.agent_pos[1]],
            obs,
            reward,
            term,
            trunc,
            info["episode_return"],
            info["episode_length"],
            info["final_obs"],
        )
        return state, out

    ks = jax.random.split(k_steps, actions.shape[0])
    _, out = jax.lax.scan(body, state, (ks, actions))
    return obs, out


def test_jit_matches_eager():
    po = envs.PRESETS["GridNav-PO-8x8"]
    key = jax.random.key(11)
    k0, k = jax.random.split(key)
    acts = np.random.default_rng(1).integers(0, 4, 12)
    obs_e, state_e = ENV.reset(k0, po)
    obs_j, state_j = jax.jit(ENV.reset)(k0, po)
    np.testing.assert_array_equal(np.asarray(obs_e), np.asarray(obs_j))
    for a in acts:
        k, sub = jax.random.split(k)
        out_e = ENV.step(sub, state_e, int(a), po)
        out_j = step_j(sub, state_j, int(a), po)
        for x, y in zip(jax.tree.leaves(out_e), jax.tree.leaves(out_j), strict=True):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=0, atol=1e-7)
        state_e, state_j = out_e[1], out_j[1]


def test_vmap_matches_loop_and_key_determinism():
    po = envs.PRESETS["GridNav-PO-8x8"]
    acts = jnp.asarray(np.random.default_rng(2).integers(0, 4, (4, 60)), jnp.int32)
    ks = keys(4, 12)
    batched = jax.jit(jax.vmap(_rollout, in_axes=(0, 0, None)))(ks, acts, po)
    for i in range(4):
        single = _rollout(ks[i], acts[i], po)
        for x, y in zip(jax.tree.leaves(batched), jax.tree.leaves(single), strict=True):
            np.testing.assert_array_equal(np.asarray(x)[i], np.asarray(y))
    again = _rollout(ks[0], acts[0], po)
    for x, y in zip(jax.tree.leaves(again), jax.tree.leaves(_rollout(ks[0], acts[0], po)), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    other = _rollout(ks[1], acts[0], po)
    assert not np.array_equal(np.asarray(again[1][0]), np.asarray(other[1][0]))
    assert not np.allclose(np.asarray(again[1][2]), np.asarray(other[1][2]))


# ---------------------------------------------------------------- layouts / BFS
SOLVABLE_CASES = [
    *[(name, {}) for name in GRIDNAV],
    ("GridNav-Paper-8x8", {"layout": "obstacles", "obstacle_density": 0.2}),
    ("GridNav-Paper-8x8", {"layout": "obstacles", "obstacle_density": 0.3}),
    ("GridNav-Paper-8x8", {"layout": "obstacles", "obstacle_density": 0.4}),
]


@pytest.mark.parametrize(("name", "overrides"), SOLVABLE_CASES)
def test_every_layout_solvable(name, overrides):
    env, params = envs.make(name, **overrides)
    n = params.size
    obs, state = vreset(keys(1000, 5), params)
    opt = np.asarray(voptimal(state, params))
    start, goal, walls = np.asarray(state.start_pos), np.asarray(state.goal_pos), np.asarray(state.walls)
    idx = np.arange(1000)
    assert np.all(opt >= 1) and np.all(opt < n * n)
    assert np.all(np.any(start != goal, axis=1))
    assert not walls[idx, start[:, 0], start[:, 1]].any() and not walls[idx, goal[:, 0], goal[:, 1]].any()
    assert walls[:, 0, :].all() and walls[:, -1, :].all() and walls[:, :, 0].all() and walls[:, :, -1].all()
    np.testing.assert_array_equal(np.asarray(state.agent_pos), start)
    np.testing.assert_array_equal(np.asarray(state.episode_optimal_steps), opt)
    assert np.all(np.asarray(state.time) == 0)
    if params.layout == "empty":
        # Start and goal uniform over the free cells [1, N-2]^2 (paper: [1, 6]^2).
        assert start.min() == 1 and start.max() == n - 2 and goal.min() == 1 and goal.max() == n - 2
    if params.layout == "four_rooms":
        # Doors connect all rooms: every free cell is reachable.
        for i in range(0, 1000, 50):
            assert np.all(np_bfs(walls[i], start[i])[~walls[i]] < n * n)
    if params.layout == "obstacles":
        inner = walls[:, 1:-1, 1:-1].mean()
        # Isolated starts fall back to the empty room, so the density is at most the requested one.
        assert inner <= params.obstacle_density + 0.02
        assert inner > params.obstacle_density / 3


def test_optimal_steps_matches_numpy_bfs():
    rng = np.random.default_rng(3)
    n = 9
    dmap = jax.jit(layouts.distance_map)
    for _ in range(40):
        walls = np.asarray(layouts.border_walls(n)) | (rng.random((n, n)) < 0.35)
        free = np.argwhere(~walls)
        target = free[rng.integers(len(free))]
        got = np.asarray(dmap(jnp.asarray(walls), jnp.asarray(target)))
        np.testing.assert_array_equal(got, np_bfs(walls, target))
    params = PAPER.replace(layout="obstacles", obstacle_density=0.35)
    _, state = vreset(keys(200, 6), params)
    walls, start, goal = np.asarray(state.walls), np.asarray(state.start_pos), np.asarray(state.goal_pos)
    opt = np.asarray(voptimal(state, params))
    ref = np.array([np_bfs(walls[i], goal[i])[start[i, 0], start[i, 1]] for i in range(200)])
    np.testing.assert_array_equal(opt, ref)
    np.testing.assert_array_equal(np.asarray(state.episode_optimal_steps), ref)
    assert np.any(ref > np.abs(start - goal).sum(1))  # some detours, so BFS != Manhattan was exercised


def _oracle_episode(key, params):
    obs, state = ENV.reset(key, params)

    def body(carry, k):
        state, alive, length, success = carry
        k_pol, k_env = jax.random.split(k)
        a = envs.oracle_policy(k_pol, state, params)
        _, new, _, term, trunc, _ = ENV.step_env(k_env, state, a, params)
        length = length + alive
        success = success | (alive & term)
        alive = alive & ~(term | trunc)
        return (new, alive, length, success), None

    init = (state, jnp.bool_(True), jnp.int32(0), jnp.bool_(False))
    (_, _, length, success), _ = jax.lax.scan(body, init, jax.random.split(key, params.max_steps))
    return length, success, state.episode_optimal_steps


_oracle_batch = jax.jit(jax.vmap(_oracle_episode, in_axes=(0, None)))


@pytest.mark.parametrize("name", GRIDNAV)
def test_oracle_path_length_equals_optimal_steps(name):
    _, params = envs.make(name, slip_prob=0.0)
    length, success, opt = (np.asarray(x) for x in _oracle_batch(keys(1000, 7), params))
    assert success.all()
    np.testing.assert_array_equal(length, opt)


# ------------------------------------------------------------------ validation
@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("size", 4),
        ("size", 0),
        ("max_steps", 0),
        ("max_steps", -5),
        ("view_radius", -1),
        ("slip_prob", -0.1),
        ("slip_prob", 1.5),
        ("obstacle_density", -0.2),
        ("obstacle_density", 1.01),
        ("layout", "maze"),
        ("noise_scale", -1.0),
    ],
)
def test_invalid_params_raise_naming_field_and_value(field, value):
    with pytest.raises(ValueError) as exc:
        EnvParams(**{field: value})
    assert field in str(exc.value) and repr(value) in str(exc.value)
    with pytest.raises(ValueError) as exc:
        envs.make("GridNav-Paper-8x8", **{field: value})
    assert field in str(exc.value)


def test_make_unknown_preset_lists_presets():
    with pytest.raises(ValueError) as exc:
        envs.make("nope")
    msg = str(exc.value)
    assert "nope" in msg and all(name in msg for name in envs.PRESETS)
    with pytest.raises(ValueError, match="bogus"):
        envs.make("GridNav-Paper-8x8", bogus=1)


def test_presets_match_design():
    names = ("GridNav-Paper-8x8", "GridNav-PO-8x8", "GridNav-Rooms-13x13")
    paper, po, rooms = (envs.PRESETS[k] for k in names)
    assert (paper.size, paper.max_steps, paper.view_radius, paper.layout) == (8, 50, None, "empty")
    assert paper.slip_prob == 0.0
    assert paper.noise_scale == 0.1 and paper.obs_shape == (8, 8, 3)
    assert (po.view_radius, po.slip_prob) == (1, 0.1)
    assert (rooms.size, rooms.layout, rooms.view_radius, rooms.slip_prob) == (13, "four_rooms", 2, 0.05)
    assert rooms.obs_shape == (13, 13, 4)


# ------------------------------------------------------------ property tests
T_PROP = 60
PROP_MAX_STEPS = 20
LAYOUT_PARAMS = {
    "empty": EnvParams(size=8, max_steps=PROP_MAX_STEPS, layout="empty"),
    "four_rooms": EnvParams(size=9, max_steps=PROP_MAX_STEPS, layout="four_rooms", view_radius=2),
    "obstacles": EnvParams(size=8, max_steps=PROP_MAX_STEPS, layout="obstacles"),
}


@settings(max_examples=50, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    layout=st.sampled_from(sorted(LAYOUT_PARAMS)),
    density=st.floats(0.0, 0.6),
    slip=st.floats(0.0, 0.5),
    actions=st.lists(st.integers(-1, 4), min_size=T_PROP, max_size=T_PROP),
)
def test_property_walls_and_returns(seed, layout, density, slip, actions):
    params = LAYOUT_PARAMS[layout].replace(obstacle_density=density, slip_prob=slip)
    first_obs, out = _rollout(jax.random.key(seed), jnp.asarray(actions, jnp.int32), params)
    pos, in_wall, _, reward, term, trunc, ep_ret, ep_len, final_obs = (np.asarray(x) for x in out)
    # The agent never stands in a wall (including right after auto-resets).
    assert not in_wall.any()
    assert not (term & trunc).any()
    # Episode bookkeeping: lengths and returns of every ended episode.
    start = 0
    for t in range(T_PROP):
        if not (term[t] or trunc[t]):
            assert ep_len[t] == t - start + 1
            continue
        length = t - start + 1
        assert ep_len[t] == length <= PROP_MAX_STEPS
        assert trunc[t] == (length == PROP_MAX_STEPS and not term[t])
        if term[t]:
            expected = params.goal_reward + (length - 1) * params.step_penalty
            # The final observation shows the agent on the goal.
            assert np.array_equal(final_obs[t, ..., 0], final_obs[t, ..., 1])
        else:
            expected = length * params.step_penalty
        assert ep_ret[t] == pytest.approx(expected, abs=1e-4)
        assert reward[start : t + 1].sum() == pytest.approx(expected, abs=1e-4)
        start = t + 1
    # A step moves at most one cell (slip only changes the direction).  On a step that ends
    # an episode `pos` is already the next episode's start, so those steps are skipped.
    prev = np.concatenate([np.argwhere(np.asarray(first_obs[..., 0]) == 1), pos[:-1]])
    steps = np.abs(pos - prev).sum(1)
    assert np.all(steps[~(term | trunc)] <= 1)


@pytest.mark.parametrize("size", [7, 12, 13])
def test_four_rooms_distance_equals_the_bfs_for_every_pair_of_cells(size):
    """The closed-form four-rooms distance (the reset's ``optimal_steps``) is the BFS distance for
    every pair of free cells (door cells included) on 8 random layouts per size."""
    for seed in range(8):
        walls = layouts.four_rooms_walls(jax.random.PRNGKey(seed), size)
        free = jnp.asarray(np.argwhere(~np.asarray(walls)))
        bfs = jax.vmap(layouts.distance_map, in_axes=(None, 0))(walls, free)[:, free[:, 0], free[:, 1]]
        over_a = jax.vmap(layouts.four_rooms_distance, in_axes=(None, 0, None))
        pair = jax.vmap(over_a, in_axes=(None, None, 0))
        closed = pair(walls, free, free)  # [b, a]
        np.testing.assert_array_equal(np.asarray(closed), np.asarray(bfs))
        assert int(bfs.max()) > size  # some pairs need a detour through the doors
