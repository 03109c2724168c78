"""Baselines that are not in the paper (docs/design.md §6): PPO on the observation itself.

* ``ppo-mlp``: a memoryless actor-critic on the observation [N, N, C]: the encoder (below) ->
  Dense(H) -> ReLU, then separate heads Dense(H) -> ReLU -> Dense(A) (pi) and Dense(H) -> ReLU ->
  Dense(1) (V); H = ``Config.baseline_hidden``, A = the env's actions (4 on GridNav, 6 on MiniGrid).
* ``ppo-gru``: the encoder -> GRU(H) -> the same heads.  The hidden state is carried in the runner
  state across rollout segments (like SHWM-NM's map) and reset to 0 where an episode starts; the
  loss replays each segment from its stored first hidden state (truncated BPTT).
* ``ppo-gru-rnd``: ``ppo-gru`` with random network distillation (``shwm_jax.core.rnd``): a second
  value head Dense(H) -> ReLU -> Dense(1) (``v_int``) beside V, so the value output is [.., 2] =
  (V_ext, V_int), and the rollout keeps each step's pre-reset next observation (``next_obs``), on
  which RND's intrinsic reward is computed (``ppo.baseline_update``).

The encoder (``Config.baseline_encoder``) ends in Dense(H) -> ReLU, so the torso's input has width H:

* ``"dense"`` (default): Dense(H) -> ReLU on the flattened observation [N*N*C].
* ``"conv"`` (XLand-MiniGrid's and rl-starter-files' encoder): a per-cell tile embedding, Dense(16)
  over the channel axis (a 1x1 convolution; on one-hot tile planes an embedding of the tile type, no
  activation), then Conv 2x2 (stride 1, VALID) with 16, 32, 64 channels, each -> ReLU, flatten,
  Dense(H) -> ReLU.  Each 2x2 VALID conv shrinks the view by 1, and a conv is applied only while both
  spatial sizes are >= 2: a 7x7 or 8x8 view (or a 19x19 grid) gets all three (4x4x64, 5x5x64,
  16x16x64), MiniGrid-Memory's 3x3 view the first two (1x1x32; the 64-channel conv is left out).

``Config.baseline_prev_action_reward`` (XLand-MiniGrid's GRU-PPO recipe; default off): the torso's
input is [encoder(obs); one_hot(previous action, A); previous reward] (width H + A + 1), both 0 at an
episode's first step (``first``).  They are carried in ``BaselineCarry`` across rollout segments and
stored in ``Transition`` (the inputs of each step, 0 at first steps), so that ``replay`` reproduces
the rollout's log pi and V.  On MiniGrid the reward is paid only at the step that ends an episode, so
there the previous reward is always 0; GridNav pays its step penalty every step.

No world model, no map, no uncertainty: phases 1-2 are skipped (``Config.uses_world_model``), no
epsilon-random actions (the PPO ratio is pi's own), no bonus (r only; ``ppo-gru-rnd``: RND's
non-episodic intrinsic return, ``Config.bonus = "non-episodic"``).  Everything else is the
agent's PPO (``ppo``): GAE (Eq. 27 with eta = 0), the clipped loss (Eq. 26, ``ppo.clipped_loss``),
the minibatches over envs and the Adam schedule (``ppo.sgd_epochs``), the episode statistics and
the evaluation (``act_fn``: greedy = argmax, sampled = a ~ pi).  Shapes: ``Transition`` [T, E].
"""

from __future__ import annotations

from typing import NamedTuple

import distrax
import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

import envs
from shwm_jax.core.config import Config


def orthogonal(scale: float = 1.0):
    """A (semi-)orthogonal initializer without LAPACK: the orthogonal polar factor of a Gaussian
    matrix, by Newton-Schulz iterations X <- 1.5 X - 0.5 X X^T X from X / ||X||_F (matmuls only).
    For an [m, n] Gaussian matrix the polar factor has the distribution of flax's QR-based
    ``orthogonal`` (Haar on the Stiefel manifold); times ``scale``.

    Why not flax's: under XLA:CPU (jax 0.10) the vmapped initialisation of the GRU's three QR-based
    recurrent kernels deadlocked in 3 of 4 tries (every thread waiting on a futex in
    ``block_until_ready``; PureJaxRL's ppo_rnn.py hangs the same way there), while the same
    program without LAPACK calls never did."""

    def init(key, shape, dtype=jnp.float32):
        if len(shape) != 2:
            raise ValueError(f"orthogonal: shape {shape} is invalid; allowed: a 2-D [fan_in, fan_out] shape")
        m, n = shape
        a = jax.random.normal(key, (max(m, n), min(m, n)), jnp.float32)
        x = a / jnp.linalg.norm(a)  # every singular value <= 1 < sqrt(3): the iteration converges

        def step(_, x):
            return 1.5 * x - 0.5 * x @ (x.T @ x)

        # the smallest singular value grows x1.5 per step until ~1, then converges quadratically
        x = jax.lax.fori_loop(0, ORTHOGONAL_STEPS, step, x)
        x = x if m >= n else x.T
        return (scale * x).astype(dtype)

    return init


ORTHOGONAL_STEPS = 80  # enough for a smallest singular value of ||A||_F * 1e-12 (1.5^68 > 1e12)


CONV_CHANNELS = (16, 32, 64)  # the "conv" encoder's 2x2 VALID convs (module docstring)
TILE_EMBED = 16  # the "conv" encoder's per-cell embedding width
RECURRENT = ("ppo-gru", "ppo-gru-rnd")  # the baselines with the GRU torso


class BaselineNet(nn.Module):
    """``(hidden [.., H], obs [.., N, N, C], first [..], prev_action [..], prev_reward [..]) -> (hidden',
    logits [.., A], value [..])``; ``prev_action`` (int) and ``prev_reward`` are read only with
    ``prev_action_reward`` (module docstring), and are taken as 0 where ``first``.  With
    ``value_heads = 2`` (``ppo-gru-rnd``) the value is [.., 2] = (V_ext, V_int)."""

    hidden: int = 128
    recurrent: bool = False
    num_actions: int = 4
    encoder: str = "dense"
    prev_action_reward: bool = False
    value_heads: int = 1

    @nn.compact
    def __call__(self, h, obs, first, prev_action=None, prev_reward=None):
        x = obs
        if self.encoder == "conv":
            x = nn.Dense(TILE_EMBED, name="tile_embed")(x)  # a 1x1 conv: per-cell embedding
            for i, channels in enumerate(CONV_CHANNELS):
                if min(x.shape[-3], x.shape[-2]) < 2:  # a 3x3 view: two convs (module docstring)
                    break
                x = nn.relu(nn.Conv(channels, (2, 2), padding="VALID", name=f"conv_{i}")(x))
        x = x.reshape(x.shape[:-3] + (-1,))
        x = nn.relu(nn.Dense(self.hidden, name="embed")(x))
        if self.prev_action_reward:
            keep = (~first)[..., None].astype(x.dtype)  # an episode's first step: no previous step
            a_prev = jax.nn.one_hot(prev_action, self.num_actions, dtype=x.dtype) * keep
            r_prev = jnp.asarray(prev_reward, x.dtype)[..., None] * keep
            x = jnp.concatenate([x, a_prev, r_prev], axis=-1)
        if self.recurrent:
            h = jnp.where(first[..., None], jnp.zeros_like(h), h)  # an episode's first step: h = 0
            h, x = nn.GRUCell(self.hidden, recurrent_kernel_init=orthogonal(), name="gru")(h, x)
        else:
            x = nn.relu(nn.Dense(self.hidden, name="torso")(x))
        a = nn.relu(nn.Dense(self.hidden, name="pi_hidden")(x))
        logits = nn.Dense(self.num_actions, kernel_init=orthogonal(0.01), name="pi")(a)
        v = nn.relu(nn.Dense(self.hidden, name="v_hidden")(x))
        value = nn.Dense(1, kernel_init=orthogonal(1.0), name="v")(v)[..., 0]
        if self.value_heads == 2:  # RND's intrinsic value head, on the same torso output
            v_int = nn.relu(nn.Dense(self.hidden, name="v_int_hidden")(x))
            v_int = nn.Dense(1, kernel_init=orthogonal(1.0), name="v_int")(v_int)[..., 0]
            value = jnp.stack([value, v_int], axis=-1)
        return h, logits, value


def make_net(config: Config) -> BaselineNet:
    return BaselineNet(
        hidden=config.baseline_hidden,
        recurrent=config.variant in RECURRENT,
        num_actions=config.env_params.num_actions,
        encoder=config.baseline_encoder,
        prev_action_reward=config.baseline_prev_action_reward,
        value_heads=2 if config.uses_rnd else 1,
    )


def init_params(key: jax.Array, config: Config) -> dict:
    obs_shape = config.env_params.obs_shape
    h = jnp.zeros((config.baseline_hidden,))
    net = make_net(config)
    return net.init(key, h, jnp.zeros(obs_shape), jnp.bool_(True), jnp.int32(0), jnp.float32(0))["params"]


def apply(params, config: Config, h, obs, first, prev_action=None, prev_reward=None):
    """``BaselineNet``'s step; ``prev_action`` and ``prev_reward`` are needed only with
    ``Config.baseline_prev_action_reward`` (else ignored)."""
    if config.baseline_prev_action_reward and (prev_action is None or prev_reward is None):
        raise ValueError(
            "baselines.apply: prev_action and prev_reward are None; allowed: arrays of the previous "
            "action and reward (Config.baseline_prev_action_reward=True reads them)"
        )
    return make_net(config).apply({"params": params}, h, obs, first, prev_action, prev_reward)


@struct.dataclass
class BaselineCarry:
    """The runner state of a baseline (leading axis = env), carried across updates."""

    env_state: envs.EnvState
    obs: jax.Array
    hidden: jax.Array  # [E, H]: the GRU state before obs (zeros, and unused, for ppo-mlp)
    first: jax.Array  # [E]: obs is an episode's first
    # [E]: the action and reward of the step that led to obs, 0 where obs is an episode's first (read
    # only with Config.baseline_prev_action_reward)
    prev_action: jax.Array
    prev_reward: jax.Array


class Transition(NamedTuple):
    obs: jax.Array
    first: jax.Array
    prev_action: jax.Array  # the step's previous action and reward (``BaselineCarry``'s, 0 at first)
    prev_reward: jax.Array
    action: jax.Array
    log_prob: jax.Array
    value: jax.Array
    next_value: jax.Array  # V of the pre-reset next observation (GAE's truncation/segment-end value)
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    episode_return: jax.Array
    episode_length: jax.Array
    next_obs: jax.Array | None = None  # the pre-reset next observation (``ppo-gru-rnd`` only: RND's input)


def init_carry(key: jax.Array, config: Config, num_envs: int) -> BaselineCarry:
    env, env_params = config.make_env()
    env_params = envs.rollout_params(env_params)  # the same transitions, no optimal-steps search
    obs, env_state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(key, num_envs), env_params)
    hidden = jnp.zeros((num_envs, config.baseline_hidden))
    first = jnp.ones((num_envs,), bool)
    return BaselineCarry(
        env_state, obs, hidden, first, jnp.zeros((num_envs,), jnp.int32), jnp.zeros((num_envs,), jnp.float32)
    )


def rollout(params, carry: BaselineCarry, key, config: Config):
    """``rollout_steps`` x ``num_envs`` steps of pi from ``carry`` (auto-reset): (carry, [T, E] steps)."""
    env, env_params = config.make_env()
    env_params = envs.rollout_params(env_params)  # the same transitions, no optimal-steps search

    def one_env(c: BaselineCarry, k):
        k_act, k_env = jax.random.split(k)
        h, logits, value = apply(params, config, c.hidden, c.obs, c.first, c.prev_action, c.prev_reward)
        dist = distrax.Categorical(logits=logits)
        action = dist.sample(seed=k_act).astype(jnp.int32)
        obs2, state2, reward, term, trunc, info = env.step(k_env, c.env_state, action, env_params)
        # V(s_{t+1}) of the pre-reset observation, from the hidden state after s_t (and a_t, r_t before it)
        next_value = apply(params, config, h, info["final_obs"], jnp.bool_(False), action, reward)[2]
        tr = Transition(
            c.obs, c.first, c.prev_action, c.prev_reward, action, dist.log_prob(action), value, next_value,
            reward, term, trunc, info["episode_return"], info["episode_length"],
            info["final_obs"] if config.uses_rnd else None,
        )  # fmt: skip
        done = term | trunc  # obs2 is the next episode's first: no previous action or reward
        prev_action = jnp.where(done, jnp.int32(0), action)
        prev_reward = jnp.where(done, jnp.float32(0), reward.astype(jnp.float32))
        return BaselineCarry(state2, obs2, h, done, prev_action, prev_reward), tr

    def step(c, k):
        return jax.vmap(one_env)(c, jax.random.split(k, config.num_envs))

    return jax.lax.scan(step, carry, jax.random.split(key, config.rollout_steps))


def replay(params, config: Config, h0, traj: Transition):
    """Logits [T, B, A] and values [T, B] of a segment ``traj`` (its ``obs``, ``first``, ``prev_action``
    and ``prev_reward``, [T, B, ..]), the GRU run from its stored first state ``h0`` [B, H] (gradients
    stop there: truncated BPTT); the MLP applied to every step at once.  Values [T, B, 2] with two
    value heads (``ppo-gru-rnd``)."""
    inputs = (traj.obs, traj.first, traj.prev_action, traj.prev_reward)
    if config.variant not in RECURRENT:
        _, logits, values = apply(params, config, jnp.zeros(traj.obs.shape[:2] + h0.shape[-1:]), *inputs)
        return logits, values

    def step(h, x):
        h, logits, value = apply(params, config, h, *x)
        return h, (logits, value)

    _, (logits, values) = jax.lax.scan(step, jax.lax.stop_gradient(h0), inputs)
    return logits, values


def act_fn(agent_params, wm_params, config: Config, sampled: bool = False):
    """The evaluation's policy step (``evaluate.run_episodes``): greedy = argmax of pi, sampled = a ~ pi.

    The carry is ``(hidden [H], return [1], previous action)``: the shape of ``agent.act_fn``'s
    ``(map, previous latent, previous action)``, so ``policy.Policy`` holds either; no aux.  With
    ``Config.baseline_prev_action_reward`` the step reads the previous action from the carry and the
    previous reward as ``env_state.episode_return`` less the return the carry holds (that of the
    previous step's state; the slot is unused otherwise), both 0 where ``first``.  ``policy.Policy``
    passes no rewards (its env state's return is 0): there the previous reward is 0, which is what
    training sees on MiniGrid (rewards only at an episode's last step), not on GridNav.
    """
    del wm_params
    use_prev = config.baseline_prev_action_reward

    def act(carry, key, obs, env_state, first):
        hidden, ret, prev_action = carry
        if use_prev:
            now = jnp.reshape(env_state.episode_return, (1,)).astype(jnp.float32)
            prev_reward = jnp.where(first, jnp.float32(0), now[0] - ret[0])
            ret = now
        else:
            prev_reward = jnp.float32(0)  # not read
        h, logits, _ = apply(agent_params, config, hidden, obs, first, prev_action, prev_reward)
        if sampled:
            action = distrax.Categorical(logits=logits).sample(seed=key).astype(jnp.int32)
        else:
            action = jnp.argmax(logits).astype(jnp.int32)
        return action, (h, ret, action), {}

    return act


def carry_init(config: Config):
    return (jnp.zeros((config.baseline_hidden,)), jnp.zeros((1,)), jnp.int32(0))
