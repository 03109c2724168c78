"""Tests for shwm_jax.core.neural_map (paper Eq. 16–23, docs/design.md §3)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shwm_jax.core import neural_map as nm
from shwm_jax.core.config import Config


def _random_state(rng: np.random.Generator, h=5, f=4) -> nm.MapState:
    return nm.MapState(
        features=jnp.asarray(rng.normal(size=(h, h, f)), jnp.float32),
        uncertainty=jnp.asarray(rng.uniform(size=(h, h)), jnp.float32),
        written=jnp.ones((h, h), bool),  # every cell written: "pooled" and "literal" agree
    )


def _np_read(features, uncertainty, query, gamma):
    """NumPy (float64) transcription of Eq. 20–22."""
    m = np.asarray(features, np.float64)
    u = np.asarray(uncertainty, np.float64)
    q = np.asarray(query, np.float64)
    f = m.shape[-1]
    logits = (np.einsum("ijf,f->ij", m, q) - gamma * u) / np.sqrt(f)
    e = np.exp(logits - logits.max())
    attn = e / e.sum()
    return np.einsum("ij,ijf->f", attn, m), float((attn * u).sum()), attn


def _np_smoothness(features):
    """NumPy transcription of Eq. 23 with explicit loops (N = H*W, existing pairs only)."""
    m = np.asarray(features, np.float64)
    h, w, _ = m.shape
    total = 0.0
    for i in range(h):
        for j in range(w):
            if i + 1 < h:
                total += np.sum((m[i, j] - m[i + 1, j]) ** 2)
            if j + 1 < w:
                total += np.sum((m[i, j] - m[i, j + 1]) ** 2)
    return total / (h * w)


def _random_walk(rng, steps, map_size):
    c = np.array([map_size // 2, map_size // 2])
    moves = np.array([[-1, 0], [1, 0], [0, -1], [0, 1]])
    cells = []
    for _ in range(steps):
        c = np.clip(c + moves[rng.integers(4)], 0, map_size - 1)
        cells.append(c.copy())
    return np.asarray(cells, np.int32)


# ------------------------------------------------------------------- init / cell_index


def test_init_shapes_and_values():
    s = nm.init(17, 64)
    assert s.features.shape == (17, 17, 64) and s.features.dtype == jnp.float32
    assert s.uncertainty.shape == (17, 17) and s.uncertainty.dtype == jnp.float32
    assert float(jnp.abs(s.features).max()) == 0.0
    assert float(s.uncertainty.min()) == 1.0 == float(s.uncertainty.max())
    assert s.map_size == 17 and s.feature_dim == 64


def test_cell_index_start_relative_frame():
    map_size = Config().resolved_map_size(8)
    assert map_size == 17
    start = jnp.array([3, 5])
    np.testing.assert_array_equal(nm.cell_index(start, start, map_size), [8, 8])
    np.testing.assert_array_equal(nm.cell_index(jnp.array([4, 3]), start, map_size), [9, 6])
    # extreme offsets of the 8x8 env (free cells [1, 6]^2) stay inside the map
    np.testing.assert_array_equal(nm.cell_index(jnp.array([6, 6]), jnp.array([1, 1]), map_size), [13, 13])
    np.testing.assert_array_equal(nm.cell_index(jnp.array([1, 1]), jnp.array([6, 6]), map_size), [3, 3])
    # clipped, never wrapped
    np.testing.assert_array_equal(nm.cell_index(jnp.array([0, 30]), jnp.array([20, 0]), 5), [0, 4])
    idx = jax.jit(jax.vmap(nm.cell_index, in_axes=(0, 0, None)), static_argnums=2)(
        jnp.array([[1, 1], [2, 3]]), jnp.array([[1, 1], [1, 1]]), 17
    )
    assert idx.dtype == jnp.int32
    np.testing.assert_array_equal(idx, [[8, 8], [9, 10]])


# ------------------------------------------------------------------------------ write


def test_write_hand_computed_one_cell():
    rng = np.random.default_rng(0)
    s = _random_state(rng, h=3, f=2)
    s = s.replace(
        features=s.features.at[1, 2].set(jnp.array([2.0, -4.0])),
        uncertainty=s.uncertainty.at[1, 2].set(0.5),
        written=s.written.at[1, 2].set(False),
    )
    out = jax.jit(nm.write)(s, jnp.array([1, 2]), jnp.array([1.0, 3.0]), 0.2, 0.5, 0.3)
    # Eq. 17: 0.5*[2, -4] + 0.5*(1-0.2)*[1, 3] = [1.4, -0.8];  Eq. 18: 0.3*0.5 + 0.7*0.2 = 0.29
    np.testing.assert_allclose(out.features[1, 2], [1.4, -0.8], rtol=1e-6)
    np.testing.assert_allclose(out.uncertainty[1, 2], 0.29, rtol=1e-6)
    mask = np.ones((3, 3), bool)
    mask[1, 2] = False
    np.testing.assert_array_equal(np.asarray(out.features)[mask], np.asarray(s.features)[mask])
    np.testing.assert_array_equal(np.asarray(out.uncertainty)[mask], np.asarray(s.uncertainty)[mask])
    assert bool(out.written[1, 2]) and not bool(s.written[1, 2])
    assert out.features.dtype == jnp.float32 and out.uncertainty.dtype == jnp.float32


def test_write_with_traced_config_hyperparameters():
    cfg = Config()
    s = nm.init(cfg.resolved_map_size(8), cfg.feature_dim)

    @jax.jit
    def f(cfg, s, v):
        return nm.write(s, jnp.array([8, 8]), v, 0.0, cfg.map_alpha, cfg.map_beta)

    v = jnp.ones(64)
    out = f(cfg, s, v)
    np.testing.assert_allclose(out.features[8, 8], 0.5 * np.ones(64), rtol=1e-6)  # (1 - 0.5) * 1 * 1
    np.testing.assert_allclose(out.uncertainty[8, 8], 0.3, rtol=1e-6)  # 0.3*1 + 0.7*0
    out2 = f(cfg.replace(map_alpha=0.9, map_beta=0.8), s, v)  # same compiled function, other leaves
    np.testing.assert_allclose(out2.features[8, 8], 0.1 * np.ones(64), rtol=1e-5)
    np.testing.assert_allclose(out2.uncertainty[8, 8], 0.8, rtol=1e-6)


# ------------------------------------------------------------------------------- read


@pytest.mark.parametrize("gamma", [0.0, 2.0, 7.5])
def test_read_matches_numpy(gamma):
    rng = np.random.default_rng(1)
    s = _random_state(rng, h=17, f=64)
    q = jnp.asarray(rng.normal(size=64), jnp.float32)
    ctx, u_map, attn = jax.jit(nm.read)(s, q, gamma)
    ref_ctx, ref_u, ref_attn = _np_read(s.features, s.uncertainty, q, gamma)
    assert ctx.shape == (64,) and u_map.shape == () and attn.shape == (17, 17)
    np.testing.assert_allclose(attn, ref_attn, rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(ctx, ref_ctx, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(u_map, ref_u, rtol=1e-5)
    np.testing.assert_allclose(float(attn.sum()), 1.0, rtol=1e-5)
    assert ref_attn.max() > 2.0 / (17 * 17)  # not the trivial uniform case


def test_read_initial_map_is_uniform_with_u_map_one():
    _, u_map, attn = nm.read(nm.init(17, 64), jnp.ones(64), 2.0)
    np.testing.assert_allclose(attn, np.full((17, 17), 1 / 289), rtol=1e-5)
    np.testing.assert_allclose(u_map, 1.0, rtol=1e-6)


def test_read_prefers_low_uncertainty_as_gamma_grows():
    rng = np.random.default_rng(2)
    s = _random_state(rng, h=6, f=8)
    low = np.zeros((6, 6), bool)
    low[::2] = True  # half the rows certain
    s = s.replace(uncertainty=jnp.asarray(np.where(low, 0.1, 0.9), jnp.float32))
    q = jnp.asarray(rng.normal(size=8), jnp.float32)
    gammas = [0.0, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0]
    read_g = jax.jit(jax.vmap(nm.read, in_axes=(None, None, 0)))
    _, u_maps, attn = read_g(s, q, jnp.asarray(gammas))
    mass_low = np.asarray(attn)[:, low].sum(axis=1)
    assert np.all(np.diff(mass_low) > 0), mass_low
    assert np.all(np.diff(np.asarray(u_maps)) < 0), u_maps
    assert mass_low[-1] > 0.9 and mass_low[0] < 0.9


# ------------------------------------------------------ write-uncertainty fixed point


def _walk_scan(mode: str, steps=50, u_local=0.2, seed=3, read_mode="pooled"):
    cfg = Config()
    map_size, f = cfg.resolved_map_size(8), cfg.feature_dim
    rng = np.random.default_rng(seed)
    cells = jnp.asarray(_random_walk(rng, steps, map_size))
    values = jnp.asarray(rng.normal(size=(steps, f)), jnp.float32)  # fake f(z_t)
    queries = jnp.asarray(rng.normal(size=(steps, f)), jnp.float32)  # fake MLP_query(z_t)

    def step(state, inp):
        cell, v, q = inp
        _, u_map, _ = nm.read(state, q, cfg.map_gamma, read_mode)
        u_total = jnp.clip(u_local + u_map, 0.0, 1.0)  # Eq. 15 with U_local = U_enc/10 + U_dyn/10
        u_write = u_total if mode == "total" else jnp.asarray(u_local, jnp.float32)
        return nm.write(state, cell, v, u_write, cfg.map_alpha, cfg.map_beta), (u_map, u_total)

    state, (u_maps, u_totals) = jax.jit(lambda s: jax.lax.scan(step, s, (cells, values, queries)))(
        nm.init(map_size, f)
    )
    visited = np.zeros((map_size, map_size), bool)
    visited[np.asarray(cells)[:, 0], np.asarray(cells)[:, 1]] = True
    return state, visited, np.asarray(u_maps), np.asarray(u_totals)


@pytest.mark.parametrize("read_mode", nm.MAP_READS)
def test_literal_total_write_is_stuck_at_initial_uncertainty(read_mode):
    state, visited, _, u_totals = _walk_scan("total", read_mode=read_mode)
    assert visited.sum() >= 5  # the walk went somewhere
    np.testing.assert_array_equal(np.asarray(state.uncertainty), 1.0)  # U never leaves 1
    np.testing.assert_array_equal(np.asarray(state.features), 0.0)  # (1 - U_total) = 0: nothing written
    np.testing.assert_array_equal(u_totals, 1.0)


def test_local_write_lowers_uncertainty_on_visited_cells():
    state, visited, u_maps, _ = _walk_scan("local", read_mode="pooled")
    u = np.asarray(state.uncertainty)
    assert u[visited].max() < u[~visited].min()
    np.testing.assert_array_equal(u[~visited], 1.0)
    feats = np.abs(np.asarray(state.features)).sum(-1)
    assert np.all(feats[visited] > 0) and np.all(feats[~visited] == 0)
    assert u_maps[0] == pytest.approx(1.0, abs=1e-5)  # the empty map reads U_map = 1
    assert u_maps[-1] < 0.6  # the pooled read sees the visited cells' certainty (0.3 + 0.7 * 0.2 = 0.44)


# ------------------------------------------------------------------------ smoothness


def test_smoothness_loss_matches_numpy_and_is_zero_for_constant_map():
    rng = np.random.default_rng(4)
    s = _random_state(rng, h=5, f=3)
    s = s.replace(features=s.features[:, :4])  # non-square, to pin the axes (H=5, W=4)
    np.testing.assert_allclose(jax.jit(nm.smoothness_loss)(s), _np_smoothness(s.features), rtol=1e-5)
    const = nm.MapState(jnp.full((5, 5, 3), 0.7), jnp.ones((5, 5)), jnp.ones((5, 5), bool))
    assert float(nm.smoothness_loss(const)) == 0.0
    # hand-computed: 2x2x1 map [[0, 1], [0, 0]] -> pairs (0,0)-(0,1)=1, (0,1)-(1,1)=1, others 0; N=4
    tiny = nm.MapState(jnp.array([[[0.0], [1.0]], [[0.0], [0.0]]]), jnp.ones((2, 2)), jnp.ones((2, 2), bool))
    np.testing.assert_allclose(nm.smoothness_loss(tiny), 2.0 / 4.0)


# ------------------------------------------------------------------------- gradients


def test_gradients_reach_query_and_value_feature():
    rng = np.random.default_rng(5)
    s = _random_state(rng, h=7, f=8)
    q = jnp.asarray(rng.normal(size=8), jnp.float32)
    w = jnp.asarray(rng.normal(size=8), jnp.float32)

    g_ctx = jax.grad(lambda q: jnp.dot(nm.read(s, q, 2.0)[0], w))(q)
    g_u = jax.grad(lambda q: nm.read(s, q, 2.0)[1])(q)
    for g in (g_ctx, g_u):
        assert np.all(np.isfinite(g)) and float(jnp.abs(g).max()) > 1e-6

    def write_then_read(v):
        s2 = nm.write(nm.init(7, 8), jnp.array([3, 4]), v, 0.2, 0.5, 0.3)
        ctx, u_map, _ = nm.read(s2, q, 2.0)
        return jnp.dot(ctx, w) + u_map

    g_v = jax.grad(write_then_read)(jnp.asarray(rng.normal(size=8), jnp.float32))
    assert np.all(np.isfinite(g_v)) and float(jnp.abs(g_v).max()) > 1e-6


def test_gradients_reach_projection_and_query_params():
    z = jnp.asarray(np.random.default_rng(6).normal(size=32), jnp.float32)
    proj, qmlp = nm.MapProjection(64), nm.QueryMLP()
    p_params = proj.init(jax.random.key(0), z)
    q_params = qmlp.init(jax.random.key(1), z)
    assert p_params["params"]["dense"]["kernel"].shape == (32, 64)
    assert q_params["params"]["hidden"]["kernel"].shape == (32, 64)
    assert q_params["params"]["out"]["kernel"].shape == (64, 64)
    assert qmlp.apply(q_params, z).shape == (64,)

    def loss(pp, qp):  # two steps of the recursion: write f(z), then read with MLP_query(z)
        s = nm.init(17, 64)
        s = nm.write(s, jnp.array([8, 8]), proj.apply(pp, z), 0.2, 0.5, 0.3)
        s = nm.write(s, jnp.array([8, 9]), proj.apply(pp, -z), 0.4, 0.5, 0.3)
        ctx, u_map, _ = nm.read(s, qmlp.apply(qp, z), 2.0)
        return jnp.sum(ctx**2) + u_map

    gp, gq = jax.jit(jax.grad(loss, argnums=(0, 1)))(p_params, q_params)
    for g in jax.tree_util.tree_leaves((gp, gq)):
        assert np.all(np.isfinite(g)) and float(jnp.abs(g).max()) > 0


# ------------------------------------------------------------------------------ vmap


def test_vmap_over_batch_of_maps_equals_loop():
    rng = np.random.default_rng(7)
    b, h, f = 3, 5, 4
    states = [_random_state(rng, h=h, f=f) for _ in range(b)]
    batch = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *states)
    cells = jnp.array([[0, 0], [2, 3], [4, 4]])
    values = jnp.asarray(rng.normal(size=(b, f)), jnp.float32)
    u_w = jnp.array([0.1, 0.5, 0.9])
    queries = jnp.asarray(rng.normal(size=(b, f)), jnp.float32)

    wb = jax.jit(jax.vmap(nm.write, in_axes=(0, 0, 0, 0, None, None)))(batch, cells, values, u_w, 0.5, 0.3)
    rb = jax.jit(jax.vmap(nm.read, in_axes=(0, 0, None)))(wb, queries, 2.0)
    lb = jax.vmap(nm.smoothness_loss)(wb)
    for k in range(b):
        wk = nm.write(states[k], cells[k], values[k], u_w[k], 0.5, 0.3)
        np.testing.assert_allclose(wb.features[k], wk.features, rtol=1e-6)
        np.testing.assert_allclose(wb.uncertainty[k], wk.uncertainty, rtol=1e-6)
        for got, want in zip(rb, nm.read(wk, queries[k], 2.0), strict=True):
            np.testing.assert_allclose(got[k], want, rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(lb[k], nm.smoothness_loss(wk), rtol=1e-5)


# ------------------------------------------------------------------------ reset_where


def test_reset_where_under_vmap():
    rng = np.random.default_rng(8)
    states = [_random_state(rng, h=5, f=4) for _ in range(3)]
    batch = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *states)
    done = jnp.array([True, False, True])
    out = jax.jit(jax.vmap(lambda s, d: nm.reset_where(s, d, 5, 4)))(batch, done)
    fresh = nm.init(5, 4)
    for k in range(3):
        want = fresh if bool(done[k]) else states[k]
        np.testing.assert_array_equal(out.features[k], want.features)
        np.testing.assert_array_equal(out.uncertainty[k], want.uncertainty)
    single = nm.reset_where(states[1], jnp.bool_(False))
    np.testing.assert_array_equal(single.features, states[1].features)
    with pytest.raises(ValueError, match="map_size"):
        nm.reset_where(states[0], True, 7, 4)
    with pytest.raises(ValueError, match="feature_dim"):
        nm.reset_where(states[0], True, 5, 8)


def _dense_segment(values, u, cells, first, q, gamma, alpha, beta, m, mode="pooled", init=None, post_q=None):
    """Step-by-step reference: reset -> read -> write (v already scaled) -> smoothness -> post read."""
    post_q = q if post_q is None else post_q

    def step(ms, x):
        v, uu, c, f, qq, pq = x
        ms = nm.reset_where(ms, f)
        ctx, um, _ = nm.read(ms, qq, gamma, mode)
        feats = ms.features.at[c[0], c[1]].set(alpha * ms.features[c[0], c[1]] + v)
        unc = ms.uncertainty.at[c[0], c[1]].set(beta * ms.uncertainty[c[0], c[1]] + (1 - beta) * uu)
        ms = nm.MapState(feats, unc, ms.written.at[c[0], c[1]].set(True))
        pctx, pum, _ = nm.read(ms, pq, gamma, mode)
        return ms, (ctx, um, nm.smoothness_loss(ms), pctx, pum)

    ms0 = nm.init(m, values.shape[-1]) if init is None else init
    _, out = jax.lax.scan(step, ms0, (values, u, cells, first, q, post_q))
    return out


def _segment_inputs(t_len=40, f=8, m=7, seed=0, first0=True):
    k = jax.random.split(jax.random.PRNGKey(seed), 6)
    values = jax.random.normal(k[0], (t_len, f))
    u = jax.random.uniform(k[1], (t_len,))
    walk = jax.random.randint(k[2], (t_len, 2), -1, 2)
    cells = jnp.clip(jnp.cumsum(walk, 0) + 3, 0, m - 1)  # revisits and the map border
    first = (jax.random.uniform(k[3], (t_len,)) < 0.1).at[0].set(first0)
    q = jax.random.normal(k[4], (t_len, f)) * 2
    post_q = jax.random.normal(k[5], (t_len, f)) * 2
    return values, u, cells, first, q, post_q


def _init_map(m, f, seed=1, n_written=9):
    """A map carried in from an earlier segment: some written cells with features and U < 1."""
    rng = np.random.default_rng(seed)
    written = np.zeros((m, m), bool)
    written.flat[rng.choice(m * m, n_written, replace=False)] = True
    feats = np.where(written[..., None], rng.normal(size=(m, m, f)), 0.0)
    unc = np.where(written, rng.uniform(0.2, 0.9, size=(m, m)), 1.0)
    return nm.MapState(jnp.asarray(feats, jnp.float32), jnp.asarray(unc, jnp.float32), jnp.asarray(written))


def _read_fields(out):
    return [np.asarray(x) for x in out]


@pytest.mark.parametrize("mode", nm.MAP_READS)
@pytest.mark.parametrize("carried", [False, True])
def test_segment_replay_equals_the_step_by_step_map_and_its_gradients(mode, carried):
    t_len, f, m = 40, 8, 7
    values, u, cells, first, q, post_q = _segment_inputs(t_len, f, m, first0=not carried)
    init = _init_map(m, f) if carried else None
    args = (2.0, 0.5, 0.3, m)
    dense = _dense_segment(values, u, cells, first, q, *args, mode=mode, init=init, post_q=post_q)
    kw = dict(mode=mode, init=init, max_init_cells=12, post_queries=post_q)
    closed = nm.segment_replay(values, u, cells, first, q, *args, **kw)
    assert int(jnp.sum(first)) >= 2  # the segment spans several episodes
    if carried:
        assert not bool(first[0]) and int(jnp.argmax(first)) > 3  # the carried episode lasts a while
        # the carried map matters: a fresh-map replay reads other values before the first reset
        fresh = nm.segment_replay(values, u, cells, first, q, *args, mode=mode, post_queries=post_q)
        assert float(jnp.abs(fresh.u_map[:3] - closed.u_map[:3]).max()) > 1e-3
    for a, b in zip(dense, closed[:5], strict=True):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-4, atol=1e-5)
    # the segment mean of Eq. 23 (the loss's term, from the plan's pair weights) is the per-step mean
    assert float(jnp.abs(dense[2]).max()) > 0
    np.testing.assert_allclose(float(closed.smooth_mean), float(jnp.mean(dense[2])), rtol=1e-5)
    no_steps = nm.segment_replay(values, u, cells, first, q, *args, **kw, per_step_smooth=False)
    assert no_steps.smooth is None and float(no_steps.smooth_mean) == pytest.approx(float(closed.smooth_mean))

    def loss_d(v, qq, pq, smooth_mean=False):
        out = _dense_segment(v, u, cells, first, qq, *args, mode=mode, init=init, post_q=pq)
        return jnp.mean(out[2]) if smooth_mean else sum(o.sum() for o in out)

    def loss_c(v, qq, pq, smooth_mean=False):
        out = nm.segment_replay(v, u, cells, first, qq, *args, **{**kw, "post_queries": pq})
        return out.smooth_mean if smooth_mean else sum(o.sum() for o in out[:5])

    for sm in (False, True):
        gd = jax.grad(loss_d, argnums=(0, 1, 2))(values, q, post_q, sm)
        gc = jax.grad(loss_c, argnums=(0, 1, 2))(values, q, post_q, sm)
        for a, b in zip(gd[: 1 if sm else 3], gc, strict=False):
            assert float(jnp.abs(a).max()) > 0
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-4, atol=1e-4)


# ------------------------------------------------------------- pooled vs literal read


def _hand_read(feats, unc, written, q, gamma, mode):
    """NumPy float64: Eq. 20-22 over cells, unwritten cells pooled into one slot for "pooled"."""
    m = np.asarray(feats, np.float64).reshape(-1, feats.shape[-1])
    u = np.asarray(unc, np.float64).reshape(-1)
    wr = np.asarray(written).reshape(-1)
    logits = (m @ np.asarray(q, np.float64) - gamma * u) / np.sqrt(m.shape[1])
    if mode == "pooled" and (~wr).any():
        logits = np.where(wr, logits, logits - np.log((~wr).sum()))
    a = np.exp(logits - logits.max())
    a /= a.sum()
    return a @ m, float(a @ u), a


def test_pooled_read_by_hand_on_a_small_written_map():
    # 3x3 map, F = 2; two written cells (0, 0) and (1, 2); q = [1, 0]; gamma = 2
    s = nm.init(3, 2)
    s = nm.write(s, jnp.array([0, 0]), jnp.array([2.0, 0.0]), 0.2, 0.5, 0.3)  # M = 0.5*0.8*[2,0] = [0.8, 0]
    s = nm.write(s, jnp.array([1, 2]), jnp.array([0.0, 4.0]), 0.5, 0.5, 0.3)  # M = [0, 1], U = 0.3 + 0.35
    np.testing.assert_allclose(s.features[0, 0], [0.8, 0.0], rtol=1e-6)
    np.testing.assert_allclose(s.uncertainty[0, 0], 0.3 + 0.7 * 0.2, rtol=1e-6)
    q = jnp.array([1.0, 0.0])
    # pooled by hand: logits (0.8 - 2*0.44)/sqrt2, (0 - 2*0.65)/sqrt2, and one unknown slot -2/sqrt2
    l1, l2, lu = (0.8 - 0.88) / np.sqrt(2), -1.3 / np.sqrt(2), -2 / np.sqrt(2)
    e = np.exp([l1, l2, lu])
    a = e / e.sum()
    want_c = a[0] * np.array([0.8, 0.0]) + a[1] * np.array([0.0, 1.0])
    want_u = a[0] * 0.44 + a[1] * 0.65 + a[2] * 1.0
    c, u_map, attn = nm.read(s, q, 2.0, "pooled")
    np.testing.assert_allclose(c, want_c, rtol=1e-5)
    np.testing.assert_allclose(u_map, want_u, rtol=1e-5)
    np.testing.assert_allclose(float(attn.sum()), 1.0, rtol=1e-6)
    np.testing.assert_allclose(float(np.asarray(attn)[~np.asarray(s.written)].sum()), a[2], rtol=1e-5)
    # literal: the 7 unwritten cells each carry the logit lu
    e7 = np.exp([l1, l2] + [lu] * 7)
    a7 = e7 / e7.sum()
    _, u_lit, _ = nm.read(s, q, 2.0, "literal")
    np.testing.assert_allclose(u_lit, a7[0] * 0.44 + a7[1] * 0.65 + a7[2:].sum(), rtol=1e-5)
    for mode in nm.MAP_READS:
        ref = _hand_read(s.features, s.uncertainty, s.written, q, 2.0, mode)
        got = nm.read(s, q, 2.0, mode)
        for g, r in zip(got, ref, strict=True):
            np.testing.assert_allclose(np.asarray(g).reshape(-1), np.asarray(r).reshape(-1), rtol=1e-5)


def test_empty_map_reads_u_map_one_and_no_context_in_both_modes():
    for mode in nm.MAP_READS:
        c, u_map, attn = nm.read(nm.init(17, 64), jnp.ones(64), 2.0, mode)
        assert float(u_map) == pytest.approx(1.0, abs=1e-6)
        assert float(jnp.abs(c).max()) == 0.0
        np.testing.assert_allclose(attn, np.full((17, 17), 1 / 289), rtol=1e-5)


def test_u_map_falls_under_pooled_and_stays_near_one_under_literal():
    """The saturation this read fixes: 15 writes on the 17x17 map (U = 0.3 + 0.7 * 0.12 each)."""
    rng = np.random.default_rng(11)
    q = jnp.asarray(rng.normal(size=64), jnp.float32) * 0.1
    s = nm.init(17, 64)
    u_pooled, u_literal, mass_pooled, mass_literal = [], [], [], []
    for cell in _random_walk(rng, 40, 17):
        for mode, us, ms in (("pooled", u_pooled, mass_pooled), ("literal", u_literal, mass_literal)):
            _, u_map, attn = nm.read(s, q, 2.0, mode)
            us.append(float(u_map))
            ms.append(float(np.asarray(attn)[np.asarray(s.written)].sum()))
        v = jnp.asarray(rng.normal(size=64), jnp.float32)
        s = nm.write(s, jnp.asarray(cell), v, 0.12, 0.5, 0.3)
        if int(s.written.sum()) >= 15:
            break
    assert int(s.written.sum()) == 15 and len(u_pooled) >= 15
    # after the first write the pooled read falls well below 1; the literal one stays near it
    assert u_pooled[0] == pytest.approx(1.0) and u_literal[0] == pytest.approx(1.0)
    assert max(u_pooled[2:]) < 0.8 and u_pooled[-1] < 0.55
    assert min(u_literal) > 0.93
    # attention mass on the visited cells: most of it pooled, a few percent literally
    assert mass_pooled[-1] > 0.75 and mass_literal[-1] < 0.08


def test_read_mode_is_checked():
    with pytest.raises(ValueError, match="allowed: pooled, literal"):
        nm.read(nm.init(5, 4), jnp.ones(4), 2.0, "pool")


@pytest.mark.parametrize("mode", nm.MAP_READS)
def test_slot_map_reads_and_writes_like_the_dense_map(mode):
    """The rollout's ``SlotMap`` (written cells only) against the dense ``MapState``: the same reads
    (context, U_map), the same map (``to_dense``) and mean feature norm after every write, through
    revisits and an episode reset; then a closed-form replay from either gives the same reads."""
    t_len, f, m = 40, 8, 7
    values, u, cells, first, q, _ = _segment_inputs(t_len, f, m)
    gamma, alpha, beta = 2.0, 0.5, 0.3

    def step(maps, x):
        dense, slots = maps
        v, uu, c, fs, qq = x
        dense, slots = nm.reset_where(dense, fs), nm.reset_where(slots, fs)
        rd, rs = nm.read(dense, qq, gamma, mode)[:2], nm.read(slots, qq, gamma, mode)[:2]
        dense = nm.write(dense, c, v, uu, alpha, beta)
        slots = nm.write(slots, c, v, uu, alpha, beta)
        back = nm.to_dense(slots)
        norms = (nm.mean_feature_norm(dense), nm.mean_feature_norm(slots))
        pairs = ((dense.features, back.features), (dense.uncertainty, back.uncertainty))
        return (dense, slots), (rd, rs, *pairs, (dense.written, back.written), norms)

    maps0 = (nm.init(m, f), nm.init_slots(m, f, slots=t_len))
    (_, slots), outs = jax.lax.scan(step, maps0, (values, u, cells, first, q))
    rd, rs, feats, unc, written, norms = outs
    for a, b in [*zip(rd, rs, strict=True), feats, unc, norms]:
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(written[1]), np.asarray(written[0]))
    assert int(slots.used.sum()) == int(nm.to_dense(slots).written.sum()) > 3  # one slot per cell
    # a later segment replayed in closed form from the slot map or from its dense map reads the same
    v2, u2, c2, f2, q2, pq2 = _segment_inputs(t_len, f, m, seed=3, first0=False)
    args = (gamma, alpha, beta, m)
    from_slots = nm.segment_replay(v2, u2, c2, f2, q2, *args, mode=mode, init=slots, post_queries=pq2)
    from_dense = nm.segment_replay(
        v2, u2, c2, f2, q2, *args, mode=mode, init=nm.to_dense(slots), max_init_cells=t_len, post_queries=pq2
    )
    for a, b in zip(from_dense, from_slots, strict=True):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-6)
