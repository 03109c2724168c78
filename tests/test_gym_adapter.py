"""Tests of the gymnasium adapters (envs/gym_adapter.py; docs/design.md §2)."""

from __future__ import annotations

import warnings

import gymnasium as gym
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env, data_equivalence
from gymnasium.vector import AutoresetMode, SyncVectorEnv

import envs
from envs.grid_nav import ACTION_DELTAS
from envs.gym_adapter import GridNavEnv, GridNavVectorEnv, env_id, register_all

PRESETS = list(envs.PRESETS)


def _non_goal_action(env: GridNavEnv) -> int:
    """An action whose (slip-free) move does not reach the goal."""
    s = env.state
    for a in range(4):
        if not np.array_equal(np.asarray(s.agent_pos) + ACTION_DELTAS[a], np.asarray(s.goal_pos)):
            return a
    raise AssertionError("unreachable")


# ------------------------------------------------------------------ single env
@pytest.mark.parametrize("preset", PRESETS)
def test_check_env_passes_without_warnings(preset):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(GridNavEnv(preset))
        check_env(GridNavEnv(preset, render_mode="rgb_array"))
        made = gym.make(env_id(preset))
        check_env(made.unwrapped)
        made.close()
    assert not caught, [str(w.message) for w in caught]


def test_registration_is_idempotent_and_complete():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ids = register_all()
        ids_again = envs.register_gymnasium()
    assert not caught, [str(w.message) for w in caught]
    assert ids == ids_again == [f"shwm/{p}-v0" for p in PRESETS]
    for preset, eid in zip(PRESETS, ids, strict=True):
        spec = gym.spec(eid)
        assert spec.entry_point == "envs.gym_adapter:GridNavEnv"
        assert spec.vector_entry_point == "envs.gym_adapter:GridNavVectorEnv"
        assert spec.max_episode_steps is None and spec.kwargs == {"preset": preset}


def test_gym_make_spaces_and_no_time_limit():
    env = gym.make("shwm/GridNav-Rooms-13x13-v0")
    assert isinstance(env.unwrapped, GridNavEnv) and env.unwrapped.preset == "GridNav-Rooms-13x13"
    assert not any(isinstance(w, gym.wrappers.TimeLimit) for w in _wrappers(env))
    assert env.observation_space == gym.spaces.Box(0.0, 1.0, (13, 13, 4), np.float32)
    assert env.action_space == gym.spaces.Discrete(4)
    obs, info = env.reset(seed=0)
    assert obs.shape == (13, 13, 4) and obs.dtype == np.float32 and env.observation_space.contains(obs)
    assert set(info) == {"optimal_steps", "episode_return", "episode_length", "agent_pos"}
    np.testing.assert_array_equal(info["agent_pos"], np.asarray(env.unwrapped.state.agent_pos))
    assert info["agent_pos"].dtype == np.int32 and info["agent_pos"].shape == (2,)
    # Overrides reach the params.
    assert gym.make("shwm/GridNav-Paper-8x8-v0", max_steps=7).unwrapped.params.max_steps == 7


def _wrappers(env):
    while isinstance(env, gym.Wrapper):
        yield env
        env = env.env


def test_reset_seed_reproducible():
    env = GridNavEnv("GridNav-PO-8x8")
    obs_a, info_a = env.reset(seed=123)
    steps_a = [env.step(a) for a in (0, 1, 2, 3, 0)]
    obs_b, info_b = env.reset(seed=123)
    steps_b = [env.step(a) for a in (0, 1, 2, 3, 0)]
    np.testing.assert_array_equal(obs_a, obs_b)
    assert data_equivalence(info_a, info_b)  # agent_pos is an array
    for x, y in zip(steps_a, steps_b, strict=True):
        np.testing.assert_array_equal(x[0], y[0])
        assert data_equivalence(x[1:], y[1:])
    obs_c, _ = env.reset(seed=124)
    assert not np.array_equal(obs_a, obs_c)
    # Unseeded resets continue the generator: consecutive episodes differ.
    obs_d, _ = env.reset()
    obs_e, _ = env.reset()
    assert not np.array_equal(obs_d, obs_e)


@pytest.mark.parametrize("action", [4, -1, 1.5, 2.0, "up", None, True, np.array([1]), np.float32(2.0), 10**9])
def test_bad_action_raises(action):
    env = GridNavEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError) as exc:
        env.step(action)
    msg = str(exc.value)
    assert "0..3" in msg and "action" in msg


@pytest.mark.parametrize("action", [0, np.int64(1), np.int32(2), np.array(3), jnp.int32(1), np.uint8(2)])
def test_integer_actions_accepted(action):
    env = GridNavEnv()
    env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(action)
    assert isinstance(reward, float) and isinstance(terminated, bool) and isinstance(truncated, bool)
    assert obs.dtype == np.float32 and info["episode_length"] == 1


def test_single_env_truncates_without_autoreset():
    env = GridNavEnv("GridNav-Paper-8x8")
    _, info = env.reset(seed=5)
    assert info["episode_length"] == 0
    start = np.asarray(env.state.start_pos)
    for t in range(1, 51):
        obs, reward, terminated, truncated, info = env.step(_non_goal_action(env))
        assert not terminated and reward == pytest.approx(-0.01)
        assert truncated == (t == 50) and info["episode_length"] == t
    assert info["episode_return"] == pytest.approx(-0.5, abs=1e-5)
    # No auto-reset: the state is the truncated episode's (time 50, same start).
    assert int(env.state.time) == 50
    np.testing.assert_array_equal(np.asarray(env.state.start_pos), start)
    agent = np.asarray(env.state.agent_pos)
    assert obs[agent[0], agent[1], 0] == 1.0 and obs[..., 0].sum() == 1.0


def test_single_env_terminates_on_goal():
    env = GridNavEnv("GridNav-Paper-8x8")
    _, info = env.reset(seed=6)
    optimal = info["optimal_steps"]
    assert optimal >= 1
    for t in range(1, optimal + 1):
        action = int(envs.oracle_policy(None, env.state, env.params))
        obs, reward, terminated, truncated, info = env.step(action)
        assert terminated == (t == optimal) and not truncated
    assert reward == pytest.approx(10.0)
    assert info["episode_length"] == optimal
    assert info["episode_return"] == pytest.approx(10.0 - 0.01 * (optimal - 1), abs=1e-5)
    np.testing.assert_array_equal(obs[..., 0], obs[..., 1])  # agent on the goal


def test_render_modes():
    env = GridNavEnv("GridNav-Paper-8x8", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (128, 128, 3) and frame.dtype == np.uint8
    quiet = GridNavEnv()
    quiet.reset(seed=0)
    assert quiet.render() is None
    with pytest.raises(ValueError, match="render_mode"):
        GridNavEnv(render_mode="human")


def test_step_before_reset_raises():
    with pytest.raises(RuntimeError, match="reset"):
        GridNavEnv().step(0)


# ------------------------------------------------------------------ vector env
N_VEC = 8  # one batch size (and preset) for most tests: one compile of the batched kernels


def test_vector_env_spaces_and_shapes():
    vec = GridNavVectorEnv(8, preset="GridNav-Rooms-13x13")
    assert vec.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    assert vec.single_observation_space.shape == (13, 13, 4)
    assert vec.observation_space.shape == (8, 13, 13, 4)
    assert vec.single_action_space == gym.spaces.Discrete(4)
    assert vec.action_space == gym.spaces.MultiDiscrete(np.full(8, 4))
    obs, info = vec.reset(seed=0)
    assert obs.shape == (8, 13, 13, 4) and obs.dtype == np.float32 and vec.observation_space.contains(obs)
    assert info["episode_length"].shape == (8,) and np.all(info["episode_length"] == 0)
    obs, reward, term, trunc, info = vec.step(vec.action_space.sample())
    assert obs.shape == (8, 13, 13, 4) and vec.observation_space.contains(obs)
    assert reward.shape == (8,) and reward.dtype == np.float64
    assert term.shape == trunc.shape == (8,) and term.dtype == trunc.dtype == np.bool_
    frames = GridNavVectorEnv(N_VEC, render_mode="rgb_array")
    frames.reset(seed=0)
    rendered = frames.render()
    assert len(rendered) == N_VEC and rendered[0].shape == (128, 128, 3) and rendered[0].dtype == np.uint8


@pytest.mark.parametrize(
    "actions",
    [
        np.zeros(3, np.int64),
        np.zeros((4, 1), np.int64),
        np.full(4, 4),
        np.array([0, 1, -1, 2]),
        np.full(4, 1.0),
        [0, 1, 2, 3.5],
        2,
    ],
)
def test_vector_env_bad_actions_raise(actions):
    vec = GridNavVectorEnv(4)
    with pytest.raises(ValueError, match="0..3"):
        vec.step(actions)


def test_vector_env_seed_reproducible():
    vec = GridNavVectorEnv(N_VEC)
    acts = np.random.default_rng(0).integers(0, 4, (5, N_VEC))
    runs = []
    for _ in range(2):
        obs, _ = vec.reset(seed=42)
        runs.append([obs] + [vec.step(a)[0] for a in acts])
    for x, y in zip(*runs, strict=True):
        np.testing.assert_array_equal(x, y)
    other, _ = vec.reset(seed=43)
    assert not np.array_equal(other, runs[0][0])


def test_vector_env_same_step_autoreset_semantics():
    n, steps = N_VEC, 80
    vec = GridNavVectorEnv(n, preset="GridNav-Paper-8x8")
    obs, info = vec.reset(seed=1)
    rng = np.random.default_rng(1)
    counter = np.zeros(n, np.int64)
    returns = np.zeros(n)
    seen_term = seen_trunc = 0
    for _ in range(steps):
        prev_opt = info["optimal_steps"].copy()
        obs, reward, term, trunc, info = vec.step(rng.integers(0, 4, n))
        counter += 1
        returns += reward
        done = term | trunc
        state = vec.state
        # Returned obs always show the current episode's agent (a fresh one for ended envs).
        agent_ch = obs[..., 0]
        for i in range(n):
            assert (
                agent_ch[i, state.agent_pos[i, 0], state.agent_pos[i, 1]] == 1.0 and agent_ch[i].sum() == 1.0
            )
        if not done.any():
            assert "final_obs" not in info and "final_info" not in info
            np.testing.assert_array_equal(info["episode_length"], counter)
            continue
        np.testing.assert_array_equal(info["_final_obs"], done)
        np.testing.assert_array_equal(info["_final_info"], done)
        fin = info["final_info"]
        for i in range(n):
            if not done[i]:
                assert info["final_obs"][i] is None
                assert info["episode_length"][i] == counter[i]
                continue
            final = info["final_obs"][i]
            assert final.shape == (8, 8, 3) and final.dtype == np.float32
            assert fin["episode_length"][i] == counter[i] and fin["_episode_length"][i]
            assert fin["episode_return"][i] == pytest.approx(returns[i], abs=1e-4)
            assert fin["optimal_steps"][i] == prev_opt[i]
            if term[i]:
                seen_term += 1
                np.testing.assert_array_equal(final[..., 0], final[..., 1])  # agent on the goal
                assert returns[i] == pytest.approx(10.0 - 0.01 * (counter[i] - 1), abs=1e-4)
            else:
                seen_trunc += 1
                assert counter[i] == 50 and returns[i] == pytest.approx(-0.5, abs=1e-4)
                assert not np.array_equal(final[..., 0], final[..., 1])
            # The top-level info describes the new episode, and its obs is the new start.
            assert info["episode_length"][i] == 0 and info["episode_return"][i] == 0.0
            assert int(state.time[i]) == 0
            np.testing.assert_array_equal(obs[i, ..., 1].nonzero(), np.asarray(state.goal_pos[i])[:, None])
        counter[done] = 0
        returns[done] = 0.0
    assert seen_term > 0 and seen_trunc > 0


def test_vector_info_matches_sync_vector_env_structure():
    n = N_VEC
    ours = GridNavVectorEnv(n)
    sync = SyncVectorEnv([GridNavEnv] * n, autoreset_mode=AutoresetMode.SAME_STEP)
    o_info = ours.reset(seed=0)[1]
    s_info = sync.reset(seed=0)[1]
    _same_structure(o_info, s_info)
    # Always "up": every episode ends by step 50 (goal straight above, or truncation), so
    # steps with and without endings are compared; where an env ends differs between the two
    # (different episodes), so the masks are compared against each env's own `done`.
    both_ended = 0
    for _ in range(52):
        acts = np.zeros(n, np.int64)
        o = ours.step(acts)
        s = sync.step(acts)
        assert o[0].shape == s[0].shape and o[0].dtype == s[0].dtype
        for a, b in zip(o[1:4], s[1:4], strict=True):
            assert a.shape == b.shape and a.dtype == b.dtype
        _same_structure(o[4], s[4])
        both_ended += "final_info" in o[4] and "final_info" in s[4]
    assert both_ended > 0


def _same_structure(a: dict, b: dict):
    """Same keys, dtypes and shapes; masks checked for consistency within each info."""
    for info in (a, b):
        if "final_obs" in info:
            done = info["_final_obs"]
            assert [x is not None for x in info["final_obs"]] == done.tolist()
            np.testing.assert_array_equal(info["_final_info"], done)
            for k, v in info["final_info"].items():
                if k.startswith("_"):
                    np.testing.assert_array_equal(v, done)
        for k, v in info.items():
            if k.startswith("_") and k not in ("_final_obs", "_final_info"):
                assert v.all(), k
    a_keys = set(a) - {"final_obs", "_final_obs", "final_info", "_final_info"}
    b_keys = set(b) - {"final_obs", "_final_obs", "final_info", "_final_info"}
    assert a_keys == b_keys, (a_keys, b_keys)
    for k in a_keys:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
    for x, y in ((a, b), (b, a)):
        if "final_info" in x and "final_info" in y:
            assert set(x["final_info"]) == set(y["final_info"])
            for k in x["final_info"]:
                assert x["final_info"][k].dtype == y["final_info"][k].dtype, k


def test_make_vec_vector_entry_point_and_sync():
    vec = gym.make_vec("shwm/GridNav-Paper-8x8-v0", num_envs=8, vectorization_mode="vector_entry_point")
    assert isinstance(vec.unwrapped, GridNavVectorEnv) and vec.num_envs == 8
    obs, _ = vec.reset(seed=0)
    assert obs.shape == (8, 8, 8, 3)
    obs, reward, term, trunc, _ = vec.step(np.arange(8) % 4)
    assert obs.shape == (8, 8, 8, 3) and reward.shape == term.shape == trunc.shape == (8,)
    po = gym.make_vec(
        "shwm/GridNav-PO-8x8-v0", num_envs=2, vectorization_mode="vector_entry_point", slip_prob=0.0
    )
    assert po.unwrapped.params.slip_prob == 0.0 and po.unwrapped.params.view_radius == 1
    sync = gym.make_vec("shwm/GridNav-Paper-8x8-v0", num_envs=2, vectorization_mode="sync")
    obs, _ = sync.reset(seed=0)
    assert obs.shape == (2, 8, 8, 3)
    vec.close()
    sync.close()


@pytest.mark.parametrize("num_envs", [0, -1, 2.5, True])
def test_vector_env_bad_num_envs(num_envs):
    with pytest.raises(ValueError, match="num_envs"):
        GridNavVectorEnv(num_envs)
