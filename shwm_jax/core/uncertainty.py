"""Uncertainty estimates of the world model (paper §3.2.1.3-3.2.1.6, Eq. 11, 13-15, 25; docs/design.md §3).

Pure functions of arrays; every numeric weight is read from the ``Config`` argument so it stays a
traced leaf under ``jit``.

* ``u_enc`` (Eq. 11): perceptual uncertainty, the mean of sigma^2 over the D_s stochastic dims.
* ``ensemble_mean`` (Eq. 13) and ``u_dyn`` (Eq. 14): epistemic uncertainty,
  (1/M) sum_m ||z^(m) - z_bar||^2 (a squared norm: summed over the latent dims).
* ``u_local``: clip(U_enc/10 + U_dyn/10, 0, 1), the neural map's default write uncertainty.
* ``u_total`` (Eq. 15, clipped to [0, 1] as in docs/design.md §3): U_enc/10 + U_dyn/10 + U_map.
* ``exploration_epsilon`` (Eq. 25).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

MEMBER_AXIS = -2  # TransitionEnsemble's broadcast output is [..., M, latent_dim]


def u_enc(logvar: jax.Array) -> jax.Array:
    """Eq. 11: U_enc = (1/D_s) sum_i sigma_i^2 with sigma^2 = exp(logvar); reduces the last axis."""
    return jnp.mean(jnp.exp(logvar), axis=-1)


def ensemble_mean(z_members: jax.Array, axis: int = MEMBER_AXIS) -> jax.Array:
    """Eq. 13: z_bar = (1/M) sum_m z^(m) over the member ``axis`` (default -2: [..., M, D])."""
    return jnp.mean(z_members, axis=axis)


def u_dyn(z_members: jax.Array, axis: int = MEMBER_AXIS) -> jax.Array:
    """Eq. 14: U_dyn = (1/M) sum_m ||z^(m) - z_bar||^2, summed over the latent (last) axis.

    Computed with the pairwise identity (1/M) sum_m ||z_m - z_bar||^2
    = (1/(2 M^2)) sum_{m, m'} ||z_m - z_m'||^2, which is exactly 0 (not merely ~1e-7) when all
    members agree bitwise, in particular for M = 1 (``no-ensemble``), and has no cancellation.
    ``axis`` is the member axis; the latent axis must be the last one.
    """
    z = jnp.moveaxis(z_members, axis, -2)  # [..., M, D]
    m = z.shape[-2]
    diff = z[..., :, None, :] - z[..., None, :, :]  # [..., M, M, D]
    return jnp.sum(jnp.square(diff), axis=(-3, -2, -1)) / (2.0 * m * m)


def u_local(u_enc, u_dyn, config) -> jax.Array:
    """docs/design.md §3 "local" write uncertainty: clip(U_enc * u_enc_scale + U_dyn * u_dyn_scale, 0, 1)."""
    return jnp.clip(u_enc * config.u_enc_scale + u_dyn * config.u_dyn_scale, 0.0, 1.0)


def u_total_raw(u_enc, u_dyn, u_map, config) -> jax.Array:
    """Eq. 15 before the clip: U_enc * u_enc_scale + U_dyn * u_dyn_scale + U_map."""
    return u_enc * config.u_enc_scale + u_dyn * config.u_dyn_scale + u_map


def u_total(u_enc, u_dyn, u_map, config) -> jax.Array:
    """Eq. 15 (clipped, docs/design.md §3): clip(U_enc * u_enc_scale + U_dyn * u_dyn_scale + U_map, 0, 1)."""
    return jnp.clip(u_total_raw(u_enc, u_dyn, u_map, config), 0.0, 1.0)


def exploration_epsilon(u_total, updates_done, config) -> jax.Array:
    """Eq. 25: eps_t = eps_min + (eps_max * eps_decay^u - eps_min) * U_total, u = PPO updates done."""
    decayed = config.eps_max * jnp.power(config.eps_decay, updates_done)
    return config.eps_min + (decayed - config.eps_min) * u_total
