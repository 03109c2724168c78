"""Phase 1 of Algorithm 1: random-policy episodes, the 70/15/15 split by episode, minibatches.

``collect(key, config)``: ``config.collect_episodes`` episodes of the uniform random policy (env
``vmap``ped over episodes, ``lax.scan`` over time, one jitted call) into fixed-shape ``[E, T, ...]``
arrays (T = the env's ``max_steps``) with a validity ``mask``.  Step t of episode e holds
(o_t, a_t, r_t, o_{t+1}, done_t) and the agent's positions before and after it.  Invariants:
``mask[e]`` is a prefix of ``length[e]`` ones (every episode ends by t = T - 1), padding is all
zeros, and ``next_obs[e, t] == obs[e, t + 1]`` within an episode.  ``split_episodes``: a random
permutation gives ``int(E * train_frac)`` train (id 0), ``int(E * val_frac)`` validation (id 1),
the rest test (id 2); static sizes, disjoint splits.  ``epoch_orders``: random orders of a split's
transitions, valid first; step k < ``num_batches(n_valid, B)`` = ceil(n_valid / B) takes positions
``[k*B, (k+1)*B)`` (a ``dynamic_slice``), so each valid transition comes once per order and only
the last batch can be partial.  Notes: docs/design-choices.md, "shwm_jax.core.data".
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct

TRAIN, VAL, TEST = 0, 1, 2
SPLITS = {"train": TRAIN, "val": VAL, "test": TEST}


@struct.dataclass
class Dataset:
    """Fixed-shape episodes; every field is a pytree leaf (``vmap`` over seeds adds an axis).

    Shapes for E episodes of at most T steps on an N x N x C observation:
    ``obs``/``next_obs`` float32[E, T, N, N, C]; ``action`` int32[E, T]; ``reward`` float32[E, T];
    ``done`` (terminated or truncated) / ``terminated`` / ``mask`` (valid step) bool[E, T];
    ``pos``/``next_pos`` int32[E, T, 2] (agent before/after the step); ``start_pos``/``goal_pos``
    int32[E, 2]; ``length`` int32[E] (valid steps); ``split`` int8[E] (0 train, 1 val, 2 test).
    """

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    done: jax.Array
    terminated: jax.Array
    mask: jax.Array
    pos: jax.Array
    next_pos: jax.Array
    start_pos: jax.Array
    goal_pos: jax.Array
    length: jax.Array
    split: jax.Array

    @property
    def num_episodes(self) -> int:
        return self.mask.shape[-2]

    @property
    def max_steps(self) -> int:
        return self.mask.shape[-1]

    @property
    def obs_shape(self) -> tuple[int, int, int]:
        return tuple(self.obs.shape[-3:])


def split_sizes(config) -> tuple[int, int, int]:
    """Static (train, val, test) episode counts; the formula of ``Config.validate``."""
    e = config.collect_episodes
    n_train, n_val = int(e * config.train_frac), int(e * config.val_frac)
    return n_train, n_val, e - n_train - n_val


def dataset_nbytes(config) -> int:
    """Bytes of one seed's phase-1 ``Dataset`` (``collect(key, config)``), from the env's shapes alone.

    ``obs`` and ``next_obs`` (float32 [E, T, N, N, C]) are nearly all of it: 2.1 GB per seed for
    500 episodes of MiniGrid-DoorKey-8x8 (T = 640, 8 x 8 x 13).
    """
    _, params = config.make_env()
    e, t = config.collect_episodes, params.max_steps
    n_obs = math.prod(int(d) for d in params.obs_shape)
    # obs, next_obs; action, reward; done, terminated, mask; pos, next_pos
    per_step = 2 * 4 * n_obs + 4 + 4 + 3 * 1 + 2 * 2 * 4
    per_episode = 2 * 2 * 4 + 4 + 1  # start_pos, goal_pos; length; split
    return e * (t * per_step + per_episode)


def _episode(key, env, params):
    t_max = params.max_steps
    k_reset, k_act, k_steps = jax.random.split(key, 3)
    obs0, state0 = env.reset(k_reset, params)
    actions = jax.random.randint(k_act, (t_max,), 0, params.num_actions, dtype=jnp.int32)

    def step(carry, xs):
        obs, state, alive = carry
        action, k = xs
        nobs, nstate, reward, term, trunc, _ = env.step_env(k, state, action, params)
        done = term | trunc
        out = {
            "obs": obs, "action": action, "reward": reward, "next_obs": nobs, "done": done,
            "terminated": term, "mask": alive, "pos": state.agent_pos, "next_pos": nstate.agent_pos,
        }  # fmt: skip
        return (nobs, nstate, alive & ~done), out

    _, traj = jax.lax.scan(step, (obs0, state0, jnp.bool_(True)), (actions, jax.random.split(k_steps, t_max)))
    mask = traj["mask"]
    traj = {
        k: (
            v
            if k == "mask"
            else jnp.where(mask.reshape(mask.shape + (1,) * (v.ndim - 1)), v, jnp.zeros_like(v))
        )
        for k, v in traj.items()
    }
    traj["start_pos"], traj["goal_pos"] = state0.start_pos, state0.goal_pos
    traj["length"] = jnp.sum(mask, dtype=jnp.int32)
    return traj


@jax.jit
def collect(key: jax.Array, config) -> Dataset:
    """Phase 1: ``config.collect_episodes`` random-policy episodes of ``config.env_id``, split by episode.

    One jitted, vmappable function of the key (the env preset and the counts are static config
    fields).
    """
    env, params = config.make_env()
    e = config.collect_episodes
    k_ep, k_split = jax.random.split(key)
    traj = jax.vmap(lambda k: _episode(k, env, params))(jax.random.split(k_ep, e))
    n_train, n_val, _ = split_sizes(config)
    rank = jnp.arange(e)
    ids = jnp.where(rank < n_train, TRAIN, jnp.where(rank < n_train + n_val, VAL, TEST)).astype(jnp.int8)
    split = jnp.zeros((e,), jnp.int8).at[jax.random.permutation(k_split, e)].set(ids)
    return Dataset(split=split, **traj)


def split_episodes(dataset: Dataset, split, config) -> Dataset:
    """The episodes of one split (``"train"``/``"val"``/``"test"`` or 0/1/2), static count, in index order."""
    sid = SPLITS[split] if isinstance(split, str) else int(split)
    n = split_sizes(config)[sid]
    idx = jnp.argsort(dataset.split != sid, stable=True)[:n]
    return jax.tree.map(lambda x: x[idx], dataset)


def flatten_transitions(ds: Dataset) -> dict[str, jax.Array]:
    """[E, T, ...] step fields -> [E*T, ...] (episode-major); per-episode fields are dropped."""
    keys = ("obs", "action", "reward", "next_obs", "done", "terminated", "mask", "pos", "next_pos")
    return {k: getattr(ds, k).reshape((-1,) + getattr(ds, k).shape[2:]) for k in keys}


def final_obs(ds: Dataset) -> jax.Array:
    """The last observation o_{L} of each episode (``next_obs`` at step length - 1): [E, N, N, C]."""
    last = jnp.maximum(ds.length - 1, 0)
    return jnp.take_along_axis(ds.next_obs, last[:, None, None, None, None], axis=1)[:, 0]


def next_step_values(per_step: jax.Array, per_final: jax.Array, length: jax.Array) -> jax.Array:
    """Values of o_{t+1} from values of o_t: ``per_step`` [E, T, ...] (of obs), ``per_final`` [E, ...].

    Returns v' with v'[e, t] = per_step[e, t + 1] for t < length - 1 and per_final[e] at
    t = length - 1 (valid because next_obs[e, t] == obs[e, t + 1] inside an episode); padding
    steps get per_final too (they are masked).
    """
    shifted = jnp.concatenate([per_step[:, 1:], per_final[:, None]], axis=1)
    t = jnp.arange(per_step.shape[1])
    last = (t[None, :] >= (length[:, None] - 1)).reshape(length.shape + (-1,) + (1,) * (per_step.ndim - 2))
    return jnp.where(last, per_final[:, None], shifted)


def num_batches(n_valid: jax.Array, batch_size: int) -> jax.Array:
    """ceil(n_valid / batch_size): minibatch steps of one epoch (traced when n_valid is)."""
    return (n_valid + batch_size - 1) // batch_size


def epoch_orders(key: jax.Array, mask: jax.Array, num_orders: int, batch_size: int) -> jax.Array:
    """``num_orders`` independent random orders of the transitions with the valid ones first.

    ``mask`` bool[C] -> int32[num_orders, ceil(C / batch_size) * batch_size]; positions past the
    valid count point at padding (mask 0), and the tail is padded with index 0 (also unused
    or masked: it lies past n_valid).
    """
    cap = mask.shape[0]
    u = jax.random.uniform(key, (num_orders, cap))
    order = jnp.argsort(jnp.where(mask[None, :], u, 2.0), axis=-1).astype(jnp.int32)
    padded = -(-cap // batch_size) * batch_size
    return jnp.pad(order, ((0, 0), (0, padded - cap)))


def gather(flat: dict[str, jax.Array], idx: jax.Array) -> dict[str, jax.Array]:
    return {k: v[idx] for k, v in flat.items()}
