"""The xminigrid adapter (envs/minigrid.py): its transitions against xminigrid's own step, its
egocentric and grid-frame observations against xminigrid's field of view, optimal_steps against a brute-force
search over the true dynamics, the registration, and an end-to-end ``train.py`` run per task.

Compilation dominates: every jitted function is built once per task (module-level caches) and one
program per task (``_sample``) yields all the states and steps the tests compare.
"""

from __future__ import annotations

import functools
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import xminigrid
from xminigrid.core.observation import transparent_field_of_view
from xminigrid.types import TimeStep

import envs
from envs import minigrid
from envs.minigrid import MiniGrid, MiniGridParams

ROOT = Path(__file__).resolve().parents[1]
TASKS = ("MiniGrid-FourRooms", "MiniGrid-DoorKey-8x8", "MiniGrid-Memory-S8", "MiniGrid-Memory-S13",
         "MiniGrid-UnlockPickUp", "MiniGrid-BlockedUnlockPickUp")  # fmt: skip
HOLD = ("MiniGrid-UnlockPickUp", "MiniGrid-BlockedUnlockPickUp")
ORACLE_PREFIX = 32  # hold tasks: up to this many oracle steps from the reset before the random walk
ENV = MiniGrid()
N_STATES = 96  # random states per task
WALK = 48  # at most this many steps from the reset to a sampled state


def _generic_step(xm, xm_action, params: MiniGridParams):
    """xminigrid's own ``step`` (FourRooms / DoorKey: the generic one with its rule and goal dispatch)."""
    v = params.view_size
    timestep = TimeStep(
        state=xm, step_type=jnp.uint8(1), reward=jnp.float32(0), discount=jnp.float32(1),
        observation=jnp.zeros((v, v, 2), jnp.uint8),
    )  # fmt: skip
    return minigrid.xm_env(params.task).step(params.xm_params(), timestep, xm_action)


def _doorkey_progress(state, stage):
    """DoorKey: stage 1 = the key picked up (its cell floor, the key in the pocket), 2 = also the door
    open, as xminigrid's pick_up and toggle leave them (a random walk rarely gets there)."""
    grid = state.xm.grid
    tile = grid[..., 0:1]
    floor = jnp.array([minigrid.FLOOR, 7], jnp.uint8)  # black floor, as pick_up leaves it
    grid = jnp.where((tile == minigrid.KEY) & (stage >= 1), floor, grid)
    door_open = jnp.array([minigrid.DOOR_OPEN, 5], jnp.uint8)  # yellow
    grid = jnp.where((tile == minigrid.DOOR_LOCKED) & (stage >= 2), door_open, grid)
    pocket = jnp.where(stage >= 1, jnp.array([minigrid.KEY, 5], jnp.uint8), state.xm.agent.pocket)
    return state.replace(xm=state.xm.replace(grid=grid, agent=state.xm.agent.replace(pocket=pocket)))


def _facing(state, tile_id):
    """``state`` with the agent on a floor cell beside the (first) ``tile_id`` cell, facing it."""
    tile = state.xm.grid[..., 0]
    w = tile.shape[1]
    flat = jnp.argmax((tile == tile_id).reshape(-1))
    target = jnp.stack([flat // w, flat % w])
    stand = target[None, :] - jnp.asarray(minigrid.DIRECTIONS)  # from there heading d reaches the target
    free = tile[stand[:, 0], stand[:, 1]] == minigrid.FLOOR
    d = jnp.argmax(free)
    agent = state.xm.agent.replace(position=stand[d].astype(jnp.int32), direction=d.astype(jnp.int32))
    return state.replace(xm=state.xm.replace(agent=agent))


def _oracle_prefix(state, n, params: MiniGridParams):
    """``state`` after ``n`` oracle steps (fewer if the episode ends: the last state before it ends)."""

    def body(s, t):
        _, s2, _, term, trunc, _ = ENV.step_env(
            jax.random.key(0), s, minigrid.oracle_policy(None, s, params), params
        )
        go = (t < n) & ~term & ~trunc
        return jax.tree.map(lambda x, y: jnp.where(go, x, y), s2, s), None

    return jax.lax.scan(body, state, jnp.arange(ORACLE_PREFIX))[0]


def _sample_one(key, params: MiniGridParams):
    """A mid-episode state (a reset, then up to WALK random actions that do not end the episode; on
    DoorKey a third each with the key carried and with the door open too; every third state one step
    before the limit), one random action and the step of both the adapter and xminigrid from it."""
    k_reset, k_len, k_stage, k_act, k_walk, k_late, k_face = jax.random.split(key, 7)
    state = ENV.reset_env(k_reset, params)
    stage = jax.random.randint(k_stage, (), 0, 3)
    if params.task == "DoorKey":
        state = _doorkey_progress(state, stage)
    length = jax.random.randint(k_len, (), 0, WALK)
    hold = params.task in minigrid.HOLD_TASKS
    if hold:  # a random walk seldom moves the ball, opens the door or drops the key: the oracle does first
        state = _oracle_prefix(state, jax.random.randint(k_stage, (), 0, ORACLE_PREFIX), params)
        length = length // 8

    def body(s, xs):
        t, k = xs
        a = jax.random.randint(k, (), 0, minigrid.NUM_ACTIONS)
        _, s2, _, term, trunc, _ = ENV.step_env(k, s, a, params)
        go = (t < length) & ~term & ~trunc
        return jax.tree.map(lambda x, y: jnp.where(go, x, y), s2, s), None

    state, _ = jax.lax.scan(body, state, (jnp.arange(WALK), jax.random.split(k_walk, WALK)))
    late = jax.random.uniform(k_late) < 1 / 3
    state = state.replace(
        xm=state.xm.replace(step_num=jnp.where(late, params.max_steps - 1, state.xm.step_num))
    )
    action = jax.random.randint(k_act, (), -1, minigrid.NUM_ACTIONS + 1)  # includes two invalid ones
    if params.task == "DoorKey":  # a third of the states face the key (then pick it up) or the door (toggle)
        face = jax.random.uniform(k_face) < 1 / 3
        key_side = stage == 0
        faced = jax.tree.map(
            lambda a, b: jnp.where(key_side, a, b),
            _facing(state, minigrid.KEY),
            _facing(state, minigrid.DOOR_LOCKED),
        )
        state = jax.tree.map(lambda a, b: jnp.where(face, a, b), faced, state)
        action = jnp.where(face, jnp.where(key_side, 3, 5), action)
    if hold:  # a third of the states take the oracle's action: its pickups, drops, toggles and successes
        face = jax.random.uniform(k_face) < 1 / 3
        action = jnp.where(face, minigrid.oracle_policy(None, state, params), action)
    obs, new, reward, term, trunc, _ = ENV.step_env(key, state, action, params)
    theirs = _generic_step(state.xm, jnp.asarray(minigrid.XM_ACTION)[jnp.clip(action, 0, 5)], params)
    v = params.view_size
    return {
        "state": state, "action": action, "obs_before": ENV.get_obs(state, params),
        "grid_obs": ENV.get_obs(state, params.replace(observation="grid")),
        "see_through": ENV.get_obs(state, params.replace(see_through_walls=True)),
        "ego": transparent_field_of_view(state.xm.grid, state.xm.agent, v, v),
        "new": new, "reward": reward, "terminated": term, "truncated": trunc, "obs": obs,
        "theirs": theirs, "optimal": ENV.optimal_steps(state, params),
    }  # fmt: skip


@functools.cache
def sample(name: str) -> dict:
    """``N_STATES`` samples of ``_sample_one`` for one task (numpy), computed once per session."""
    params = envs.PRESETS[name]
    keys = jax.random.split(jax.random.key(TASKS.index(name)), N_STATES)
    out = jax.jit(jax.vmap(_sample_one, in_axes=(0, None)), static_argnums=1)(keys, params)
    return jax.tree.map(np.asarray, jax.device_get(out))


# --------------------------------------------------------------------- registration
def test_presets_registered_with_xminigrids_parameters():
    for name in TASKS:
        env, params = envs.make(name)
        assert isinstance(env, MiniGrid) and isinstance(params, MiniGridParams)
        xm_id = envs.XMINIGRID_IDS[name]
        if xm_id is None:  # MemoryS13: xminigrid's Memory class at its defaults (it registers S8, S16, ...)
            xm_params = minigrid.xm_env(params.task).default_params()
        else:
            assert xm_id in xminigrid.registered_environments()
            xm_params = xminigrid.make(xm_id)[1]
        got = (params.height, params.width, params.view_size, params.max_steps)
        assert got == (xm_params.height, xm_params.width, xm_params.view_size, xm_params.max_steps)
        assert params.num_actions == 6
        assert params.observation == "egocentric" and not params.see_through_walls  # MiniGrid's occlusion
        v = params.view_size
        assert params.obs_shape == (v, v, len(params.tiles) + 5)
        grid = params.replace(observation="grid")
        assert grid.obs_shape == (params.height, params.width, 6 + len(params.tiles))
        assert f"shwm/{name}-v0" in envs.register_gymnasium()
    assert envs.PRESETS["MiniGrid-Memory-S13"].obs_shape == (3, 3, 9)
    assert envs.make("MiniGrid-Memory-S13", observation="grid")[1].obs_shape == (7, 13, 10)
    assert envs.PRESETS["MiniGrid-FourRooms"].obs_shape == (7, 7, 8)
    assert envs.make("MiniGrid-FourRooms", max_steps=50)[1].max_steps == 50


def test_actions_are_minigrids():
    from minigrid.core.actions import Actions  # Farama MiniGrid (the test extra)

    assert minigrid.ACTION_NAMES == tuple(Actions(i).name for i in range(6))
    s = sample("MiniGrid-FourRooms")
    a, d0, d1 = s["action"], s["state"].xm.agent.direction, s["new"].xm.agent.direction
    assert np.all(d1[a == 0] == (d0[a == 0] - 1) % 4) and np.all(d1[a == 1] == (d0[a == 1] + 1) % 4)
    moved = np.any(s["new"].xm.agent.position != s["state"].xm.agent.position, axis=-1)
    assert moved.any() and np.all(a[moved] == 2)  # only "forward" moves


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"task": "Maze"}, "task"),
        ({"view_size": 4}, "view_size"),
        ({"max_steps": 0}, "max_steps"),
        ({"task": "Memory", "height": 9, "width": 13}, "height"),
        ({"task": "DoorKey", "height": 8, "width": 9}, "width"),
        ({"tiles": (minigrid.WALL, minigrid.WALL)}, "tiles"),
        ({"tiles": (0,)}, "tiles"),
        ({"optimal_steps_at_reset": 1}, "optimal_steps_at_reset"),
    ],
)
def test_invalid_params_raise_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        MiniGridParams(**kwargs)


def test_make_rejects_unknown_override():
    with pytest.raises(ValueError, match=r"slip_prob.*allowed: task, height"):
        envs.make("MiniGrid-DoorKey-8x8", slip_prob=0.1)


# ------------------------------------------------------------------------ dynamics
@pytest.mark.parametrize("name", [t for t in TASKS if t not in HOLD])  # the hold tasks step as DoorKey does
def test_rollout_params_step_the_same_without_the_optimal_steps_search(name):
    """``envs.rollout_params`` (training rollouts) changes nothing ``step`` returns but the new
    episodes' ``episode_optimal_steps`` (-1: not computed), over 60 auto-reset steps of 64 envs."""
    env, params = envs.make(name)
    fast = envs.rollout_params(params)
    assert fast.optimal_steps_at_reset is False and params.optimal_steps_at_reset is True
    assert envs.rollout_params(envs.make("GridNav-Rooms-13x13")[1]) == envs.make("GridNav-Rooms-13x13")[1]
    n = 64
    _, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(jax.random.PRNGKey(0), n), params)
    # half of the episodes start 30 steps before the limit, so that every task has resets in 60 steps
    clock = state.xm.step_num
    near = jnp.where(jnp.arange(n) % 2 == 0, params.max_steps - 30, 0).astype(clock.dtype)
    state = state.replace(xm=state.xm.replace(step_num=near))

    @functools.partial(jax.jit, static_argnums=1)
    def run(state, p):
        def body(st, k):
            k_act, k_env = jax.random.split(k)
            a = jax.random.randint(k_act, (n,), 0, 6)
            obs, st, r, te, tr, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                jax.random.split(k_env, n), st, a, p
            )
            return st, (
                obs,
                r,
                te,
                tr,
                info["episode_length"],
                info["episode_return"],
                st.xm.agent.position,
                st.episode_optimal_steps,
            )

        return jax.lax.scan(body, state, jax.random.split(jax.random.PRNGKey(1), 60))[1]

    a, b = run(state, params), run(state, fast)
    for x, y in zip(a[:-1], b[:-1], strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    resets = np.asarray(a[2] | a[3])
    assert resets.any(axis=0).sum() >= n // 2  # episodes ended (and the fresh ones are what differ)
    opt_full, opt_fast = np.asarray(a[-1]), np.asarray(b[-1])
    after = np.cumsum(resets, axis=0) > 0  # envs whose current episode began with a step's reset
    assert np.all(opt_fast[after] == -1) and np.all(opt_full[after] >= 0)
    np.testing.assert_array_equal(opt_fast[~after], opt_full[~after])  # the first episodes: reset() as given


def test_rollout_params_change_no_training_number():
    """PPO's rollouts use ``envs.rollout_params``; with ``make``'s params instead, every output of
    a smoke run (parameters, histories, evaluations) is the same, bit for bit."""
    from shwm_jax import get_preset
    from shwm_jax.core import algorithm

    cfg = get_preset("smoke", env_id="MiniGrid-FourRooms").for_variant("ppo-mlp").validate()
    fast = jax.jit(algorithm.make_train(cfg))(jax.random.PRNGKey(3))
    real = envs.rollout_params
    try:
        envs.rollout_params = lambda p: p
        full = jax.jit(algorithm.make_train(cfg))(jax.random.PRNGKey(3))
    finally:
        envs.rollout_params = real
    la, lb = jax.tree.leaves(fast), jax.tree.leaves(full)
    assert len(la) == len(lb) > 10
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize("name", TASKS)
def test_transitions_agree_with_xminigrids_step(name):
    s = sample(name)
    ours, theirs, valid = s["new"].xm, s["theirs"], (s["action"] >= 0) & (s["action"] < 6)
    assert valid.sum() > N_STATES // 2 and (~valid).sum() > 0
    v = valid
    np.testing.assert_array_equal(ours.agent.position[v], theirs.state.agent.position[v])
    np.testing.assert_array_equal(ours.agent.direction[v], theirs.state.agent.direction[v])
    np.testing.assert_array_equal(ours.agent.pocket[v], theirs.state.agent.pocket[v])
    np.testing.assert_array_equal(ours.grid[v], theirs.state.grid[v])
    # to a float32 ulp: XLA may turn the division by the constant max_steps into a product with its
    # reciprocal in one program and not in the other (seen at max_steps 288)
    np.testing.assert_allclose(s["reward"][v], theirs.reward[v], rtol=1e-6, atol=0)
    assert np.array_equal(s["reward"][v] > 0, theirs.reward[v] > 0)
    xm_term = theirs.discount == 0
    xm_done = theirs.step_type == 2
    np.testing.assert_array_equal(s["terminated"][v], xm_term[v])
    np.testing.assert_array_equal((s["terminated"] | s["truncated"])[v], xm_done[v])
    assert not np.any(s["terminated"] & s["truncated"])
    # the time limit fired (every third state starts one step before it), and the steps did something
    assert s["truncated"].sum() >= N_STATES // 6
    assert np.any(ours.agent.position != s["state"].xm.agent.position, -1).sum() >= 3
    # an action outside 0..5 is a no-op that takes a step
    bad = ~valid
    np.testing.assert_array_equal(ours.grid[bad], s["state"].xm.grid[bad])
    np.testing.assert_array_equal(ours.agent.position[bad], s["state"].xm.agent.position[bad])
    np.testing.assert_array_equal(ours.step_num[bad], s["state"].xm.step_num[bad] + 1)
    assert np.all(s["reward"][bad] == 0) and not s["terminated"][bad].any()


def test_doorkey_samples_cover_key_and_door_and_goal():
    s = sample("MiniGrid-DoorKey-8x8")
    tiles = s["state"].xm.grid[..., 0]
    carried = s["state"].xm.agent.pocket[:, 0] == minigrid.KEY
    door_open = np.any(tiles == minigrid.DOOR_OPEN, axis=(1, 2))
    assert carried.sum() >= 10 and door_open.sum() >= 10
    # the sampled steps include a pickup and an opened door (xminigrid's own step agrees on them)
    new_tiles, new_pocket = s["new"].xm.grid[..., 0], s["new"].xm.agent.pocket[:, 0]
    assert np.any((new_pocket == minigrid.KEY) & ~carried)
    assert np.any(np.any(new_tiles == minigrid.DOOR_OPEN, axis=(1, 2)) & ~door_open)


@pytest.mark.parametrize("name", HOLD)
def test_hold_samples_cover_every_stage_and_the_pickup_succeeds(name):
    """The sampled states and steps of a hold task reach each stage (the ball moved, the key carried,
    the door opened, the key dropped again) and include successful pickups of the box, with
    xminigrid's own step agreeing (``test_transitions_agree_with_xminigrids_step``)."""
    s = sample(name)
    tile, pocket = s["state"].xm.grid[..., 0], s["state"].xm.agent.pocket[:, 0]
    opened = np.any(tile == minigrid.DOOR_OPEN, axis=(1, 2))
    carried = pocket == minigrid.KEY
    assert (carried & ~opened).sum() >= 5 and (carried & opened).sum() >= 5
    assert (opened & (pocket == minigrid.EMPTY)).sum() >= 5  # the key dropped after the door opened
    success = s["terminated"] & (s["reward"] > 0)
    assert success.sum() >= 3
    np.testing.assert_array_equal(s["new"].xm.agent.pocket[success, 0], minigrid.SQUARE)
    if name == "MiniGrid-BlockedUnlockPickUp":
        ball_held = (pocket == minigrid.BALL).sum()
        assert ball_held >= 3 and (np.any(tile == minigrid.BALL, axis=(1, 2)) & carried).sum() >= 3


def test_memory_wrong_object_terminates_without_success():
    name = "MiniGrid-Memory-S13"
    params = envs.PRESETS[name]
    state = jax.tree.map(lambda x: x[0], sample(name)["state"])
    ok, bad = state.xm.carry.success_pos, state.xm.carry.failure_pos
    rows = []
    for cell in (ok, bad):  # stand between the two objects, face one cell, step forward
        heading = 0 if cell[0] < 3 else 2  # up to row 2, down to row 4
        agent = state.xm.agent.replace(position=np.array([3, cell[1]], np.int32), direction=np.int32(heading))
        rows.append(state.replace(xm=state.xm.replace(agent=agent, step_num=np.int32(0))))
    rows += [rows[0]] * (_PER * 6 - 2)  # the brute-force search's batch: no extra compile
    batch = jax.tree.map(lambda *x: np.stack(x), *rows)
    new, reward, term, trunc = jax.device_get(
        _batched_transition(name)(batch, np.full(_PER * 6, 2, np.int32), params)
    )
    success = np.asarray(ENV.is_success(term, reward))
    np.testing.assert_array_equal(new.xm.agent.position[:2], np.stack([ok, bad]))
    assert term[0] and not trunc[0] and reward[0] > 0 and success[0]
    assert term[1] and not trunc[1] and reward[1] == 0 and not success[1]


# --------------------------------------------------------------------- observation
def _global_cell(pos, d, i, j, v):
    """The grid cell of egocentric cell (i, j): the agent sits at (v - 1, v // 2) facing up."""
    ahead, lateral = v - 1 - i, j - v // 2
    fwd, right = minigrid.DIRECTIONS[d], minigrid.DIRECTIONS[(d + 1) % 4]
    return pos + ahead * fwd + lateral * right


@pytest.mark.parametrize("name", TASKS)
def test_grid_observation_places_every_visible_tile_at_its_cell(name):
    params = envs.PRESETS[name]
    s = sample(name)
    v, h, w, k = params.view_size, params.height, params.width, len(params.tiles)
    xm = s["state"].xm
    for b in range(N_STATES):
        obs, ego, grid = s["grid_obs"][b], s["ego"][b], xm.grid[b]
        pos, d = xm.agent.position[b], int(xm.agent.direction[b])
        expected = np.zeros((h, w, k), np.float32)
        for i in range(v):
            for j in range(v):
                r, c = _global_cell(pos, d, i, j, v)
                if not (0 <= r < h and 0 <= c < w):
                    assert ego[i, j, 0] == minigrid.EMPTY  # xminigrid pads off the grid with EMPTY
                    continue
                np.testing.assert_array_equal(ego[i, j], grid[r, c])  # the geometry is xminigrid's
                expected[r, c, params.tiles.index(int(ego[i, j, 0]))] = 1.0
        np.testing.assert_array_equal(obs[..., 6:], expected)
        agent = np.zeros((h, w), np.float32)
        agent[pos[0], pos[1]] = 1.0
        np.testing.assert_array_equal(obs[..., 0], agent)
        np.testing.assert_array_equal(obs[..., 1:5], agent[..., None] * (np.arange(4) == d))
        np.testing.assert_array_equal(obs[..., 5], agent * (xm.agent.pocket[b, 0] != minigrid.EMPTY))
    grid_shape = params.replace(observation="grid").obs_shape
    assert s["grid_obs"].dtype == np.float32 and s["grid_obs"].shape[1:] == grid_shape


@pytest.mark.parametrize("name", TASKS)
def test_egocentric_observation_is_the_view_ahead_with_the_agent_bottom_middle(name):
    """Each plane cell (i, j) holds the tile of the grid cell i rows ahead and j - v//2 to the right of
    the agent (off the grid: a wall, as MiniGrid's slice fills it) in the transparent view; the agent's
    own cell shows what it carries (floor when nothing); heading and carrying planes are constant over
    the view.  The default (occluded) view shows the same or nothing at every cell."""
    params = envs.PRESETS[name]
    s = sample(name)
    v, h, w, k = params.view_size, params.height, params.width, len(params.tiles)
    xm = s["state"].xm
    assert s["obs_before"].dtype == np.float32 and s["obs_before"].shape[1:] == params.obs_shape
    for b in range(N_STATES):
        obs, grid = s["see_through"][b], xm.grid[b]
        pos, d = xm.agent.position[b], int(xm.agent.direction[b])
        pocket = int(xm.agent.pocket[b, 0])
        expected = np.zeros((v, v, k), np.float32)
        for i in range(v):
            for j in range(v):
                r, c = _global_cell(pos, d, i, j, v)
                tile = int(grid[r, c, 0]) if (0 <= r < h and 0 <= c < w) else minigrid.WALL
                if (i, j) == (v - 1, v // 2):
                    tile = pocket if pocket != minigrid.EMPTY else minigrid.FLOOR
                if tile in params.tiles:
                    expected[i, j, params.tiles.index(tile)] = 1.0
        np.testing.assert_array_equal(obs[..., :k], expected)
        np.testing.assert_array_equal(obs[..., k : k + 4], np.broadcast_to(np.arange(4) == d, (v, v, 4)))
        np.testing.assert_array_equal(obs[..., k + 4], np.full((v, v), pocket != minigrid.EMPTY, np.float32))
    occluded = s["obs_before"][..., :k]
    hidden = occluded.sum(-1) == 0  # unseen cells: no tile plane
    np.testing.assert_array_equal(occluded[~hidden], s["see_through"][..., :k][~hidden])
    assert (s["see_through"][..., :k].sum(-1) > 0).all()  # the transparent view shows every cell
    if name != "MiniGrid-Memory-S8":  # a 3x3 view seldom has a cell behind a wall
        assert hidden.any()
    np.testing.assert_array_equal(s["obs_before"][..., k:], s["see_through"][..., k:])
    # after the step: the step's observation is that of its new state (one heading per view cell)
    assert s["obs"][..., k : k + 4].sum() == N_STATES * v * v
    assert s["obs"].shape[1:] == params.obs_shape


def test_occluded_view_hides_what_walls_hide():
    """``see_through_walls=False``: a cell behind a wall across the view is unseen (no plane set; a
    single wall cell does not hide it in MiniGrid, whose visibility spreads diagonally), while the
    transparent view shows it."""
    params = envs.PRESETS["MiniGrid-FourRooms"]
    state = ENV.reset_env(jax.random.key(3), params)
    grid = np.asarray(state.xm.grid).copy()
    # face up, with a wall across the row right ahead and floor behind it
    r, c = 4, 8
    grid[1:8, 1:17] = (minigrid.FLOOR, 7)
    grid[r - 1, 1:17] = (minigrid.WALL, 6)
    agent = state.xm.agent.replace(position=jnp.array([r, c]), direction=jnp.asarray(0))
    state = state.replace(xm=state.xm.replace(grid=jnp.asarray(grid), agent=agent))
    v = params.view_size
    seen = ENV.get_obs(state, params.replace(see_through_walls=True))
    hidden = ENV.get_obs(state, params)  # the default: MiniGrid's occlusion
    floor = params.tiles.index(minigrid.FLOOR)
    # two rows ahead: behind the wall
    k = len(params.tiles)
    assert seen[v - 3, v // 2, floor] == 1.0 and hidden[v - 3, v // 2, :k].sum() == 0  # no tile: unseen
    wall = params.tiles.index(minigrid.WALL)
    assert seen[v - 2, v // 2, wall] == 1.0 and hidden[v - 2, v // 2, wall] == 1.0
    image = np.asarray(ENV.minigrid_obs(state, params)["image"])
    assert tuple(image[v // 2, v - 3]) == (minigrid.MG_UNSEEN, 0, 0)


@pytest.mark.parametrize("name", TASKS)
def test_tiles_cover_the_task_and_colour_follows_the_tile(name):
    """The observation drops colour and keeps the preset's tiles: lossless when every tile the task
    shows is listed and each tile type has one colour."""
    params = envs.PRESETS[name]
    s = sample(name)
    grids = np.concatenate([s["state"].xm.grid, s["new"].xm.grid])
    assert set(np.unique(grids[..., 0]).tolist()) <= set(params.tiles)
    if name in HOLD:  # colours vary, but the key always has the door's colour and there is one of each
        tile, colour = grids[..., 0], grids[..., 1]
        pocket = np.concatenate([s["state"].xm.agent.pocket, s["new"].xm.agent.pocket])
        doors = np.isin(tile, (minigrid.DOOR_LOCKED, minigrid.DOOR_CLOSED, minigrid.DOOR_OPEN))
        assert np.all(doors.sum(axis=(1, 2)) == 1)
        door_colour = (colour * doors).max(axis=(1, 2))
        on_floor = tile == minigrid.KEY
        held = pocket[:, 0] == minigrid.KEY
        assert np.all(on_floor.sum(axis=(1, 2)) + held == 1)
        np.testing.assert_array_equal((colour * on_floor).max(axis=(1, 2))[~held], door_colour[~held])
        np.testing.assert_array_equal(pocket[held, 1], door_colour[held])
        assert held.any() and (~held).any()
        return
    for t in np.unique(grids[..., 0]):
        assert len(np.unique(grids[..., 1][grids[..., 0] == t])) == 1, (name, t)


# ------------------------------------------------------------------- optimal steps
def _brute_force_steps(name: str, start, max_depth: int = 60) -> int:
    """Fewest actions from ``start`` to a successful step, by breadth-first search over the states the
    adapter's own transition reaches (the clock held at 0, so only the dynamics count)."""
    params = envs.PRESETS[name]
    per = _PER
    step = _batched_transition(name)

    def ident(s):
        return (s.xm.agent.position.tobytes(), int(s.xm.agent.direction), s.xm.agent.pocket.tobytes(),
                s.xm.grid.tobytes())  # fmt: skip

    frontier, seen = [start], {ident(start)}
    for depth in range(1, max_depth + 1):
        nxt = []
        for lo in range(0, len(frontier), per):
            chunk = frontier[lo : lo + per]
            pad = chunk + [chunk[0]] * (per - len(chunk))
            # row 6 i + a: state i of the chunk, action a
            stacked = jax.tree.map(lambda *x: np.repeat(np.stack(x), 6, axis=0), *pad)
            actions = np.tile(np.arange(6, dtype=np.int32), per)
            new, reward, term, _ = jax.device_get(step(stacked, actions, params))
            for q in range(len(chunk) * 6):
                if term[q] and reward[q] > 0:
                    return depth
                if term[q]:
                    continue
                s = jax.tree.map(lambda x, q=q: x[q], new)
                s = s.replace(xm=s.xm.replace(step_num=np.int32(0)))
                if ident(s) not in seen:
                    seen.add(ident(s))
                    nxt.append(s)
        frontier = nxt
    raise AssertionError(f"no success within {max_depth} actions")


HOLD_DEPTH = 14  # the hold tasks' searched states are at most this many actions from success
_PER = 10  # states per call of the search, each with all 6 actions (a fixed batch: one compile)


@functools.cache
def _batched_transition(name: str):
    del name  # one jitted function per task (its params are static)
    return jax.jit(
        lambda s, a, p: jax.vmap(ENV.transition, in_axes=(None, 0, 0, None))(jax.random.key(0), s, a, p),
        static_argnums=2,
    )


@pytest.mark.parametrize("name", TASKS)
def test_optimal_steps_equal_a_brute_force_search(name):
    s = sample(name)
    state = s["state"]
    picks = [0, 1, 2]
    if name == "MiniGrid-DoorKey-8x8":  # one state per stage: key on the floor, carried, door open
        carried = state.xm.agent.pocket[:, 0] == minigrid.KEY
        opened = np.any(state.xm.grid[..., 0] == minigrid.DOOR_OPEN, axis=(1, 2))
        picks = [int(np.flatnonzero(m)[0]) for m in (~carried, carried & ~opened, opened)]
    if name in HOLD:  # one state per late stage (the search's cost grows fast with the depth)
        carried = state.xm.agent.pocket[:, 0] == minigrid.KEY
        opened = np.any(state.xm.grid[..., 0] == minigrid.DOOR_OPEN, axis=(1, 2))
        near = s["optimal"] <= HOLD_DEPTH
        stages = (carried & ~opened, carried & opened, ~carried & opened)
        picks = [int(np.flatnonzero(m & near)[0]) for m in stages]
    for b in picks:
        one = jax.tree.map(lambda x, b=b: x[b], state)
        one = one.replace(xm=one.xm.replace(step_num=np.int32(0)))
        assert int(s["optimal"][b]) == _brute_force_steps(name, one), (name, b)


def test_oracle_follows_optimal_steps():
    from shwm_jax.core import evaluate

    res = evaluate.evaluate_reference(0, "MiniGrid-DoorKey-8x8", "oracle", num_episodes=8)
    assert res["success_rate"] == 1.0 and res["path_efficiency"] == 1.0 and res["timeout_rate"] == 0.0
    assert res["trajectory_length"] == res["optimal_length"] > 5


# ------------------------------------------------------------------------ end to end
@pytest.mark.parametrize("name", ["MiniGrid-DoorKey-8x8", "MiniGrid-Memory-S13"])
def test_train_smoke_runs_end_to_end_on_a_door_task_and_a_memory_task(tmp_path, name):
    """A MiniGrid task with a door and one with Memory's cue run from ``train.py --env`` (FourRooms differs
    from them only in its grid, which the step tests cover)."""
    out = tmp_path / "run"
    env = {**os.environ, "SHWM_CODE_VERSION": "tests"}
    args = ["--preset", "smoke", "--env", name, "--num-seeds", "1", "--eval-episodes", "8"]
    # 10 training episodes (of up to 845 steps) are plenty for a smoke run (compilation is most of its time)
    args += ["--set", "collect_episodes=10", "wm_epochs=1"]
    args += ["--quiet", "--no-checkpoints", "--no-tensorboard", "--out", str(out)]
    proc = subprocess.run(
        [sys.executable, str(ROOT / "train.py"), *args], cwd=ROOT, env=env, capture_output=True, text=True,
        timeout=900,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    from shwm_jax.run import results

    metrics = json.loads((out / "metrics.json").read_text())
    results.validate_metrics(metrics)
    assert metrics["env"] == name and metrics["variant"] == "shwm-nm"
    assert metrics["references"]["oracle"]["summary"]["success_rate"]["mean"] == 1.0
    ev = metrics["per_seed"][0]["eval"]
    assert np.isfinite(ev["recon_mse"]) and 0.0 <= ev["success_rate"] <= 1.0
    assert ev["trajectory_length"] <= envs.PRESETS[name].max_steps and ev["optimal_length"] > 0
    # the saved agent acts on MiniGrid's 6 actions: the policy head and the ensemble's action input
    from shwm_jax.run import saved_agent

    agent_params, wm_params = saved_agent.load_run(out).params(0)
    assert agent_params["policy"]["Dense_2"]["kernel"].shape[-1] == 6
    assert wm_params["ensemble"]["members"]["fc0"]["kernel"].shape[-2] == 32 + 6
    assert metrics["observation"] == "egocentric" and metrics["obs_shape"] == list(
        envs.PRESETS[name].obs_shape
    )
    if name == "MiniGrid-Memory-S13":
        _gym_loop_acts_as_the_functional_policy(out, name)


def _gym_loop_acts_as_the_functional_policy(run_dir, name):
    """docs/cli.md's load -> act loop on MiniGrid: the policy fed the gymnasium dict and
    ``info["agent_pos"]`` acts as on the functional env's planes and cell; without the cell it refuses."""
    import gymnasium as gym

    from shwm_jax import load_policy

    policy = load_policy(run_dir, seed=0)
    env = gym.make(f"shwm/{name}-v0")
    obs, info = env.reset(seed=3)
    with pytest.raises(ValueError, match="cell=info"):
        policy.act(jax.random.key(0), obs, policy.reset())
    state = twin = policy.reset()
    params = envs.PRESETS[name]
    for t in range(12):
        functional = env.unwrapped.state
        k = jax.random.key(t)
        action, state = policy.act(k, obs, state, cell=info["agent_pos"])
        planes = MiniGrid().get_obs(functional, params)
        same, twin = policy.act(k, planes, twin, cell=functional.agent_pos)
        assert int(action) == int(same)
        np.testing.assert_allclose(np.asarray(state.map.features), np.asarray(twin.map.features))
        obs, _, terminated, truncated, info = env.step(int(action))
        if terminated or truncated:
            break


def test_baselines_and_agent_size_their_heads_to_the_env():
    from shwm_jax.core import agent, baselines, config, world_model

    key = jax.random.key(0)
    for name, n in (("MiniGrid-Memory-S13", 6), ("GridNav-Paper-8x8", 4)):  # shapes only: eval_shape
        cfg = config.get_preset("smoke", env_id=name)
        obs = jnp.zeros(envs.PRESETS[name].obs_shape)
        for variant in ("ppo-mlp", "ppo-gru"):
            c = cfg.for_variant(variant)
            params = jax.eval_shape(baselines.init_params, key, c)
            h = jnp.zeros((c.baseline_hidden,))
            _, logits, _ = jax.eval_shape(baselines.apply, params, c, h, obs, jnp.bool_(True))
            assert logits.shape == (n,)
        policy = jax.eval_shape(agent.init_agent_params, key, cfg)["policy"]
        assert policy["Dense_2"]["kernel"].shape[-1] == n
        wm = jax.eval_shape(functools.partial(world_model.init_world_model, obs_shape=obs.shape), key, cfg)
        assert wm["ensemble"]["members"]["fc0"]["kernel"].shape[-2] == cfg.latent_dim + n
        z = jnp.zeros((cfg.latent_dim,))
        members = jax.eval_shape(world_model.predict_next, wm, z, jnp.int32(n - 1), cfg)
        assert members.shape == (cfg.ensemble_size, cfg.latent_dim)


def test_fig7_draws_a_minigrid_observation_with_its_own_channel_names(tmp_path):
    from shwm_jax.analysis import plots
    from shwm_jax.run import experiments

    for params in envs.PRESETS.values():
        assert len(params.channel_names) == params.num_channels
    name = "MiniGrid-Memory-S8"
    (tmp_path / "experiment.json").write_text(json.dumps({"env": name}))  # a record from before the field
    grid_names = experiments._channel_names(tmp_path)  # what make_figures passes to Fig. 7
    assert grid_names == envs.make(name, observation="grid")[1].channel_names and len(grid_names) == 10
    (tmp_path / "experiment.json").write_text(json.dumps({"env": name, "observation": "egocentric"}))
    names = experiments._channel_names(tmp_path)
    assert names == envs.PRESETS[name].channel_names and len(names) == 9 and "walls" in names
    assert experiments._channel_names(tmp_path / "absent") == ("agent", "goal", "noise", "walls")
    env, params = envs.make(name)
    obs, _ = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(jax.random.key(0), 2), params)
    obs = np.asarray(obs)
    out = plots.fig7_reconstructions(obs, obs, tmp_path / "fig7.png", channel_names=names)
    assert Path(out).stat().st_size > 0
    with pytest.raises(ValueError, match="C = 9"):  # GridNav's four names (make_figures before the fix)
        plots.fig7_reconstructions(obs, obs, tmp_path / "bad.png")


def test_map_writes_at_the_agents_cell_on_the_egocentric_view():
    """The egocentric view does not show the agent's cell: the neural map writes at the env state's
    ``agent_pos`` (start-relative, ``neural_map.cell_index``), step after step, and the written slot is
    that cell."""
    from shwm_jax.core import agent, config, ppo, world_model

    cfg = config.get_preset("smoke", env_id="MiniGrid-FourRooms").for_variant("shwm-obs").validate()
    assert cfg.env_params.obs_shape == (7, 7, 8)
    key = jax.random.key(0)
    wm = world_model.init_world_model(key, cfg, cfg.env_params.obs_shape)
    params = agent.init_agent_params(key, cfg)
    env, env_params = cfg.make_env()
    c = ppo.init_actor(key, cfg, 3)
    m = agent.map_size_for(cfg)
    fwd = jax.jit(
        jax.vmap(lambda c, k: agent.forward(params, wm, c, k, jnp.int32(0), cfg)[3:5], in_axes=(0, None))
    )
    step = jax.jit(jax.vmap(lambda k, s, a: env.step_env(k, s, a, env_params)))
    moved = False
    for t in range(12):
        cells, maps = fwd(c, key)
        pos, start = np.asarray(c.env_state.agent_pos), np.asarray(c.env_state.start_pos)
        np.testing.assert_array_equal(np.asarray(cells), pos - start + m // 2)
        flat = np.asarray(cells)[:, 0] * m + np.asarray(cells)[:, 1]
        assert all(f in np.asarray(maps.cells)[e] for e, f in enumerate(flat))  # the written slot
        moved |= bool(np.any(pos != start))
        action = jnp.full((3,), 2 if t % 3 else 1, jnp.int32)  # forward, with a right turn now and then
        obs, state, *_ = step(jax.random.split(jax.random.key(t), 3), c.env_state, action)
        c = c.replace(env_state=state, obs=obs, map_state=maps, first=jnp.zeros((3,), bool))
    assert moved  # the check covered cells away from the start


def test_config_observation_picks_the_view_and_old_records_read_as_the_grid_frame():
    from shwm_jax.core.config import Config, get_preset

    cfg = get_preset("smoke", env_id="MiniGrid-FourRooms")
    kinds = {
        o: cfg.replace(observation=o).validate() for o in ("", "egocentric", "egocentric-transparent", "grid")
    }
    assert {o: c.observation_record()["observation"] for o, c in kinds.items()} == {
        "": "egocentric", "egocentric": "egocentric", "egocentric-transparent": "egocentric-transparent",
        "grid": "grid",
    }  # fmt: skip
    assert kinds["egocentric-transparent"].env_params.see_through_walls
    assert not kinds[""].env_params.see_through_walls
    assert kinds["grid"].observation_record()["obs_shape"] == [19, 19, 9]
    assert kinds[""].observation_record()["obs_shape"] == [7, 7, 8]
    # a config.json from before the field (every MiniGrid agent then saw the grid frame)
    old = {k: v for k, v in cfg.to_dict().items() if k != "observation"}
    assert Config.from_dict(old).observation_kind == "grid"
    assert Config.from_dict(get_preset("smoke").to_dict()).observation_kind == "grid"  # GridNav's only one
    with pytest.raises(ValueError, match="Config.observation='egocentric' is invalid"):
        get_preset("smoke").replace(observation="egocentric").validate()
    with pytest.raises(ValueError, match="Config.observation='ego' is invalid"):
        cfg.replace(observation="ego").validate()
    with pytest.raises(ValueError, match="MiniGridParams.observation='x'"):
        envs.make("MiniGrid-FourRooms", observation="x")
