"""Flax linen modules of the stochastic hybrid world model (paper §3.2.1, §3.3.2; docs/design.md §3).

* ``Encoder`` (Eq. 8-10): 3 x Conv(3x3, stride 2, padding 1; 32/64/128 channels, ReLU), flatten,
  three Dense(16) heads ``d``, ``mu``, ``log sigma^2`` (clipped to ``[logvar_min, logvar_max]``);
  z = [d; s], s ~ N(mu, diag(sigma^2)) (``sample_stochastic``); d is layer-normalised over its
  16 dims without scale or shift (``normalize_d``).
* ``Decoder``: Dense(32 -> h3*w3*128) -> 3 x ConvTranspose(3x3, stride 2; 64/32/C channels) ->
  sigmoid, cropped to ``out_shape`` = (N, N, C); h3 = ceil(N/8) (8x8 -> 1x1; 13x13 -> 2x2).
* ``TransitionEnsemble`` (Eq. 12): M members MLP(32+4 -> 256 -> 256 -> 32), one ``nn.vmap`` of
  ``TransitionMLP`` (parameters stacked on a leading member axis, each member its own init).
* ``RewardHead``: MLP(32 -> 128 -> 64 -> 1), r_hat_t = head(z_{t+1}).

Convolutions are im2col + matmul with ``nn.Conv``'s parameter layout and outputs (``Conv2dIm2col``,
``ConvTranspose2dIm2col``; padding-only taps skipped: ``live_taps``), He-normal init.  All leading
axes are batch axes.  Reasoning: docs/design-choices.md, "shwm_jax.core.networks".
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import distrax
import jax
import jax.numpy as jnp
from flax import linen as nn

# He (fan-in, ReLU gain) init for the convolutions: every one of them feeds a ReLU (or the sigmoid
# output).  With LeCun init the autoencoder sat ~2x longer on the "mean image" plateau.
CONV_INIT = nn.initializers.he_normal()
ENCODER_CHANNELS = (32, 64, 128)
DECODER_CHANNELS = (64, 32)  # then C (the observation's channels)


def conv_out_size(n: int, kernel: int = 3, stride: int = 2, padding: int = 1) -> int:
    return (n + 2 * padding - kernel) // stride + 1


def encoder_spatial(n: int, layers: int = 3) -> int:
    """Spatial size after the encoder's stride-2 convolutions: 8 -> 1, 13 -> 2."""
    for _ in range(layers):
        n = conv_out_size(n)
    return n


def live_taps(n: int, kernel: int, stride: int, padding: int) -> tuple[int, ...]:
    """Kernel taps (along one axis) that touch a real input pixel for some output position.

    A tap that only ever reads the zero padding contributes exactly 0 to the output and gets an
    exactly-0 gradient, so it can be left out of the matmul: e.g. the encoder's last conv on a
    2x2 map keeps 2 of 3 taps per axis (4 of 9), which cuts its FLOPs by 2.25x.
    """
    out = conv_out_size(n, kernel, stride, padding)
    return tuple(i for i in range(kernel) if any(0 <= u * stride + i - padding < n for u in range(out)))


def im2col(x: jax.Array, kernel: int, stride: int, padding: int, taps=None) -> jax.Array:
    """[B, H, W, C] -> [B, Ho, Wo, T*C] for the (rows, cols) ``taps`` (default all k*k), order (ti, tj, c)."""
    b, h, w, c = x.shape
    ho, wo = conv_out_size(h, kernel, stride, padding), conv_out_size(w, kernel, stride, padding)
    rows, cols = taps if taps is not None else (range(kernel), range(kernel))
    xp = jnp.pad(x, ((0, 0), (padding, padding), (padding, padding), (0, 0)))
    patches = [
        xp[:, i : i + stride * (ho - 1) + 1 : stride, j : j + stride * (wo - 1) + 1 : stride, :]
        for i in rows
        for j in cols
    ]
    return jnp.concatenate(patches, axis=-1)


def _flatten_batch(x: jax.Array, event_ndim: int) -> tuple[jax.Array, tuple[int, ...]]:
    lead = x.shape[: x.ndim - event_ndim]
    return x.reshape((math.prod(lead),) + x.shape[x.ndim - event_ndim :]), lead


class Conv2dIm2col(nn.Module):
    """Conv(kernel x kernel, stride, padding) as im2col + one matmul; ``nn.Conv`` parameter layout."""

    features: int
    kernel_size: int = 3
    stride: int = 2
    padding: int = 1
    kernel_init: nn.initializers.Initializer = CONV_INIT

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:  # [B, H, W, C_in] -> [B, Ho, Wo, features]
        k, cin = self.kernel_size, x.shape[-1]
        kernel = self.param("kernel", self.kernel_init, (k, k, cin, self.features), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
        rows = live_taps(x.shape[1], k, self.stride, self.padding)
        cols = live_taps(x.shape[2], k, self.stride, self.padding)
        patches = im2col(x, k, self.stride, self.padding, (rows, cols))
        kmat = kernel[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1]  # live taps are contiguous
        return patches @ kmat.reshape(len(rows) * len(cols) * cin, self.features) + bias


class ConvTranspose2dIm2col(nn.Module):
    """PyTorch ``ConvTranspose2d(3, stride=2, padding=1, output_padding=1)``: [B,H,W,Ci] -> [B,2H,2W,Co].

    ``kernel[ki, kj]`` is the tap that input pixel (i, j) adds to output (2i + ki - 1, 2j + kj - 1).
    """

    features: int
    kernel_init: nn.initializers.Initializer = CONV_INIT

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        b, h, w, cin = x.shape
        co = self.features
        kernel = self.param("kernel", self.kernel_init, (3, 3, cin, co), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros_init(), (co,), jnp.float32)
        # tap 0 feeds output 2i - 1: dead (only ever cropped) when the axis has a single pixel
        r0, c0 = (0 if h > 1 else 1), (0 if w > 1 else 1)
        nr, nc = 3 - r0, 3 - c0
        wmat = jnp.transpose(kernel[r0:, c0:], (2, 0, 1, 3)).reshape(cin, nr * nc * co)
        y = (x.reshape(b * h * w, cin) @ wmat).reshape(b, h, w, nr, nc, co)  # every live tap of every pixel

        def next_pixel(t, axis):  # t[i+1] along ``axis``, zero past the end
            pad = [(0, 0)] * t.ndim
            pad[axis] = (0, 1)
            return jax.lax.slice_in_dim(jnp.pad(t, pad), 1, t.shape[axis] + 1, axis=axis)

        # rows: even 2i <- tap 1 of row i; odd 2i+1 <- tap 2 of row i + tap 0 of row i+1
        odd = y[:, :, :, 2 - r0] + (next_pixel(y[:, :, :, 0], 1) if r0 == 0 else 0.0)
        rows = jnp.stack([y[:, :, :, 1 - r0], odd], axis=2)  # [B, H, 2, W, nc, Co]
        odd = rows[..., 2 - c0, :] + (next_pixel(rows[..., 0, :], 3) if c0 == 0 else 0.0)
        cols = jnp.stack([rows[..., 1 - c0, :], odd], axis=4)  # [B, H, 2, W, 2, Co]
        return cols.reshape(b, 2 * h, 2 * w, co) + bias


class Encoder(nn.Module):
    """Eq. 8-10: o_t [..., N, N, C] -> (d, mu, logvar), each [..., det_dim | sto_dim].

    ``logvar`` = log sigma^2, clipped to [logvar_min, logvar_max] (pass the config's traced
    values at call time so a sweep over them does not recompile).  ``features`` (the flattened
    conv trunk) and ``heads`` are exposed so a loss can route gradients per head
    (``world_model.wm_loss`` keeps the KL's gradient out of the trunk).
    """

    det_dim: int = 16
    sto_dim: int = 16
    channels: Sequence[int] = ENCODER_CHANNELS
    normalize_d: bool = True

    def setup(self):
        self.convs = [Conv2dIm2col(ch, name=f"conv{i}") for i, ch in enumerate(self.channels)]
        self.d = nn.Dense(self.det_dim, name="d")
        self.mu = nn.Dense(self.sto_dim, name="mu")
        self.logvar = nn.Dense(self.sto_dim, name="logvar")

    def features(self, obs: jax.Array) -> jax.Array:
        """The conv trunk: [..., N, N, C] -> [..., h3 * w3 * 128] (ReLU after every conv)."""
        x, lead = _flatten_batch(obs.astype(jnp.float32), 3)
        for conv in self.convs:
            x = nn.relu(conv(x))
        return x.reshape(lead + (-1,))

    def heads(self, h: jax.Array, logvar_min=-10.0, logvar_max=5.0):
        """(d, mu, clip(logvar)) from trunk features ``h`` [..., F]; d is layer-normalised (no affine)."""
        d = self.d(h)
        if self.normalize_d:
            d = (d - jnp.mean(d, -1, keepdims=True)) * jax.lax.rsqrt(jnp.var(d, -1, keepdims=True) + 1e-5)
        return d, self.mu(h), jnp.clip(self.logvar(h), logvar_min, logvar_max)

    def __call__(self, obs: jax.Array, logvar_min=-10.0, logvar_max=5.0):
        return self.heads(self.features(obs), logvar_min, logvar_max)


class Decoder(nn.Module):
    """z [..., 32] -> o_hat [..., N, N, C] in (0, 1) (sigmoid), ``out_shape = (N, N, C)``."""

    out_shape: tuple[int, int, int]
    channels: Sequence[int] = DECODER_CHANNELS
    base_channels: int = ENCODER_CHANNELS[-1]

    @nn.compact
    def __call__(self, z: jax.Array) -> jax.Array:
        n_h, n_w, c = self.out_shape
        h, w = encoder_spatial(n_h), encoder_spatial(n_w)
        x, lead = _flatten_batch(z.astype(jnp.float32), 1)
        x = nn.Dense(h * w * self.base_channels, name="dense")(x)  # Linear(32, 128*h*w), no activation
        x = x.reshape(x.shape[0], h, w, self.base_channels)
        for i, ch in enumerate(tuple(self.channels) + (c,)):
            x = ConvTranspose2dIm2col(ch, name=f"deconv{i}")(x)
            if i < len(self.channels):
                x = nn.relu(x)
        x = nn.sigmoid(x[:, :n_h, :n_w, :])  # crop (13x13: 16 -> 13); a no-op for 8x8
        return x.reshape(lead + (n_h, n_w, c))


class TransitionMLP(nn.Module):
    """One member of Eq. 12: MLP([z; one-hot(a)] -> 256 -> 256 -> latent_dim), ReLU."""

    latent_dim: int = 32
    hidden: int = 256

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = nn.relu(nn.Dense(self.hidden, name="fc0")(x))
        x = nn.relu(nn.Dense(self.hidden, name="fc1")(x))
        return nn.Dense(self.latent_dim, name="out")(x)


class TransitionEnsemble(nn.Module):
    """Eq. 12: ``num_members`` transition MLPs as one ``nn.vmap``-lifted module.

    Parameters: every leaf of ``params["members"]`` has a leading member axis of size M.

    * ``__call__(z [..., 32], action_onehot [..., 4])`` -> ``[..., M, 32]`` (member axis second
      to last): every member on the same input.
    * ``__call__(z [M, ..., 32], action_onehot [M, ..., 4], per_member=True)`` -> ``[M, ..., 32]``
      (member axis first): member m on its own input ``z[m]`` (own minibatch, docs/design.md §3).
    """

    num_members: int = 5
    latent_dim: int = 32
    hidden: int = 256

    @nn.compact
    def __call__(self, z: jax.Array, action_onehot: jax.Array, per_member: bool = False) -> jax.Array:
        x = jnp.concatenate([z, action_onehot.astype(z.dtype)], axis=-1)
        if not per_member:
            x = jnp.broadcast_to(x, (self.num_members,) + x.shape)
        members = nn.vmap(
            TransitionMLP,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=0,
            out_axes=0,
            axis_size=self.num_members,
        )(self.latent_dim, self.hidden, name="members")
        x, lead = _flatten_batch(x, 1)  # [M * B, 36] with M first (flattened lead = (M, ...))
        x = x.reshape((self.num_members, -1, x.shape[-1]))
        y = members(x)  # [M, B, latent_dim]
        y = y.reshape(lead + (self.latent_dim,))
        return y if per_member else jnp.moveaxis(y, 0, -2)


class RewardHead(nn.Module):
    """r_hat_t = head(z_{t+1}): MLP(32 -> 128 -> 64 -> 1), ReLU; ``[..., 32] -> [...]``."""

    hidden: Sequence[int] = (128, 64)

    @nn.compact
    def __call__(self, z_next: jax.Array) -> jax.Array:
        x = z_next
        for i, h in enumerate(self.hidden):
            x = nn.relu(nn.Dense(h, name=f"fc{i}")(x))
        return nn.Dense(1, name="out")(x)[..., 0]


def stochastic_distribution(mu: jax.Array, logvar: jax.Array) -> distrax.Normal:
    """q(s_t | o_t) = N(mu_t, diag(sigma_t^2)) (Eq. 9-10), sigma = exp(logvar / 2)."""
    return distrax.Normal(loc=mu, scale=jnp.exp(0.5 * logvar))


def sample_stochastic(key: jax.Array | None, mu: jax.Array, logvar: jax.Array, eps: jax.Array | None = None):
    """s = mu + sigma * eps with eps ~ N(0, I): the reparameterised sample (gradients reach mu, logvar).

    Draws eps from ``key`` via ``distrax.Normal.sample``, or uses the given standard-normal ``eps``
    (so a training loop can draw the noise of many steps in one call).
    """
    q = stochastic_distribution(mu, logvar)
    if eps is None:
        return q.sample(seed=key)
    return q.loc + q.scale * eps


def kl_standard_normal(mu: jax.Array, logvar: jax.Array) -> jax.Array:
    """Eq. 30: KL(N(mu, sigma^2) || N(0, I)) summed over the last axis (``distrax``)."""
    q = stochastic_distribution(mu, logvar)
    p = distrax.Normal(jnp.zeros_like(mu), jnp.ones_like(mu))
    return jnp.sum(q.kl_divergence(p), axis=-1)
