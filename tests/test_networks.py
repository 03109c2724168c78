"""Networks (im2col convolutions, shapes, the ensemble) and the uncertainty functions."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import linen as nn
from hypothesis import given, settings
from hypothesis import strategies as st

from shwm_jax import get_preset
from shwm_jax.core import networks, uncertainty

KEY = jax.random.PRNGKey(0)


def _conv_transpose_reference(x, kernel, bias):
    """PyTorch ConvTranspose2d(3, stride 2, padding 1, output_padding 1) via a dilated convolution."""
    y = jax.lax.conv_general_dilated(
        x, kernel[::-1, ::-1], (1, 1), ((1, 2), (1, 2)), lhs_dilation=(2, 2),
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
    )  # fmt: skip
    return y + bias


@pytest.mark.parametrize("n", [2, 4, 7, 8, 13])
def test_conv_im2col_equals_flax_conv_values_and_grads(n):
    x = jax.random.normal(KEY, (3, n, n, 5))
    mine = networks.Conv2dIm2col(16)
    ref = nn.Conv(16, (3, 3), strides=2, padding=1)
    params = jax.jit(mine.init)(KEY, x)
    assert jax.tree.map(jnp.shape, params) == jax.tree.map(jnp.shape, jax.eval_shape(ref.init, KEY, x))
    np.testing.assert_allclose(jax.jit(mine.apply)(params, x), jax.jit(ref.apply)(params, x), atol=2e-6)
    g_mine = jax.jit(jax.grad(lambda p: jnp.sum(jnp.sin(mine.apply(p, x)))))(params)
    g_ref = jax.jit(jax.grad(lambda p: jnp.sum(jnp.sin(ref.apply(p, x)))))(params)
    for a, b in zip(jax.tree.leaves(g_mine), jax.tree.leaves(g_ref), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-4, rtol=1e-5)


@pytest.mark.parametrize("n", [1, 2, 4, 7])
def test_conv_transpose_im2col_equals_dilated_conv(n):
    x = jax.random.normal(KEY, (2, n, n, 6))
    mod = networks.ConvTranspose2dIm2col(5)
    params = jax.jit(mod.init)(KEY, x)
    p = params["params"]
    y = jax.jit(mod.apply)(params, x)
    assert y.shape == (2, 2 * n, 2 * n, 5)
    np.testing.assert_allclose(y, jax.jit(_conv_transpose_reference)(x, p["kernel"], p["bias"]), atol=2e-6)
    # gradient with respect to the input agrees too (the im2col backward is a col2im)
    gx = jax.jit(jax.grad(lambda x: jnp.sum(jnp.sin(mod.apply(params, x)))))(x)
    gr = jax.jit(jax.grad(lambda x: jnp.sum(jnp.sin(_conv_transpose_reference(x, p["kernel"], p["bias"])))))(
        x
    )
    np.testing.assert_allclose(gx, gr, atol=1e-5)


def test_conv_transpose_single_pixel_by_hand():
    # one input pixel i = 0 feeds outputs o = 2i + k - 1: o = 0 <- tap 1, o = 1 <- tap 2 (tap 0 cropped)
    mod = networks.ConvTranspose2dIm2col(1)
    params = mod.init(KEY, jnp.ones((1, 1, 1, 1)))
    y = mod.apply(params, jnp.ones((1, 1, 1, 1)))[0, :, :, 0]
    np.testing.assert_allclose(y, params["params"]["kernel"][1:, 1:, 0, 0], atol=1e-7)


def test_live_taps():
    assert networks.live_taps(2, 3, 2, 1) == (1, 2)  # the encoder's last conv on 8x8 (2x2 map)
    assert networks.live_taps(1, 3, 2, 1) == (1,)
    assert networks.live_taps(4, 3, 2, 1) == (0, 1, 2)


@pytest.mark.parametrize("obs_shape", [(8, 8, 3), (13, 13, 4)])
def test_module_shapes(obs_shape):
    lead = (2, 3)
    enc, dec = networks.Encoder(16, 16), networks.Decoder(obs_shape)
    ens, rew = networks.TransitionEnsemble(5, 32), networks.RewardHead()

    @jax.jit
    def run(obs):
        pe = enc.init(KEY, obs)
        d, mu, logvar = enc.apply(pe, obs, -10.0, 5.0)
        z = jnp.concatenate([d, mu], -1)
        o_hat = dec.apply(dec.init(KEY, z), z)
        a = jax.nn.one_hot(jnp.zeros(lead, jnp.int32), 4)
        pt = ens.init(KEY, z, a)
        zm, am = jnp.broadcast_to(z, (5,) + z.shape), jnp.broadcast_to(a, (5,) + a.shape)
        r = rew.apply(rew.init(KEY, z), z)
        return pe, (d, mu, logvar), o_hat, ens.apply(pt, z, a), ens.apply(pt, zm, am, per_member=True), r

    # shapes only (no compilation); the values are checked in the tests below and in test_world_model
    pe, (d, mu, logvar), o_hat, pred, per, r = jax.eval_shape(
        run, jax.ShapeDtypeStruct(lead + obs_shape, jnp.float32)
    )
    assert d.shape == mu.shape == logvar.shape == lead + (16,)
    assert o_hat.shape == lead + obs_shape and o_hat.dtype == jnp.float32
    assert pred.shape == lead + (5, 32)
    assert per.shape == (5,) + lead + (32,)
    assert r.shape == lead
    # the encoder's parameters do not depend on the leading axes; its flatten does on N
    assert pe["params"]["d"]["kernel"].shape[0] == 128 * networks.encoder_spatial(obs_shape[0]) ** 2


def test_logvar_is_clipped():
    enc = networks.Encoder(16, 16)
    obs = 100.0 * jax.random.normal(KEY, (64, 8, 8, 3))
    _, _, logvar = jax.jit(lambda o: enc.apply(enc.init(KEY, o), o, -1.0, 0.5))(obs)
    assert float(logvar.min()) >= -1.0 and float(logvar.max()) <= 0.5
    assert float(logvar.min()) == -1.0 and float(logvar.max()) == 0.5  # large inputs hit both bounds


def test_ensemble_members_have_different_parameters_and_predictions():
    ens = networks.TransitionEnsemble(5, 32)
    z = jax.random.normal(KEY, (7, 32))
    a = jax.nn.one_hot(jnp.arange(7) % 4, 4)
    params = jax.jit(ens.init)(KEY, z, a)
    for leaf in jax.tree.leaves(params):
        assert leaf.shape[0] == 5
    for kernel in [params["params"]["members"][k]["kernel"] for k in ("fc0", "fc1", "out")]:
        for i in range(5):
            for j in range(i + 1, 5):
                assert not np.allclose(kernel[i], kernel[j])
    pred = jax.jit(ens.apply)(params, z, a)
    # per-member mode on identical inputs == broadcast mode
    zm, am = jnp.broadcast_to(z, (5,) + z.shape), jnp.broadcast_to(a, (5,) + a.shape)
    per = jax.jit(lambda p, z, a: ens.apply(p, z, a, per_member=True))(params, zm, am)
    np.testing.assert_allclose(jnp.moveaxis(per, 0, -2), pred, atol=1e-6)
    spread = jnp.std(pred, axis=-2)
    assert float(spread.min()) > 1e-4
    assert float(jnp.min(uncertainty.u_dyn(pred))) > 0


def test_u_dyn_is_exactly_zero_for_one_member_and_for_identical_members():
    z = jax.random.normal(KEY, (9, 32))
    a = jax.nn.one_hot(jnp.arange(9) % 4, 4)
    one = networks.TransitionEnsemble(1, 32)
    pred1 = jax.jit(lambda z, a: one.apply(one.init(KEY, z, a), z, a))(z, a)
    assert pred1.shape == (9, 1, 32)
    assert np.all(np.asarray(uncertainty.u_dyn(pred1)) == 0.0)
    ens = networks.TransitionEnsemble(5, 32)
    params = jax.jit(ens.init)(KEY, z, a)
    same = jax.tree.map(lambda x: jnp.broadcast_to(x[:1], x.shape), params)
    apply = jax.jit(ens.apply)
    assert np.all(np.asarray(jax.jit(uncertainty.u_dyn)(apply(same, z, a))) == 0.0)
    assert float(jnp.min(uncertainty.u_dyn(apply(params, z, a)))) > 0


@settings(max_examples=25, deadline=None)
@given(
    mu=st.lists(st.floats(-5, 5, width=32), min_size=16, max_size=16),
    logvar=st.lists(st.floats(-10, 5, width=32), min_size=16, max_size=16),
)
def test_kl_matches_closed_form(mu, logvar):
    mu, logvar = np.asarray(mu, np.float32), np.asarray(logvar, np.float32)
    closed = 0.5 * np.sum(mu.astype(np.float64) ** 2 + np.exp(logvar.astype(np.float64)) - 1.0 - logvar)
    got = float(networks.kl_standard_normal(jnp.asarray(mu), jnp.asarray(logvar)))
    np.testing.assert_allclose(got, closed, rtol=1e-4, atol=1e-4)


def test_kl_is_zero_at_the_prior():
    assert float(networks.kl_standard_normal(jnp.zeros(16), jnp.zeros(16))) == pytest.approx(0.0, abs=1e-7)


def test_reparameterization_gradient():
    mu = jnp.linspace(-1.0, 1.0, 16)
    logvar = jnp.linspace(-2.0, 1.0, 16)
    s = networks.sample_stochastic(KEY, mu, logvar)
    eps = (s - mu) / jnp.exp(0.5 * logvar)
    assert float(jnp.std(eps)) > 0.1  # a genuine sample, not the mean
    # d s_i / d mu_i = 1 and d s_i / d logvar_i = 0.5 * sigma_i * eps_i (s = mu + sigma * eps)
    g_mu = jax.grad(lambda m: jnp.sum(networks.sample_stochastic(KEY, m, logvar)))(mu)
    g_lv = jax.grad(lambda lv: jnp.sum(networks.sample_stochastic(KEY, mu, lv)))(logvar)
    np.testing.assert_allclose(g_mu, jnp.ones(16), atol=1e-6)
    np.testing.assert_allclose(g_lv, 0.5 * jnp.exp(0.5 * logvar) * eps, rtol=1e-5, atol=1e-6)


def test_uncertainty_functions():
    cfg = get_preset("smoke")
    logvar = jnp.log(jnp.array([[0.5] * 8 + [1.5] * 8]))
    np.testing.assert_allclose(uncertainty.u_enc(logvar), [1.0], rtol=1e-6)
    z = jax.random.normal(KEY, (4, 5, 32))
    zbar = uncertainty.ensemble_mean(z)
    np.testing.assert_allclose(zbar, z.mean(axis=1), rtol=1e-6)
    naive = jnp.mean(jnp.sum((z - zbar[:, None]) ** 2, axis=-1), axis=-1)  # Eq. 14 as written
    np.testing.assert_allclose(uncertainty.u_dyn(z), naive, rtol=1e-5)
    np.testing.assert_allclose(uncertainty.u_dyn(jnp.moveaxis(z, 1, 0), axis=0), naive, rtol=1e-5)
    u_e, u_d = jnp.array([1.0, 5.0, 20.0]), jnp.array([2.0, 4.0, 0.0])
    np.testing.assert_allclose(uncertainty.u_local(u_e, u_d, cfg), [0.3, 0.9, 1.0], rtol=1e-6)
    np.testing.assert_allclose(
        uncertainty.u_total(u_e, u_d, jnp.array([0.5, 0.5, 0.0]), cfg), [0.8, 1.0, 1.0]
    )
    eps = uncertainty.exploration_epsilon(jnp.array([0.0, 1.0, 0.5]), 10, cfg)
    e10 = 0.3 * 0.995**10
    np.testing.assert_allclose(eps, [0.01, e10, 0.01 + 0.5 * (e10 - 0.01)], rtol=1e-5)
