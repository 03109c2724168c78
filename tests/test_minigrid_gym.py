"""The gymnasium observation of the MiniGrid ids (envs/gym_adapter.py): MiniGrid's own Dict, against
Farama MiniGrid's ``gen_obs()`` on the same grid, cell, heading and carried object; ``ImgObsWrapper``
on it; the vector env's batched Dict and ``final_obs``; ``info["agent_pos"]``; the grid-frame override;
and ``planes_from_minigrid`` of the Dict against the functional env's ``get_obs``.

Compilation dominates: the tests share the default params of each task (one compile of the single
env's reset and step per params; module-level caches for the other jitted functions).
"""

from __future__ import annotations

import functools
import warnings

import gymnasium as gym
import jax
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode, SyncVectorEnv
from gymnasium.vector.utils import batch_space
from minigrid.core.grid import Grid
from minigrid.core.mission import MissionSpace
from minigrid.core.world_object import Ball, Box, Door, Goal, Key, Wall
from minigrid.minigrid_env import MiniGridEnv
from minigrid.wrappers import ImgObsWrapper

import envs
from envs import minigrid as M
from envs.gym_adapter import GridNavEnv, GridNavVectorEnv, env_id

VIEW = {"MiniGrid-FourRooms": 7, "MiniGrid-DoorKey-8x8": 7, "MiniGrid-Memory-S8": 3, "MiniGrid-Memory-S13": 3,
        "MiniGrid-UnlockPickUp": 7, "MiniGrid-BlockedUnlockPickUp": 7}  # fmt: skip
COMPARED = (
    "MiniGrid-FourRooms",
    "MiniGrid-DoorKey-8x8",
    "MiniGrid-Memory-S8",
    "MiniGrid-BlockedUnlockPickUp",
)
# xminigrid colour -> Farama colour name (xminigrid.core.constants.Colors)
COLOUR = {1: "red", 2: "green", 3: "blue", 4: "purple", 5: "yellow", 6: "grey"}


def _dict_space(view: int) -> gym.spaces.Dict:
    return gym.spaces.Dict(
        {"image": gym.spaces.Box(0, 255, (view, view, 3), np.uint8), "direction": gym.spaces.Discrete(4)}
    )


# ------------------------------------------------------------------ Farama MiniGrid
class _Blank(MiniGridEnv):
    """A Farama env whose grid, agent and pocket the test sets (``_farama_obs``)."""

    def __init__(self, width: int, height: int, view: int, see_through_walls: bool):
        super().__init__(
            mission_space=MissionSpace(mission_func=lambda: ""),
            width=width,
            height=height,
            agent_view_size=view,
            see_through_walls=see_through_walls,
            max_steps=10,
        )

    def _gen_grid(self, width, height):
        self.grid = Grid(width, height)
        self.agent_pos, self.agent_dir = (1, 1), 0


def _farama_object(tile: int, colour: int):
    c = COLOUR.get(int(colour), "grey")
    make = {
        M.WALL: lambda: Wall(),
        M.GOAL: lambda: Goal(),
        M.KEY: lambda: Key(c),
        M.BALL: lambda: Ball(c),
        M.SQUARE: lambda: Box(c),
        M.DOOR_LOCKED: lambda: Door(c, is_locked=True),
        M.DOOR_CLOSED: lambda: Door(c),
        M.DOOR_OPEN: lambda: Door(c, is_open=True),
    }
    assert int(tile) in make or int(tile) == M.FLOOR, f"tile {tile} has no Farama object"
    return make.get(int(tile), lambda: None)()


@functools.cache
def _farama_env(width: int, height: int, view: int, see_through_walls: bool) -> _Blank:
    env = _Blank(width, height, view, see_through_walls)
    env.reset(seed=0)
    return env


def _farama_obs(state, params: M.MiniGridParams, see_through_walls: bool) -> dict:
    """Farama's ``gen_obs()`` with ``state``'s grid, agent cell and heading and carried object."""
    env = _farama_env(params.width, params.height, params.view_size, see_through_walls)
    grid = np.asarray(state.xm.grid)
    env.grid = Grid(params.width, params.height)
    for r in range(params.height):
        for c in range(params.width):
            obj = _farama_object(*grid[r, c])
            if obj is not None:
                env.grid.set(c, r, obj)  # Farama: (x, y) = (col, row)
    row, col = (int(v) for v in np.asarray(state.agent_pos))
    env.agent_pos = (col, row)
    env.agent_dir = (int(state.direction) + 3) % 4  # xminigrid 0 up, 1 right -> Farama 0 right, 3 up
    pocket = np.asarray(state.xm.agent.pocket)
    env.carrying = _farama_object(*pocket) if pocket[0] != M.EMPTY else None
    return env.gen_obs()


@functools.cache
def _oracle(preset: str):
    params = envs.PRESETS[preset]
    return jax.jit(lambda state: M.oracle_policy(None, state, params))


@functools.cache
def _planes_and_get_obs(preset: str, see_through_walls: bool):
    env, params = envs.make(preset, see_through_walls=see_through_walls)
    return jax.jit(
        lambda image, direction, state: (
            M.planes_from_minigrid(image, direction, params),
            env.get_obs(state, params),
        )
    )


# ------------------------------------------------------------------ spaces, check_env
@pytest.mark.parametrize("preset", list(VIEW))
def test_observation_space_is_minigrids_dict(preset):
    env = gym.make(env_id(preset))
    assert env.observation_space == _dict_space(VIEW[preset])
    assert env.action_space == gym.spaces.Discrete(6)
    vec = GridNavVectorEnv(3, preset)
    assert vec.single_observation_space == _dict_space(VIEW[preset])
    assert vec.observation_space == batch_space(_dict_space(VIEW[preset]), 3)


def test_check_env_passes_without_warnings():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        made = gym.make("shwm/MiniGrid-FourRooms-v0")
        check_env(made.unwrapped)
        made.close()
    assert not caught, [str(w.message) for w in caught]


def test_grid_override_keeps_the_float_box():
    env = gym.make("shwm/MiniGrid-FourRooms-v0", observation="grid")
    assert env.observation_space == gym.spaces.Box(0.0, 1.0, (19, 19, 9), np.float32)
    assert GridNavVectorEnv(2, "MiniGrid-FourRooms", observation="grid").single_observation_space == (
        env.observation_space
    )
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == (19, 19, 9)
    row, col = info["agent_pos"]
    assert obs[row, col, 0] == 1.0 and obs[..., 0].sum() == 1.0  # channel 0: the agent's cell


# ------------------------------------------------------------------ against Farama MiniGrid
@pytest.mark.parametrize("preset", COMPARED)
def test_observation_equals_farama_gen_obs(preset):
    """Two envs in lockstep (same seeds and actions, so the same states): the transparent view
    (``see_through_walls=True``) against Farama's ``see_through_walls=True``, and the default
    (``see_through_walls=False``, MiniGrid's occlusion) against Farama's ``False``.  12 random actions
    from each seeded reset, then the oracle (on DoorKey: the key is picked up and carried, the door
    opened) until the episode ends; the planes of each Dict equal the functional env's ``get_obs`` of
    the state."""
    pair = (gym.make(env_id(preset), see_through_walls=True), gym.make(env_id(preset)))
    assert not pair[1].unwrapped.params.see_through_walls
    params = pair[0].unwrapped.params
    rng = np.random.default_rng(0)
    seen = {"states": 0, "carrying": 0, "door_open": 0, "occluded_differs": 0}
    for seed in range(2):
        outs = [env.reset(seed=seed) + (False, False) for env in pair]  # (obs, info, terminated, truncated)
        for t in range(200):
            state = pair[0].unwrapped.state
            np.testing.assert_array_equal(
                np.asarray(state.xm.grid), np.asarray(pair[1].unwrapped.state.xm.grid)
            )
            for (obs, info, _, _), env, stw in zip(outs, pair, (True, False), strict=True):
                assert env.observation_space.contains(obs) and isinstance(obs["direction"], int)
                np.testing.assert_array_equal(info["agent_pos"], np.asarray(env.unwrapped.state.agent_pos))
                farama = _farama_obs(env.unwrapped.state, params, stw)
                np.testing.assert_array_equal(obs["image"], farama["image"], err_msg=f"{preset} {stw} {t}")
                assert obs["direction"] == farama["direction"]
                planes, get_obs = _planes_and_get_obs(preset, stw)(
                    obs["image"], obs["direction"], env.unwrapped.state
                )
                np.testing.assert_array_equal(np.asarray(planes), np.asarray(get_obs))
            seen["states"] += 1
            seen["occluded_differs"] += not np.array_equal(outs[0][0]["image"], outs[1][0]["image"])
            seen["carrying"] += int(np.asarray(state.xm.agent.pocket)[0]) != M.EMPTY
            seen["door_open"] += bool(np.any(np.asarray(state.xm.grid)[..., 0] == M.DOOR_OPEN))
            if outs[0][2] or outs[0][3]:
                assert outs[1][2:] == outs[0][2:]
                break
            action = int(rng.integers(0, 6)) if t < 12 else int(_oracle(preset)(state))
            outs = [(o, i, te, tr) for o, _, te, tr, i in (env.step(action) for env in pair)]
        else:
            raise AssertionError(f"{preset}: the oracle did not end the episode of seed {seed}")
    if preset in ("MiniGrid-DoorKey-8x8", "MiniGrid-BlockedUnlockPickUp"):
        assert seen["carrying"] > 0 and seen["door_open"] > 0, seen
    if preset != "MiniGrid-Memory-S8":  # Memory's 3x3 view rarely has a wall in front of another cell
        assert seen["occluded_differs"] > 0, seen


# ------------------------------------------------------------------ Farama wrappers
def test_img_obs_wrapper():
    wrapped = ImgObsWrapper(gym.make("shwm/MiniGrid-FourRooms-v0"))
    plain = gym.make("shwm/MiniGrid-FourRooms-v0")
    assert wrapped.observation_space == gym.spaces.Box(0, 255, (7, 7, 3), np.uint8)
    img, _ = wrapped.reset(seed=3)
    obs, _ = plain.reset(seed=3)
    np.testing.assert_array_equal(img, obs["image"])
    for action in (2, 1, 2, 2, 0, 2):
        img, reward, term, trunc, _ = wrapped.step(action)
        obs, reward_p, term_p, trunc_p, _ = plain.step(action)
        assert img.dtype == np.uint8 and wrapped.observation_space.contains(img)
        np.testing.assert_array_equal(img, obs["image"])
        assert (reward, term, trunc) == (reward_p, term_p, trunc_p)


# ------------------------------------------------------------------ vector env
N = 4


def _single_max3() -> GridNavEnv:
    return GridNavEnv("MiniGrid-FourRooms", max_steps=3)


def test_vector_env_dict_final_obs_and_agent_pos():
    """``max_steps=3``: every env truncates on the third step.  Batched Dict shapes and dtypes;
    ``final_obs`` holds each ended env's Dict, equal to what the single env's step from the same
    state shows; the top-level info and observation are the new episode's; ``agent_pos`` is the
    state's (``final_info``: the ended episode's last cell)."""
    vec = GridNavVectorEnv(N, "MiniGrid-FourRooms", max_steps=3)
    single = _single_max3()
    single.reset(seed=0)
    obs, info = vec.reset(seed=0)
    rng = np.random.default_rng(0)
    for t in range(1, 4):
        assert vec.observation_space.contains(obs)
        assert obs["image"].shape == (N, 7, 7, 3) and obs["image"].dtype == np.uint8
        assert obs["direction"].shape == (N,) and obs["direction"].dtype == np.int64
        assert info["agent_pos"].shape == (N, 2) and info["agent_pos"].dtype == np.int32
        np.testing.assert_array_equal(info["agent_pos"], np.asarray(vec.state.agent_pos))
        assert info["_agent_pos"].all()
        before = vec.state
        actions = rng.integers(0, 6, N)
        obs, _, term, trunc, info = vec.step(actions)
        assert not term.any() and ("final_obs" in info) == (t == 3)
        np.testing.assert_array_equal(trunc, np.full(N, t == 3))
    np.testing.assert_array_equal(info["_final_obs"], np.ones(N, bool))
    fin = info["final_info"]
    assert fin["agent_pos"].shape == (N, 2) and fin["agent_pos"].dtype == np.int32 and fin["_agent_pos"].all()
    np.testing.assert_array_equal(fin["episode_length"], np.full(N, 3))
    for i in range(N):
        final = info["final_obs"][i]
        assert isinstance(final, dict) and vec.single_observation_space.contains(final)
        assert isinstance(final["direction"], int)
        # the single env stepped from env i's state before the last step
        single._state = jax.tree.map(lambda x, i=i: x[i], before)
        expect, _, _, trunc_i, info_i = single.step(int(actions[i]))
        assert trunc_i
        np.testing.assert_array_equal(final["image"], expect["image"])
        assert final["direction"] == expect["direction"]
        np.testing.assert_array_equal(fin["agent_pos"][i], info_i["agent_pos"])
    # the new episodes: time 0, the observation and agent_pos of the fresh states
    np.testing.assert_array_equal(info["episode_length"], np.zeros(N))
    np.testing.assert_array_equal(info["agent_pos"], np.asarray(vec.state.agent_pos))
    np.testing.assert_array_equal(np.asarray(vec.state.start_pos), np.asarray(vec.state.agent_pos))


def test_vector_info_matches_sync_vector_env_structure():
    """Same obs, info and ``final_info`` keys, dtypes and shapes as ``SyncVectorEnv`` of the single env."""
    ours = GridNavVectorEnv(N, "MiniGrid-FourRooms", max_steps=3)
    sync = SyncVectorEnv([_single_max3] * N, autoreset_mode=AutoresetMode.SAME_STEP)
    assert ours.observation_space == sync.observation_space
    results = [ours.reset(seed=0), sync.reset(seed=0)]
    for t in range(4):
        (o_obs, o_info), (s_obs, s_info) = ((r[0], r[-1]) for r in results)
        assert set(o_obs) == set(s_obs) == {"image", "direction"}
        for k in o_obs:
            assert o_obs[k].dtype == s_obs[k].dtype and o_obs[k].shape == s_obs[k].shape, k
        assert set(o_info) == set(s_info), (set(o_info), set(s_info))
        for k, v in o_info.items():
            if k == "final_obs":
                for a, b in zip(v, s_info[k], strict=True):
                    assert type(a) is type(b) and set(a) == set(b)
                    assert type(a["direction"]) is type(b["direction"])
                    assert a["image"].dtype == b["image"].dtype and a["image"].shape == b["image"].shape
            elif k == "final_info":
                assert set(v) == set(s_info[k])
                for kk in v:
                    assert v[kk].dtype == s_info[k][kk].dtype and v[kk].shape == s_info[k][kk].shape, kk
            else:
                assert v.dtype == s_info[k].dtype and v.shape == s_info[k].shape, k
        assert ("final_obs" in o_info) == (t == 3)
        actions = np.full(N, 1, np.int64)
        results = [ours.step(actions), sync.step(actions)]


# ------------------------------------------------------------------ agent_pos on GridNav
def test_gridnav_info_has_agent_pos():
    """Every env's info has ``agent_pos``; GridNav's vector ``final_info`` holds the ended episode's
    last cell (the goal on termination)."""
    env = GridNavEnv("GridNav-Paper-8x8")
    _, info = env.reset(seed=0)
    assert info["agent_pos"].dtype == np.int32 and info["agent_pos"].shape == (2,)
    np.testing.assert_array_equal(info["agent_pos"], np.asarray(env.state.agent_pos))
    vec = GridNavVectorEnv(8, "GridNav-Paper-8x8")
    vec.reset(seed=0)
    ended = 0
    for _ in range(52):  # always "up": each episode ends on the goal or by truncation within 50 steps
        goal, before = np.asarray(vec.state.goal_pos), np.asarray(vec.state.agent_pos)
        obs, _, term, trunc, info = vec.step(np.zeros(8, np.int64))
        np.testing.assert_array_equal(info["agent_pos"], np.asarray(vec.state.agent_pos))
        if "final_info" not in info:
            continue
        fin = info["final_info"]
        for i in np.flatnonzero(term | trunc):
            ended += 1
            up = np.maximum(before[i] - (1, 0), (1, before[i][1]))  # the wall border stops it
            np.testing.assert_array_equal(fin["agent_pos"][i], goal[i] if term[i] else up)
    assert ended > 0
