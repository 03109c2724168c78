"""The stochastic hybrid world model (paper §3.2.1, Eq. 8-14 and 28-32; docs/design.md §3).

``WMParams = {"encoder", "decoder", "ensemble", "reward"}`` (flax trees); every function is pure.
``encode``: z = [d; s], s ~ N(mu, sigma^2) (Eq. 8-10; mean latent [d; mu] without a key), U_enc
(Eq. 11); ``predict_next[_per_member]``: the M-member ensemble [.., M, 32] (Eq. 12); ``decode``,
``predict_reward``.  ``wm_loss`` (Eq. 28 without map and policy terms), ``mask``-weighted means
over valid transitions on the latent z_{t+1} of o_{t+1}: ``recon`` (Eq. 29), ``kl`` (Eq. 30 over
the stochastic dims, x ``kl_weight``, free bits), ``dyn`` (Eq. 31: member m on its own minibatch
against sg([d_{t+1}; mu_{t+1}])), ``reward`` (Eq. 32).  Gradients: recon -> decoder and encoder;
KL -> mu/logvar heads only; reward -> its head, encoder x ``reward_encoder_grad``; dyn ->
ensemble only.  ``train_step``: one Adam step; ``joint_update``: the same loss in phase 3.
Pre-training is ``shwm_jax.core.pretrain``.  Float32 throughout.  Reasoning and measurements:
docs/design-choices.md, "shwm_jax.core.world_model".
"""

from __future__ import annotations

import math

import distrax
import jax
import jax.numpy as jnp
import optax
from flax import struct

from shwm_jax.core import networks, uncertainty

WMParams = dict  # {"encoder": ..., "decoder": ..., "ensemble": ..., "reward": ...}


@struct.dataclass
class Latent:
    """The hybrid latent of Eq. 8-10: z = [d; s]; ``s`` = ``mu`` when not sampled."""

    d: jax.Array
    mu: jax.Array
    logvar: jax.Array
    s: jax.Array
    z: jax.Array

    @property
    def mean(self) -> jax.Array:
        """[d; mu]: the latent mean (the dynamics target and the evaluation latent)."""
        return jnp.concatenate([self.d, self.mu], axis=-1)


# ----------------------------------------------------------------------------- modules
def _encoder(config) -> networks.Encoder:
    return networks.Encoder(det_dim=config.det_dim, sto_dim=config.sto_dim)


def num_actions(config) -> int:
    """The action count of ``config.env_id`` (the width of the ensemble's one-hot action input)."""
    return config.env_params.num_actions


def _ensemble(config) -> networks.TransitionEnsemble:
    return networks.TransitionEnsemble(num_members=config.ensemble_size, latent_dim=config.latent_dim)


_REWARD = networks.RewardHead()


def init_world_model(key: jax.Array, config, obs_shape) -> WMParams:
    """Fresh parameters for an observation of shape ``obs_shape`` = (N, N, C)."""
    obs_shape = tuple(int(s) for s in obs_shape)
    ke, kd, kt, kr = jax.random.split(key, 4)
    z = jnp.zeros((1, config.latent_dim), jnp.float32)
    return {
        "encoder": _encoder(config).init(ke, jnp.zeros((1,) + obs_shape, jnp.float32))["params"],
        "decoder": networks.Decoder(obs_shape).init(kd, z)["params"],
        "ensemble": _ensemble(config).init(kt, z, jnp.zeros((1, num_actions(config))))["params"],
        "reward": _REWARD.init(kr, z)["params"],
    }


def init_output_bias(params: WMParams, obs: jax.Array, mask: jax.Array) -> WMParams:
    """Set the decoder's output bias to the logit of the mean pixel of each channel over ``obs[mask]``.

    A data-dependent init (a pure function of the data): the decoder starts at the mean image
    of every channel instead of 0.5 everywhere, which skips the first phase of learning.
    """
    w = mask.astype(jnp.float32).reshape(mask.shape + (1, 1, 1))
    mean = jnp.sum(w * obs, axis=tuple(range(obs.ndim - 1))) / jnp.maximum(
        jnp.sum(w) * obs.shape[-3] * obs.shape[-2], 1
    )
    mean = jnp.clip(mean, 1e-3, 1.0 - 1e-3)
    dec = dict(params["decoder"])
    last = f"deconv{len(networks.DECODER_CHANNELS)}"
    dec[last] = {**dec[last], "bias": jnp.log(mean) - jnp.log1p(-mean)}
    return {**params, "decoder": dec}


def encoder_outputs(params: WMParams, obs: jax.Array, config) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(d, mu, logvar) of Eq. 8-10 for obs [..., N, N, C]; logvar clipped to the config's range."""
    return _encoder(config).apply({"params": params["encoder"]}, obs, config.logvar_min, config.logvar_max)


def make_latent(d, mu, logvar, config, key=None, eps=None) -> Latent:
    """z = [d; s]: s ~ N(mu, sigma^2) when ``key`` (or standard-normal ``eps``) is given and the
    latent is stochastic, else s = mu."""
    if (key is not None or eps is not None) and config.stochastic_latent:
        s = networks.sample_stochastic(key, mu, logvar, eps)
    else:
        s = mu
    return Latent(d=d, mu=mu, logvar=logvar, s=s, z=jnp.concatenate([d, s], axis=-1))


def encode(params: WMParams, obs: jax.Array, config, key: jax.Array | None = None) -> Latent:
    """Encode o_t [..., N, N, C] -> ``Latent`` (each field [..., 16], z [..., 32]).

    ``key=None`` or ``deterministic-latent``: s = mu (the latent mean).
    """
    d, mu, logvar = encoder_outputs(params, obs, config)
    return make_latent(d, mu, logvar, config, key)


def latent_u_enc(latent: Latent, config) -> jax.Array:
    """Eq. 11 for a ``Latent``; exactly 0 for ``deterministic-latent`` (its logvar is ignored)."""
    if not config.stochastic_latent:
        return jnp.zeros(latent.logvar.shape[:-1], jnp.float32)
    return uncertainty.u_enc(latent.logvar)


def predict_next(params: WMParams, z: jax.Array, action: jax.Array, config) -> jax.Array:
    """Eq. 12: every member's z_{t+1} from (z_t [..., 32], a_t int [...]) -> [..., M, 32]."""
    onehot = jax.nn.one_hot(action, num_actions(config), dtype=jnp.float32)
    return _ensemble(config).apply({"params": params["ensemble"]}, z, onehot)


def predict_next_per_member(params: WMParams, z: jax.Array, action: jax.Array, config) -> jax.Array:
    """Member m on its own input: z [M, ..., 32], action int [M, ...] -> [M, ..., 32]."""
    onehot = jax.nn.one_hot(action, num_actions(config), dtype=jnp.float32)
    return _ensemble(config).apply({"params": params["ensemble"]}, z, onehot, per_member=True)


def predict_reward(params: WMParams, z_next: jax.Array) -> jax.Array:
    """r_hat_t = head(z_{t+1}): [..., 32] -> [...]."""
    return _REWARD.apply({"params": params["reward"]}, z_next)


def decoder_shape(params: WMParams) -> tuple[int, int, int]:
    """The decoder's uncropped output (8*h3, 8*w3, C); equals (N, N, C) for the 8x8 presets."""
    p = params["decoder"]
    c = p["deconv2"]["kernel"].shape[-1]
    h = math.isqrt(p["dense"]["kernel"].shape[-1] // networks.ENCODER_CHANNELS[-1])
    return (8 * h, 8 * h, c)


def decode(params: WMParams, z: jax.Array, obs_shape=None) -> jax.Array:
    """o_hat = Decoder(z): [..., 32] -> [..., N, N, C] in (0, 1).

    ``obs_shape`` (N, N, C) sets the crop; the default ``decoder_shape(params)`` is right for
    N = 8 (pass it for other sizes, e.g. (13, 13, 4)).
    """
    obs_shape = decoder_shape(params) if obs_shape is None else tuple(int(s) for s in obs_shape)
    return networks.Decoder(obs_shape).apply({"params": params["decoder"]}, z)


# ------------------------------------------------------------------------------- losses
def _scale_grad(x: jax.Array, scale) -> jax.Array:
    """Identity forward; the gradient flowing back through it is multiplied by ``scale``."""
    sg = jax.lax.stop_gradient(x)
    return sg + scale * (x - sg)


def _masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """sum(mask * x) / max(sum(mask), 1) over all axes (mask broadcast to x)."""
    mask = jnp.broadcast_to(mask.astype(x.dtype), x.shape)
    return jnp.sum(mask * x) / jnp.maximum(jnp.sum(mask), 1.0)


def kl_free_bits_term(mu: jax.Array, logvar: jax.Array, mask: jax.Array, free_bits) -> jax.Array:
    """The KL term of the loss with free bits (Kingma et al. 2016, "Improved variational inference
    with inverse autoregressive flow"): sum_j max(free_bits, KL_j), KL_j the ``mask``-weighted batch
    mean of dim j's KL (Eq. 30 per dim).

    A dim whose batch-mean KL is below ``free_bits`` (nats) gets no KL gradient.  With
    ``free_bits`` = 0 it is the plain Eq. 30 KL (summed over dims, mean over the batch); 0 when
    no row is valid."""
    q = networks.stochastic_distribution(mu, logvar)
    per_dim = q.kl_divergence(distrax.Normal(jnp.zeros_like(mu), jnp.ones_like(mu)))  # [B, sto_dim]
    w = mask.astype(per_dim.dtype)[..., None]
    n = jnp.sum(w)
    kl_dim = jnp.sum(w * per_dim, axis=0) / jnp.maximum(n, 1.0)  # [sto_dim]
    return jnp.where(n > 0, jnp.sum(jnp.maximum(kl_dim, free_bits)), 0.0)  # 0 on an all-padding batch


def wm_loss(
    params: WMParams,
    batch: dict,
    key: jax.Array | None,
    config,
    member_batch: dict | None = None,
    eps: jax.Array | None = None,
):
    """Eq. 28 without the map and policy terms, on one minibatch; returns (total, components).

    ``batch``: ``obs``/``next_obs`` [B, N, N, C], ``action`` int [B], ``reward`` [B], ``mask`` [B]
    (1 valid, 0 padding).  Reconstruction (Eq. 29), KL (Eq. 30) and the reward (Eq. 32) all use the
    encoding z_{t+1} of the transition's next observation o_{t+1} (one encoder pass serves all
    three; ``obs`` is only read when ``member_batch`` is None).  ``member_batch`` (optional):
    member m's own minibatch of (block-cached) latents, ``z`` [M, B, 32] (inputs), ``action`` int
    [M, B], ``target`` [M, B, 32] and ``mask`` [M, B].  Without it every member regresses
    sg(z_t) -> sg([d_{t+1}; mu_{t+1}]) on ``batch`` (e.g. joint training on rollout data).
    Components: recon, kl (Eq. 30, the value reported), kl_loss (the KL term the total uses:
    ``kl_free_bits_term``, equal to kl when ``config.kl_free_bits`` = 0), dyn (mean over members of
    their own losses), reward, ``dyn_members`` [M].
    ``eps`` [B, sto_dim] (optional) replaces the draw of the sample's noise from ``key``.
    """
    next_obs = batch["next_obs"]
    mask = batch["mask"].astype(jnp.float32)
    enc = _encoder(config)
    h = enc.apply({"params": params["encoder"]}, next_obs, method="features")
    d, mu, logvar = enc.apply({"params": params["encoder"]}, h, config.logvar_min, config.logvar_max,
                              method="heads")  # fmt: skip
    lat = make_latent(d, mu, logvar, config, key, eps)  # z_{t+1}

    recon_per = jnp.mean(jnp.square(decode(params, lat.z, next_obs.shape[-3:]) - next_obs), axis=(-3, -2, -1))
    recon = _masked_mean(recon_per, mask)
    if config.stochastic_latent:  # same value; the gradient reaches the mu/logvar heads only
        _, mu_k, logvar_k = enc.apply({"params": params["encoder"]}, jax.lax.stop_gradient(h),
                                      config.logvar_min, config.logvar_max, method="heads")  # fmt: skip
        kl = _masked_mean(networks.kl_standard_normal(mu_k, logvar_k), mask)
        kl_loss = kl_free_bits_term(mu_k, logvar_k, mask, config.kl_free_bits)
    else:
        kl = kl_loss = jnp.zeros((), jnp.float32)
    z_r = _scale_grad(lat.z, config.reward_encoder_grad)
    reward = _masked_mean(jnp.square(predict_reward(params, z_r) - batch["reward"]), mask)

    if member_batch is None:  # every member on this batch: z_t = [d_t; s_t] of o_t, no gradient
        d0, mu0, lv0 = encoder_outputs(params, batch["obs"], config)
        k_in = None if key is None else jax.random.fold_in(key, 1)
        z_t = jax.lax.stop_gradient(make_latent(d0, mu0, lv0, config, k_in).z)
        pred = jnp.moveaxis(predict_next(params, z_t, batch["action"], config), -2, 0)
        target = jax.lax.stop_gradient(lat.mean)[None]
        m_mask = jnp.broadcast_to(mask, pred.shape[:2])
    else:
        pred = predict_next_per_member(
            params, jax.lax.stop_gradient(member_batch["z"]), member_batch["action"], config
        )
        target = jax.lax.stop_gradient(member_batch["target"])
        m_mask = member_batch["mask"].astype(jnp.float32)
    sq = jnp.sum(jnp.square(pred - target), axis=-1)  # [M, B]
    dyn_members = jnp.sum(m_mask * sq, axis=-1) / jnp.maximum(jnp.sum(m_mask, axis=-1), 1.0)
    dyn = jnp.mean(dyn_members)

    total = recon + config.kl_weight * kl_loss + dyn + reward
    return total, {"recon": recon, "kl": kl, "kl_loss": kl_loss, "dyn": dyn, "reward": reward,
                   "dyn_members": dyn_members}  # fmt: skip


def optimizer(config) -> optax.GradientTransformation:
    """Adam with the (traced) world-model learning rate, 3e-4 in Table 2."""
    return optax.adam(config.wm_lr)


def train_step(params, opt_state, batch, member_batch, key, config, eps=None):
    """One Adam step on ``wm_loss``; returns (params, opt_state, total, components)."""
    (loss, aux), grads = jax.value_and_grad(wm_loss, has_aux=True)(params, batch, key, config, member_batch,
                                                                   eps)  # fmt: skip
    updates, opt_state = optimizer(config).update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss, aux


# ------------------------------------------------------------ joint training (phase 3)
JOINT_METRICS = ("wm_loss", "wm_recon", "wm_kl", "wm_dyn", "wm_reward")


def joint_init(params: WMParams, config) -> optax.OptState:
    """Optimizer state for ``joint_update``: a fresh state of the pre-training optimizer
    (``optimizer(config)``, Adam at ``wm_lr``) for ``params``."""
    return optimizer(config).init(params)


def joint_update(params: WMParams, opt_state, batch: dict, key: jax.Array, config):
    """One Adam step of the pre-training loss ``wm_loss`` on arbitrary transitions (phase 3's
    ``joint_training``: Eq. 28 continues on rollout data); returns (params, opt_state, metrics).

    ``batch``: flat arrays with a leading transition axis B: ``obs`` and ``next_obs`` [B, N, N, C]
    (``next_obs`` of an episode-ending step is the pre-reset final observation), ``action`` int [B],
    ``reward`` [B] (the env's r_t, without the bonus) and ``mask`` [B] (float or bool; 1 = valid).
    ``config.joint_parts = "ensemble"``: only the ensemble's parameters change (the others are kept as
    they were; their optimizer moments still move, unread).
    Loss and gradient routing are ``wm_loss``'s (``train_step``) with ``member_batch=None``: every
    member regresses sg(z_t) -> sg([d_{t+1}; mu_{t+1}]) on this same batch (z_t a fresh,
    stop-gradiented encoding of ``obs``).  ``key`` draws the samples s of z_{t+1} and z_t.
    Invariants: masked-out rows are zeroed first (even NaN cannot reach the result); a batch with no
    valid row leaves ``params`` and ``opt_state`` unchanged.  ``metrics``: ``JOINT_METRICS`` on the
    batch before the step (``wm_kl`` the raw Eq. 30 KL) and ``wm_valid``, the valid count.  Jittable,
    vmappable over seeds (params, opt_state, batch, key); numeric config leaves stay traced.
    """
    mask = batch["mask"].astype(bool)
    rows = lambda x: jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - 1)), x, jnp.zeros_like(x))
    clean = {k: rows(batch[k]) for k in ("obs", "next_obs", "action", "reward")}
    clean["mask"] = mask.astype(jnp.float32)
    new_p, new_o, loss, aux = train_step(params, opt_state, clean, None, key, config)
    if config.joint_parts == "ensemble":  # the encoder, decoder and reward head keep their values
        new_p = {name: new_p[name] if name == "ensemble" else params[name] for name in params}
    any_valid = jnp.any(mask)
    params, opt_state = jax.tree.map(
        lambda a, o: jnp.where(any_valid, a, o), (new_p, new_o), (params, opt_state)
    )
    metrics = {"wm_loss": loss, "wm_recon": aux["recon"], "wm_kl": aux["kl"], "wm_dyn": aux["dyn"],
               "wm_reward": aux["reward"], "wm_valid": jnp.sum(clean["mask"])}  # fmt: skip
    return params, opt_state, metrics
