"""Phase 2 of Algorithm 1: pre-training the world model on the collected dataset (paper §3.2.4-3.2.5,
Eq. 28-35; docs/design.md §3).

``pretrain(key, dataset, config) -> (WMParams, history)`` is jittable and vmaps over seeds.  An
epoch is ceil(n_valid / B) fixed-shape Adam steps of ``world_model.wm_loss`` in blocks of M
batches (one per ensemble member, per-member orders: ``train_block``); ``pretrain_init`` +
``pretrain_epochs`` run any epoch range, so a chunked, checkpointed phase 2 computes what one
``pretrain`` does.  ``history`` holds one row per epoch (``HISTORY_KEYS``).  ``encode_split`` /
``evaluate_split`` pass over a split once per observation; ``world_model_metrics`` gives the
test-split metrics of Eq. 33-35 (z = [d; mu]).  Reasoning: docs/design-choices.md,
"shwm_jax.core.world_model".
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from shwm_jax.core import data, networks, uncertainty, world_model
from shwm_jax.core.world_model import WMParams

HISTORY_KEYS = (
    "train_loss", "recon", "kl", "dyn", "reward",
    "val_loss", "val_recon", "val_kl", "val_dyn", "val_reward", "val_latent_mse",
    "u_enc", "u_dyn", "val_target_var", "steps", "seen", "member_seen",
)  # fmt: skip


# ----------------------------------------------------------------------- split passes
def encode_split(params: WMParams, ds: data.Dataset, config):
    """Encoder outputs of o_t and o_{t+1} for every step of ``ds`` [E, T], each observation once.

    Returns ((d, mu, logvar) of o_t, (d, mu, logvar) of o_{t+1}), each [E, T, 16].
    """
    e, t = ds.mask.shape
    flat = jnp.concatenate([ds.obs.reshape((e * t,) + ds.obs_shape), data.final_obs(ds)], axis=0)
    outs = world_model.encoder_outputs(params, flat, config)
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

    recon = jnp.mean(jnp.square(world_model.decode(params, z_t, ds.obs_shape) - ds.obs), axis=(-3, -2, -1))
    members = world_model.predict_next(params, z_t, ds.action, config)  # [E, T, M, 32]
    zbar = uncertainty.ensemble_mean(members)
    latent_err = jnp.mean(jnp.square(zbar - target), axis=-1)
    dyn = jnp.mean(jnp.sum(jnp.square(members - target[..., None, :]), axis=-1), axis=-1)
    u_dyn = uncertainty.u_dyn(members)
    r_hat = world_model.predict_reward(params, target)
    if config.stochastic_latent:
        kl = networks.kl_standard_normal(mu, logvar)
        u_enc = uncertainty.u_enc(logvar)
    else:
        kl = u_enc = jnp.zeros_like(recon)

    mm = lambda x: world_model._masked_mean(x, mask)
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
    """Block ``b`` of an epoch: ``block_size`` minibatch steps (rationale: docs/design-choices.md).

    ``order`` is the epoch's world-model order of the transitions (valid first, padded to a
    multiple of block * B), ``steps`` = ceil(n_valid / B) the epoch's step count: with ``masked``
    steps k >= steps (only in the last block) leave params and world_model.optimizer state unchanged; with
    ``masked=False`` (static) every step of the block is taken (no per-step select over the
    parameters and world_model.optimizer state, which costs XLA a copy of each of them).  The block's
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
        world_model.encoder_outputs(params, jnp.concatenate([bt["obs"], bt["next_obs"]], axis=0), config)
    )
    n = nb * bsz
    cache_z = world_model.make_latent(
        d[:n], mu[:n], logvar[:n], config, eps=jax.random.normal(k_in, mu[:n].shape)
    ).z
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
        new_p, new_o, loss, aux = world_model.train_step(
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
    params = world_model.init_output_bias(
        world_model.init_world_model(k_init, config, dataset.obs_shape), flat["next_obs"], flat["mask"]
    )
    return params, world_model.optimizer(config).init(params)


def pretrain_epochs(
    key: jax.Array, dataset: data.Dataset, params: WMParams, opt_state, start, num: int, config
) -> tuple[WMParams, optax.OptState, dict[str, jax.Array]]:
    """Epochs ``start + 1 .. start + num`` of ``pretrain(key, dataset, config)``, from the
    (params, opt_state) that epoch ``start`` left.

    ``num`` is static, ``start`` may be traced.  Epoch e's key is entry e of the same split of
    ``key`` that ``pretrain`` scans over, so running the epochs in consecutive pieces (the
    checkpointed chunks of ``runner.SeedRunner``) computes what one ``pretrain`` call does.
    Returns the parameters, the world_model.optimizer state and the history rows [num] of those epochs.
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

    Means over the split's valid transitions (mask 1), "per element" where noted; z' = [d_{t+1};
    mu_{t+1}] encodes o_{t+1}, z_bar is the ensemble mean (Eq. 13) predicted from (z_t, a_t):

    * ``latent_mse`` (Eq. 33 per element): mean over transitions and the 32 dims of
      (z_bar - z')^2; ``latent_sse`` = 32 x it (Eq. 33 literally: the squared norm);
    * ``reward_mse`` (Eq. 34): mean of (head(z'_{t+1}) - r_t)^2;
    * ``recon_mse`` (Eq. 35 per element): mean over transitions and N*N*C pixels of (Decoder(z_t) - o_t)^2;
    * ``u_enc`` (Eq. 11; 0 for ``deterministic-latent``), ``u_dyn`` (Eq. 14, squared norm; 0 for
      M = 1), ``u_local`` = mean clip(U_enc/10 + U_dyn/10, 0, 1);
    * ``target_latent_var`` (per-dim variance of z', mean over dims; vs ``latent_mse``),
      ``target_latent_total_var`` (its sum, E||z' - E z'||^2; vs ``u_dyn``), ``reward_var`` (of r_t);
    * ``dyn``: mean over members of ||z^(m) - z'||^2; ``kl``: mean KL (Eq. 30); ``n``: transitions.
    """
    ds = data.split_episodes(dataset, split, config)
    ev = evaluate_split(params, ds, config)
    ev["recon_mse"] = ev.pop("recon")
    ev.pop("loss")
    return ev
