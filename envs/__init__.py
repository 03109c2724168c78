"""Pure-JAX GridNav environments (docs/design.md §2), MiniGrid tasks of xminigrid, and their
gymnasium adapter.

    env, params = envs.make("GridNav-Paper-8x8")
    env, params = envs.make("MiniGrid-DoorKey-8x8")     # envs.minigrid: xminigrid behind the same API

Every preset's params tell the core what it needs: ``size`` (the map is (2 size + 1)^2),
``max_steps``, ``obs_shape``, ``num_actions``, ``action_names`` and ``obs_high``; every env has
``reset``, ``step``, ``step_env``, ``optimal_steps``, ``render`` and ``is_success``.

Importing ``envs`` also registers the gymnasium ids ``shwm/<preset>-v0`` (string entry
points, so it costs only gymnasium's ~0.1 s import; see docs/design-choices.md, envs.gym_adapter).
"""

from __future__ import annotations

import dataclasses

from envs import minigrid
from envs.grid_nav import NUM_ACTIONS, EnvParams, EnvState, GridNav
from envs.minigrid import MiniGrid, MiniGridParams, MiniGridState
from envs.policies import REFERENCE_POLICIES, oracle_policy, random_policy

# the tiles of the tasks with a key and a door (the floor, walls, the key and the door's three states)
_DOOR_TILES = (minigrid.FLOOR, minigrid.WALL, minigrid.KEY, minigrid.DOOR_LOCKED, minigrid.DOOR_CLOSED,
               minigrid.DOOR_OPEN)  # fmt: skip
PRESETS: dict[str, EnvParams | MiniGridParams] = {
    # The paper's environment (§3.3.1): 8x8 with a wall border, full view, no slip.
    "GridNav-Paper-8x8": EnvParams(size=8, max_steps=50, view_radius=None, layout="empty"),
    # Partial observability: the goal is visible only inside a 3x3 window; 10% slip.
    "GridNav-PO-8x8": EnvParams(size=8, max_steps=50, view_radius=1, layout="empty", slip_prob=0.1),
    # Four rooms with random doors, 5x5 view window, 5% slip.
    "GridNav-Rooms-13x13": EnvParams(
        size=13, max_steps=100, view_radius=2, layout="four_rooms", slip_prob=0.05
    ),
    # xminigrid's MiniGrid tasks (envs.minigrid), with xminigrid's sizes, views and step limits.
    # = xminigrid "MiniGrid-FourRooms": 19x19, 7x7 view, 100 steps.
    "MiniGrid-FourRooms": MiniGridParams(
        task="FourRooms", height=19, width=19, view_size=7, max_steps=100,
        tiles=(minigrid.FLOOR, minigrid.WALL, minigrid.GOAL),
    ),
    # = xminigrid "MiniGrid-DoorKey-8x8": 8x8, 7x7 view, 10 * 8 * 8 = 640 steps.
    "MiniGrid-DoorKey-8x8": MiniGridParams(
        task="DoorKey", height=8, width=8, view_size=7, max_steps=640,
        tiles=(minigrid.FLOOR, minigrid.WALL, minigrid.GOAL, minigrid.KEY, minigrid.DOOR_LOCKED,
               minigrid.DOOR_CLOSED, minigrid.DOOR_OPEN),
    ),
    # = xminigrid "MiniGrid-MemoryS8": the same task with a 2-cell corridor (7x8, 3x3 view, 5 * 8^2 = 320
    # steps); the agent starts at one of 5 cells (S13: 10), with the cue in view from the first only.
    "MiniGrid-Memory-S8": MiniGridParams(
        task="Memory", height=7, width=8, view_size=3, max_steps=320,
        tiles=(minigrid.FLOOR, minigrid.WALL, minigrid.BALL, minigrid.KEY),
    ),
    # = xminigrid "MiniGrid-UnlockPickUp": two 6x6 rooms (6x11), 7x7 view, 8 * 6^2 = 288 steps; the object to
    # pick up is a box and the blocker a ball, as in Farama MiniGrid (envs.minigrid._farama_objects).
    "MiniGrid-UnlockPickUp": MiniGridParams(
        task="UnlockPickUp", height=6, width=11, view_size=7, max_steps=288,
        tiles=_DOOR_TILES + (minigrid.SQUARE,),
    ),
    # = xminigrid "MiniGrid-BlockedUnlockPickUp": the same with a ball in front of the door, 16 * 6^2 = 576
    # steps.
    "MiniGrid-BlockedUnlockPickUp": MiniGridParams(
        task="BlockedUnlockPickUp", height=6, width=11, view_size=7, max_steps=576,
        tiles=_DOOR_TILES + (minigrid.SQUARE, minigrid.BALL),
    ),
    # MiniGrid's MemoryS13: xminigrid's Memory class at its defaults (7x13, 3x3 view, 5 * 13^2 = 845
    # steps); xminigrid registers MemoryS8/16/32/64/128 but not S13.
    "MiniGrid-Memory-S13": MiniGridParams(
        task="Memory", height=7, width=13, view_size=3, max_steps=845,
        tiles=(minigrid.FLOOR, minigrid.WALL, minigrid.BALL, minigrid.KEY),
    ),
}  # fmt: skip
# The xminigrid environment each MiniGrid preset equals (None: the class at its default params).
XMINIGRID_IDS = {"MiniGrid-FourRooms": "MiniGrid-FourRooms", "MiniGrid-DoorKey-8x8": "MiniGrid-DoorKey-8x8",
                 "MiniGrid-Memory-S8": "MiniGrid-MemoryS8", "MiniGrid-Memory-S13": None,
                 "MiniGrid-UnlockPickUp": "MiniGrid-UnlockPickUp",
                 "MiniGrid-BlockedUnlockPickUp": "MiniGrid-BlockedUnlockPickUp"}  # fmt: skip


def make(name: str, **overrides) -> tuple[GridNav | MiniGrid, EnvParams | MiniGridParams]:
    """Return ``(env, params)`` for a preset; keyword overrides replace fields of its params."""
    if name not in PRESETS:
        raise ValueError(f"unknown environment {name!r}; allowed presets: {', '.join(PRESETS)}")
    params = PRESETS[name]
    if overrides:
        fields = [f.name for f in dataclasses.fields(type(params))]
        unknown = set(overrides) - set(fields)
        if unknown:
            raise ValueError(
                f"unknown {type(params).__name__} field(s) {sorted(unknown)} for {name!r}; allowed: "
                f"{', '.join(fields)}"
            )
        params = params.replace(**overrides)
    return (MiniGrid() if isinstance(params, MiniGridParams) else GridNav()), params


def rollout_params(params: EnvParams | MiniGridParams) -> EnvParams | MiniGridParams:
    """The params of training rollouts: ``params`` without the per-episode bookkeeping that no
    training quantity reads.  MiniGrid: no ``optimal_steps`` search at each auto-reset
    (``MiniGridParams.optimal_steps_at_reset``; ``episode_optimal_steps`` is -1), the same
    dynamics, observations and rewards.  GridNav: unchanged (its search is cheap).  Evaluation
    and the reference policies keep ``params`` as ``make`` returns them."""
    if isinstance(params, MiniGridParams):
        return params.replace(optimal_steps_at_reset=False)
    return params


def register_gymnasium() -> list[str]:
    """Register every preset as ``shwm/<preset>-v0`` (idempotent); return the ids.

    ``import envs`` already calls this (string entry points only, so it is cheap); call it
    again after adding a preset to ``PRESETS``.
    """
    from envs.gym_adapter import register_all

    return register_all()


__all__ = [
    "NUM_ACTIONS",
    "PRESETS",
    "REFERENCE_POLICIES",
    "EnvParams",
    "EnvState",
    "GridNav",
    "MiniGrid",
    "MiniGridParams",
    "MiniGridState",
    "XMINIGRID_IDS",
    "make",
    "oracle_policy",
    "random_policy",
    "register_gymnasium",
    "rollout_params",
]

# `gym.make("shwm/GridNav-Paper-8x8-v0")` works after `import envs`.
register_gymnasium()
