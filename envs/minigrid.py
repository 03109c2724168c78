"""MiniGrid tasks of XLand-MiniGrid (``xminigrid``) behind the project's env API (docs/design.md §2).

    env, params = envs.make("MiniGrid-FourRooms")  # also "MiniGrid-DoorKey-8x8", "MiniGrid-Memory-S8"/"-S13",
    # "MiniGrid-UnlockPickUp", "MiniGrid-BlockedUnlockPickUp"
    obs, state = env.reset(key, params)
    obs, state, reward, terminated, truncated, info = env.step(key, state, action, params)

The dynamics are xminigrid's own: ``step_env`` calls the xminigrid environment's ``step`` on the
state it carries (``MiniGridState.xm``), so cell, heading, grid, reward and the end of an episode
are xminigrid's.  What the adapter adds:

* **Actions** are MiniGrid's (Farama) numbers, ``ACTION_NAMES``: 0 left, 1 right, 2 forward,
  3 pickup, 4 drop, 5 toggle (MiniGrid's 6 ``done`` is a no-op there and xminigrid has none), sent
  to xminigrid as ``XM_ACTION[a]`` (its 0 forward, 1 turn right, 2 turn left, 3 pick up, 4 put
  down, 5 toggle).  An action outside 0..5 is a no-op that takes a step (as GridNav's).
* **Observation** (``MiniGridParams.observation``): ``"egocentric"`` (default) is MiniGrid's own
  view, what a MiniGrid agent sees: the ``view_size`` x ``view_size`` square ahead of the agent,
  rotated so that the agent stands on its bottom row's middle facing up; what walls and closed
  doors hide is unseen by default, as Farama MiniGrid shows it (``see_through_walls=False``:
  xminigrid's ``minigrid_field_of_view`` mask); ``see_through_walls=True`` is xminigrid's
  ``transparent_field_of_view``.  ``minigrid_obs`` gives it in MiniGrid's own
  encoding (``image`` uint8[view, view, 3] indexed [x, y] with (object, colour, state) as
  ``minigrid.core.constants``, and ``direction``); the networks get float32 ``[view, view, C]``
  planes made from that image (``planes_from_minigrid``, the same function a saved policy applies
  to a gymnasium observation): one plane per tile type of ``params.tiles`` (the agent's own cell
  shows what it carries, as in MiniGrid), then its heading (4 planes: up, right, down, left) and
  whether it carries an object, each broadcast over the view.  ``"grid"`` is the earlier
  grid-frame observation ``[H, W, C]``: channel 0 the agent's cell, 1-4 its heading (one-hot on
  its cell), 5 carrying, then one plane per tile type that is 1 where a cell of the current view
  holds that tile, 0 outside the view.  Colours are left out of the planes: in these tasks each
  tile type has one colour (tests/test_minigrid.py).  The neural map writes at the env state's
  ``agent_pos`` whichever observation the encoder sees.
* **Reward / end**: xminigrid's (``1 - 0.9 t / max_steps`` on success, else 0); ``terminated`` is
  xminigrid's, ``truncated`` = xminigrid's and not terminated (docs/design.md §2's convention; on the
  last step a success counts as terminated only).  Memory also terminates at the wrong object
  (reward 0): ``is_success`` = terminated with reward > 0.
* **optimal_steps**: the fewest actions (turns included) from the current state to success,
  with the privileged state (the goal, the key and door, Memory's correct object): a backward
  breadth-first search over (cell, heading), staged for DoorKey (pick the key up, open the door,
  reach the goal), and for the hold tasks (pick up the ball, drop it, pick up the key, open the
  door, drop the key, pick up the box).  A drop lands on a floor cell beside no door and the dropped
  object is taken to block only the move right after it, so on the hold tasks the value is a close
  approximation (equal to a brute-force search on the tested states).  ``oracle_policy`` follows
  it.  ``max_steps`` is xminigrid's (= MiniGrid's).
* **The hold tasks** (``HOLD_TASKS``) are xminigrid's with Farama MiniGrid's objects: the object to
  pick up is a box, the blocker a ball, and BlockedUnlockPickUp always has its key
  (``_farama_objects``).

Everything is jittable and vmappable; xminigrid is imported when first used (``import envs``
stays cheap).  Choices and their reasons: docs/design-choices.md, "envs.minigrid".
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

# xminigrid.core.constants.Tiles, copied as plain ints (importing xminigrid builds device arrays).
(EMPTY, FLOOR, WALL, BALL, SQUARE, PYRAMID, GOAL, KEY) = range(8)
(DOOR_LOCKED, DOOR_CLOSED, DOOR_OPEN, HEX, STAR) = range(8, 13)
TILE_NAMES = (
    "empty", "floor", "wall", "ball", "square", "pyramid", "goal", "key",
    "door_locked", "door_closed", "door_open", "hex", "star",
)  # fmt: skip
WALKABLE = (FLOOR, GOAL, DOOR_OPEN)  # xminigrid.core.constants.WALKABLE
# xminigrid's headings (0 up, 1 right, 2 down, 3 left) as (row, col) steps
DIRECTIONS = np.array([[-1, 0], [0, 1], [1, 0], [0, -1]], dtype=np.int32)
ACTION_NAMES = ("left", "right", "forward", "pickup", "drop", "toggle")  # MiniGrid's 0..5
NUM_ACTIONS = len(ACTION_NAMES)
XM_ACTION = np.array([2, 1, 0, 3, 4, 5], dtype=np.int32)  # MiniGrid action -> xminigrid action
FIXED_CHANNELS = 6  # agent, 4 headings, carrying
UNREACHABLE = 1 << 20  # optimal_steps when success cannot be reached
OBSERVATIONS = ("egocentric", "grid")  # MiniGridParams.observation
EGO_FIXED_CHANNELS = 5  # the egocentric planes after the tiles: 4 headings, carrying

# MiniGrid's (Farama) encoding, minigrid.core.constants: OBJECT_TO_IDX, COLOR_TO_IDX, STATE_TO_IDX
MG_UNSEEN, MG_EMPTY, MG_WALL, MG_DOOR, MG_KEY, MG_BALL, MG_BOX, MG_GOAL = 0, 1, 2, 4, 5, 6, 7, 8
# xminigrid tile -> MiniGrid object (-1: no MiniGrid object: pyramid, hex, star) and door state
MG_OBJECT = np.array([MG_UNSEEN, MG_EMPTY, MG_WALL, MG_BALL, MG_BOX, -1, MG_GOAL, MG_KEY,
                      MG_DOOR, MG_DOOR, MG_DOOR, -1, -1], np.int32)  # fmt: skip
MG_STATE = np.zeros(13, np.int32)
MG_STATE[[DOOR_OPEN, DOOR_CLOSED, DOOR_LOCKED]] = (0, 1, 2)
# xminigrid colour -> MiniGrid colour (red 0, green 1, blue 2, purple 3, yellow 4, grey 5); xminigrid's
# empty, black (its floor), orange, white, brown and pink have none and encode as 0
MG_COLOR = np.array([0, 0, 1, 2, 3, 4, 5, 0, 0, 0, 0, 0], np.int32)
# MiniGrid (object, state) -> xminigrid tile (EMPTY: unseen or no tile of these tasks)
XM_TILE = np.zeros((11, 3), np.int32)
XM_TILE[MG_EMPTY], XM_TILE[MG_WALL], XM_TILE[MG_BALL], XM_TILE[MG_BOX] = FLOOR, WALL, BALL, SQUARE
XM_TILE[MG_GOAL], XM_TILE[MG_KEY] = GOAL, KEY
XM_TILE[MG_DOOR] = (DOOR_OPEN, DOOR_CLOSED, DOOR_LOCKED)

# task -> (xminigrid module, class)
TASKS = {
    "FourRooms": ("xminigrid.envs.minigrid.fourrooms", "FourRooms"),
    "DoorKey": ("xminigrid.envs.minigrid.doorkey", "DoorKey"),
    "Memory": ("xminigrid.envs.minigrid.memory", "Memory"),
    "UnlockPickUp": ("xminigrid.envs.minigrid.unlockpickup", "UnlockPickUp"),
    "BlockedUnlockPickUp": ("xminigrid.envs.minigrid.blockedunlockpickup", "BlockedUnlockPickUp"),
}
# The tasks whose goal is to pick up an object (xminigrid's ``AgentHoldGoal``): two rooms, a locked door
# between them, its key in the agent's room, the object (a box) in the other; BlockedUnlockPickUp also
# puts a ball in front of the door on the agent's side.
HOLD_TASKS = ("UnlockPickUp", "BlockedUnlockPickUp")
PICKABLE = (BALL, SQUARE, PYRAMID, KEY, HEX, STAR)  # xminigrid.core.constants.PICKABLE


def _is_int(x: Any) -> bool:
    return isinstance(x, int | np.integer) and not isinstance(x, bool)


@struct.dataclass
class MiniGridParams:
    """Static parameters of one MiniGrid task (all ``pytree_node=False``, as xminigrid's).

    ``task`` picks xminigrid's environment class; ``height``, ``width``, ``view_size`` and
    ``max_steps`` are passed to it; ``tiles`` lists the tile types the observation has a plane
    for (a tile type not listed is invisible, so a preset lists every type its task can show).
    ``observation``: ``"egocentric"`` (MiniGrid's view, the default) or ``"grid"`` (the grid frame;
    module docstring); ``see_through_walls``: whether the egocentric view shows cells behind walls
    and closed doors (False, the default: MiniGrid's occlusion; True: xminigrid's transparent view).
    ``optimal_steps_at_reset``: whether ``reset_env`` computes the episode's ``optimal_steps``
    (a breadth-first search over the grid); False leaves ``episode_optimal_steps`` at -1 (not
    computed).  ``step`` resets every episode of a batch at every step and selects, so the search
    runs at every step: it was 93% of a FourRooms step's time (``envs.rollout_params`` turns it
    off for training rollouts, which read no optimal length).
    """

    task: str = struct.field(pytree_node=False, default="FourRooms")
    height: int = struct.field(pytree_node=False, default=19)
    width: int = struct.field(pytree_node=False, default=19)
    view_size: int = struct.field(pytree_node=False, default=7)
    max_steps: int = struct.field(pytree_node=False, default=100)
    tiles: tuple = struct.field(pytree_node=False, default=(FLOOR, WALL, GOAL))
    optimal_steps_at_reset: bool = struct.field(pytree_node=False, default=True)
    observation: str = struct.field(pytree_node=False, default="egocentric")
    see_through_walls: bool = struct.field(pytree_node=False, default=False)

    def __post_init__(self):
        if self.task not in TASKS:
            raise ValueError(f"MiniGridParams.task={self.task!r} is not a task; allowed: {', '.join(TASKS)}")
        for name in ("height", "width", "max_steps"):
            v = getattr(self, name)
            if not _is_int(v) or v < 1:
                raise ValueError(f"MiniGridParams.{name}={v!r} is invalid; allowed: an integer >= 1")
        if not _is_int(self.view_size) or self.view_size < 3 or self.view_size % 2 == 0:
            raise ValueError(
                f"MiniGridParams.view_size={self.view_size!r} is invalid; allowed: an odd integer >= 3"
            )
        h, w = self.height, self.width
        if self.task == "Memory" and (h != 7 or w < 8):
            raise ValueError(
                f"MiniGridParams height={h!r}, width={w!r} do not fit task 'Memory'; allowed: height 7 "
                "and width >= 8 (xminigrid's layout)"
            )
        if self.task == "DoorKey" and (h != w or h < 5):
            raise ValueError(
                f"MiniGridParams height={h!r}, width={w!r} do not fit task 'DoorKey'; allowed: "
                "height == width >= 5"
            )
        if self.task in HOLD_TASKS and (h < 3 or w < 7):
            raise ValueError(
                f"MiniGridParams height={h!r}, width={w!r} do not fit task {self.task!r}; allowed: "
                "height >= 3 and width >= 7 (two rooms side by side)"
            )
        if self.task == "FourRooms" and (h != w or h < 7):
            raise ValueError(
                f"MiniGridParams height={h!r}, width={w!r} do not fit task 'FourRooms'; allowed: "
                "height == width >= 7"
            )
        if not isinstance(self.optimal_steps_at_reset, bool):
            raise ValueError(
                f"MiniGridParams.optimal_steps_at_reset={self.optimal_steps_at_reset!r} is invalid; "
                "allowed: True or False"
            )
        if self.observation not in OBSERVATIONS:
            raise ValueError(
                f"MiniGridParams.observation={self.observation!r} is invalid; "
                f"allowed: {', '.join(OBSERVATIONS)}"
            )
        if not isinstance(self.see_through_walls, bool):
            raise ValueError(
                f"MiniGridParams.see_through_walls={self.see_through_walls!r} is invalid; "
                "allowed: True or False"
            )
        tiles = tuple(self.tiles)
        bad = any(not _is_int(t) or not (FLOOR <= t <= STAR) for t in tiles)
        if not tiles or bad or len(set(tiles)) < len(tiles):
            raise ValueError(
                f"MiniGridParams.tiles={self.tiles!r} is invalid; allowed: distinct tile ids in "
                f"{FLOOR}..{STAR} ({', '.join(f'{i} {n}' for i, n in enumerate(TILE_NAMES) if i)})"
            )
        if self.observation == "egocentric" and any(MG_OBJECT[t] < 0 for t in tiles):
            raise ValueError(
                f"MiniGridParams.tiles={self.tiles!r} lists a tile that MiniGrid's encoding has no object "
                "for (pyramid, hex, star); allowed with observation='egocentric': "
                + ", ".join(f"{i} {n}" for i, n in enumerate(TILE_NAMES) if i and MG_OBJECT[i] >= 0)
            )

    # the attributes the core reads from any env's params
    @property
    def size(self) -> int:
        """The larger side: the neural map is (2 size + 1)^2 (``Config.resolved_map_size``)."""
        return max(self.height, self.width)

    @property
    def num_actions(self) -> int:
        return NUM_ACTIONS

    @property
    def action_names(self) -> tuple[str, ...]:
        return ACTION_NAMES

    @property
    def num_channels(self) -> int:
        fixed = EGO_FIXED_CHANNELS if self.observation == "egocentric" else FIXED_CHANNELS
        return fixed + len(self.tiles)

    @property
    def obs_shape(self) -> tuple[int, int, int]:
        if self.observation == "egocentric":
            return (self.view_size, self.view_size, self.num_channels)
        return (self.height, self.width, self.num_channels)

    @property
    def channel_names(self) -> tuple[str, ...]:
        """The observation's channels in order (``TILE_NAMES``; the wall plane is named ``walls``, as
        GridNav's, for Fig. 7): egocentric: one per tile of ``tiles``, the heading (4), carrying;
        grid: agent, its heading (4), carrying, then one per tile."""
        heading = ("heading_up", "heading_right", "heading_down", "heading_left")
        tiles = tuple("walls" if t == WALL else TILE_NAMES[t] for t in self.tiles)
        if self.observation == "egocentric":
            return tiles + heading + ("carrying",)
        return ("agent", *heading, "carrying") + tiles

    @property
    def obs_high(self) -> float:
        """Upper bound of every observation entry (the gymnasium Box)."""
        return 1.0

    def xm_params(self):
        """xminigrid's ``EnvParams`` of this task."""
        return _xminigrid("xminigrid.environment").EnvParams(
            height=self.height, width=self.width, view_size=self.view_size, max_steps=self.max_steps
        )


@struct.dataclass
class MiniGridState:
    """One episode: xminigrid's ``State`` plus what the core reads of every env state.

    ``agent_pos``, ``direction``, ``time`` and ``walls`` are read off ``xm`` (so they cannot
    disagree with it); ``start_pos`` is the agent's first cell (the map's frame), ``goal_pos`` the
    cell whose reaching ends the episode with success (Memory: the cell beside the correct object).
    """

    xm: Any  # xminigrid.types.State (grid uint8[H, W, 2], agent, step_num, key as raw uint32 data, ...)
    start_pos: jax.Array  # int32[2]
    goal_pos: jax.Array  # int32[2]
    episode_return: jax.Array  # float32
    episode_optimal_steps: jax.Array  # int32, optimal_steps at the episode's start

    @property
    def agent_pos(self) -> jax.Array:
        return self.xm.agent.position.astype(jnp.int32)

    @property
    def direction(self) -> jax.Array:
        return self.xm.agent.direction.astype(jnp.int32)

    @property
    def time(self) -> jax.Array:
        return self.xm.step_num.astype(jnp.int32)

    @property
    def walls(self) -> jax.Array:
        return self.xm.grid[..., 0] == WALL


def _xminigrid(module: str):
    """Import an xminigrid module.  Importing it builds device arrays at module level; inside a
    trace (``envs.make`` runs in jitted code) those would be tracers that leak, so the import is
    evaluated eagerly."""
    import importlib

    with jax.ensure_compile_time_eval():
        return importlib.import_module(module)


@functools.cache
def xm_env(task: str):
    """The (stateless) xminigrid environment object of ``task``."""
    module, name = TASKS[task]
    return getattr(_xminigrid(module), name)()


# ------------------------------------------------------------------------------ geometry
def view_mask(pos: jax.Array, direction: jax.Array, height: int, width: int, view: int) -> jax.Array:
    """bool[H, W]: the grid cells of xminigrid's ``view`` x ``view`` field of view.

    The square's back row holds the agent in its middle and it extends ``view - 1`` cells ahead
    (``xminigrid.core.observation.crop_field_of_view``); cells off the grid are dropped.
    """
    y, x = pos[0], pos[1]
    half = view // 2
    r0 = jnp.stack([y - view + 1, y - half, y, y - half])[direction]
    c0 = jnp.stack([x - half, x, x - half, x - view + 1])[direction]
    rows = (jnp.arange(height) >= r0) & (jnp.arange(height) < r0 + view)
    cols = (jnp.arange(width) >= c0) & (jnp.arange(width) < c0 + view)
    return rows[:, None] & cols[None, :]


def egocentric_view(state: MiniGridState, params: MiniGridParams) -> jax.Array:
    """uint8[view, view, 2] (xminigrid tile, colour) of the agent's view, rows from the farthest, the
    agent on ``[view - 1, view // 2]`` facing up (xminigrid's ``crop_field_of_view`` and
    ``align_with_up``), as MiniGrid shows it: cells off the grid are grey walls, cells hidden by a
    wall or a closed door are ``EMPTY`` (unseen) unless ``params.see_through_walls``, and the
    agent's own cell holds what it carries (black floor when nothing)."""
    obs = _xminigrid("xminigrid.core.observation")
    v = params.view_size
    crop = obs.crop_field_of_view(state.xm.grid, state.xm.agent, v, v)  # off the grid: EMPTY
    wall = jnp.array([WALL, 6], jnp.uint8)  # grey, as MiniGrid's grid.slice fills it
    crop = jnp.where(crop[..., :1] == EMPTY, wall, crop)
    view = obs.align_with_up(crop, state.xm.agent.direction)
    if not params.see_through_walls:
        seen = obs.generate_viz_mask_minigrid(view)
        view = jnp.where(seen[..., None], view, jnp.uint8(EMPTY))
    pocket = state.xm.agent.pocket.astype(jnp.uint8)
    here = jnp.where(pocket[0] == EMPTY, jnp.array([FLOOR, 7], jnp.uint8), pocket)
    return view.at[v - 1, v // 2].set(here)


def minigrid_direction(direction: jax.Array) -> jax.Array:
    """MiniGrid's heading (0 right, 1 down, 2 left, 3 up) of xminigrid's (0 up, 1 right, 2 down, 3 left)."""
    return (jnp.asarray(direction, jnp.int32) + 3) % 4


def minigrid_image(state: MiniGridState, params: MiniGridParams) -> jax.Array:
    """uint8[view, view, 3]: the view in MiniGrid's encoding (``gen_obs()["image"]``: indexed [x, y],
    (object, colour, state) per ``minigrid.core.constants``; unseen (0, 0, 0), empty floor
    (1, 0, 0), door state 0 open, 1 closed, 2 locked)."""
    view = egocentric_view(state, params).astype(jnp.int32)
    tile, colour = view[..., 0], view[..., 1]
    obj = jnp.asarray(MG_OBJECT)[tile]
    plain = (obj == MG_UNSEEN) | (obj == MG_EMPTY)
    colour = jnp.where(plain, 0, jnp.asarray(MG_COLOR)[colour])
    image = jnp.stack([jnp.maximum(obj, 0), colour, jnp.asarray(MG_STATE)[tile]], axis=-1)
    return jnp.swapaxes(image, 0, 1).astype(jnp.uint8)  # [row, col] -> MiniGrid's [x, y]


def planes_from_minigrid(image: jax.Array, direction: jax.Array, params: MiniGridParams) -> jax.Array:
    """float32[view, view, C] network planes of a MiniGrid observation (``image`` uint8[view, view, 3]
    indexed [x, y], ``direction`` MiniGrid's heading): one plane per tile of ``params.tiles``, rows from
    the farthest (the agent on the bottom row's middle), then the heading (up, right, down, left)
    and carrying, broadcast over the view.  Leading axes are batch axes."""
    image = jnp.swapaxes(jnp.asarray(image, jnp.int32), -3, -2)  # [x, y] -> [row, col]
    obj = jnp.clip(image[..., 0], 0, XM_TILE.shape[0] - 1)
    tile = jnp.asarray(XM_TILE)[obj, jnp.clip(image[..., 2], 0, 2)]
    planes = tile[..., None] == jnp.asarray(params.tiles, jnp.int32)
    v = params.view_size
    carrying = image[..., v - 1, v // 2, 0] > MG_EMPTY  # MiniGrid shows the carried object there
    heading = (jnp.asarray(direction, jnp.int32) + 1) % 4  # -> xminigrid's 0 up, 1 right, 2 down, 3 left
    fixed = jnp.concatenate([heading[..., None] == jnp.arange(4), carrying[..., None]], axis=-1)
    fixed = jnp.broadcast_to(fixed[..., None, None, :], planes.shape[:-1] + (EGO_FIXED_CHANNELS,))
    return jnp.concatenate([planes, fixed], axis=-1).astype(jnp.float32)


def _cell(pos: jax.Array, height: int, width: int) -> jax.Array:
    return (jnp.arange(height)[:, None] == pos[0]) & (jnp.arange(width)[None, :] == pos[1])


def _ahead(x: jax.Array, d: int, fill) -> jax.Array:
    """``out[r, c] = x[r + dr_d, c + dc_d]`` (``fill`` off the grid) for heading ``d`` (static)."""
    dr, dc = (int(v) for v in DIRECTIONS[d])
    pad = jnp.pad(x, 1, constant_values=fill)
    h, w = x.shape
    return pad[1 + dr : 1 + dr + h, 1 + dc : 1 + dc + w]


def _facing(cells: jax.Array) -> jax.Array:
    """bool[H, W, 4]: pose (r, c, d) has a cell of ``cells`` right ahead."""
    return jnp.stack([_ahead(cells, d, False) for d in range(4)], axis=-1)


def cost_to_go(walk: jax.Array, seed: jax.Array) -> jax.Array:
    """int32[H, W, 4]: the fewest actions from each pose (cell, heading) to a ``seed`` value.

    ``seed`` int32[H, W, 4] holds what ending at a pose is worth (0 on a target cell, the next
    stage's cost + 1 where a pickup/toggle leads on, ``UNREACHABLE`` elsewhere).  Moves: turn left
    or right (1 action), forward into a ``walk`` cell (1 action).  A ``lax.while_loop`` of
    relaxations (forward along each heading, then the turns in closed form: 1 for +-90 degrees, 2
    for 180) until nothing changes; poses on non-``walk`` cells stay ``UNREACHABLE``.
    """
    inf = jnp.int32(UNREACHABLE)
    h, w = walk.shape

    def relax(v):
        fwd = jnp.stack(
            [jnp.where(_ahead(walk, d, False), _ahead(v[..., d], d, inf) + 1, inf) for d in range(4)], axis=-1
        )
        v = jnp.minimum(v, fwd)
        v = jnp.minimum(v, _turned(v))
        return jnp.minimum(jnp.where(walk[..., None], v, inf), inf)

    def body(carry):
        v, _, i = carry
        new = relax(v)
        return new, jnp.any(new != v), i + 1

    v0 = jnp.where(walk[..., None], jnp.minimum(seed, inf), inf).astype(jnp.int32)
    v, _, _ = jax.lax.while_loop(lambda c: c[1] & (c[2] < 4 * h * w), body, (v0, jnp.bool_(True), 0))
    return v


class _Tables(struct.PyTreeNode):
    """Cost-to-go of the current state's stage and of the stages after a pickup / a toggle / a drop;
    the hold tasks also say which cells a useful pickup or drop faces."""

    now: jax.Array  # int32[H, W, 4]
    after_pickup: jax.Array | None = None
    after_toggle: jax.Array | None = None
    after_drop: jax.Array | None = None
    pick: jax.Array | None = None  # bool[H, W]: the object whose pickup leads to ``after_pickup``
    put: jax.Array | None = None  # bool[H, W]: where a drop leads to ``after_drop``
    target: jax.Array | None = None  # bool[H, W]: the object to pick up (success)


def _beside(doors: jax.Array) -> jax.Array:
    """bool[H, W]: the cells left and right of a ``doors`` cell (the only ways through a door in the
    vertical wall of the hold tasks)."""
    return _ahead(doors, 1, False) | _ahead(doors, 3, False)


def _turned(v: jax.Array) -> jax.Array:
    """int32[H, W, 4]: the cost-to-go ``v`` from a pose after first turning away from the cell ahead
    (left or right: 1 action, around: 2), the value of a pose just after a drop there: the dropped
    object blocks the cell ahead, and a shortest path from the turned pose is taken not to pass it."""
    return jnp.minimum(
        jnp.minimum(jnp.roll(v, 1, axis=-1), jnp.roll(v, -1, axis=-1)) + 1, jnp.roll(v, 2, axis=-1) + 2
    )


def _hold_tables(state: MiniGridState, params: MiniGridParams) -> _Tables:
    """The hold tasks' stages, last first: face the box and pick it up (``box``); carrying something
    with the door open, drop it (``drop``); carrying the key, open the door (``unlock``; a closed,
    unlocked door opens with an empty pocket too: ``reopen``); pick the key up (``key``); carrying the
    ball, drop it (``dropblock``); pick up the ball in front of the door (``ball``).  Each stage's
    walkable cells are the current ones plus what the stages before it clear (the ball, the key, the
    door); a drop lands on a floor cell beside no door and is taken not to block (module docstring)."""
    grid = state.xm.grid
    tile = grid[..., 0]
    inf = jnp.int32(UNREACHABLE)
    walk = jnp.isin(tile, jnp.asarray(WALKABLE))
    locked, closed = tile == DOOR_LOCKED, tile == DOOR_CLOSED
    doors = locked | closed | (tile == DOOR_OPEN)
    beside = _beside(doors)
    goal = state.xm.goal_encoding
    target = (tile == goal[1]) & (grid[..., 1] == goal[2])
    movable = jnp.isin(tile, jnp.asarray(PICKABLE)) & ~target
    blocker = movable & (tile != KEY) & beside
    pocket = state.xm.agent.pocket[0]
    empty, shut, is_locked, blocked = (
        pocket == EMPTY,
        jnp.any(locked | closed),
        jnp.any(locked),
        jnp.any(blocker),
    )
    put_now = (tile == FLOOR) & ~beside
    # the key carried while the ball still blocks the door (off the stages' order): the key is dropped
    # first and picked up again later, from where it lies then (``put_now`` stands in for that cell)
    odd = is_locked & (pocket == KEY) & blocked
    keys = jnp.where(odd, put_now, (tile == KEY) & is_locked)  # a key on the floor to be picked up
    w_ball = walk | blocker
    w_key = w_ball | keys
    w_open = w_key | doors
    put_later = ((tile == FLOOR) | keys) & ~beside

    def stage(walkable, cells, after):
        return cost_to_go(walkable, jnp.where(_facing(cells), after + 1, inf))

    box = cost_to_go(w_open, jnp.where(_facing(target), 1, inf))
    drop = stage(w_open, put_later, _turned(box))
    unlock = stage(w_key, locked | closed, drop)
    reopen = stage(w_key, closed, box)
    key = stage(w_ball, keys, unlock)
    dropblock = stage(w_ball, put_now, _turned(key))
    ball = stage(walk, blocker, dropblock)
    key_first = stage(walk, put_now, _turned(ball))
    on_floor = jnp.where(blocked, ball, key)
    when_locked = jnp.where(
        pocket == KEY, jnp.where(odd, key_first, unlock), jnp.where(empty, on_floor, dropblock)
    )
    when_shut = jnp.where(is_locked, when_locked, jnp.where(empty, reopen, unlock))
    now = jnp.where(shut, when_shut, jnp.where(empty, box, drop))
    drops_ball = is_locked & ~empty & (pocket != KEY)
    return _Tables(
        now,
        after_pickup=jnp.where(blocked, dropblock, unlock),
        after_toggle=jnp.where(empty, box, drop),
        after_drop=_turned(jnp.where(shut, jnp.where(odd, ball, key), box)),
        pick=jnp.where(blocked, blocker, keys) & is_locked,
        put=jnp.where(shut, put_now & (drops_ball | odd), put_later),
        target=target,
    )


def _tables(state: MiniGridState, params: MiniGridParams) -> _Tables:
    if params.task in HOLD_TASKS:
        return _hold_tables(state, params)
    grid = state.xm.grid
    tile = grid[..., 0]
    walk = jnp.isin(tile, jnp.asarray(WALKABLE))
    inf = jnp.int32(UNREACHABLE)
    if params.task == "Memory":  # success: the cell beside the correct object; the other one ends it
        walk = walk & ~_cell(state.xm.carry.failure_pos, params.height, params.width)
        target = _cell(state.xm.carry.success_pos, params.height, params.width)
    else:
        target = tile == GOAL
    target = jnp.broadcast_to(target[..., None], walk.shape + (4,))
    if params.task != "DoorKey":
        return _Tables(cost_to_go(walk, jnp.where(target, 0, inf)))
    # DoorKey: 3 stages (key on the floor -> carried -> door open)
    doors = (tile == DOOR_LOCKED) | (tile == DOOR_CLOSED)
    keys = tile == KEY
    # after the door opens the key is carried (its cell free) unless it lies on the floor now with the
    # door already open (dropped: then it blocks); one table serves both cases
    opened = cost_to_go(walk | doors | (keys & jnp.any(doors)), jnp.where(target, 0, inf))
    carried = cost_to_go(walk | keys, jnp.where(_facing(doors), opened + 1, inf))
    on_floor = cost_to_go(walk, jnp.where(_facing(keys), carried + 1, inf))
    holds_key = state.xm.agent.pocket[0] == KEY
    door_open = ~jnp.any(doors)
    closed = jnp.any(tile == DOOR_CLOSED)
    now = jnp.where(door_open, opened, jnp.where(holds_key | closed, carried, on_floor))
    return _Tables(now, carried, opened)


def _goal_step(xm, xm_action: jax.Array, params: MiniGridParams):
    """``xminigrid.environment.Environment.step`` of FourRooms, DoorKey and the hold tasks, specialised
    to their rule (``EmptyRule``: nothing) and goal (``AgentOnTileGoal``, the green goal tile: a forward
    move onto it; the hold tasks' ``AgentHoldGoal``: a pickup that leaves the goal's object in the
    pocket), which the generic step dispatches among every rule and goal type with ``lax.switch`` (most
    of a step's compile time: a vmapped ``step_env`` compiled in 6.2 s with it, 1.8 s without).
    Returns (state, terminated, reward); tests/test_minigrid.py checks it against xminigrid's own
    generic step."""
    take_action = _xminigrid("xminigrid.core.actions").take_action
    grid, agent, _ = take_action(xm.grid, xm.agent, xm_action)
    new = xm.replace(grid=grid, agent=agent, step_num=xm.step_num + 1)
    if params.task in HOLD_TASKS:  # AgentHoldGoal: a pickup that leaves the goal's object in the pocket
        terminated = (xm_action == 3) & jnp.all(agent.pocket == xm.goal_encoding[1:3])
    else:
        on = grid[agent.position[0], agent.position[1]]
        # the goal tile of both tasks is (GOAL, GREEN = 2) (xminigrid.envs.minigrid.fourrooms / doorkey)
        terminated = (xm_action == 0) & (on[0] == GOAL) & (on[1] == 2)
    reward = jnp.where(terminated, 1.0 - 0.9 * (new.step_num / params.max_steps), 0.0)
    return new, terminated, reward


def _farama_objects(xm, params: MiniGridParams, key: jax.Array):
    """A hold task's layout with Farama MiniGrid's objects, colours kept: the object to pick up (in the
    right room) a box, the one in front of the door (BlockedUnlockPickUp) a ball.  xminigrid draws
    each from five entities, three of which (pyramid, hex, star) MiniGrid has no encoding for; the
    goal is the box.  xminigrid's BlockedUnlockPickUp puts the ball over the key when it drew the
    key's cell in front of the door (7% of its episodes have no key and cannot be solved); the key
    then goes to a cell of the agent's room drawn with ``key`` (a floor cell beside no door, not the
    agent's), as Farama's ``place_obj`` would."""
    grid = xm.grid
    tile = grid[..., 0]
    h, w = params.height, params.width
    cols = jnp.arange(w)[None, :]
    entity = jnp.isin(tile, jnp.asarray((BALL, SQUARE, PYRAMID, HEX, STAR)))
    tile = jnp.where(entity & (cols > w // 2), SQUARE, jnp.where(entity, BALL, tile))
    grid = grid.at[..., 0].set(tile.astype(grid.dtype))
    doors = tile == DOOR_LOCKED
    beside = _beside(doors)
    free = (tile == FLOOR) & (cols < w // 2) & ~beside & ~_cell(xm.agent.position, h, w)
    cell = jax.random.categorical(key, jnp.where(free, 0.0, -jnp.inf).reshape(-1))
    door_colour = jnp.max(jnp.where(doors, grid[..., 1], 0))
    key_tile = jnp.stack([jnp.uint8(KEY), door_colour.astype(jnp.uint8)])
    placed = grid.at[cell // w, cell % w].set(key_tile.astype(grid.dtype))
    grid = jnp.where(jnp.any(tile == KEY), grid, placed)
    return xm.replace(
        grid=grid, goal_encoding=xm.goal_encoding.at[1].set(jnp.asarray(SQUARE, xm.goal_encoding.dtype))
    )


def _pose(v: jax.Array, pos: jax.Array, d: jax.Array) -> jax.Array:
    return v[pos[0], pos[1], d]


# --------------------------------------------------------------------------------- env
class MiniGrid:
    """The MiniGrid task family (one object serves every ``MiniGridParams``, as ``GridNav``)."""

    num_actions: int = NUM_ACTIONS

    def __eq__(self, other: object) -> bool:
        return type(other) is type(self)

    def __hash__(self) -> int:
        return hash(type(self))

    @staticmethod
    def default_params() -> MiniGridParams:
        return MiniGridParams()

    # ------------------------------------------------------------------ reset
    def reset_env(self, key: jax.Array, params: MiniGridParams) -> MiniGridState:
        """A fresh episode's state from xminigrid's ``reset`` (no observation)."""
        # xminigrid's reset without its (unused) egocentric observation
        xm = xm_env(params.task)._generate_problem(params.xm_params(), key)
        if params.task in HOLD_TASKS:
            xm = _farama_objects(xm, params, jax.random.fold_in(key, 1))
        if jax.dtypes.issubdtype(xm.key.dtype, jax.dtypes.prng_key):
            # raw uint32 data, like the keys the rest of the state meets (none of these tasks reads it)
            xm = xm.replace(key=jax.random.key_data(xm.key))
        if params.task == "Memory":
            goal = xm.carry.success_pos.astype(jnp.int32)
        elif params.task in HOLD_TASKS:  # the box's cell
            at = (xm.grid[..., 0] == xm.goal_encoding[1]) & (xm.grid[..., 1] == xm.goal_encoding[2])
            flat = jnp.argmax(at.reshape(-1))
            goal = jnp.stack([flat // params.width, flat % params.width]).astype(jnp.int32)
        else:
            flat = jnp.argmax((xm.grid[..., 0] == GOAL).reshape(-1))
            goal = jnp.stack([flat // params.width, flat % params.width]).astype(jnp.int32)
        state = MiniGridState(
            xm=xm,
            start_pos=xm.agent.position.astype(jnp.int32),
            goal_pos=goal,
            episode_return=jnp.float32(0.0),
            episode_optimal_steps=jnp.int32(0),
        )
        if not params.optimal_steps_at_reset:
            return state.replace(episode_optimal_steps=jnp.int32(-1))
        return state.replace(episode_optimal_steps=self.optimal_steps(state, params))

    def reset(self, key: jax.Array, params: MiniGridParams | None = None) -> tuple[jax.Array, MiniGridState]:
        params = self.default_params() if params is None else params
        state = self.reset_env(key, params)
        return self.get_obs(state, params), state

    # ------------------------------------------------------------ observation
    def get_obs(self, state: MiniGridState, params: MiniGridParams) -> jax.Array:
        """float32 planes of ``params.observation`` (module docstring): egocentric ``[view, view, C]``
        (``planes_from_minigrid`` of ``minigrid_obs``), or the grid frame ``[H, W, C]``."""
        if params.observation == "egocentric":
            mg = self.minigrid_obs(state, params)
            return planes_from_minigrid(mg["image"], mg["direction"], params)
        h, w = params.height, params.width
        agent = _cell(state.agent_pos, h, w)
        heading = agent[..., None] & (jnp.arange(4) == state.direction)
        carrying = agent & (state.xm.agent.pocket[0] != EMPTY)
        seen = view_mask(state.agent_pos, state.direction, h, w, params.view_size)
        tile = state.xm.grid[..., 0]
        tiles = seen[..., None] & (tile[..., None] == jnp.asarray(params.tiles, tile.dtype))
        return jnp.concatenate([agent[..., None], heading, carrying[..., None], tiles], axis=-1).astype(
            jnp.float32
        )

    @staticmethod
    def minigrid_obs(state: MiniGridState, params: MiniGridParams) -> dict[str, jax.Array]:
        """MiniGrid's own observation of ``state``: ``{"image": uint8[view, view, 3], "direction": int32}``
        (``minigrid_image``, ``minigrid_direction``), whatever ``params.observation`` is."""
        return {"image": minigrid_image(state, params), "direction": minigrid_direction(state.direction)}

    # ------------------------------------------------------------------- step
    def transition(
        self, key: jax.Array, state: MiniGridState, action: jax.Array, params: MiniGridParams
    ) -> tuple[MiniGridState, jax.Array, jax.Array, jax.Array]:
        """xminigrid's step for MiniGrid action ``action`` (no observation, no reset)."""
        del key  # the dynamics of these tasks are deterministic
        types = _xminigrid("xminigrid.types")
        action = jnp.asarray(action, jnp.int32)
        valid = (action >= 0) & (action < NUM_ACTIONS)
        xm_action = jnp.asarray(XM_ACTION)[jnp.clip(action, 0, NUM_ACTIONS - 1)]
        if params.task == "Memory":  # its own step (no rules, no goal object)
            v = params.view_size
            timestep = types.TimeStep(
                state=state.xm,
                step_type=jnp.uint8(1),  # StepType.MID
                reward=jnp.float32(0.0),
                discount=jnp.float32(1.0),
                observation=jnp.zeros((v, v, 2), jnp.uint8),
            )
            out = xm_env(params.task).step(params.xm_params(), timestep, xm_action)
            stepped, done, reward = out.state, out.discount == 0.0, out.reward  # discount 0 iff terminated
        else:
            stepped, done, reward = _goal_step(state.xm, xm_action, params)
        # an invalid action: no-op (only the clock moves)
        idle = state.xm.replace(step_num=state.xm.step_num + 1)
        xm = jax.tree.map(lambda a, b: jnp.where(valid, a, b), stepped, idle)
        terminated = valid & done
        truncated = (xm.step_num >= params.max_steps) & ~terminated
        reward = jnp.where(valid, reward, 0.0).astype(jnp.float32)
        new_state = state.replace(xm=xm, episode_return=state.episode_return + reward)
        return new_state, reward, terminated, truncated

    @staticmethod
    def _info(state: MiniGridState) -> dict[str, jax.Array]:
        return {
            "optimal_steps": state.episode_optimal_steps,
            "episode_return": state.episode_return,
            "episode_length": state.time,
            "agent_pos": state.agent_pos,  # of the step's state, before an auto-reset
        }

    def step_env(
        self, key: jax.Array, state: MiniGridState, action: jax.Array, params: MiniGridParams | None = None
    ):
        """One step without auto-reset.  Returns (obs, state, reward, terminated, truncated, info)."""
        params = self.default_params() if params is None else params
        state, reward, terminated, truncated = self.transition(key, state, action, params)
        obs = self.get_obs(state, params)
        info = self._info(state)
        info["final_obs"] = obs
        return obs, state, reward, terminated, truncated, info

    def step(
        self, key: jax.Array, state: MiniGridState, action: jax.Array, params: MiniGridParams | None = None
    ):
        """One step with auto-reset (``step_env`` + ``reset_env`` + select), as ``GridNav.step``."""
        params = self.default_params() if params is None else params
        k_move, k_reset = jax.random.split(key)
        stepped, reward, terminated, truncated = self.transition(k_move, state, action, params)
        final_obs = self.get_obs(stepped, params)
        fresh = self.reset_env(k_reset, params)
        done = terminated | truncated
        new_state = jax.tree.map(lambda a, b: jnp.where(done, a, b), fresh, stepped)
        obs = jnp.where(done, self.get_obs(fresh, params), final_obs)
        info = self._info(stepped)
        info["final_obs"] = final_obs
        if params.observation == "egocentric":  # MiniGrid's own, for the gymnasium adapter (unused: DCE)
            info["final_minigrid_obs"] = self.minigrid_obs(stepped, params)
        return obs, new_state, reward, terminated, truncated, info

    @staticmethod
    def is_success(terminated: jax.Array, reward: jax.Array) -> jax.Array:
        """Whether an episode-ending step succeeded: terminated with a positive reward (Memory also
        terminates, with reward 0, at the wrong object)."""
        return terminated & (reward > 0)

    # ---------------------------------------------------------------- helpers
    def optimal_steps(self, state: MiniGridState, params: MiniGridParams | None = None) -> jax.Array:
        """The fewest actions (int32) from ``state`` to success (``UNREACHABLE`` if none); jittable."""
        params = self.default_params() if params is None else params
        return _pose(_tables(state, params).now, state.agent_pos, state.direction)

    def render(self, state: MiniGridState, params: MiniGridParams | None = None, tile: int = 16) -> jax.Array:
        """uint8 RGB image of shape (H*tile, W*tile, 3).

        Floor white (light grey outside the view), walls dark grey, goal green, key yellow, doors
        brown (open: pale), ball blue, any other object purple; the agent a red triangle pointing
        along its heading.
        """
        params = self.default_params() if params is None else params
        h, w = params.height, params.width
        palette = np.full((13, 3), (0.6, 0.3, 0.8), np.float32)
        palette[[EMPTY, FLOOR]] = 1.0
        palette[WALL] = 0.25
        palette[GOAL] = (0.1, 0.7, 0.2)
        palette[KEY] = (0.95, 0.8, 0.1)
        palette[DOOR_LOCKED] = (0.45, 0.3, 0.1)
        palette[DOOR_CLOSED] = (0.65, 0.45, 0.2)
        palette[DOOR_OPEN] = (0.9, 0.8, 0.6)
        palette[BALL] = (0.2, 0.4, 0.9)
        img = jnp.asarray(palette)[state.xm.grid[..., 0]]
        seen = view_mask(state.agent_pos, state.direction, h, w, params.view_size)
        img = jnp.where(seen[..., None] | (state.xm.grid[..., 0:1] != FLOOR), img, 0.85)
        img = jnp.repeat(jnp.repeat(img, tile, axis=0), tile, axis=1)
        i = np.arange(tile)
        up = i[:, None] >= 2 * np.abs(i[None, :] - (tile - 1) / 2)  # a triangle, apex at the top
        tri = jnp.asarray(np.stack([np.rot90(up, -k) for k in range(4)]))[state.direction]  # clockwise
        agent = jnp.repeat(jnp.repeat(_cell(state.agent_pos, h, w), tile, axis=0), tile, axis=1)
        img = jnp.where((agent & jnp.tile(tri, (h, w)))[..., None], jnp.array([0.85, 0.1, 0.1]), img)
        return (img * 255).astype(jnp.uint8)


# ------------------------------------------------------------------ reference policies
def random_policy(key: jax.Array, state: MiniGridState, params: MiniGridParams) -> jax.Array:
    """Uniform over the six MiniGrid actions."""
    del state
    return jax.random.randint(key, (), 0, params.num_actions)


def oracle_policy(key: jax.Array, state: MiniGridState, params: MiniGridParams) -> jax.Array:
    """An action along a shortest path to success (``MiniGrid.optimal_steps``): the argmin over the
    actions of the cost-to-go after them, ties by action order (left, right, forward, pickup, drop,
    toggle).  Privileged (it sees the whole grid, Memory's correct side); it never drops."""
    del key
    t = _tables(state, params)
    pos, d = state.agent_pos, state.direction
    tile = state.xm.grid[..., 0]
    inf = jnp.int32(UNREACHABLE)
    front = jnp.clip(pos + jnp.asarray(DIRECTIONS)[d], 0, jnp.array([params.height - 1, params.width - 1]))
    ahead = tile[front[0], front[1]]
    moved = jnp.where(jnp.isin(ahead, jnp.asarray(WALKABLE)), front, pos)
    turns = [_pose(t.now, pos, (d - 1) % 4), _pose(t.now, pos, (d + 1) % 4)]
    q = [*turns, _pose(t.now, moved, d), inf, inf, inf]
    if params.task in HOLD_TASKS:
        pocket = state.xm.agent.pocket[0]
        empty = pocket == EMPTY
        q[3] = jnp.where(
            empty & t.target[front[0], front[1]],
            0,
            jnp.where(empty & t.pick[front[0], front[1]], _pose(t.after_pickup, pos, d), inf),
        )
        q[4] = jnp.where(~empty & t.put[front[0], front[1]], _pose(t.after_drop, pos, d), inf)
        opens = ((ahead == DOOR_LOCKED) & (pocket == KEY)) | (ahead == DOOR_CLOSED)
        q[5] = jnp.where(opens, _pose(t.after_toggle, pos, d), inf)
    if params.task == "DoorKey":
        pocket = state.xm.agent.pocket[0]
        q[3] = jnp.where((ahead == KEY) & (pocket == EMPTY), _pose(t.after_pickup, pos, d), inf)
        opens = ((ahead == DOOR_LOCKED) & (pocket == KEY)) | (ahead == DOOR_CLOSED)
        q[5] = jnp.where(opens, _pose(t.after_toggle, pos, d), inf)
    return jnp.argmin(jnp.stack(q)).astype(jnp.int32)


__all__ = [
    "ACTION_NAMES",
    "NUM_ACTIONS",
    "TASKS",
    "UNREACHABLE",
    "XM_ACTION",
    "MiniGrid",
    "MiniGridParams",
    "MiniGridState",
    "OBSERVATIONS",
    "cost_to_go",
    "egocentric_view",
    "minigrid_direction",
    "minigrid_image",
    "oracle_policy",
    "planes_from_minigrid",
    "random_policy",
    "view_mask",
]
