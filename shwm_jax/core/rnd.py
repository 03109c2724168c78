"""Random network distillation (Burda, Edwards, Storkey & Klimov 2018, "Exploration by random
network distillation") for the baseline ``ppo-gru-rnd`` (docs/design.md §6; not in the paper).

* Two feed-forward networks on the observation the policy sees (the env's float planes, flattened):
  a fixed random target f and a predictor f^ trained to match it, both Dense(H) -> ReLU -> Dense(H)
  -> ReLU -> Dense(K) (``RNDNet``; H = ``Config.rnd_hidden``, K = ``Config.rnd_embed_dim``,
  orthogonal initialisation with gain sqrt(2) as RND's).  f's parameters are never trained: they
  live in ``RNDState.target``, outside every gradient.
* Observation normalisation (RND's ``ob_rms``): x = clip((o - mean) / std, -5, 5) per entry, the
  running mean and variance over every observation seen (``bonus.update_moments`` per entry),
  carried in ``RNDState`` across updates and updated with each segment's observations before they
  are read, so the first segment is normalised by its own moments.
* The intrinsic reward of step t is the predictor's error on the next (pre-reset) observation,
  i_t = mean_K (f^(x_{t+1}) - f(x_{t+1}))^2 (``errors``); ``ppo.baseline_update`` normalises it with
  ``bonus.intrinsic_rewards`` and learns it on the GRU net's second value head with the
  non-episodic GAE (``ppo.two_head_advantages``).
* The predictor's loss (``predictor_loss``) is the same squared error, each sample of a minibatch
  kept with probability ``Config.rnd_update_proportion`` (RND's random mask), added to the PPO loss;
  ``ppo.rnd_optimizer`` steps the predictor with its own clip and Adam moments.

Pure functions of pytrees; shapes: observations [..., N, N, C], embeddings [..., K].
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from shwm_jax.core import bonus
from shwm_jax.core.baselines import orthogonal
from shwm_jax.core.config import Config

OBS_CLIP = 5.0  # RND's clip of the normalised observation
OBS_VAR_FLOOR = 1e-8  # an entry constant so far (var 0) normalises to 0, a change of it to +-5


class RNDNet(nn.Module):
    """``obs [..., N, N, C] -> embedding [..., K]``: Dense(H) -> ReLU -> Dense(H) -> ReLU -> Dense(K)."""

    hidden: int = 128
    embed: int = 64

    @nn.compact
    def __call__(self, x):
        x = x.reshape(x.shape[:-3] + (-1,))
        for i in range(2):
            x = nn.relu(nn.Dense(self.hidden, kernel_init=orthogonal(math.sqrt(2)), name=f"dense_{i}")(x))
        return nn.Dense(self.embed, kernel_init=orthogonal(math.sqrt(2)), name="out")(x)


@struct.dataclass
class RNDState:
    """RND's state, carried in ``ppo.PPOState.rnd`` across updates (and checkpointed with it)."""

    target: dict  # f's parameters: random, never trained
    predictor: dict  # f^'s parameters (trained by ``ppo.baseline_update``)
    obs_count: jax.Array  # []: observations seen
    obs_mean: jax.Array  # [N, N, C]: their running mean and (population) variance per entry
    obs_var: jax.Array


def make_net(config: Config) -> RNDNet:
    return RNDNet(hidden=config.rnd_hidden, embed=config.rnd_embed_dim)


def init_rnd(key: jax.Array, config: Config) -> RNDState:
    """Target and predictor from independent keys; no observation seen (mean 0, var 1, count 0: the
    first segment's moments replace them)."""
    obs_shape = config.env_params.obs_shape
    k_target, k_predictor = jax.random.split(key)
    net, x = make_net(config), jnp.zeros(obs_shape)
    return RNDState(
        target=net.init(k_target, x)["params"],
        predictor=net.init(k_predictor, x)["params"],
        obs_count=jnp.float32(0.0),
        obs_mean=jnp.zeros(obs_shape),
        obs_var=jnp.ones(obs_shape),
    )


def update_obs_moments(state: RNDState, obs: jax.Array) -> RNDState:
    """The observation moments with a batch ``obs`` [T, E, N, N, C] added (every [T, E] sample)."""
    axes = tuple(range(obs.ndim - len(state.obs_mean.shape)))
    count, mean, var = bonus.update_moments(state.obs_count, state.obs_mean, state.obs_var, obs, axes)
    return state.replace(obs_count=count, obs_mean=mean, obs_var=var)


def normalise(state: RNDState, obs: jax.Array) -> jax.Array:
    """clip((obs - mean) / std, -5, 5) per entry (RND's observation normalisation)."""
    std = jnp.sqrt(jnp.maximum(state.obs_var, OBS_VAR_FLOOR))
    return jnp.clip((obs - state.obs_mean) / std, -OBS_CLIP, OBS_CLIP)


def embed(params, x: jax.Array, config: Config) -> jax.Array:
    """f (target parameters) or f^ (predictor parameters) of normalised observations ``x``."""
    return make_net(config).apply({"params": params}, x)


def errors(prediction: jax.Array, target: jax.Array) -> jax.Array:
    """mean_K (f^(x) - f(x))^2 per sample: the intrinsic reward and the predictor's per-sample loss."""
    return jnp.mean((prediction - jax.lax.stop_gradient(target)) ** 2, axis=-1)


def predictor_loss(predictor, x: jax.Array, target_emb: jax.Array, key, config: Config) -> jax.Array:
    """The predictor's MSE on the samples of ``x`` [T, B, ...] (their target embeddings ``target_emb``
    [T, B, K]) that RND's random mask keeps: each with probability ``rnd_update_proportion``; the
    mean over the kept ones (0 if none is)."""
    err = errors(embed(predictor, x, config), target_emb)
    keep = (jax.random.uniform(key, err.shape) < config.rnd_update_proportion).astype(err.dtype)
    return jnp.sum(err * keep) / jnp.maximum(jnp.sum(keep), 1.0)


def segment_rewards(state: RNDState, next_obs: jax.Array, config: Config):
    """A segment's RND inputs from its next observations ``next_obs`` [T, E, N, N, C]: (the state with
    the moments updated by them, their normalisation x, the target's embeddings f(x) [T, E, K], the
    intrinsic rewards i_t = the predictor's error [T, E], before any reward normalisation)."""
    state = update_obs_moments(state, next_obs)
    x = normalise(state, next_obs)
    target_emb = embed(state.target, x, config)
    return state, x, target_emb, errors(embed(state.predictor, x, config), target_emb)
