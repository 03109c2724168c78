"""Uncertainty-aware neural map memory (paper §3.2.2, Eq. 16–23; DESIGN §3).

The map is an immutable pytree ``MapState`` holding

* ``features``    ``M``     float32[H, W, F]  (Eq. 16; 17 x 17 x 64 for the 8x8 env)
* ``uncertainty`` ``U_map`` float32[H, W]     (Eq. 16), each entry in [0, 1]

and every operation is a pure, jittable, ``vmap``-able function of it, so a batch of
maps is ``jax.vmap`` over a leading axis and the map recursion can be carried through
``lax.scan`` (and replayed inside the PPO loss so gradients reach ``f`` and
``MLP_query``, DESIGN §3).

Per agent step (DESIGN §3, in this order): ``q = QueryMLP(z)``; ``read`` (Eq. 20–22)
gives the context ``c`` and ``U_map``; the caller forms ``U_total`` (Eq. 15) and the
write uncertainty (``config.map_write_uncertainty``: ``"local"`` = clip(U_enc/10 +
U_dyn/10, 0, 1), the default; ``"total"`` = the literal Eq. 17–18 with ``U_total``);
``write`` (Eq. 17–18) stores ``MapProjection(z)`` at the agent's cell.

Why ``"local"`` is the default: with the literal form the written uncertainty
``0.3·U + 0.7·clip(U_local + U_map, 0, 1)`` is never below the attention-weighted
mean ``U_map``, so the map's uncertainty cannot fall below its initial value; with
``U`` initialised to 1, ``U_total ≡ 1``, so Eq. 18 keeps ``U ≡ 1`` and Eq. 17 never
writes a feature (``1 - U_total = 0``).  ``tests/test_neural_map.py`` demonstrates
this fixed point.

Numeric hyperparameters (``alpha``, ``beta``, ``gamma``) are ordinary arguments so
they can be traced leaves of ``Config`` (``config.map_alpha`` etc.); shapes
(``map_size``, ``feature_dim``) are static Python ints.

Frame (DESIGN §3): start-relative, ``cell = pos - start + map_size // 2`` with
``map_size = 2N + 1``, so every reachable offset fits; ``cell_index`` additionally
clips to the map so an index can never wrap around or be silently dropped.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

__all__ = [
    "MapState",
    "init",
    "cell_index",
    "write",
    "read",
    "smoothness_loss",
    "reset_where",
    "MapProjection",
    "QueryMLP",
]

_HIGHEST = jax.lax.Precision.HIGHEST  # the map is tiny; keep f32 matmuls exact on GPU/TPU too


@struct.dataclass
class MapState:
    """The neural map (Eq. 16): ``features`` M[H, W, F] and ``uncertainty`` U_map[H, W]."""

    features: jax.Array  # float32[H, W, F]
    uncertainty: jax.Array  # float32[H, W]

    @property
    def map_size(self) -> int:
        return self.uncertainty.shape[-1]

    @property
    def feature_dim(self) -> int:
        return self.features.shape[-1]


def init(map_size: int, feature_dim: int) -> MapState:
    """The map at episode start (DESIGN §3): features all 0, uncertainty all 1."""
    return MapState(
        features=jnp.zeros((map_size, map_size, feature_dim), jnp.float32),
        uncertainty=jnp.ones((map_size, map_size), jnp.float32),
    )


def cell_index(pos, start_pos, map_size: int) -> jax.Array:
    """Map cell of grid position ``pos`` in the start-relative frame (DESIGN §3).

    ``cell = pos - start_pos + map_size // 2``, int32[2] (row, col), so the episode's
    start cell is the map centre.  The result is clipped to ``[0, map_size - 1]``:
    with ``map_size >= 2N - 1`` (``Config.validate``) clipping never triggers; it only
    guards against negative indices wrapping around.
    """
    pos = jnp.asarray(pos, jnp.int32)
    start_pos = jnp.asarray(start_pos, jnp.int32)
    cell = pos - start_pos + map_size // 2
    return jnp.clip(cell, 0, map_size - 1).astype(jnp.int32)


def write(state: MapState, cell, value_feature, u_write, alpha, beta) -> MapState:
    """Uncertainty-weighted write at one cell (Eq. 17–18).

    Eq. 17: ``M[c] <- alpha * M[c] + (1 - alpha) * (1 - u_write) * value_feature``
    Eq. 18: ``U[c] <- beta * U[c] + (1 - beta) * u_write``

    ``value_feature`` is ``f(z_t)`` (float[F]), already projected by the caller
    (``MapProjection``); ``u_write`` is a scalar in [0, 1] (``U_local`` or the literal
    ``U_total``, see the module docstring).  Exactly one cell (a single ``.at[].set``
    scatter per array) changes.  Differentiable in ``value_feature``, ``u_write`` and
    the map.  ``cell`` is clipped to the map, like ``cell_index``.
    """
    h, w = state.uncertainty.shape
    cell = jnp.asarray(cell, jnp.int32)
    i = jnp.clip(cell[0], 0, h - 1)
    j = jnp.clip(cell[1], 0, w - 1)
    feat_dtype = state.features.dtype
    unc_dtype = state.uncertainty.dtype
    new_m = alpha * state.features[i, j] + (1.0 - alpha) * (1.0 - u_write) * value_feature
    new_u = beta * state.uncertainty[i, j] + (1.0 - beta) * u_write
    return MapState(
        features=state.features.at[i, j].set(new_m.astype(feat_dtype)),
        uncertainty=state.uncertainty.at[i, j].set(jnp.asarray(new_u, unc_dtype)),
    )


def read(state: MapState, query, gamma):
    """Attention read over all cells (Eq. 20–22).

    Eq. 20: ``logits_ij = (q · M_ij - gamma * U_ij) / sqrt(F)``, ``attn = softmax`` over
    all H·W cells (F = feature dim, 64 in the paper, hence the paper's sqrt(64)).
    Eq. 21: ``c = sum_ij attn_ij M_ij``.  Eq. 22: ``U_map = sum_ij attn_ij U_ij``.

    Returns ``(context float[F], u_map scalar, attention float[H, W])``.  A larger
    ``gamma`` moves attention towards low-uncertainty cells.  Differentiable in
    ``query`` (so gradients reach ``MLP_query``) and in the map.
    """
    h, w, f = state.features.shape
    m = state.features.reshape(h * w, f)
    u = state.uncertainty.reshape(h * w)
    scores = jnp.einsum("nf,f->n", m, query, precision=_HIGHEST)
    logits = (scores - gamma * u) / jnp.sqrt(jnp.asarray(f, m.dtype))
    attn = jax.nn.softmax(logits)
    context = jnp.einsum("n,nf->f", attn, m, precision=_HIGHEST)
    u_map = jnp.einsum("n,n->", attn, u, precision=_HIGHEST)
    return context, u_map, attn.reshape(h, w)


def smoothness_loss(state: MapState) -> jax.Array:
    """Map smoothness regulariser (Eq. 23).

    ``L_map = (1/N) sum_ij ( ||M_ij - M_{i+1,j}||^2 + ||M_ij - M_{i,j+1}||^2 )`` with

    * ``N = H * W``, the number of cells (289 for a 17x17 map), fixed by the shape;
    * ``||.||^2`` the squared Euclidean norm over the F feature channels (a sum, not a
      mean, over channels);
    * only neighbour pairs that exist: no wrap-around and no padding, i.e. the
      ``(H-1)·W`` vertical pairs ``(i, j)-(i+1, j)`` and the ``H·(W-1)`` horizontal
      pairs ``(i, j)-(i, j+1)``; each unordered pair is counted once.

    Zero for a constant map.  Only the features enter; the uncertainty does not.
    """
    m = state.features
    h, w, _ = m.shape
    dv = m[1:, :, :] - m[:-1, :, :]
    dh = m[:, 1:, :] - m[:, :-1, :]
    return (jnp.sum(dv**2) + jnp.sum(dh**2)) / (h * w)


def reset_where(
    state: MapState, done, map_size: int | None = None, feature_dim: int | None = None
) -> MapState:
    """``init`` where ``done`` (scalar bool), else ``state`` unchanged.

    Meant for use under ``vmap`` inside scans (reset the map of each env whose episode
    ended).  ``map_size``/``feature_dim`` are optional: the fresh map takes the shape of
    ``state``; when given they are checked against it (static shapes, so this also works
    when only ``state`` and ``done`` are vmapped or traced).
    """
    h, w, f = state.features.shape
    if map_size is not None and (h, w) != (map_size, map_size):
        raise ValueError(f"reset_where: map_size={map_size} but the state's map is {h}x{w}")
    if feature_dim is not None and f != feature_dim:
        raise ValueError(f"reset_where: feature_dim={feature_dim} but the state's features have F={f}")
    done = jnp.asarray(done, jnp.bool_)
    return MapState(
        features=jnp.where(done, jnp.zeros_like(state.features), state.features),
        uncertainty=jnp.where(done, jnp.ones_like(state.uncertainty), state.uncertainty),
    )


class MapProjection(nn.Module):
    """``f: R^32 -> R^64`` of Eq. 17, a single ``Dense(feature_dim)`` (with bias)."""

    feature_dim: int = 64

    @nn.compact
    def __call__(self, z):
        return nn.Dense(self.feature_dim, name="dense")(z)


class QueryMLP(nn.Module):
    """``MLP_query`` of Eq. 19: ``Dense(hidden_dim) -> ReLU -> Dense(feature_dim)`` (32 -> 64 -> 64)."""

    hidden_dim: int = 64
    feature_dim: int = 64

    @nn.compact
    def __call__(self, z):
        h = nn.relu(nn.Dense(self.hidden_dim, name="hidden")(z))
        return nn.Dense(self.feature_dim, name="out")(h)


def segment_replay(values, u_write, cells, first, queries, gamma, alpha, beta, map_size: int):
    """All reads of one segment at once, in closed form (Eq. 17-23); no per-step map carry.

    Equivalent to running, for t = 0..T-1 from a fresh map (``first[0]`` must be True):
    ``reset_where(first[t])`` -> ``read(query[t])`` -> ``write(cells[t], values[t], u_write[t])``
    -> ``smoothness_loss``, when the written values and uncertainties do not depend on the
    reads (``map_write_uncertainty="local"``; the literal ``"total"`` write needs the
    sequential scan).  Used by the PPO loss, whose backward pass through the dense 17x17x64
    map carry costs ~20x more.

    Why it is exact: within an episode the map holds non-zero features / uncertainty < 1
    only in written cells, so (with ``e`` the episode of a step and ``rank_s`` the number of
    earlier writes to ``cells[s]`` in it)

    * the cell's value right after write ``s`` is ``R_s = sum_{s'} G[s, s'] v_{s'}`` with
      ``G[s, s'] = alpha^(rank_s - rank_s')`` over earlier-or-equal writes to the same cell
      (Eq. 17 unrolled; ``v = (1 - alpha)(1 - u) f(z)`` is passed in as ``values``
      already multiplied), and likewise ``UR_s = beta^(rank_s+1) + (1-beta) sum G_beta u``
      (Eq. 18);
    * the read at ``t`` (before the write at ``t``) sees each visited cell through its
      latest write ``s < t`` and every never-written cell with feature 0 and uncertainty 1;
      the latter all share the logit ``-gamma / sqrt(F)`` and enter the softmax as one term
      weighted by their count (Eq. 20-22);
    * Eq. 23 over all neighbour pairs equals ``sum_c deg(c) ||M_c||^2 - sum_{c != c'
      adjacent} M_c . M_c'`` over written cells (unwritten cells are 0), ``deg`` counting the
      neighbours inside the map.

    Args (one segment of one agent; ``T`` steps): ``values`` [T, F], ``u_write`` [T],
    ``cells`` int [T, 2], ``first`` bool [T], ``queries`` [T, F].  Returns ``(context [T,
    F], u_map [T], smooth [T])`` where ``smooth[t]`` is Eq. 23 of the map after write ``t``.
    """
    t_len, f = values.shape
    steps = jnp.arange(t_len)
    ep = jnp.cumsum(first.astype(jnp.int32))
    same_cell = jnp.all(cells[:, None, :] == cells[None, :, :], axis=-1)
    same = same_cell & (ep[:, None] == ep[None, :])  # [s, s']
    earlier = steps[None, :] < steps[:, None]  # s' < s
    rank = jnp.sum(same & earlier, axis=1)  # earlier writes to the same cell in the episode
    chain = same & (steps[None, :] <= steps[:, None])
    power = jnp.where(chain, rank[:, None] - rank[None, :], 0).astype(values.dtype)
    r = (jnp.where(chain, alpha**power, 0.0)) @ values  # [T, F] value after write s
    ur = beta ** (rank + 1).astype(values.dtype) + (1.0 - beta) * (
        jnp.where(chain, beta**power, 0.0) @ u_write
    )
    # next write to the same cell (T if none): s is the latest write of its cell for t in (s, next_s].
    later = same & (steps[None, :] > steps[:, None])
    next_s = jnp.min(jnp.where(later, steps[None, :], t_len), axis=1)
    same_ep = ep[:, None] == ep[None, :]  # [t, s]
    visible = (steps[None, :] < steps[:, None]) & (steps[:, None] <= next_s[None, :]) & same_ep  # read at t
    scale = jnp.sqrt(jnp.asarray(f, values.dtype))
    logits = (jnp.einsum("tf,sf->ts", queries, r, precision=_HIGHEST) - gamma * ur[None, :]) / scale
    unvisited = map_size * map_size - jnp.sum(visible, axis=1)
    logit_u = -gamma / scale
    mx = jax.lax.stop_gradient(jnp.maximum(jnp.max(jnp.where(visible, logits, -jnp.inf), axis=1), logit_u))
    w = jnp.where(visible, jnp.exp(logits - mx[:, None]), 0.0)
    w_u = unvisited * jnp.exp(logit_u - mx)
    z = jnp.sum(w, axis=1) + w_u
    attn = w / z[:, None]
    context = jnp.einsum("ts,sf->tf", attn, r, precision=_HIGHEST)
    u_map = attn @ ur + w_u / z
    # Eq. 23 after the write at t: the latest writes s <= t < next_s of the episode.
    held = (steps[None, :] <= steps[:, None]) & (steps[:, None] < next_s[None, :]) & same_ep  # [t, s]
    i, j = cells[:, 0], cells[:, 1]
    deg = (i > 0).astype(values.dtype) + (i < map_size - 1) + (j > 0) + (j < map_size - 1)
    adj = (jnp.abs(i[:, None] - i[None, :]) + jnp.abs(j[:, None] - j[None, :])) == 1
    gram = jnp.einsum("sf,uf->su", r, r, precision=_HIGHEST)
    sq = jnp.diagonal(gram)
    held_f = held.astype(values.dtype)
    # sum_{s,u} held[t,s] held[t,u] adj[s,u] gram[s,u] as a [T, T] product (no [T, T, T] tensor)
    pair = jnp.sum((held_f @ (adj.astype(values.dtype) * gram)) * held_f, axis=1)
    smooth = (held_f @ (deg * sq) - pair) / (map_size * map_size)
    return context, u_map, smooth
