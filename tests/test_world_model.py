"""World model: losses, pre-training (jit/vmap/determinism), metrics, variants, Config.validate."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shwm_jax import Config, get_preset
from shwm_jax.core import data, pretrain, uncertainty
from shwm_jax.core import world_model as wm

CFG = get_preset("smoke")  # 20 episodes (14 train), 2 epochs at batch 32
KEY = jax.random.PRNGKey(0)


def _seed_run(key, config):
    """The lead's pattern: collect and pre-train from one key."""
    k_c, k_p = jax.random.split(key)
    ds = data.collect(k_c, config)
    params, hist = pretrain.pretrain(k_p, ds, config)
    return params, hist


@pytest.fixture(scope="module")
def pretrain_jit():
    return jax.jit(pretrain.pretrain)  # one compilation shared by every test below


@pytest.fixture(scope="module")
def runs(pretrain_jit):
    """Two seeds run one by one (same computation as ``_seed_run``): [(params, hist, ds, k_p)], keys."""
    keys = jax.random.split(jax.random.PRNGKey(7), 2)
    out = []
    for k in keys:
        k_c, k_p = jax.random.split(k)
        ds = data.collect(k_c, CFG)
        params, hist = jax.block_until_ready(pretrain_jit(k_p, ds, CFG))
        out.append((params, hist, ds, k_p))
    return out, keys


@pytest.fixture(scope="module")
def dataset(runs):
    return runs[0][0][2]


@pytest.fixture(scope="module")
def params0(runs):
    return runs[0][0][0]  # trained parameters of seed 0


@pytest.fixture(scope="module")
def batch(dataset):
    """The first 32 valid training transitions."""
    flat = pretrain.training_transitions(dataset, CFG)
    idx = jnp.asarray(np.flatnonzero(np.asarray(flat["mask"]))[:32])
    b = {k: v[idx] for k, v in flat.items()}
    b["mask"] = b["mask"].astype(jnp.float32)
    return b


def _member_batch(params, b, key):
    d, mu, logvar = wm.encoder_outputs(params, b["obs"], CFG)
    d1, mu1, _ = wm.encoder_outputs(params, b["next_obs"], CFG)
    z = wm.make_latent(d, mu, logvar, CFG, key).z
    m = CFG.ensemble_size
    rep = lambda x: jnp.stack([jnp.roll(x, i, axis=0) for i in range(m)])  # a different order per member
    return {"z": rep(z), "action": rep(b["action"]), "target": rep(jnp.concatenate([d1, mu1], -1)),
            "mask": rep(b["mask"])}  # fmt: skip


# ---------------------------------------------------------------------------------- shapes
@pytest.mark.parametrize(
    "env_id,obs_shape", [("GridNav-Paper-8x8", (8, 8, 3)), ("GridNav-Rooms-13x13", (13, 13, 4))]
)
def test_world_model_shapes(env_id, obs_shape):
    cfg = get_preset("smoke", env_id=env_id)

    def run(key, obs, action, reward):
        params = wm.init_world_model(key, cfg, obs_shape)
        lat = wm.encode(params, obs, cfg, key)
        members = wm.predict_next(params, lat.z, action, cfg)
        batch = {
            "obs": obs,
            "next_obs": obs,
            "action": action,
            "reward": reward,
            "mask": jnp.ones_like(reward),
        }
        loss, aux = wm.wm_loss(params, batch, key, cfg)
        return lat, members, wm.predict_reward(params, lat.z), wm.decode(params, lat.z, obs_shape), loss, aux

    spec = lambda shape, dt=jnp.float32: jax.ShapeDtypeStruct(shape, dt)
    args = (KEY, spec((6,) + obs_shape), spec((6,), jnp.int32), spec((6,)))
    lat, members, r, o_hat, loss, aux = jax.eval_shape(run, *args)
    assert lat.d.shape == lat.mu.shape == lat.logvar.shape == lat.s.shape == (6, 16)
    assert lat.z.shape == (6, 32)
    assert members.shape == (6, 5, 32)
    assert r.shape == (6,)
    assert o_hat.shape == (6,) + obs_shape
    assert loss.shape == () and aux["dyn_members"].shape == (5,)


def test_decode_default_shape_is_right_for_8x8(params0):
    z = jax.random.normal(KEY, (3, 32))
    assert wm.decoder_shape(params0) == (8, 8, 3)
    out = jax.jit(wm.decode)(params0, z)
    assert out.shape == (3, 8, 8, 3) and bool(jnp.all((out > 0) & (out < 1)))


# ------------------------------------------------------------------------------- the loss
def test_one_step_lowers_the_loss_on_a_fixed_batch(params0, batch):
    k_mb, k_loss = jax.random.split(jax.random.PRNGKey(3))
    mb = _member_batch(params0, batch, k_mb)
    opt_state = wm.optimizer(CFG).init(params0)

    @jax.jit
    def run(params, opt_state):
        loss0, aux0 = wm.wm_loss(params, batch, k_loss, CFG, mb)
        p1, _, _, _ = wm.train_step(params, opt_state, batch, mb, k_loss, CFG)
        loss1, aux1 = wm.wm_loss(p1, batch, k_loss, CFG, mb)
        return loss0, loss1, aux0, aux1

    loss0, loss1, aux0, aux1 = run(params0, opt_state)
    assert float(loss1) < float(loss0)
    for k in ("recon", "dyn", "reward"):
        assert float(aux1[k]) < float(aux0[k]), k
    assert np.all(np.asarray(aux1["dyn_members"]) < np.asarray(aux0["dyn_members"]))  # every member learns


def test_jit_equals_no_jit(params0, batch):
    mb = _member_batch(params0, batch, KEY)
    f = lambda p: wm.wm_loss(p, batch, KEY, CFG, mb)
    eager_loss, eager_aux = f(params0)
    jit_loss, jit_aux = jax.jit(f)(params0)
    np.testing.assert_allclose(eager_loss, jit_loss, rtol=1e-5)
    for k in eager_aux:
        np.testing.assert_allclose(eager_aux[k], jit_aux[k], rtol=1e-5, atol=1e-7)
    lat_e = wm.encode(params0, batch["obs"], CFG, KEY)
    lat_j = jax.jit(lambda p, o, k: wm.encode(p, o, CFG, k))(params0, batch["obs"], KEY)
    np.testing.assert_allclose(lat_e.z, lat_j.z, rtol=1e-5, atol=1e-6)


def test_padding_contributes_nothing(params0, batch):
    mb = _member_batch(params0, batch, KEY)
    mask = jnp.arange(32) < 20
    b1 = dict(batch, mask=mask.astype(jnp.float32))
    garbage = {  # padded rows replaced by junk
        "obs": jnp.where(mask[:, None, None, None], batch["obs"], 7.0),
        "next_obs": jnp.where(mask[:, None, None, None], batch["next_obs"], -3.0),
        "reward": jnp.where(mask, batch["reward"], 1e3),
        "action": jnp.where(mask, batch["action"], 2),
    }
    b2 = dict(b1, **garbage)
    mb1 = dict(mb, mask=jnp.broadcast_to(mask.astype(jnp.float32), (5, 32)))
    mb2 = dict(mb1, target=jnp.where(mask[None, :, None], mb["target"], 50.0))
    g = jax.jit(jax.value_and_grad(lambda p, b, m: wm.wm_loss(p, b, KEY, CFG, m)[0]))
    (l1, g1), (l2, g2) = g(params0, b1, mb1), g(params0, b2, mb2)
    np.testing.assert_allclose(l1, l2, rtol=1e-6)
    for a, b in zip(jax.tree.leaves(g1), jax.tree.leaves(g2), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-8)


def test_gradient_routing(params0, batch):
    """Recon trains the trunk; the KL reaches only the mu/logvar heads; the ensemble only via dyn."""
    mb = _member_batch(params0, batch, KEY)

    @jax.jit
    def grads(p, cfg):
        return {name: jax.grad(lambda p, n=name: wm.wm_loss(p, batch, KEY, cfg, mb)[1][n])(p)
                for name in ("kl", "dyn", "recon", "reward")}  # fmt: skip

    g = grads(params0, CFG.replace(reward_encoder_grad=1.0))
    norm = lambda t: float(sum(jnp.sum(jnp.square(x)) for x in jax.tree.leaves(t)))
    assert norm(g["kl"]["encoder"]["conv0"]) == 0.0 and norm(g["kl"]["encoder"]["mu"]) > 0
    assert norm(g["dyn"]["encoder"]) == 0.0 and norm(g["dyn"]["ensemble"]) > 0
    assert norm(g["recon"]["encoder"]["conv0"]) > 0 and norm(g["recon"]["ensemble"]) == 0.0
    # the reward's gradient reaches the encoder scaled by config.reward_encoder_grad (traced)
    g2 = grads(params0, CFG.replace(reward_encoder_grad=0.25))
    assert grads._cache_size() == 1
    r1, r2 = g["reward"], g2["reward"]
    np.testing.assert_allclose(
        r2["encoder"]["d"]["kernel"], 0.25 * r1["encoder"]["d"]["kernel"], rtol=1e-4, atol=1e-9
    )
    np.testing.assert_allclose(r2["reward"]["out"]["kernel"], r1["reward"]["out"]["kernel"], rtol=1e-6)
    assert norm(g2["reward"]["encoder"]) > 0


def test_encoder_reparameterization_gradient(params0, batch):
    """d s / d logvar != 0 through the encoder: the sample's noise depends on the logvar head."""
    obs = batch["obs"]

    def s_sum(p, key):
        return jnp.sum(wm.encode(p, obs, CFG, key).s)

    g = jax.jit(jax.grad(s_sum))(params0, KEY)
    assert float(jnp.sum(jnp.abs(g["encoder"]["logvar"]["kernel"]))) > 0
    assert float(jnp.sum(jnp.abs(g["encoder"]["mu"]["kernel"]))) > 0
    g_mean = jax.jit(jax.grad(lambda p: jnp.sum(wm.encode(p, obs, CFG).s)))(params0)
    assert float(jnp.sum(jnp.abs(g_mean["encoder"]["logvar"]["kernel"]))) == 0.0  # s = mu without a key


def test_free_bits_term_by_hand():
    """sum_j max(lambda, masked batch mean of KL_j); dims below lambda get no gradient."""
    mu = jnp.array([[0.1, 1.0, 0.0], [0.3, -2.0, 0.0], [9.0, 9.0, 9.0]])
    logvar = jnp.array([[0.0, -1.0, -3.0], [0.2, 0.0, -2.0], [5.0, 5.0, 5.0]])
    mask = jnp.array([1.0, 1.0, 0.0])  # the third row is padding
    per = 0.5 * (mu**2 + jnp.exp(logvar) - 1.0 - logvar)
    kl_dim = np.asarray((per[0] + per[1]) / 2)  # ~ [0.035, 1.43, 0.76]
    for lam in (0.0, 0.5, 1.0, 2.0):
        got = wm.kl_free_bits_term(mu, logvar, mask, lam)
        np.testing.assert_allclose(got, np.maximum(kl_dim, lam).sum(), rtol=1e-5)
    closed = jax.vmap(lambda m, v: 0.5 * jnp.sum(m**2 + jnp.exp(v) - 1 - v))(mu[:2], logvar[:2])
    np.testing.assert_allclose(wm.kl_free_bits_term(mu, logvar, mask, 0.0), jnp.mean(closed), rtol=1e-5)
    g_mu, g_lv = jax.grad(wm.kl_free_bits_term, argnums=(0, 1))(mu, logvar, mask, 1.0)
    below = kl_dim < 1.0  # dims 0 and 2
    assert np.all(np.asarray(g_mu)[:, below] == 0.0) and np.all(np.asarray(g_lv)[:, below] == 0.0)
    assert np.all(np.asarray(g_mu)[:2, ~below] != 0.0)
    assert np.all(np.asarray(g_mu)[2] == 0.0) and np.all(np.asarray(g_lv)[2] == 0.0)  # padding
    assert float(wm.kl_free_bits_term(mu, logvar, jnp.zeros(3), 1.0)) == 0.0  # nothing valid


def test_free_bits_in_the_loss(params0, batch):
    """kl_free_bits = 0 is the plain KL; above every dim's KL the KL term has no gradient (traced)."""

    @jax.jit
    def run(p, cfg):
        (total, aux), g = jax.value_and_grad(lambda p: wm.wm_loss(p, batch, KEY, cfg), has_aux=True)(p)
        g_kl = jax.grad(lambda p: wm.wm_loss(p, batch, KEY, cfg)[1]["kl_loss"])(p)
        return total, aux, g_kl

    total0, aux0, g0 = run(params0, CFG.replace(kl_free_bits=0.0))
    np.testing.assert_allclose(aux0["kl_loss"], aux0["kl"], rtol=1e-5)
    np.testing.assert_allclose(
        total0, aux0["recon"] + CFG.kl_weight * aux0["kl"] + aux0["dyn"] + aux0["reward"], rtol=1e-6
    )
    assert float(jnp.sum(jnp.abs(g0["encoder"]["logvar"]["kernel"]))) > 0
    lam = 1e3
    total1, aux1, g1 = run(params0, CFG.replace(kl_free_bits=lam))
    assert run._cache_size() == 1
    np.testing.assert_allclose(aux1["kl"], aux0["kl"], rtol=1e-6)  # the reported KL is Eq. 30's
    np.testing.assert_allclose(aux1["kl_loss"], CFG.sto_dim * lam, rtol=1e-6)
    assert all(float(jnp.max(jnp.abs(x))) == 0.0 for x in jax.tree.leaves(g1))
    # phases 1-2 read it, so pre-trainings are shared only between equal values
    from shwm_jax.core import algorithm

    assert "kl_free_bits" in algorithm.PRETRAIN_FIELDS
    assert algorithm.pretrain_signature(CFG) != algorithm.pretrain_signature(CFG.replace(kl_free_bits=0.0))


# ----------------------------------------------------------------- joint training (phase 3)
def _masked_rows(b, mask, value):
    """``b`` with the rows where ``mask`` is False replaced by ``value``."""
    out = {}
    for k, x in b.items():
        if k == "mask":
            continue
        m = mask.reshape(mask.shape + (1,) * (x.ndim - 1))
        out[k] = jnp.where(m, x, jnp.asarray(value).astype(x.dtype))
    return dict(out, mask=mask.astype(jnp.float32))


@pytest.fixture(scope="module")
def joint_update_jit():
    return jax.jit(wm.joint_update)


def test_joint_update_trains_every_subtree_and_lowers_the_loss(params0, batch, joint_update_jit):
    opt = wm.joint_init(params0, CFG)
    p1, o1, met = joint_update_jit(params0, opt, batch, KEY, CFG)
    for k in wm.JOINT_METRICS + ("wm_valid",):
        assert met[k].shape == () and math.isfinite(float(met[k])), k
    assert float(met["wm_valid"]) == 32.0
    loss0, aux0 = wm.wm_loss(
        params0, batch, KEY, CFG
    )  # the metrics are wm_loss on the batch, before the step
    np.testing.assert_allclose(met["wm_loss"], loss0, rtol=1e-5)
    for k in ("recon", "kl", "dyn", "reward"):
        np.testing.assert_allclose(met[f"wm_{k}"], aux0[k], rtol=1e-5, atol=1e-8)
    for sub in ("encoder", "decoder", "ensemble", "reward"):  # every leaf the loss reaches moves
        flat0 = jax.tree_util.tree_leaves_with_path(params0[sub])
        for (path, a), b in zip(flat0, jax.tree.leaves(p1[sub]), strict=True):
            assert not np.array_equal(np.asarray(a), np.asarray(b)), (sub, jax.tree_util.keystr(path))
    ensemble_kernel = np.asarray(
        p1["ensemble"]["members"]["fc1"]["kernel"] - params0["ensemble"]["members"]["fc1"]["kernel"]
    )
    assert all(np.any(ensemble_kernel[m] != 0) for m in range(CFG.ensemble_size))  # every member
    p, o = p1, o1
    for i in range(1, 6):
        p, o, _ = joint_update_jit(p, o, batch, jax.random.fold_in(KEY, i), CFG)
    loss_k, aux_k = wm.wm_loss(p, batch, KEY, CFG)
    assert float(loss_k) < float(loss0)
    for k in ("recon", "dyn", "reward"):
        assert float(aux_k[k]) < float(aux0[k]), k
    # numeric config leaves are traced: another learning rate does not recompile
    joint_update_jit(params0, opt, batch, KEY, CFG.replace(wm_lr=1e-3, kl_free_bits=0.1))
    assert joint_update_jit._cache_size() == 1


def test_joint_update_masked_rows_have_no_effect(params0, batch, joint_update_jit):
    opt = wm.joint_init(params0, CFG)
    mask = jnp.arange(32) % 3 != 1  # rows 1, 4, 7, ... are masked out
    zeros = _masked_rows(batch, mask, 0)
    junk = _masked_rows(batch, mask, 7)
    junk["next_obs"] = jnp.where(mask[:, None, None, None], batch["next_obs"], jnp.nan)
    junk["reward"] = jnp.where(mask, batch["reward"], jnp.inf)
    junk["action"] = jnp.where(mask, batch["action"], 12345)
    junk["mask"] = mask  # bool is accepted
    r_zero = joint_update_jit(params0, opt, zeros, KEY, CFG)
    r_junk = joint_update_jit(params0, opt, junk, KEY, CFG)
    for a, b in zip(jax.tree.leaves(r_zero), jax.tree.leaves(r_junk), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert float(r_junk[2]["wm_valid"]) == float(jnp.sum(mask))
    # the same loss as on the valid rows alone (the noise differs per row, so compare to wm_loss)
    loss, _ = wm.wm_loss(params0, zeros, KEY, CFG)
    np.testing.assert_allclose(r_junk[2]["wm_loss"], loss, rtol=1e-5)
    # no valid transition: nothing moves (not even by Adam's momentum)
    p1, o1, _ = joint_update_jit(params0, opt, batch, KEY, CFG)
    none = dict(batch, mask=jnp.zeros(32, jnp.float32))
    p2, o2, met = joint_update_jit(p1, o1, none, KEY, CFG)
    for a, b in zip(jax.tree.leaves((p1, o1)), jax.tree.leaves((p2, o2)), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert float(met["wm_valid"]) == 0.0 and float(met["wm_loss"]) == 0.0


def test_joint_update_vmaps_over_seeds(runs, batch):
    (p_a, _, _, _), (p_b, _, _, _) = runs[0]
    stack = lambda *xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)
    keys = jax.random.split(KEY, 2)
    b2 = dict(batch, reward=batch["reward"][::-1])  # a different batch for the second seed
    opts = [wm.joint_init(p, CFG) for p in (p_a, p_b)]
    vm = jax.jit(jax.vmap(wm.joint_update, in_axes=(0, 0, 0, 0, None)))
    pv, ov, mv = vm(stack(p_a, p_b), stack(*opts), stack(batch, b2), keys, CFG)
    for i, (p, o, b) in enumerate(((p_a, opts[0], batch), (p_b, opts[1], b2))):
        ps, os_, ms = jax.jit(wm.joint_update)(p, o, b, keys[i], CFG)
        for a, c in zip(jax.tree.leaves((pv, ov, mv)), jax.tree.leaves((ps, os_, ms)), strict=True):
            np.testing.assert_allclose(np.asarray(a[i]), np.asarray(c), rtol=1e-4, atol=1e-6)


# ---------------------------------------------------------------------------- pre-training
def test_history_and_epochs(runs):
    params, hist, ds, _ = runs[0][0]
    for k in pretrain.HISTORY_KEYS:
        assert k in hist, k
        assert hist[k].shape[0] == CFG.wm_epochs
        assert bool(jnp.all(jnp.isfinite(hist[k])))
    assert hist["member_seen"].shape == (CFG.wm_epochs, CFG.ensemble_size)
    # every valid training transition once per epoch, for the world-model batch and each member
    n_valid = int(jnp.sum(data.split_episodes(ds, "train", CFG).mask))
    np.testing.assert_array_equal(np.asarray(hist["seen"]), n_valid)
    np.testing.assert_array_equal(np.asarray(hist["member_seen"]), n_valid)
    np.testing.assert_array_equal(np.asarray(hist["steps"]), math.ceil(n_valid / CFG.wm_batch_size))
    assert float(hist["train_loss"][-1]) < float(hist["train_loss"][0])
    assert float(hist["recon"][-1]) < float(hist["recon"][0])


def test_same_key_gives_bitwise_identical_history(runs, pretrain_jit):
    _, h0, ds0, k_p0 = runs[0][0]
    _, h0b = pretrain_jit(k_p0, ds0, CFG)
    for k in h0:
        np.testing.assert_array_equal(np.asarray(h0[k]), np.asarray(h0b[k]), err_msg=k)
    h1 = runs[0][1][1]
    assert not np.array_equal(np.asarray(h0["train_loss"]), np.asarray(h1["train_loss"]))


def test_vmap_over_seeds_equals_seed_by_seed(runs, pretrain_jit):
    """Parameters at kl_free_bits = 0; histories at the default too.

    The free-bits hinge max(lambda, KL_j) is not smooth: a dim whose batch KL equals lambda to float
    rounding can take the KL gradient in one program and not in the other (seen at 0.5: 3 weights
    off by 5e-4 in one of two seeds, all others within 1e-7), so the tight parameter check runs on
    the smooth loss, where the batched program matches to float rounding."""
    per_seed, keys = runs
    vm = jax.jit(jax.vmap(_seed_run, in_axes=(0, None)))
    cfg0 = CFG.replace(kl_free_bits=0.0)
    params_v, hist_v = vm(keys, cfg0)
    _, hist_d = vm(keys, CFG)
    for i, (_, h_d, ds, k_p) in enumerate(per_seed):
        p, h = pretrain_jit(k_p, ds, cfg0)
        for k in h:
            np.testing.assert_allclose(np.asarray(hist_v[k][i]), np.asarray(h[k]), rtol=2e-3, atol=1e-5,
                                       err_msg=k)  # fmt: skip
            np.testing.assert_allclose(np.asarray(hist_d[k][i]), np.asarray(h_d[k]), rtol=2e-3, atol=1e-5,
                                       err_msg=k)  # fmt: skip
        for a, b in zip(jax.tree.leaves(jax.tree.map(lambda x, i=i: x[i], params_v)), jax.tree.leaves(p),
                        strict=True):  # fmt: skip
            np.testing.assert_allclose(a, b, rtol=2e-3, atol=2e-5)


def test_numeric_sweep_does_not_recompile(runs, pretrain_jit):
    _, h1, ds0, k_p0 = runs[0][0]
    cfg2 = CFG.replace(wm_lr=1e-3, kl_weight=0.05, reward_encoder_grad=0.5, logvar_min=-8.0, kl_free_bits=0.1)
    _, h2 = pretrain_jit(k_p0, ds0, cfg2)
    assert pretrain_jit._cache_size() == 1
    assert not np.allclose(np.asarray(h1["train_loss"]), np.asarray(h2["train_loss"]))


# -------------------------------------------------------------------------------- metrics
def test_metrics(runs):
    params, _, ds, _ = runs[0][0]
    m = jax.jit(pretrain.world_model_metrics, static_argnums=3)(params, ds, CFG, "test")
    for k in ("latent_mse", "reward_mse", "recon_mse", "u_enc", "u_dyn", "target_latent_var", "reward_var"):
        assert m[k].shape == () and math.isfinite(float(m[k])), k
    assert float(m["u_dyn"]) > 0 and float(m["u_enc"]) > 0
    np.testing.assert_allclose(m["latent_sse"], 32 * m["latent_mse"], rtol=1e-5)
    # recon_mse and latent_mse by hand (Eq. 35 / Eq. 33 per element) on the test split
    te = data.split_episodes(ds, "test", CFG)
    mask = np.asarray(te.mask)
    lat = wm.encode(params, te.obs, CFG)
    err = jnp.mean(jnp.square(wm.decode(params, lat.mean) - te.obs), axis=(-3, -2, -1))
    np.testing.assert_allclose(m["recon_mse"], np.asarray(err)[mask].mean(), rtol=1e-4)
    zbar = uncertainty.ensemble_mean(wm.predict_next(params, lat.mean, te.action, CFG))
    target = wm.encode(params, te.next_obs, CFG).mean
    np.testing.assert_allclose(m["latent_mse"], np.asarray(jnp.mean((zbar - target) ** 2, -1))[mask].mean(),
                               rtol=1e-4)  # fmt: skip
    np.testing.assert_allclose(m["reward_var"], np.asarray(te.reward)[mask].var(), rtol=1e-4)
    assert int(m["n"]) == int(mask.sum())


# ------------------------------------------------------------------------------- variants
def test_deterministic_latent(params0, batch, dataset):
    cfg = CFG.for_variant("deterministic-latent")

    @jax.jit
    def run(p, obs, key):
        lat = wm.encode(p, obs, cfg, key)
        lat_s = wm.encode(p, obs, CFG, key)
        _, aux = wm.wm_loss(p, batch, key, cfg)
        _, aux_sto = wm.wm_loss(p, batch, key, CFG)  # also the member_batch=None path
        return lat, lat_s, wm.latent_u_enc(lat, cfg), wm.latent_u_enc(lat_s, CFG), aux, aux_sto

    lat, lat_s, u_det, u_sto, aux, aux_sto = run(params0, batch["obs"], KEY)
    np.testing.assert_array_equal(lat.s, lat.mu)
    assert np.all(np.asarray(u_det) == 0.0)
    assert float(aux["kl"]) == 0.0
    # the stochastic default samples: s != mu and U_enc > 0
    assert not np.allclose(lat_s.s, lat_s.mu) and float(jnp.min(u_sto)) > 0
    m = jax.jit(pretrain.world_model_metrics, static_argnums=3)(params0, dataset, cfg, "test")
    assert float(m["u_enc"]) == 0.0 and float(m["kl"]) == 0.0
    # the KL term of the stochastic loss against the closed form (Eq. 30)
    _, mu, logvar = wm.encoder_outputs(params0, batch["next_obs"], CFG)
    closed = 0.5 * jnp.sum(mu**2 + jnp.exp(logvar) - 1.0 - logvar, axis=-1)
    np.testing.assert_allclose(aux_sto["kl"], jnp.mean(closed), rtol=1e-4)
    assert float(aux_sto["dyn"]) > 0


def test_no_ensemble_pretrains_with_u_dyn_exactly_zero(dataset):
    cfg = CFG.for_variant("no-ensemble").replace(wm_epochs=1)
    assert cfg.ensemble_size == 1 and pretrain.block_size(cfg) == 1
    params, hist = jax.jit(pretrain.pretrain)(KEY, dataset, cfg)
    assert jax.tree.leaves(params["ensemble"])[0].shape[0] == 1
    assert np.all(np.asarray(hist["u_dyn"]) == 0.0)
    z = jax.random.normal(KEY, (4, 32))
    members = wm.predict_next(params, z, jnp.arange(4), cfg)
    assert members.shape == (4, 1, 32)
    assert np.all(np.asarray(uncertainty.u_dyn(members)) == 0.0)
    n_valid = int(jnp.sum(data.split_episodes(dataset, "train", cfg).mask))
    assert float(hist["member_seen"][0, 0]) == n_valid


def test_trained_members_differ(params0):
    z = jax.random.normal(KEY, (16, 32))
    members = jax.jit(lambda p, z: wm.predict_next(p, z, jnp.arange(16) % 4, CFG))(params0, z)
    assert float(jnp.min(uncertainty.u_dyn(members))) > 0
    k = params0["ensemble"]["members"]["fc1"]["kernel"]
    assert not np.allclose(k[0], k[1])


# ---------------------------------------------------------------------------- Config.validate
BAD_FIELDS = [
    ("env_id", "GridNav-Nope"), ("variant", "nope"), ("preset", "nope"), ("map_write_uncertainty", "nope"),
    ("collect_episodes", 0), ("wm_epochs", 0), ("wm_batch_size", 0), ("det_dim", 0), ("sto_dim", 0),
    ("ensemble_size", 0), ("feature_dim", 0), ("num_envs", 0), ("rollout_steps", 0), ("num_updates", 0),
    ("ppo_epochs", 0), ("num_minibatches", 0), ("updates_per_chunk", 0), ("eval_episodes", 0),
    ("wm_epochs", 2.5), ("ensemble_size", True), ("map_size", -1), ("map_size", 5),
    ("train_frac", 0.0), ("train_frac", 1.0), ("val_frac", 0.0), ("val_frac", 0.3),
    ("wm_lr", 0.0), ("wm_lr", float("inf")), ("policy_lr", -1e-4),
    ("kl_weight", -0.01), ("map_smooth_weight", -1.0), ("u_enc_scale", -0.1), ("u_dyn_scale", float("nan")),
    ("vf_coef", -0.5), ("ent_coef", -0.01), ("eta", -0.01), ("map_gamma", -2.0),
    ("reward_encoder_grad", -0.1), ("reward_encoder_grad", 1.5), ("kl_free_bits", -0.1),
    ("kl_free_bits", float("inf")), ("joint_training", 1),
    ("max_grad_norm", 0.0), ("map_alpha", 1.5), ("map_beta", -0.1), ("discount", 1.01), ("gae_lambda", -0.1),
    ("eps_max", 1.5), ("eps_min", -0.1), ("eps_decay", 1.1), ("clip_eps", 0.0), ("clip_eps", 1.0),
    ("eps_min", 0.5), ("logvar_min", 5.0), ("num_minibatches", 3), ("collect_episodes", 1),
    ("collect_episodes", 6),  # 4 train, 0 validation, 2 test episodes: nothing to validate on
    ("wm_batch_size", 20_000), ("obs_embed_dim", -1), ("obs_embed_dim", 1.5),
]  # fmt: skip


@pytest.mark.parametrize("field,value", BAD_FIELDS)
def test_validate_rejects_each_bad_field(field, value):
    cfg = get_preset("paper").replace(**{field: value})
    with pytest.raises(ValueError, match=field):
        cfg.validate()


def test_validate_rejects_no_ensemble_with_five_members():
    with pytest.raises(ValueError, match="ensemble_size"):
        get_preset("paper").replace(variant="no-ensemble").validate()


@pytest.mark.parametrize("preset", ["paper", "full", "rooms", "rooms-obs", "smoke"])
def test_presets_and_variants_validate(preset):
    from shwm_jax.core.config import VARIANTS

    for v in VARIANTS:
        assert isinstance(get_preset(preset).for_variant(v).validate(), Config)
