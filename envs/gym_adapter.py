"""Gymnasium adapters for every preset of ``envs.PRESETS`` (docs/design.md §2; GridNav and the MiniGrid
tasks): a single ``gymnasium.Env`` and a JAX ``VectorEnv``.

    import gymnasium as gym
    import envs                                   # registers shwm/<preset>-v0 (cheap)
    env = gym.make("shwm/GridNav-Paper-8x8-v0")
    vec = gym.make_vec("shwm/GridNav-Paper-8x8-v0", num_envs=1024, vectorization_mode="vector_entry_point")

``GridNavEnv``: no auto-reset (``GridNav.step_env``); ``reset(seed=s)`` is reproducible.
``GridNavVectorEnv``: ``jit(vmap(GridNav.step))``, ``AutoresetMode.SAME_STEP`` with
``SyncVectorEnv``'s ``final_obs`` / ``final_info`` conventions, rewards, info keys and dtypes.
The env of a preset is ``envs.make``'s (``GridNav`` or ``envs.minigrid.MiniGrid``; the class names
stay).  Observation space ``Box(0, params.obs_high, params.obs_shape, float32)`` (GridNav:
``max(1, noise_scale)``; MiniGrid with ``observation="grid"``), except for the MiniGrid tasks with
their default egocentric view: MiniGrid's own ``Dict({"image": Box(0, 255, (view, view, 3), uint8),
"direction": Discrete(4)})`` (``MiniGrid.minigrid_obs``: Farama ``gen_obs()`` without
``"mission"``; batched ``image`` uint8[B, view, view, 3], ``direction`` int64[B]), so code written
for Farama MiniGrid's image and direction (``minigrid.wrappers.ImgObsWrapper`` included) runs on it
unchanged, and ``envs.minigrid.planes_from_minigrid`` turns it into the float planes the agent is
trained on.
Action space ``Discrete(params.num_actions)``; an action outside it raises ``ValueError``; info
always has ``optimal_steps``, ``episode_return``, ``episode_length`` and ``agent_pos`` (int32
(row, col) of the agent's cell, which the egocentric view does not show and the neural map writes
at).  ``register_all()`` registers every ``envs.PRESETS`` entry as ``shwm/<preset>-v0`` (no
``TimeLimit``).  Every choice in full: docs/design-choices.md, "envs.gym_adapter".
"""

from __future__ import annotations

import functools
import numbers
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.envs.registration import EnvSpec
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from envs.grid_nav import EnvParams, EnvState
from envs.minigrid import MiniGridParams

NAMESPACE = "shwm"
VERSION = 0
ENTRY_POINT = "envs.gym_adapter:GridNavEnv"
VECTOR_ENTRY_POINT = "envs.gym_adapter:GridNavVectorEnv"
RENDER_FPS = 10

# The envs hold no state and compare equal by type, so the module-level jitted functions take the env
# as a static argument and compile once per env class and static params configuration (static
# fields are part of the params' treedef, traceable ones are arguments).


def env_id(preset: str) -> str:
    """The gymnasium id of a preset, e.g. ``shwm/GridNav-Paper-8x8-v0``."""
    return f"{NAMESPACE}/{preset}-v{VERSION}"


def _make(preset: str, overrides: dict[str, Any]):
    from envs import make  # late import: envs/__init__ imports this module

    return make(preset, **overrides)


def _minigrid_dict(params) -> bool:
    """Whether the observation handed out is MiniGrid's own Dict (egocentric MiniGrid params)."""
    return isinstance(params, MiniGridParams) and params.observation == "egocentric"


def _observation_space(params) -> spaces.Space:
    if _minigrid_dict(params):  # MiniGrid's own (minigrid.minigrid_env.MiniGridEnv), without "mission"
        v = params.view_size
        return spaces.Dict(
            {"image": spaces.Box(0, 255, (v, v, 3), np.uint8), "direction": spaces.Discrete(4)}
        )
    return spaces.Box(low=0.0, high=params.obs_high, shape=params.obs_shape, dtype=np.float32)


def _handout(env, obs: jax.Array, state, params):
    """The observation to hand out (traced, one state): ``env.minigrid_obs`` for egocentric MiniGrid
    params, else ``obs`` (the float planes)."""
    return env.minigrid_obs(state, params) if _minigrid_dict(params) else obs


def _host_obs(obs, params):
    """One observation on the host: MiniGrid's ``{"image": uint8, "direction": int}`` or float32."""
    if _minigrid_dict(params):
        return {"image": np.array(obs["image"], dtype=np.uint8), "direction": int(obs["direction"])}
    return np.array(obs, dtype=np.float32)


def _host_obs_batch(obs, params):
    """A batch on the host: ``{"image": uint8[B, v, v, 3], "direction": int64[B]}`` or float32[B, ...]
    (the layout ``batch_space`` / ``SyncVectorEnv`` give)."""
    if _minigrid_dict(params):
        return {
            "image": np.array(obs["image"], dtype=np.uint8),
            "direction": np.array(obs["direction"], np.int64),
        }
    return np.array(obs, dtype=np.float32)


def _info(state: EnvState) -> dict[str, Any]:
    """Host-side info of the current episode (plain Python numbers; ``agent_pos`` int32 (row, col))."""
    return {
        "optimal_steps": int(state.episode_optimal_steps),
        "episode_return": float(state.episode_return),
        "episode_length": int(state.time),
        "agent_pos": np.array(state.agent_pos, dtype=np.int32),
    }


# ----------------------------------------------------------------- jitted kernels
@functools.partial(jax.jit, static_argnums=0)
def _reset(env, key: jax.Array, params: EnvParams):
    key, sub = jax.random.split(key)
    obs, state = env.reset(sub, params)
    return key, _handout(env, obs, state, params), state


@functools.partial(jax.jit, static_argnums=0)
def _step_env(env, key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams):
    key, sub = jax.random.split(key)
    obs, state, reward, terminated, truncated, _ = env.step_env(sub, state, action, params)
    return key, _handout(env, obs, state, params), state, reward, terminated, truncated


@functools.partial(jax.jit, static_argnums=0)
def _render(env, state: EnvState, params: EnvParams):
    return env.render(state, params)


@functools.partial(jax.jit, static_argnums=(0, 3))
def _reset_batch_jit(env, key: jax.Array, params: EnvParams, num_envs: int):
    key, sub = jax.random.split(key)
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(sub, num_envs), params)
    return key, jax.vmap(lambda o, s: _handout(env, o, s, params))(obs, state), state


def _step_one(env, key: jax.Array, state, action: jax.Array, params):
    """``env.step`` (same-step auto-reset) with the observations handed out (``_handout``):
    ``info["final_obs"]`` is the handed-out observation of the state the step reached before the
    reset (MiniGrid's view: ``info["final_minigrid_obs"]``, which ``MiniGrid.step`` gives), and
    ``info["agent_pos"]`` its cell."""
    obs, new_state, reward, terminated, truncated, info = env.step(key, state, action, params)
    info = dict(info)
    final_dict = info.pop("final_minigrid_obs", None)
    if _minigrid_dict(params):
        info["final_obs"] = final_dict
    return _handout(env, obs, new_state, params), new_state, reward, terminated, truncated, info


@functools.partial(jax.jit, static_argnums=0)
def _step_batch_jit(env, key: jax.Array, state: EnvState, actions: jax.Array, params: EnvParams):
    key, sub = jax.random.split(key)
    keys = jax.random.split(sub, actions.shape[0])
    obs, new_state, reward, terminated, truncated, info = jax.vmap(
        lambda k, s, a: _step_one(env, k, s, a, params)
    )(keys, state, actions)
    return key, obs, new_state, reward, terminated, truncated, info


@functools.partial(jax.jit, static_argnums=0)
def _render_batch_jit(env, state: EnvState, params: EnvParams):
    return jax.vmap(env.render, in_axes=(0, None))(state, params)


def _seed_key(rng: np.random.Generator) -> jax.Array:
    """A JAX key derived from one uint32 of gymnasium's generator."""
    return jax.random.key(int(rng.integers(0, 2**32, dtype=np.uint64)))


def _as_action(action: Any, num_actions: int) -> int:
    """Validate one action; return it as an int in 0..num_actions-1 or raise ``ValueError``."""
    if isinstance(action, jax.Array):
        action = np.asarray(action)
    if isinstance(action, np.ndarray):
        if action.shape != () or action.dtype.kind not in "iu":
            raise ValueError(
                f"invalid action {action!r} (shape {action.shape}, dtype {action.dtype}); allowed: an "
                f"integer scalar in 0..{num_actions - 1}"
            )
        action = action.item()
    if isinstance(action, bool | np.bool_) or not isinstance(action, numbers.Integral):
        raise ValueError(
            f"invalid action {action!r} of type {type(action).__name__}; allowed: an integer in "
            f"0..{num_actions - 1}"
        )
    if not 0 <= int(action) < num_actions:
        raise ValueError(f"action {action!r} is out of range; allowed: an integer in 0..{num_actions - 1}")
    return int(action)


def _as_actions(actions: Any, num_envs: int, num_actions: int) -> np.ndarray:
    """Validate a batch of actions; return int32[num_envs] or raise ``ValueError``."""
    if isinstance(actions, jax.Array):
        actions = np.asarray(actions)
    arr = np.asarray(actions)
    if arr.shape != (num_envs,):
        raise ValueError(
            f"actions have shape {arr.shape}; allowed: shape ({num_envs},) of integers in "
            f"0..{num_actions - 1}"
        )
    if arr.dtype.kind not in "iu":
        raise ValueError(
            f"actions have dtype {arr.dtype}; allowed: integers in 0..{num_actions - 1}, shape ({num_envs},)"
        )
    bad = (arr < 0) | (arr >= num_actions)
    if np.any(bad):
        idx = np.flatnonzero(bad)
        raise ValueError(
            f"actions {arr[idx[:8]].tolist()} at indices {idx[:8].tolist()} are out of range; allowed: "
            f"integers in 0..{num_actions - 1}"
        )
    return arr.astype(np.int32)


def _check_render_mode(render_mode: str | None, allowed: list[str]) -> None:
    if render_mode is not None and render_mode not in allowed:
        raise ValueError(f"render_mode={render_mode!r} is not supported; allowed: None or {allowed}")


# --------------------------------------------------------------------- single env
class GridNavEnv(gymnasium.Env):
    """One episode of a preset (GridNav or MiniGrid) behind the gymnasium API (no auto-reset).

    Args:
        preset: a name of ``envs.PRESETS``.
        render_mode: ``None`` or ``"rgb_array"`` (``render()`` returns uint8 ``(H*16, W*16, 3)``).
        **param_overrides: replace fields of the preset's ``EnvParams``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": RENDER_FPS}

    def __init__(self, preset: str = "GridNav-Paper-8x8", render_mode: str | None = None, **param_overrides):
        _check_render_mode(render_mode, self.metadata["render_modes"])
        self.preset = preset
        self.env, self.params = _make(preset, param_overrides)
        self.render_mode = render_mode
        self.observation_space = _observation_space(self.params)
        self.action_space = spaces.Discrete(self.params.num_actions)
        self._key: jax.Array | None = None
        self._state: EnvState | None = None
        self.spec = EnvSpec(
            id=env_id(preset),
            entry_point=ENTRY_POINT,
            kwargs={"preset": preset, **param_overrides},
            vector_entry_point=VECTOR_ENTRY_POINT,
        )

    @property
    def state(self) -> EnvState | None:
        """The current ``EnvState`` (on device), or ``None`` before the first reset."""
        return self._state

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        key, obs, state = _reset(self.env, _seed_key(self.np_random), self.params)
        self._key, self._state = key, state
        obs, state = jax.device_get((obs, state))
        return _host_obs(obs, self.params), _info(state)

    def step(self, action):
        a = _as_action(action, self.params.num_actions)
        if self._state is None:
            raise RuntimeError("GridNavEnv.step called before reset(); call reset() first")
        key, obs, state, reward, terminated, truncated = _step_env(
            self.env, self._key, self._state, np.int32(a), self.params
        )
        self._key, self._state = key, state
        obs, state, reward, term, trunc = jax.device_get((obs, state, reward, terminated, truncated))
        return _host_obs(obs, self.params), float(reward), bool(term), bool(trunc), _info(state)

    def render(self):
        if self.render_mode is None:
            return None
        if self._state is None:
            raise RuntimeError("GridNavEnv.render called before reset(); call reset() first")
        return np.array(_render(self.env, self._state, self.params))


# --------------------------------------------------------------------- vector env
class GridNavVectorEnv(gymnasium.vector.VectorEnv):
    """``num_envs`` episodes of a preset stepped by one ``jit(vmap(env.step))`` call (same-step autoreset).

    Args:
        num_envs: number of parallel episodes (>= 1).
        preset: a name of ``envs.PRESETS``.
        render_mode: ``None`` or ``"rgb_array"`` (``render()`` returns a tuple of frames).
        **param_overrides: replace fields of the preset's ``EnvParams``.
    """

    metadata = {
        "render_modes": ["rgb_array"],
        "render_fps": RENDER_FPS,
        "autoreset_mode": AutoresetMode.SAME_STEP,
    }

    def __init__(
        self,
        num_envs: int,
        preset: str = "GridNav-Paper-8x8",
        render_mode: str | None = None,
        **param_overrides,
    ):
        if isinstance(num_envs, bool) or not isinstance(num_envs, numbers.Integral) or num_envs < 1:
            raise ValueError(f"num_envs={num_envs!r} is invalid; allowed: an integer >= 1")
        _check_render_mode(render_mode, self.metadata["render_modes"])
        self.num_envs = int(num_envs)
        self.preset = preset
        self.env, self.params = _make(preset, param_overrides)
        self.render_mode = render_mode
        self.single_observation_space = _observation_space(self.params)
        self.single_action_space = spaces.Discrete(self.params.num_actions)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._key: jax.Array | None = None
        self._state: EnvState | None = None

    @property
    def state(self) -> EnvState | None:
        """The batched ``EnvState`` (leading axis ``num_envs``), or ``None`` before reset."""
        return self._state

    @staticmethod
    def _batch_info(state: EnvState) -> dict[str, Any]:
        # Same keys, masks and dtypes SyncVectorEnv builds from GridNavEnv's Python-number infos.
        n = state.time.shape[0]
        ones = np.ones(n, dtype=np.bool_)
        return {
            "optimal_steps": np.asarray(state.episode_optimal_steps, dtype=np.int64),
            "_optimal_steps": ones,
            "episode_return": np.asarray(state.episode_return, dtype=np.float64),
            "_episode_return": ones.copy(),
            "episode_length": np.asarray(state.time, dtype=np.int64),
            "_episode_length": ones.copy(),
            "agent_pos": np.array(state.agent_pos, dtype=np.int32),
            "_agent_pos": ones.copy(),
        }

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed, options=options)
        key, obs, state = _reset_batch_jit(self.env, _seed_key(self.np_random), self.params, self.num_envs)
        self._key, self._state = key, state
        obs, state = jax.device_get((obs, state))
        return _host_obs_batch(obs, self.params), self._batch_info(state)

    def step(self, actions):
        acts = _as_actions(actions, self.num_envs, self.params.num_actions)
        if self._state is None:
            raise RuntimeError("GridNavVectorEnv.step called before reset(); call reset() first")
        key, obs, state, reward, terminated, truncated, info = _step_batch_jit(
            self.env, self._key, self._state, jnp.asarray(acts), self.params
        )
        self._key, self._state = key, state
        obs, host_state, reward, terminated, truncated, info = jax.device_get(
            (obs, state, reward, terminated, truncated, info)
        )
        terminated = np.asarray(terminated, dtype=np.bool_)
        truncated = np.asarray(truncated, dtype=np.bool_)
        infos = self._batch_info(host_state)
        done = terminated | truncated
        if np.any(done):
            # SyncVectorEnv's final_obs: an object array holding each ended env's own observation
            final_obs = np.full(self.num_envs, fill_value=None, dtype=object)
            final_np = _host_obs_batch(info["final_obs"], self.params)
            for i in np.flatnonzero(done):
                if isinstance(final_np, dict):  # as GridNavEnv hands it out
                    final_obs[i] = {
                        "image": np.array(final_np["image"][i]),
                        "direction": int(final_np["direction"][i]),
                    }
                else:
                    final_obs[i] = np.array(final_np[i])
            final_info = {}
            fields = (
                ("optimal_steps", np.int64),
                ("episode_return", np.float64),
                ("episode_length", np.int64),
            )
            for name, dtype in fields:
                final_info[name] = np.where(done, np.asarray(info[name], dtype=dtype), dtype(0))
                final_info[f"_{name}"] = done.copy()
            pos = np.asarray(info["agent_pos"], dtype=np.int32)
            final_info["agent_pos"] = np.where(done[:, None], pos, np.int32(0))
            final_info["_agent_pos"] = done.copy()
            infos.update(
                final_obs=final_obs, _final_obs=done.copy(), final_info=final_info, _final_info=done.copy()
            )
        return (
            _host_obs_batch(obs, self.params),
            np.asarray(reward, dtype=np.float64),  # SyncVectorEnv's reward dtype
            terminated,
            truncated,
            infos,
        )

    def render(self):
        if self.render_mode is None:
            return None
        if self._state is None:
            raise RuntimeError("GridNavVectorEnv.render called before reset(); call reset() first")
        frames = np.asarray(_render_batch_jit(self.env, self._state, self.params))
        return tuple(frames[i] for i in range(self.num_envs))


# -------------------------------------------------------------------- registration
def register_all() -> list[str]:
    """Register every preset as ``shwm/<preset>-v0`` (idempotent); return the ids."""
    from envs import PRESETS  # late import: envs/__init__ imports this module

    ids = []
    for preset in PRESETS:
        eid = env_id(preset)
        if eid not in gymnasium.registry:
            gymnasium.register(
                id=eid,
                entry_point=ENTRY_POINT,
                vector_entry_point=VECTOR_ENTRY_POINT,
                max_episode_steps=None,
                kwargs={"preset": preset},
            )
        ids.append(eid)
    return ids


__all__ = ["GridNavEnv", "GridNavVectorEnv", "env_id", "register_all"]
