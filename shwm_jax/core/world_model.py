"""Phase 2 of Algorithm 1: the stochastic hybrid world model and its pre-training (paper §3.2.1,
§3.2.4-3.2.5, Eq. 8-14 and 28-35; DESIGN §3).

Parameters are a plain dict ``WMParams = {"encoder", "decoder", "ensemble", "reward"}`` of flax
parameter trees; every function here is pure, and ``pretrain(key, dataset, config)`` is one
jittable function of (key, data) that ``jax.vmap`` maps over seeds unchanged.

Loss (Eq. 28 without the map and policy terms; per minibatch, ``mask``-weighted means over the
valid transitions only, so padding contributes nothing).  The world-model terms use the latent
z_{t+1} = [d_{t+1}; s_{t+1}] of each sampled transition's next observation o_{t+1}, so one
encoder pass serves all three (over an epoch every observation of the training split but the
episodes' first ones is reconstructed; o_t would skip the goal-reaching final observations):

* ``recon`` (Eq. 29): mean over the N*N*C pixels of (Decoder(z_{t+1}) - o_{t+1})^2, with s the
  reparameterised sample (s = mu for ``deterministic-latent``);
* ``kl`` (Eq. 30): KL(q(s|o) || N(0, I)) summed over the 16 stochastic dims (closed form,
  ``distrax``), weighted by ``config.kl_weight``, with free bits (below); 0 for
  ``deterministic-latent``;
* ``dyn`` (Eq. 31 per member): member m's mean of ||z^(m)_{t+1} - sg([d_{t+1}; mu_{t+1}])||^2 (a
  squared norm over the 32 dims) on *its own* minibatch, averaged over the M members; Eq. 31 on
  the ensemble mean is the reported ``latent_mse``;
* ``reward`` (Eq. 32): (head(z_{t+1}) - r_t)^2.

Gradient routing (the loss *values* are Eq. 28's; which parameters each term trains is a choice,
made from measurements on the ``paper`` data, quoted below):

* reconstruction trains the decoder and the whole encoder (conv trunk and the d, mu, logvar
  heads);
* the KL reaches only the mu/logvar heads (it is evaluated on the stop-gradiented trunk
  features).  With the paper's weighting (recon averaged over 192 pixels, 0.01 x KL summed over
  16 dims) the KL's gradient otherwise dominates the trunk's Adam-normalised updates, the
  stochastic half collapses to the prior anyway, and reconstruction stalled on the "mean image"
  plateau (test recon 0.003-0.006 after 20k steps instead of 0.0007);
* the reward trains the reward head, and reaches the encoder scaled by
  ``config.reward_encoder_grad`` (0.01): at full weight its MSE (rewards of 10) dominates the
  encoder and recon stayed at 0.005; at 0 the head, on latents not shaped for it, stayed near
  the reward variance;
* the dynamics loss trains the ensemble only: its inputs z_t and targets [d_{t+1}; mu_{t+1}]
  are stop-gradiented (the members have their own minibatches, and a representation that a
  regression could move would move U_dyn's scale with it).

Free bits (``config.kl_free_bits`` = lambda, default 0.5 nats per dim; Kingma et al. 2016): the loss's
KL term is sum_j max(lambda, KL_j), KL_j the batch mean of dim j's KL, so a dim whose KL is below
lambda gets no KL gradient (``kl_free_bits_term``; the reported ``kl`` stays Eq. 30's value).
With the plain KL (lambda = 0) the stochastic half sat at the prior: d carries what the decoder
needs, and test U_enc = mean(sigma^2) was 1.000 from the first epoch on.  Measured on
GridNav-Paper-8x8, 2 seeds (0, 1), test split (``runner.phase1``/``phase2`` under
``jit(vmap)``):

  preset (epochs x batch)  lambda  U_enc          recon MSE        latent MSE     U_dyn
  paper (50 x 32)          0       1.000, 1.000   0.00095, 0.00136 0.037, 0.042   0.289, 0.326
  paper (50 x 32)          0.5     0.258, 0.243   0.00109, 0.00113 0.037, 0.041   0.295, 0.329
  full (20 x 256)          0       0.999, 0.999   0.00258, 0.00214 0.173, 0.200   0.234, 0.230
  full (20 x 256)          0.5     0.568, 0.627   0.00253, 0.00216 0.166, 0.194   0.241, 0.230

(The paper reports a mean aleatoric uncertainty of 0.2411.)  At the ``full`` preset U_enc is
still falling at the last epoch (20x fewer steps) and the test KL (1.1-1.5 nats) is below
16 lambda; recon there misses 0.002 with either lambda.  With lambda = 0 the results equal the
code before free bits to float rounding (histories bitwise or to ~2e-7).

Latent scale: d is layer-normalised over its 16 dims (no affine; ``networks.Encoder``).
Reconstruction alone leaves d's scale free, and with the sampled s beside it in z the decoder
gains signal-to-noise from a larger d, so d grew without bound (std ~5 per dim after 12 epochs,
U_dyn > 8, U_total saturated).  With the norm the latent has the scale of s (~1 per dim).

Per-member minibatches (block-shuffled orders).  An epoch is the world-model order of the
valid training transitions (a random permutation, valid first) cut into blocks of M batches.
At the start of a block its M*B transitions are encoded once, forward only (the members' inputs
[d; mu + sigma*eps] and targets [d'; mu']); during the block's M steps the world-model batch is
batch j of the block (fresh encodings, with gradients), and member m takes batch j of *its own*
random permutation of the block.  So every member sees each valid transition exactly once per
epoch in its own order, the members' batches differ at every step, their latents are at most
M-1 steps old, and the cost is 2B forward encodings per step (~11% of a step's FLOPs) instead of
2MB.  (A per-epoch snapshot of the latents was tried first: the encoder drifts within an epoch,
and the stale ensemble's latent MSE was half the target variance.)

Fixed-shape epochs.  An epoch takes ceil(n_valid / B) steps (n_valid traced): a
``lax.while_loop`` over the full blocks (no per-step masking) and then one block whose steps
past the count leave parameters and optimizer state unchanged.  Only the last batch is partial
(masked) and no fully padded batch is computed.  Under ``vmap`` over seeds the loop runs the
largest count and JAX's batching rule freezes a seed's carry once its own count is reached, so
results equal the per-seed runs.  Epochs are a ``lax.scan`` (``pretrain_epochs``: any consecutive
range of them, from the parameters and Adam state the previous epoch left, which is how
``runner.SeedRunner`` runs and checkpoints phase 2 in chunks with the same results).

Initialisation: He-normal convolutions (``networks``), and the decoder's output bias set to the
logit of the training data's mean pixel per channel (``init_output_bias``, data-dependent):
both shorten the plateau on which the decoder outputs the mean image.

Joint training (phase 3, ``config.joint_training``; DESIGN §3): ``joint_init`` / ``joint_update``
take one Adam step of the same ``wm_loss`` (same routing) on any flat batch of transitions, e.g.
a PPO rollout's.  There are no per-member minibatch orders there: every member regresses on the
same batch (``member_batch=None``).

Evaluation (validation history, ``world_model_metrics``) uses the latent mean z = [d; mu].
Everything is float32; numeric hyperparameters (``wm_lr``, ``kl_weight``, ``kl_free_bits``,
``logvar_min/max``, ``reward_encoder_grad``) are read from the traced config, so a sweep over
them compiles once.
"""

from __future__ import annotations

import math

import distrax
import jax
import jax.numpy as jnp
import optax
from flax import struct

import envs
from shwm_jax.core import data, networks, uncertainty

WMParams = dict  # {"encoder": ..., "decoder": ..., "ensemble": ..., "reward": ...}
HISTORY_KEYS = (
    "train_loss", "recon", "kl", "dyn", "reward",
    "val_loss", "val_recon", "val_kl", "val_dyn", "val_reward", "val_latent_mse",
    "u_enc", "u_dyn", "val_target_var", "steps", "seen", "member_seen",
)  # fmt: skip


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
        "ensemble": _ensemble(config).init(kt, z, jnp.zeros((1, envs.NUM_ACTIONS)))["params"],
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
    onehot = jax.nn.one_hot(action, envs.NUM_ACTIONS, dtype=jnp.float32)
    return _ensemble(config).apply({"params": params["ensemble"]}, z, onehot)


def predict_next_per_member(params: WMParams, z: jax.Array, action: jax.Array, config) -> jax.Array:
    """Member m on its own input: z [M, ..., 32], action int [M, ...] -> [M, ..., 32]."""
    onehot = jax.nn.one_hot(action, envs.NUM_ACTIONS, dtype=jnp.float32)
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
    (for a step that ended an episode, ``next_obs`` is the pre-reset final observation),
    ``action`` int [B], ``reward`` [B] (the environment's reward r_t, not the bonus-augmented
    one) and ``mask`` [B] (float or bool; 1 = a valid transition).  The loss and its gradient
    routing are ``wm_loss``'s (``train_step``), with one difference from pre-training: there are no
    per-member minibatch orders here (``member_batch=None``), so every ensemble member regresses
    sg(z_t) -> sg([d_{t+1}; mu_{t+1}]) on this same batch, with z_t = [d_t; s_t] a fresh
    (stop-gradiented) encoding of ``obs``.  Members still differ by their parameters.  ``key``
    draws the samples s of z_{t+1} and z_t.

    Masked-out rows contribute nothing: they are zeroed before the loss, so their content
    (even NaN) cannot reach the result, and a batch with no valid transition leaves ``params``
    and ``opt_state`` unchanged (Adam's momentum would otherwise still move the parameters).
    ``metrics``: the scalars of ``JOINT_METRICS`` (``wm_kl`` the raw Eq. 30 KL, before
    ``kl_weight`` and free bits) computed on the batch before the step, and ``wm_valid``, the
    number of valid transitions.  Jittable and vmappable over seeds (params, opt_state, batch,
    key); numeric config leaves stay traced.
    """
    mask = batch["mask"].astype(bool)
    rows = lambda x: jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - 1)), x, jnp.zeros_like(x))
    clean = {k: rows(batch[k]) for k in ("obs", "next_obs", "action", "reward")}
    clean["mask"] = mask.astype(jnp.float32)
    new_p, new_o, loss, aux = train_step(params, opt_state, clean, None, key, config)
    any_valid = jnp.any(mask)
    params, opt_state = jax.tree.map(
        lambda a, o: jnp.where(any_valid, a, o), (new_p, new_o), (params, opt_state)
    )
    metrics = {"wm_loss": loss, "wm_recon": aux["recon"], "wm_kl": aux["kl"], "wm_dyn": aux["dyn"],
               "wm_reward": aux["reward"], "wm_valid": jnp.sum(clean["mask"])}  # fmt: skip
    return params, opt_state, metrics


# ----------------------------------------------------------------------- split passes
def encode_split(params: WMParams, ds: data.Dataset, config):
    """Encoder outputs of o_t and o_{t+1} for every step of ``ds`` [E, T], each observation once.

    Returns ((d, mu, logvar) of o_t, (d, mu, logvar) of o_{t+1}), each [E, T, 16].
    """
    e, t = ds.mask.shape
    flat = jnp.concatenate([ds.obs.reshape((e * t,) + ds.obs_shape), data.final_obs(ds)], axis=0)
    outs = encoder_outputs(params, flat, config)
    cur = tuple(x[: e * t].reshape(e, t, -1) for x in outs)
    nxt = tuple(data.next_step_values(c, x[e * t :], ds.length) for c, x in zip(cur, outs, strict=True))
    return cur, nxt


def evaluate_split(params: WMParams, ds: data.Dataset, config) -> dict[str, jax.Array]:
    """Per-transition means over the valid steps of ``ds`` with the latent mean z = [d; mu].

    Keys: loss (= recon + kl_weight*kl + dyn + reward), recon, kl, dyn (mean over members of
    ||z^(m) - z'||^2), latent_mse, latent_sse, reward_mse, u_enc, u_dyn, u_local,
    target_latent_var, target_latent_total_var, reward_var, n (valid transitions).  See
    ``world_model_metrics`` for the definitions.
    """
    (d, mu, logvar), (d1, mu1, _) = encode_split(params, ds, config)
    mask = ds.mask.astype(jnp.float32)
    z_t = jnp.concatenate([d, mu], axis=-1)  # [E, T, 32]
    target = jnp.concatenate([d1, mu1], axis=-1)

    recon = jnp.mean(jnp.square(decode(params, z_t, ds.obs_shape) - ds.obs), axis=(-3, -2, -1))
    members = predict_next(params, z_t, ds.action, config)  # [E, T, M, 32]
    zbar = uncertainty.ensemble_mean(members)
    latent_err = jnp.mean(jnp.square(zbar - target), axis=-1)
    dyn = jnp.mean(jnp.sum(jnp.square(members - target[..., None, :]), axis=-1), axis=-1)
    u_dyn = uncertainty.u_dyn(members)
    r_hat = predict_reward(params, target)
    if config.stochastic_latent:
        kl = networks.kl_standard_normal(mu, logvar)
        u_enc = uncertainty.u_enc(logvar)
    else:
        kl = u_enc = jnp.zeros_like(recon)

    mm = lambda x: _masked_mean(x, mask)
    n = jnp.maximum(jnp.sum(mask), 1.0)
    t_mean = jnp.sum(mask[..., None] * target, axis=(0, 1)) / n
    t_var = jnp.sum(mask[..., None] * jnp.square(target - t_mean), axis=(0, 1)) / n  # [32]
    r_mean = mm(ds.reward)
    out = {
        "recon": mm(recon),
        "kl": mm(kl),
        "dyn": mm(dyn),
        "reward_mse": mm(jnp.square(r_hat - ds.reward)),
        "latent_mse": mm(latent_err),
        "latent_sse": mm(latent_err) * target.shape[-1],
        "u_enc": mm(u_enc),
        "u_dyn": mm(u_dyn),
        "u_local": mm(uncertainty.u_local(u_enc, u_dyn, config)),
        "target_latent_var": jnp.mean(t_var),
        "target_latent_total_var": jnp.sum(t_var),
        "reward_var": mm(jnp.square(ds.reward - r_mean)),
        "n": jnp.sum(mask),
    }
    out["loss"] = out["recon"] + config.kl_weight * out["kl"] + out["dyn"] + out["reward_mse"]
    return out


# --------------------------------------------------------------------------- pre-training
def training_transitions(dataset: data.Dataset, config) -> dict[str, jax.Array]:
    """The train split's transitions flattened to [E_train * T, ...] (the fields a step reads)."""
    train = data.split_episodes(dataset, data.TRAIN, config)
    keep = ("obs", "action", "reward", "next_obs", "mask")
    return {k: v for k, v in data.flatten_transitions(train).items() if k in keep}


def block_size(config) -> int:
    """Steps per block of the member orders: M (1 for ``no-ensemble``)."""
    return config.ensemble_size


def train_block(b, params, opt_state, flat, order, steps, key, config, masked: bool = True):
    """Block ``b`` of an epoch: ``block_size`` minibatch steps (see the module docstring).

    ``order`` is the epoch's world-model order of the transitions (valid first, padded to a
    multiple of block * B), ``steps`` = ceil(n_valid / B) the epoch's step count: with ``masked``
    steps k >= steps (only in the last block) leave params and optimizer state unchanged; with
    ``masked=False`` (static) every step of the block is taken (no per-step select over the
    parameters and optimizer state, which costs XLA a copy of each of them).  The block's
    transitions are encoded once at its start (forward only: the members' inputs
    [d; mu + sigma*eps] and targets [d'; mu']); member m then visits them in its own random
    order (valid first), B per step.  Returns (params, opt_state, [n, n*loss, n*recon, n*kl,
    n*dyn, n*reward, n_1, ..., n_M] summed over the block's steps), n = valid transitions of the
    world-model batches and n_m those of member m's.
    """
    bsz, nb = config.wm_batch_size, block_size(config)
    k_perm, k_in, k_steps = jax.random.split(jax.random.fold_in(key, b), 3)
    step_eps = jax.random.normal(k_steps, (nb, bsz, config.sto_dim), jnp.float32)  # the block's sample noise
    blk = jax.lax.dynamic_slice_in_dim(order, b * nb * bsz, nb * bsz)  # [nb * B] transition indices
    bt = data.gather(flat, blk)
    bt["mask"] = bt["mask"].astype(jnp.float32)
    d, mu, logvar = jax.lax.stop_gradient(
        encoder_outputs(params, jnp.concatenate([bt["obs"], bt["next_obs"]], axis=0), config)
    )
    n = nb * bsz
    cache_z = make_latent(d[:n], mu[:n], logvar[:n], config, eps=jax.random.normal(k_in, mu[:n].shape)).z
    cache_target = jnp.concatenate([d[n:], mu[n:]], axis=-1)  # sg([d_{t+1}; mu_{t+1}])
    perms = data.epoch_orders(k_perm, bt["mask"] > 0, config.ensemble_size, bsz)[:, :n]  # [M, nb * B]

    def step(carry, j):
        params, opt_state, acc = carry
        active = b * nb + j < steps
        sl = lambda x: jax.lax.dynamic_slice_in_dim(x, j * bsz, bsz)
        batch = {k: sl(bt[k]) for k in ("next_obs", "reward", "mask")}
        midx = jax.lax.dynamic_slice_in_dim(perms, j * bsz, bsz, axis=1)  # [M, B] block positions
        member_batch = {"z": cache_z[midx], "action": bt["action"][midx], "target": cache_target[midx],
                        "mask": bt["mask"][midx]}  # fmt: skip
        new_p, new_o, loss, aux = train_step(
            params, opt_state, batch, member_batch, None, config, step_eps[j]
        )
        if masked:
            params, opt_state = jax.tree.map(lambda a, o: jnp.where(active, a, o), (new_p, new_o),
                                             (params, opt_state))  # fmt: skip
        else:
            params, opt_state, active = new_p, new_o, True
        nv = jnp.where(active, jnp.sum(batch["mask"]), 0.0)
        stats = jnp.stack([1.0, loss, aux["recon"], aux["kl"], aux["dyn"], aux["reward"]])
        seen = jnp.where(active, jnp.sum(member_batch["mask"], axis=-1), 0.0)  # [M]
        return (params, opt_state, acc + jnp.concatenate([nv * stats, seen])), None

    acc0 = jnp.zeros((6 + config.ensemble_size,), jnp.float32)
    (params, opt_state, acc), _ = jax.lax.scan(step, (params, opt_state, acc0), jnp.arange(nb))
    return params, opt_state, acc


def pretrain(key: jax.Array, dataset: data.Dataset, config) -> tuple[WMParams, dict[str, jax.Array]]:
    """Phase 2: ``config.wm_epochs`` epochs of Adam(``wm_lr``) at batch ``wm_batch_size`` on the train split.

    One pure, jittable function of (key, dataset); ``jax.vmap`` over seeds works unchanged.
    Returns the trained ``WMParams`` and a history of arrays [wm_epochs]:

    * ``train_loss``, ``recon``, ``kl``, ``dyn``, ``reward``: per-transition means over the epoch's
      training minibatches (the components of the training objective, sampled latents);
    * ``val_loss``, ``val_recon``, ``val_kl``, ``val_dyn``, ``val_reward``, ``val_latent_mse``,
      ``u_enc``, ``u_dyn``, ``val_target_var`` (E||z' - E z'||^2, the scale U_dyn is compared
      with): ``evaluate_split`` on the validation split after the epoch;
    * ``steps``: minibatch steps taken in the epoch (ceil(n_valid / B)); ``seen`` [wm_epochs] and
      ``member_seen`` [wm_epochs, M]: valid transitions visited by the world-model batches and by
      each member (each equals n_valid: every valid transition once per epoch).
    """
    params, opt_state = pretrain_init(key, dataset, config)
    params, _, history = pretrain_epochs(key, dataset, params, opt_state, 0, config.wm_epochs, config)
    return params, history


def pretrain_init(key: jax.Array, dataset: data.Dataset, config) -> tuple[WMParams, optax.OptState]:
    """The parameters and Adam state before the first epoch of ``pretrain(key, dataset, config)``."""
    k_init, _ = jax.random.split(key)
    flat = training_transitions(dataset, config)
    params = init_output_bias(
        init_world_model(k_init, config, dataset.obs_shape), flat["next_obs"], flat["mask"]
    )
    return params, optimizer(config).init(params)


def pretrain_epochs(
    key: jax.Array, dataset: data.Dataset, params: WMParams, opt_state, start, num: int, config
) -> tuple[WMParams, optax.OptState, dict[str, jax.Array]]:
    """Epochs ``start + 1 .. start + num`` of ``pretrain(key, dataset, config)``, from the
    (params, opt_state) that epoch ``start`` left.

    ``num`` is static, ``start`` may be traced.  Epoch e's key is entry e of the same split of
    ``key`` that ``pretrain`` scans over, so running the epochs in consecutive pieces (the
    checkpointed chunks of ``runner.SeedRunner``) computes what one ``pretrain`` call does.
    Returns the parameters, the optimizer state and the history rows [num] of those epochs.
    """
    bsz, nb, m = config.wm_batch_size, block_size(config), config.ensemble_size
    _, k_train = jax.random.split(key)
    flat = training_transitions(dataset, config)
    val = data.split_episodes(dataset, data.VAL, config)
    n_valid = jnp.sum(flat["mask"], dtype=jnp.int32)
    steps = data.num_batches(n_valid, bsz)
    full_blocks = steps // nb  # blocks whose nb steps are all taken; then one masked block

    def train(params, opt_state, ekey):
        k_order, k_blocks = jax.random.split(ekey)
        order = data.epoch_orders(k_order, flat["mask"], 1, nb * bsz)[0]

        def body(state):
            b, params, opt_state, acc = state
            params, opt_state, a = train_block(b, params, opt_state, flat, order, steps, k_blocks, config,
                                               masked=False)  # fmt: skip
            return b + 1, params, opt_state, acc + a

        init = (jnp.int32(0), params, opt_state, jnp.zeros((6 + m,), jnp.float32))
        b, params, opt_state, acc = jax.lax.while_loop(lambda s: s[0] < full_blocks, body, init)
        # the steps % nb remaining steps (none when nb divides steps): one block with masked steps
        params, opt_state, a = train_block(b, params, opt_state, flat, order, steps, k_blocks, config)
        return params, opt_state, acc + a

    def record(params, acc):
        tr = acc[1:6] / jnp.maximum(acc[0], 1.0)
        ev = evaluate_split(params, val, config)
        return {
            "train_loss": tr[0], "recon": tr[1], "kl": tr[2], "dyn": tr[3], "reward": tr[4],
            "val_loss": ev["loss"], "val_recon": ev["recon"], "val_kl": ev["kl"], "val_dyn": ev["dyn"],
            "val_reward": ev["reward_mse"], "val_latent_mse": ev["latent_mse"],
            "u_enc": ev["u_enc"], "u_dyn": ev["u_dyn"], "steps": steps,
            "val_target_var": ev["target_latent_total_var"], "seen": acc[0], "member_seen": acc[6:],
        }  # fmt: skip

    def epoch(carry, ekey):
        params, opt_state, acc = train(*carry, ekey)
        return (params, opt_state), record(params, acc)

    epoch_keys = jax.lax.dynamic_slice_in_dim(jax.random.split(k_train, config.wm_epochs), start, num)
    if num == 1 and config.wm_epochs > 1:
        # One epoch of a longer pre-training.  XLA compiles a one-trip loop as straight-line code,
        # where it rounds differently than in the loop body of longer chunks (measured: the
        # validation split's 1/n, loop-invariant in a loop, moved val_target_var by 1 ulp), so the
        # epoch runs as a two-trip loop whose second trip trains nothing and whose row is dropped.
        def trip(carry, xs):
            j, ekey = xs
            params, opt_state = carry
            params, opt_state, acc = jax.lax.cond(
                j == 0,
                lambda: train(params, opt_state, ekey),
                lambda: (params, opt_state, jnp.zeros((6 + m,), jnp.float32)),
            )
            return (params, opt_state), record(params, acc)

        xs = (jnp.arange(2), jnp.concatenate([epoch_keys, epoch_keys]))
        (params, opt_state), history = jax.lax.scan(trip, (params, opt_state), xs)
        return params, opt_state, jax.tree.map(lambda h: h[:1], history)
    (params, opt_state), history = jax.lax.scan(epoch, (params, opt_state), epoch_keys)
    return params, opt_state, history


def world_model_metrics(params: WMParams, dataset: data.Dataset, config, split="test") -> dict:
    """Eq. 33-35 and the mean uncertainties on one split, with the latent mean z = [d; mu].

    All are means over the split's valid transitions (t with mask 1), "per element" where noted:

    * ``latent_mse`` (Eq. 33 per element): mean over transitions and the 32 latent dims of
      (z_bar_{t+1} - z'_{t+1})^2, z_bar the ensemble mean (Eq. 13) of the prediction from
      (z_t, a_t) and z' = [d_{t+1}; mu_{t+1}] the encoding of o_{t+1}; ``latent_sse`` = 32 x it
      (Eq. 33 literally: the squared norm);
    * ``reward_mse`` (Eq. 34): mean of (head(z'_{t+1}) - r_t)^2;
    * ``recon_mse`` (Eq. 35 per element): mean over transitions and the N*N*C pixels of
      (Decoder(z_t) - o_t)^2;
    * ``u_enc`` (Eq. 11; 0 for ``deterministic-latent``), ``u_dyn`` (Eq. 14, a squared norm over
      dims; 0 for M = 1), ``u_local`` = mean clip(U_enc/10 + U_dyn/10, 0, 1);
    * ``target_latent_var``: variance of z' over the split per dim, averaged over dims (compare with
      ``latent_mse``); ``target_latent_total_var``: its sum over dims = E||z' - E z'||^2 (compare
      with ``u_dyn``); ``reward_var``: variance of r_t (compare with ``reward_mse``);
    * ``dyn``: mean over members of ||z^(m) - z'||^2; ``kl``: mean KL (Eq. 30); ``n``: transitions.
    """
    ds = data.split_episodes(dataset, split, config)
    ev = evaluate_split(params, ds, config)
    ev["recon_mse"] = ev.pop("recon")
    ev.pop("loss")
    return ev
