"""Uncertainty-aware neural map memory (paper §3.2.2, Eq. 16-23; docs/design.md §3).

``MapState`` (a pytree): ``features`` M float32[H, W, F], ``uncertainty`` U float32[H, W] in
[0, 1] (Eq. 16), ``written`` bool[H, W] (cells written this episode); ``SlotMap`` holds the same
map as its K written cells only.  An episode starts from ``init``: M = 0, U = 1, nothing written.
Per step: ``read`` (Eq. 20-22) with q = ``QueryMLP(z)`` (Eq. 19), then ``write`` (Eq. 17-18) of
``MapProjection(z)`` at the agent's cell in the start-relative frame (``cell_index``).
Reads (``mode``, ``Config.map_read``): ``"literal"`` is Eq. 20-22's softmax over all H*W cells;
``"pooled"`` (default) counts the unwritten cells (all M = 0, U = 1, one shared logit) as one
"unknown" slot, their logits shifted by ``-log(n_unwritten)``: an empty map reads U_map = 1,
c = 0.  ``segment_replay`` gives all reads of a rollout segment in closed form (no dense map
carry) from an optional initial map, equal to the step-by-step recursion (tested).  Every
function is pure, jittable and ``vmap``-able (a batch of maps is a leading axis).
Why pooled: docs/design-choices.md, "The neural-map read".
"""

from __future__ import annotations

from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

__all__ = [
    "MAP_READS",
    "MapState",
    "SlotMap",
    "init",
    "init_slots",
    "to_dense",
    "mean_feature_norm",
    "cell_index",
    "write",
    "read",
    "smoothness_loss",
    "reset_where",
    "MapProjection",
    "QueryMLP",
    "SegmentReads",
    "SegmentPlan",
    "segment_plan",
    "segment_reads",
    "segment_replay",
]

MAP_READS = ("pooled", "literal")
_HIGHEST = jax.lax.Precision.HIGHEST  # the map is tiny; keep f32 matmuls exact on GPU/TPU too


@struct.dataclass
class MapState:
    """The neural map (Eq. 16): M[H, W, F], U_map[H, W], and which cells this episode wrote."""

    features: jax.Array  # float32[H, W, F]
    uncertainty: jax.Array  # float32[H, W]
    written: jax.Array  # bool[H, W]

    @property
    def map_size(self) -> int:
        return self.uncertainty.shape[-1]

    @property
    def feature_dim(self) -> int:
        return self.features.shape[-1]


def init(map_size: int, feature_dim: int) -> MapState:
    """The map at episode start (docs/design.md §3): features 0, uncertainty 1, nothing written."""
    return MapState(
        features=jnp.zeros((map_size, map_size, feature_dim), jnp.float32),
        uncertainty=jnp.ones((map_size, map_size), jnp.float32),
        written=jnp.zeros((map_size, map_size), jnp.bool_),
    )


@struct.dataclass
class SlotMap:
    """The same map held as its written cells only (the PPO rollout's carry): slot k holds cell
    ``cells[k]`` (flat index i * H + j; -1 = free) with features [K, F] and uncertainty [K].  Every
    cell not in a slot is unwritten (M = 0, U = 1).  Slots fill in write order from 0; K must be at
    least the cells one episode can write (``min(H*W, max_steps)``).  ``read``, ``write`` and
    ``reset_where`` take either kind; ``to_dense`` gives the ``MapState``."""

    features: jax.Array  # float32[K, F]
    uncertainty: jax.Array  # float32[K]
    cells: jax.Array  # int32[K]
    size: int = struct.field(pytree_node=False, default=0)  # H = W

    @property
    def map_size(self) -> int:
        return self.size

    @property
    def feature_dim(self) -> int:
        return self.features.shape[-1]

    @property
    def used(self) -> jax.Array:
        """bool[K]: the slots that hold a written cell."""
        return self.cells >= 0


def init_slots(map_size: int, feature_dim: int, slots: int) -> SlotMap:
    """An empty ``SlotMap`` (nothing written) with ``slots`` slots."""
    return SlotMap(
        features=jnp.zeros((slots, feature_dim), jnp.float32),
        uncertainty=jnp.ones((slots,), jnp.float32),
        cells=jnp.full((slots,), -1, jnp.int32),
        size=map_size,
    )


def to_dense(state: SlotMap) -> MapState:
    """The ``MapState`` a ``SlotMap`` stands for (free slots are dropped)."""
    m, f = state.size, state.feature_dim
    idx = jnp.where(state.used, state.cells, m * m)  # out of range: dropped
    feats = jnp.zeros((m * m, f), state.features.dtype).at[idx].set(state.features, mode="drop")
    unc = jnp.ones((m * m,), state.uncertainty.dtype).at[idx].set(state.uncertainty, mode="drop")
    written = jnp.zeros((m * m,), jnp.bool_).at[idx].set(True, mode="drop")
    return MapState(feats.reshape(m, m, f), unc.reshape(m, m), written.reshape(m, m))


def mean_feature_norm(state: MapState | SlotMap) -> jax.Array:
    """Mean over the H*W cells of ||M_ij|| (unwritten cells count as 0)."""
    norms = jnp.linalg.norm(state.features, axis=-1)
    if isinstance(state, SlotMap):
        return jnp.sum(jnp.where(state.used, norms, 0.0)) / (state.size * state.size)
    return jnp.mean(norms)


def cell_index(pos, start_pos, map_size: int) -> jax.Array:
    """int32[2] map cell of grid ``pos``: ``pos - start_pos + map_size // 2``, clipped to the map."""
    pos = jnp.asarray(pos, jnp.int32)
    start_pos = jnp.asarray(start_pos, jnp.int32)
    cell = pos - start_pos + map_size // 2
    return jnp.clip(cell, 0, map_size - 1).astype(jnp.int32)


def uncertainty_at(state, cell) -> jax.Array:
    """U of ``cell`` (int32[2]) in a ``MapState`` or ``SlotMap``: 1 where it is unwritten."""
    if isinstance(state, SlotMap):
        m = state.size
        cell = jnp.clip(jnp.asarray(cell, jnp.int32), 0, m - 1)
        match = state.cells == cell[0] * m + cell[1]
        return jnp.where(jnp.any(match), state.uncertainty[jnp.argmax(match)], 1.0)
    h, w = state.uncertainty.shape
    cell = jnp.asarray(cell, jnp.int32)
    return state.uncertainty[jnp.clip(cell[0], 0, h - 1), jnp.clip(cell[1], 0, w - 1)]


def write(state: MapState, cell, value_feature, u_write, alpha, beta) -> MapState:
    """Eq. 17-18 at one cell: ``M <- alpha M + (1-alpha)(1-u) f(z)``, ``U <- beta U + (1-beta) u``.

    ``value_feature`` = f(z_t) float[F]; ``u_write`` a scalar in [0, 1].  Exactly one cell
    changes (and is marked written); differentiable in the value, ``u_write`` and the map.
    """
    if isinstance(state, SlotMap):
        return _write_slot(state, cell, value_feature, u_write, alpha, beta)
    h, w = state.uncertainty.shape
    cell = jnp.asarray(cell, jnp.int32)
    i = jnp.clip(cell[0], 0, h - 1)
    j = jnp.clip(cell[1], 0, w - 1)
    new_m = alpha * state.features[i, j] + (1.0 - alpha) * (1.0 - u_write) * value_feature
    new_u = beta * state.uncertainty[i, j] + (1.0 - beta) * u_write
    return MapState(
        features=state.features.at[i, j].set(new_m.astype(state.features.dtype)),
        uncertainty=state.uncertainty.at[i, j].set(jnp.asarray(new_u, state.uncertainty.dtype)),
        written=state.written.at[i, j].set(True),
    )


def _write_slot(state: SlotMap, cell, value_feature, u_write, alpha, beta) -> SlotMap:
    m = state.size
    cell = jnp.clip(jnp.asarray(cell, jnp.int32), 0, m - 1)
    flat = cell[0] * m + cell[1]
    match = state.cells == flat
    exists = jnp.any(match)
    slot = jnp.where(exists, jnp.argmax(match), jnp.sum(state.used))  # its slot, else the next free
    old_m = jnp.where(exists, state.features[slot], 0.0)
    old_u = jnp.where(exists, state.uncertainty[slot], 1.0)
    new_m = alpha * old_m + (1.0 - alpha) * (1.0 - u_write) * value_feature
    new_u = beta * old_u + (1.0 - beta) * u_write
    return state.replace(
        features=state.features.at[slot].set(new_m.astype(state.features.dtype)),
        uncertainty=state.uncertainty.at[slot].set(jnp.asarray(new_u, state.uncertainty.dtype)),
        cells=state.cells.at[slot].set(flat),
    )


def _check_mode(mode: str) -> None:
    if mode not in MAP_READS:
        raise ValueError(f"map read mode {mode!r} is invalid; allowed: {', '.join(MAP_READS)}")


def read(state: MapState, query, gamma, mode: str = "pooled"):
    """Attention read (Eq. 20-22): ``logits = (q . M_ij - gamma U_ij) / sqrt(F)``, softmax over cells,
    ``c = sum attn M``, ``U_map = sum attn U``.  ``mode="pooled"`` adds ``-log(n_unwritten)`` to the
    unwritten cells' logits (module docstring).  Returns (c float[F], U_map [], attn float[H, W])."""
    _check_mode(mode)
    if isinstance(state, SlotMap):
        return _read_slot(state, query, gamma, mode)
    h, w, f = state.features.shape
    m = state.features.reshape(h * w, f)
    u = state.uncertainty.reshape(h * w)
    scores = jnp.einsum("nf,f->n", m, query, precision=_HIGHEST)
    logits = (scores - gamma * u) / jnp.sqrt(jnp.asarray(f, m.dtype))
    if mode == "pooled":
        unwritten = ~state.written.reshape(h * w)
        n_unw = jnp.maximum(jnp.sum(unwritten), 1).astype(m.dtype)
        logits = logits - jnp.where(unwritten, jnp.log(n_unw), 0.0)
    attn = jax.nn.softmax(logits)
    context = jnp.einsum("n,nf->f", attn, m, precision=_HIGHEST)
    u_map = jnp.einsum("n,n->", attn, u, precision=_HIGHEST)
    return context, u_map, attn.reshape(h, w)


def _read_slot(state: SlotMap, query, gamma, mode: str):
    """``read`` of a ``SlotMap``: the written slots plus the unwritten cells as one term (their
    logit -gamma/sqrt(F), weighted by 1 pooled or by their count literally); attn is over slots."""
    f = state.feature_dim
    dt = state.features.dtype
    scale = jnp.sqrt(jnp.asarray(f, dt))
    used = state.used
    logits = (
        jnp.einsum("kf,f->k", state.features, query, precision=_HIGHEST) - gamma * state.uncertainty
    ) / scale
    n_unw = state.size * state.size - jnp.sum(used)
    attn, attn_u = _pooled_softmax(logits, used, n_unw, -gamma / scale, mode)
    context = jnp.einsum("k,kf->f", attn, state.features, precision=_HIGHEST)
    return context, attn @ state.uncertainty + attn_u, attn


def _pooled_softmax(logits, vis, n_unw, logit_u, mode: str):
    """Softmax over the entries ``vis`` (last axis) plus the unwritten cells, which share the logit
    ``logit_u`` and enter once (``"pooled"``, if any) or ``n_unw`` times (``"literal"``).  Returns
    (attention over the entries, the unwritten cells' total attention)."""
    dt = logits.dtype
    pool = n_unw.astype(dt) if mode == "literal" else (n_unw > 0).astype(dt)
    mx = jax.lax.stop_gradient(jnp.maximum(jnp.max(jnp.where(vis, logits, -jnp.inf), axis=-1), logit_u))
    wts = jnp.where(vis, jnp.exp(logits - mx[..., None]), 0.0)
    w_u = pool * jnp.exp(logit_u - mx)
    z = jnp.sum(wts, axis=-1) + w_u
    return wts / z[..., None], w_u / z


def smoothness_loss(state: MapState) -> jax.Array:
    """Eq. 23: ``(1/(H W)) sum ||M_ij - M_i+1,j||^2 + ||M_ij - M_i,j+1||^2`` over existing neighbour
    pairs (squared norm over channels, no wrap-around); 0 for a constant map."""
    m = state.features
    h, w, _ = m.shape
    dv = m[1:, :, :] - m[:-1, :, :]
    dh = m[:, 1:, :] - m[:, :-1, :]
    return (jnp.sum(dv**2) + jnp.sum(dh**2)) / (h * w)


def reset_where(
    state: MapState, done, map_size: int | None = None, feature_dim: int | None = None
) -> MapState:
    """``init`` where the scalar bool ``done``, else ``state``; the optional sizes are checked."""
    if isinstance(state, SlotMap):
        if map_size is not None and state.size != map_size:
            raise ValueError(
                f"reset_where: map_size={map_size} but the state's map is {state.size}x{state.size}"
            )
        return state.replace(cells=jnp.where(done, -1, state.cells))  # free slots are never read
    h, w, f = state.features.shape
    if map_size is not None and (h, w) != (map_size, map_size):
        raise ValueError(f"reset_where: map_size={map_size} but the state's map is {h}x{w}")
    if feature_dim is not None and f != feature_dim:
        raise ValueError(f"reset_where: feature_dim={feature_dim} but the state's features have F={f}")
    done = jnp.asarray(done, jnp.bool_)
    return MapState(
        features=jnp.where(done, jnp.zeros_like(state.features), state.features),
        uncertainty=jnp.where(done, jnp.ones_like(state.uncertainty), state.uncertainty),
        written=jnp.where(done, jnp.zeros_like(state.written), state.written),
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


class SegmentReads(NamedTuple):
    """``segment_replay``'s outputs for a segment of T steps."""

    context: jax.Array  # [T, F] c_t of the read before the write at t
    u_map: jax.Array  # [T]
    smooth: jax.Array | None  # [T] Eq. 23 of the map after the write at t (``per_step_smooth``)
    post_context: jax.Array | None  # [T, F] read with post_queries[t] after the write at t
    post_u_map: jax.Array | None  # [T]
    smooth_mean: jax.Array | None = None  # [] the mean of ``smooth`` over the T steps


class SegmentPlan(NamedTuple):
    """What ``segment_replay`` needs besides the written values and the queries: it depends only on
    the cells, episode starts, write uncertainties and the initial map, none of which the agent's
    parameters change, so one plan serves every gradient step of a PPO update.  n = k + T entries
    (the initial map's written cells, then the segment's writes).  The cell features after entry e
    are ``R = base + [0; chain @ values]``: an initial entry never depends on a later one, so the
    initial map's (stop-gradient) share is folded into ``base`` once and the per-gradient-step
    product is [T, T] x [T, F] instead of [n, n] x [n, F]."""

    chain: jax.Array  # [T, T] alpha^(rank_e - rank_e') where write e' precedes e in e's cell and episode
    base: jax.Array  # [n, F] the initial map's share of R_e (stop-gradient); [n, 0] without one
    ur: jax.Array  # [n] the cell's uncertainty after entry e (Eq. 18 unrolled)
    visible: jax.Array  # bool[T, n] entry e is the latest of its cell before the write at t
    held: jax.Array  # bool[T, n] entry e is the latest of its cell after the write at t
    adj: jax.Array  # [n, n] 1 where the entries' cells are 4-neighbours
    deg: jax.Array  # [n] the entry's cell's number of in-map neighbours
    pair_weight: jax.Array  # [n, n] sum_t held[t, e] held[t, e'] adj[e, e'] (Eq. 23 summed over t)
    deg_weight: jax.Array  # [n] sum_t held[t, e] deg[e]


def segment_plan(
    u_write,
    cells,
    first,
    alpha,
    beta,
    map_size: int,
    *,
    init: MapState | None = None,
    max_init_cells: int | None = None,
) -> SegmentPlan:
    """The parameter-free part of ``segment_replay`` (u_write [T], cells int[T, 2], first bool[T])."""
    t_len = cells.shape[0]
    dt = jnp.asarray(u_write).dtype
    n_cells = map_size * map_size
    sg = jax.lax.stop_gradient
    steps = jnp.arange(t_len)
    ep_t = jnp.cumsum(first.astype(jnp.int32))  # the episode carried in from init is 0
    if init is None:
        k = 0
        cells0 = jnp.zeros((0, 2), cells.dtype)
        v0, w0 = None, jnp.zeros((0,), dt)
        ep0 = jnp.zeros((0,), jnp.int32)
    elif isinstance(init, SlotMap):
        k = init.cells.shape[0]
        cells0 = jnp.stack([init.cells // map_size, init.cells % map_size], axis=-1).astype(cells.dtype)
        v0 = sg(init.features.astype(dt))
        w0 = sg(init.uncertainty.astype(dt))
        ep0 = jnp.where(init.used, 0, -1).astype(jnp.int32)  # free slots match no step
    else:
        k = min(n_cells, max_init_cells or n_cells)
        flat = init.written.reshape(-1)
        idx = jnp.nonzero(flat, size=k, fill_value=0)[0]
        valid = jnp.arange(k) < jnp.sum(flat)
        cells0 = jnp.stack([idx // map_size, idx % map_size], axis=-1).astype(cells.dtype)
        v0 = sg(init.features.reshape(n_cells, -1)[idx].astype(dt))
        w0 = sg(init.uncertainty.reshape(n_cells)[idx].astype(dt))
        ep0 = jnp.where(valid, 0, -1).astype(jnp.int32)  # padding entries match no step
    n = k + t_len
    is_init = jnp.arange(n) < k
    tau = jnp.concatenate([jnp.full((k,), -1), steps])  # entry times
    ep = jnp.concatenate([ep0, ep_t])
    cl = jnp.concatenate([cells0, cells])
    w_in = jnp.concatenate([w0, (1.0 - beta) * sg(u_write).astype(dt)])
    ent = jnp.arange(n)
    same = jnp.all(cl[:, None, :] == cl[None, :, :], axis=-1) & (ep[:, None] == ep[None, :])  # [e, e']
    rank = jnp.sum(same & (ent[None, :] < ent[:, None]), axis=1)
    chain = same & (ent[None, :] <= ent[:, None])
    power = jnp.where(chain, rank[:, None] - rank[None, :], 0).astype(dt)
    rooted = jnp.any(chain & is_init[None, :], axis=1)  # the chain starts at an init entry
    ur = jnp.where(chain, beta**power, 0.0) @ w_in + jnp.where(rooted, 0.0, beta ** (rank + 1).astype(dt))
    later = same & (ent[None, :] > ent[:, None])
    next_tau = jnp.min(jnp.where(later, tau[None, :], t_len), axis=1)  # the cell's next entry (T: none)
    same_ep = ep_t[:, None] == ep[None, :]  # [t, e]
    visible = (tau[None, :] < steps[:, None]) & (steps[:, None] <= next_tau[None, :]) & same_ep
    held = (tau[None, :] <= steps[:, None]) & (steps[:, None] < next_tau[None, :]) & same_ep
    i, j = cl[:, 0], cl[:, 1]
    deg = (i > 0).astype(dt) + (i < map_size - 1) + (j > 0) + (j < map_size - 1)
    adj = ((jnp.abs(i[:, None] - i[None, :]) + jnp.abs(j[:, None] - j[None, :])) == 1).astype(dt)
    decay = jnp.where(chain, alpha**power, 0.0)
    if v0 is None:
        base = jnp.zeros((n, 0), dt)  # no initial map (its feature width is unknown here)
    else:
        base = jnp.matmul(decay[:, :k], v0, precision=_HIGHEST)
    held_f = held.astype(dt)
    pair_weight = jnp.matmul(held_f.T, held_f, precision=_HIGHEST) * adj
    return SegmentPlan(
        decay[k:, k:], base, ur, visible, held, adj, deg, pair_weight, jnp.sum(held_f, axis=0) * deg
    )


def segment_reads(
    plan: SegmentPlan,
    values,
    queries,
    gamma,
    map_size: int,
    *,
    mode: str = "pooled",
    post_queries=None,
    post_index=None,
    per_step_smooth: bool = True,
) -> SegmentReads:
    """The reads of ``segment_replay`` from its ``plan``: differentiable in ``values`` [T, F] (the
    written ``(1-alpha)(1-u) f(z)``), ``queries`` [T, F] and ``post_queries`` ([T, F], or [P, F] with
    ``post_index`` int[P]).  ``smooth_mean`` (Eq. 23 averaged over the segment, what the PPO loss
    needs) is always computed; the per-step ``smooth`` only with ``per_step_smooth`` (it costs a
    [T, n] x [n, n] product per call, the mean an [n, n] x [n, F] one)."""
    _check_mode(mode)
    t_len, f = values.shape
    dt = values.dtype
    n_cells = map_size * map_size
    k = plan.base.shape[0] - t_len
    seg = jnp.matmul(plan.chain, values, precision=_HIGHEST)  # [T, F] the writes' share of R
    r = jnp.concatenate([jnp.zeros((k, f), dt), seg])  # [n, F] the cell's features after entry e
    if plan.base.shape[1]:
        r = r + plan.base
    ur = plan.ur
    scale = jnp.sqrt(jnp.asarray(f, dt))
    logit_u = -gamma / scale

    def attend(q, vis):
        logits = (jnp.einsum("tf,ef->te", q, r, precision=_HIGHEST) - gamma * ur[None, :]) / scale
        attn, attn_u = _pooled_softmax(logits, vis, n_cells - jnp.sum(vis, axis=1), logit_u, mode)
        return jnp.einsum("te,ef->tf", attn, r, precision=_HIGHEST), attn @ ur + attn_u

    context, u_map = attend(queries, plan.visible)
    post_context = post_u_map = None
    if post_queries is not None:
        held = plan.held if post_index is None else plan.held[post_index]
        post_context, post_u_map = attend(post_queries, held)
    sq = jnp.sum(r * r, axis=1)  # ||R_e||^2
    pair_sum = jnp.sum(r * jnp.matmul(plan.pair_weight, r, precision=_HIGHEST))
    smooth_mean = (plan.deg_weight @ sq - pair_sum) / (n_cells * t_len)
    smooth = None
    if per_step_smooth:
        gram = jnp.einsum("sf,uf->su", r, r, precision=_HIGHEST)
        held_f = plan.held.astype(dt)
        # sum_{e,e'} held[t,e] held[t,e'] adj gram as a [T, n] product (no [T, n, n] tensor)
        pair = jnp.sum((held_f @ (plan.adj * gram)) * held_f, axis=1)
        smooth = (held_f @ (plan.deg * sq) - pair) / n_cells
    return SegmentReads(context, u_map, smooth, post_context, post_u_map, smooth_mean)


def segment_replay(
    values,
    u_write,
    cells,
    first,
    queries,
    gamma,
    alpha,
    beta,
    map_size: int,
    *,
    init: MapState | None = None,
    max_init_cells: int | None = None,
    mode: str = "pooled",
    post_queries=None,
    post_index=None,
    per_step_smooth: bool = True,
) -> SegmentReads:
    """All reads of one segment in closed form (Eq. 17-23), without a per-step map carry:
    ``segment_reads(segment_plan(...), ...)``.  Shapes: values [T, F], u_write [T], cells int[T, 2],
    first bool[T], queries [T, F]; post_queries [T, F] (or [P, F] with ``post_index`` int[P]).

    Equals, for t = 0..T-1 from ``init`` (a fresh map if None): ``reset_where(first[t])`` ->
    ``read(queries[t])`` -> write ``values[t]`` (already ``(1-alpha)(1-u) f(z)``) with ``u_write[t]``
    at ``cells[t]`` -> Eq. 23, plus a read with ``post_queries`` after the write (bootstrap values).
    Valid when the written values do not depend on the reads (``map_write_uncertainty="local"``).
    ``init`` is stop-gradiented (truncated BPTT), holds at most ``max_init_cells`` written cells
    (default H*W); no gradient reaches ``u_write``.  Entries are the init map's written cells (time
    -1, episode 0) and the T writes; after entry e a cell holds ``R_e = sum alpha^(rank_e - rank_e')
    v_e'`` over earlier entries of its cell and episode (Eq. 17 unrolled; likewise U, Eq. 18).  The
    read at t sees each cell's latest entry before t; unwritten cells share the logit -gamma/sqrt(F),
    entering once (``"pooled"``) or by count (``"literal"``).  Eq. 23 = ``sum deg(c)||M_c||^2 -
    sum_{c~c'} M_c . M_c'`` over written cells.
    """
    _check_mode(mode)
    plan = segment_plan(
        u_write, cells, first, alpha, beta, map_size, init=init, max_init_cells=max_init_cells
    )
    return segment_reads(
        plan, values, queries, gamma, map_size, mode=mode, post_queries=post_queries,
        post_index=post_index, per_step_smooth=per_step_smooth,
    )  # fmt: skip
