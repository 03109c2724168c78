"""Phase 3: uncertainty-driven PPO (paper §3.2.3, Eq. 24-27; DESIGN §3).

* Rollout: a ``lax.scan`` over ``config.rollout_steps`` with the environment vmapped
  over ``config.num_envs``.  Each segment starts fresh episodes (env and map reset, as
  Algorithm 1 resets both per episode); inside it the env auto-resets and the map is
  reset at every episode start.
* Advantages: GAE (gamma, lambda) on r_t + eta * U_total_t (Eq. 27).  Termination does
  not bootstrap; truncation at the step limit bootstraps from the value of
  ``info["final_obs"]``; the segment end bootstraps from the next observation.
* Loss: the clipped objective (Eq. 26) with the ratio of the epsilon-mixture
  probabilities (1 - eps) pi(a) + eps / 4 (the behaviour probability that chose the
  action, eps as stored), value loss, entropy bonus and lambda_map * smoothness
  (Eq. 23, averaged over the maps after each write).  The loss *replays* the map
  recursion over the rollout from the fresh map at the segment start (resetting at
  episode starts), so gradients reach f and MLP_query, as recurrent PPO does; by default
  in closed form (``neural_map.segment_replay``, exact and ~20x cheaper to differentiate
  than a scan over the dense map); minibatches split environments, not time.
* optax Adam(policy_lr) after global-norm clipping; epochs and minibatches are nested
  scans.  The world model is frozen in phase 3.

All functions take the ``Config`` as an argument so numeric hyperparameters stay
traced (a sweep over them compiles once).
"""

from __future__ import annotations

from typing import NamedTuple

import distrax
import jax
import jax.numpy as jnp
import optax
from flax import struct

import envs
from shwm_jax import agent, neural_map, uncertainty, world_model
from shwm_jax.config import Config


@struct.dataclass
class ActorCarry:
    """Per-environment recurrent state carried between steps (leading axis = env)."""

    env_state: envs.EnvState
    obs: jax.Array
    map_state: neural_map.MapState
    prev_z: jax.Array
    prev_action: jax.Array
    first: jax.Array  # the current obs is an episode's first
    u_dyn: jax.Array  # U_dyn of the current obs, from the ensemble's prediction at the previous step
    final_obs: jax.Array  # the pre-reset observation of the latest step (for bootstrapping)


class Transition(NamedTuple):
    z: jax.Array
    u_enc: jax.Array
    u_dyn: jax.Array
    cell: jax.Array
    first: jax.Array
    action: jax.Array
    behav_logp: jax.Array
    eps: jax.Array
    value: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    final_value: jax.Array
    u_map: jax.Array
    u_total: jax.Array
    map_norm: jax.Array
    episode_return: jax.Array
    episode_length: jax.Array
    optimal_steps: jax.Array


@struct.dataclass
class PPOState:
    agent_params: dict
    opt_state: optax.OptState
    wm_params: dict
    actor: ActorCarry
    key: jax.Array
    updates_done: jax.Array


def make_optimizer(config: Config) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.policy_lr))


def env_and_params(config: Config):
    return envs.make(config.env_id)


def map_size_for(config: Config) -> int:
    return config.resolved_map_size(envs.PRESETS[config.env_id].size)


def init_actor(key: jax.Array, config: Config, num_envs: int) -> ActorCarry:
    env, env_params = env_and_params(config)
    obs, env_state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(key, num_envs), env_params)
    maps = fresh_maps(config, num_envs)
    return ActorCarry(
        env_state=env_state,
        obs=obs,
        map_state=maps,
        prev_z=jnp.zeros((num_envs, config.latent_dim)),
        prev_action=jnp.zeros((num_envs,), jnp.int32),
        first=jnp.ones((num_envs,), bool),
        u_dyn=jnp.zeros((num_envs,)),
        final_obs=obs,
    )


def fresh_maps(config: Config, num_envs: int) -> neural_map.MapState:
    one = neural_map.init(map_size_for(config), config.feature_dim)
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (num_envs, *x.shape)), one)


def init_ppo(key: jax.Array, wm_params: dict, config: Config) -> PPOState:
    k_agent, k_env, k_run = jax.random.split(key, 3)
    params = agent.init_agent_params(k_agent, config)
    return PPOState(
        agent_params=params,
        opt_state=make_optimizer(config).init(params),
        wm_params=wm_params,
        actor=init_actor(k_env, config, config.num_envs),
        key=k_run,
        updates_done=jnp.int32(0),
    )


def agent_forward(
    agent_params,
    wm_params,
    c: ActorCarry,
    key,
    updates_done,
    config: Config,
    known_u_dyn: bool = False,
):
    """One agent's steps 1-6 (unbatched ``c``).

    With ``known_u_dyn`` the carry's ``u_dyn`` (computed by the rollout right after the
    previous action, see ``rollout``) is used instead of re-running the ensemble on
    (prev_z, prev_action): same number, one ensemble pass per step instead of two.
    """
    nets = agent.make_nets(config)
    # the latent the policy sees, in training and evaluation alike (config.policy_latent)
    k = key if config.policy_latent == "sample" else None
    if known_u_dyn:
        latent = world_model.encode(wm_params, c.obs, config, k)
        z, u_enc = latent.z, world_model.latent_u_enc(latent, config)
        u_dyn = jnp.where(c.first, 0.0, c.u_dyn)
    else:
        z, u_enc, u_dyn = agent.perceive(wm_params, c.obs, c.prev_z, c.prev_action, c.first, k, config)
    m = map_size_for(config)
    map_state = neural_map.reset_where(c.map_state, c.first, m, config.feature_dim)
    cell = neural_map.cell_index(c.env_state.agent_pos, c.env_state.start_pos, m)
    map_state, out = agent.map_step(
        agent_params, nets, map_state, cell, z, u_enc, u_dyn, updates_done, config
    )
    return z, u_enc, u_dyn, cell, map_state, out


def rollout(state: PPOState, config: Config) -> tuple[PPOState, Transition, jax.Array]:
    """Collect ``rollout_steps`` x ``num_envs`` transitions; returns the bootstrap value too."""
    env, env_params = env_and_params(config)
    mid_truncation = config.rollout_steps > env_params.max_steps

    def one_env(c: ActorCarry, key):
        k_z, k_act, k_env, k_final = jax.random.split(key, 4)
        z, u_enc, u_dyn, cell, map_after, out = agent_forward(
            state.agent_params, state.wm_params, c, k_z, state.updates_done, config, known_u_dyn=True
        )
        action = agent.sample_action(k_act, out.logits, out.eps)
        blp = agent.behaviour_log_prob(out.logits, action, out.eps)
        obs2, env_state2, reward, term, trunc, info = env.step(k_env, c.env_state, action, env_params)
        # U_dyn of the next observation (Eq. 14 from (z_t, a_t)), shared by the pre-reset
        # observation's value below and by the next step when the episode goes on.
        u_dyn_next = uncertainty.u_dyn(world_model.predict_next(state.wm_params, z, action, config))
        # Value of the pre-reset observation, for bootstrapping a truncated episode.  When
        # truncation can only fall on the segment's last step (segments start fresh episodes
        # and are at most max_steps long) it is the segment's bootstrap value, computed once.
        fc = c.replace(
            obs=info["final_obs"],
            map_state=map_after,
            prev_z=z,
            prev_action=action,
            first=jnp.bool_(False),
            u_dyn=u_dyn_next,
        )
        if mid_truncation:
            final_value = agent_forward(
                state.agent_params, state.wm_params, fc, k_final, state.updates_done, config, known_u_dyn=True
            )[-1].value
        else:
            final_value = jnp.zeros_like(out.value)
        done = term | trunc
        new_c = ActorCarry(env_state2, obs2, map_after, z, action, done, u_dyn_next, info["final_obs"])
        tr = Transition(
            z,
            u_enc,
            u_dyn,
            cell,
            c.first,
            action,
            blp,
            out.eps,
            out.value,
            reward,
            term,
            trunc,
            final_value,
            out.u_map,
            out.u_total,
            out.map_norm,
            info["episode_return"],
            info["episode_length"],
            info["optimal_steps"],
        )
        return new_c, tr

    def step(carry, key):
        keys = jax.random.split(key, config.num_envs)
        return jax.vmap(one_env)(carry, keys)

    key, k_reset, k_roll, k_last = jax.random.split(state.key, 4)
    # Every segment starts fresh episodes (Algorithm 1: "reset environment and neural map").
    actor = init_actor(k_reset, config, config.num_envs)
    actor, traj = jax.lax.scan(step, actor, jax.random.split(k_roll, config.rollout_steps))
    # Bootstrap value: of the last step's pre-reset observation (its next observation when the
    # episode goes on; ignored by GAE after a termination).
    boot = actor.replace(obs=actor.final_obs, first=jnp.zeros_like(actor.first))
    last = jax.vmap(
        lambda c, k: (
            agent_forward(
                state.agent_params, state.wm_params, c, k, state.updates_done, config, known_u_dyn=True
            )[-1].value
        )
    )(boot, jax.random.split(k_last, config.num_envs))
    if not mid_truncation:
        traj = traj._replace(final_value=traj.final_value.at[-1].set(last))
    return state.replace(actor=actor, key=key), traj, last


def gae(rewards, values, final_values, last_value, terminated, truncated, discount, lam):
    """Generalized advantage estimation over a time-major segment [T, E].

    ``rewards`` already include the bonus.  The value of s_{t+1} is 0 after a
    termination, ``final_values[t]`` after a truncation (the pre-reset observation)
    and ``values[t+1]`` (``last_value`` at the segment end) otherwise.  Returns
    (advantages, returns).
    """
    next_values = jnp.concatenate([values[1:], last_value[None]], axis=0)
    next_values = jnp.where(truncated, final_values, next_values)
    next_values = jnp.where(terminated, 0.0, next_values)
    done = terminated | truncated
    deltas = rewards + discount * next_values - values

    def back(acc, x):
        delta, d = x
        acc = delta + discount * lam * (1.0 - d) * acc
        return acc, acc

    _, adv = jax.lax.scan(
        back, jnp.zeros_like(last_value), (deltas, done.astype(rewards.dtype)), reverse=True
    )
    return adv, adv + values


def replay(agent_params, init_map, traj: Transition, updates_done, config: Config):
    """Re-run steps 3-6 over a segment [T, B]; returns (logits, values, smoothness) [T, B, ...].

    Segments start fresh episodes (``rollout`` resets env and map), so by default every
    read is computed at once in closed form (``agent.replay_segment``); the literal
    ``"total"`` write, whose written values depend on the reads, is replayed step by
    step with the dense map from ``init_map``.
    """
    nets = agent.make_nets(config)
    m = map_size_for(config)
    if not agent.sequential_writes(config):
        fn = lambda x: agent.replay_segment(
            agent_params, nets, x.z, x.u_enc, x.u_dyn, x.cell, x.first, m, config
        )
        return jax.vmap(fn, in_axes=1, out_axes=1)(traj)

    def one(map_state, x):
        map_state = neural_map.reset_where(map_state, x.first, m, config.feature_dim)
        map_state, out = agent.map_step(
            agent_params, nets, map_state, x.cell, x.z, x.u_enc, x.u_dyn, updates_done, config
        )
        return map_state, (out.logits, out.value, neural_map.smoothness_loss(map_state))

    def step(maps, x):
        return jax.vmap(one)(maps, x)

    _, (logits, values, smooth) = jax.lax.scan(step, init_map, traj)
    return logits, values, smooth


def ppo_loss(agent_params, init_map, traj: Transition, adv, targets, updates_done, config: Config):
    logits, values, smooth = replay(agent_params, init_map, traj, updates_done, config)
    new_logp = agent.behaviour_log_prob(logits, traj.action, traj.eps)
    ratio = jnp.exp(new_logp - traj.behav_logp)
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    pg = -jnp.mean(jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - config.clip_eps, 1 + config.clip_eps) * adv))
    v_loss = 0.5 * jnp.mean((values - targets) ** 2)
    entropy = jnp.mean(distrax.Categorical(logits=logits).entropy())
    smooth = jnp.mean(smooth)
    total = pg + config.vf_coef * v_loss - config.ent_coef * entropy + config.map_smooth_weight * smooth
    aux = {
        "pg_loss": pg,
        "value_loss": v_loss,
        "entropy": entropy,
        "smooth_loss": smooth,
        "approx_kl": jnp.mean(traj.behav_logp - new_logp),
    }
    return total, aux


def update(state: PPOState, config: Config) -> tuple[PPOState, dict]:
    """One PPO update: rollout, GAE, ``ppo_epochs`` x ``num_minibatches`` gradient steps."""
    state, traj, last_value = rollout(state, config)
    init_map = fresh_maps(config, config.num_envs)
    rewards = traj.reward + config.eta * traj.u_total
    adv, targets = gae(
        rewards,
        traj.value,
        traj.final_value,
        last_value,
        traj.terminated,
        traj.truncated,
        config.discount,
        config.gae_lambda,
    )
    opt = make_optimizer(config)
    mb = config.num_envs // config.num_minibatches

    def minibatch(carry, idx):
        params, opt_state = carry
        take_t = lambda x: jnp.take(x, idx, axis=1)  # time-major [T, E]
        sub_traj = jax.tree.map(take_t, traj)
        sub_map = jax.tree.map(lambda x: jnp.take(x, idx, axis=0), init_map)
        grads, aux = jax.grad(ppo_loss, has_aux=True)(
            params, sub_map, sub_traj, take_t(adv), take_t(targets), state.updates_done, config
        )
        updates, opt_state = opt.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        aux["grad_norm"] = optax.tree.norm(grads)
        return (params, opt_state), aux

    def epoch(carry, key):
        perm = jax.random.permutation(key, config.num_envs).reshape(config.num_minibatches, mb)
        return jax.lax.scan(minibatch, carry, perm)

    key, k_ep = jax.random.split(state.key)
    (params, opt_state), aux = jax.lax.scan(
        epoch, (state.agent_params, state.opt_state), jax.random.split(k_ep, config.ppo_epochs)
    )
    u_raw_hi = traj.u_total >= 1.0
    u_raw_lo = traj.u_total <= 0.0
    metrics = {k: v.mean() for k, v in aux.items()}
    metrics.update(episode_stats(traj))
    metrics.update(
        {
            "reward": traj.reward.mean(),
            "u_enc": traj.u_enc.mean(),
            "u_dyn": traj.u_dyn.mean(),
            "u_map": traj.u_map.mean(),
            "u_total": traj.u_total.mean(),
            "u_total_clip_frac": (u_raw_hi | u_raw_lo).mean(),
            "eps": traj.eps.mean(),
            "map_norm": traj.map_norm.mean(),
            "value": traj.value.mean(),
        }
    )
    state = state.replace(
        agent_params=params, opt_state=opt_state, key=key, updates_done=state.updates_done + 1
    )
    return state, metrics


def episode_stats(traj: Transition) -> dict:
    """Training-episode statistics of one segment ([T, num_envs] arrays of ``traj``).

    * ``success_rate``: the fraction of the ``num_envs`` episodes the segment starts fresh whose
      first end inside the segment is reaching the goal.  With ``rollout_steps >= max_steps`` every
      such episode ends inside the segment, so this is the behaviour policy's success rate
      (epsilon-mixture actions); with shorter segments (``GridNav-Rooms-13x13``: 100-step episodes,
      50-step segments at the ``full`` preset) it is the success rate *within rollout_steps steps*.
    * ``completed_success_rate``: terminations / completed episodes of the segment.  Biased upward
      when segments are shorter than episodes (an episode cut by the segment's end is not counted,
      and short successful ones are), so it is kept only beside ``success_rate``.
    * ``episode_return``, ``episode_length``: means over the episodes completed inside the segment.
    * ``episodes``: how many completed; ``episodes_cut``: how many were still running at the end.
    """
    done = traj.terminated | traj.truncated
    n_done = jnp.maximum(done.sum(), 1)
    first_end = done & (jnp.cumsum(done, axis=0) == 1)
    return {
        "episodes": done.sum(),
        "episodes_cut": (~done[-1]).sum(),
        "success_rate": (traj.terminated & first_end).sum(axis=0).mean(),
        "completed_success_rate": traj.terminated.sum() / n_done,
        "episode_return": jnp.where(done, traj.episode_return, 0).sum() / n_done,
        "episode_length": jnp.where(done, traj.episode_length, 0).sum() / n_done,
    }


def run_updates(state: PPOState, config: Config, num_updates: int) -> tuple[PPOState, dict]:
    """``num_updates`` PPO updates as one ``lax.scan`` (a phase-3 chunk)."""
    return jax.lax.scan(lambda s, _: update(s, config), state, None, length=num_updates)
