"""Phase 3: uncertainty-driven PPO (paper §3.2.3, Eq. 24-27; docs/design.md §3).

* ``PPOState.actor`` (PureJaxRL-style runner state: env, map, previous latent/action, U_dyn
  per env) carries over between updates, so episodes span segments.
* ``rollout``: ``lax.scan`` over ``rollout_steps`` of ``num_envs`` vmapped ``agent.forward``
  steps (auto-reset; the map resets at each episode start); ``Transition`` is [T, E].
* ``gae`` on r_t + eta * U_total_t (Eq. 27): termination does not bootstrap; a truncation and
  the segment end bootstrap from V of the next observation (``bootstrap_values``).  The bonus's
  other forms (``Config.bonus``, ``shwm_jax.core.bonus``): potential-based shaping in place of
  eta * U_total, or RND's non-episodic intrinsic return with its own value head and a GAE that no
  episode end cuts (``advantages``).
* ``ppo_loss``: clipped objective with the epsilon-mixture ratio (Eq. 26), value loss, entropy
  and lambda_map * Eq. 23, replaying the map from the segment's first map (``replay``;
  truncated BPTT), minibatches over envs.  ``update`` = rollout + ``ppo_epochs`` epochs.
* ``joint_training``: world-model steps of Eq. 28 after the PPO epochs; otherwise frozen.
* The baselines (``baselines``): ``baseline_update``; ``ppo-gru-rnd`` adds RND (``rnd``): its
  intrinsic reward through the non-episodic form's normalisation and GAE (``two_head_advantages``)
  and the predictor's loss added to PPO's, stepped by ``rnd_optimizer``.
"""

from __future__ import annotations

from typing import NamedTuple

import distrax
import jax
import jax.numpy as jnp
import optax
from flax import struct

import envs
from shwm_jax.core import agent, baselines, bonus, neural_map, rnd, uncertainty, world_model
from shwm_jax.core.config import Config


class Transition(NamedTuple):
    """One rollout step per env ([T, E] after the scan)."""

    z: jax.Array
    u_enc: jax.Array
    u_dyn: jax.Array
    cell: jax.Array
    first: jax.Array
    action: jax.Array
    behav_logp: jax.Array
    eps: jax.Array
    value: jax.Array  # [T, E], or [T, E, 2] = (V_ext, V_int) with the non-episodic bonus
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    u_map: jax.Array
    u_total: jax.Array
    u_total_raw: jax.Array  # Eq. 15 before its clip (the U_total health statistic)
    map_norm: jax.Array
    episode_return: jax.Array
    episode_length: jax.Array
    optimal_steps: jax.Array
    next_obs: jax.Array  # the pre-reset observation after the step
    u_dyn_next: jax.Array  # U_dyn of next_obs, from the ensemble's prediction given (z_t, a_t)
    map_gain: jax.Array  # the write's drop of U at the agent's cell (``bonus.map_gain_rewards``)
    obs: jax.Array | None  # the step's observation (stored for joint_training / obs_embed_dim only)


@struct.dataclass
class PPOState:
    agent_params: dict
    opt_state: optax.OptState
    wm_params: dict
    actor: agent.ActorCarry  # the runner state, carried across updates (baselines.BaselineCarry for those)
    key: jax.Array
    updates_done: jax.Array
    wm_opt_state: optax.OptState | None = None  # joint_training only
    int_stats: bonus.IntStats | None = None  # the non-episodic bonus only (RND's normalisation)
    rnd: rnd.RNDState | None = None  # ppo-gru-rnd only: target, predictor, observation moments


def learning_rate(config: Config):
    """``policy_lr`` under ``config.lr_schedule`` (an optax schedule of the Adam step, or a number)."""
    steps = config.num_updates * config.ppo_epochs * config.num_minibatches
    if config.lr_schedule == "linear":
        return optax.linear_schedule(config.policy_lr, 0.0, steps)
    if config.lr_schedule == "cosine":
        return optax.cosine_decay_schedule(config.policy_lr, steps)
    return config.policy_lr


def make_optimizer(config: Config) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(learning_rate(config)))


def rnd_optimizer(config: Config) -> optax.GradientTransformation:
    """``ppo-gru-rnd``'s optimiser of ``{"agent": the GRU net's parameters, "rnd": the predictor's}``:
    ``make_optimizer``'s chain on each group alone (its own global-norm clip and Adam moments, the
    same schedule), so the predictor's gradient never scales the policy's step."""
    return optax.multi_transform(
        {"agent": make_optimizer(config), "rnd": make_optimizer(config)}, {"agent": "agent", "rnd": "rnd"}
    )


def env_and_params(config: Config):
    return config.make_env()


def rollout_env_and_params(config: Config):
    """The env and the params of training rollouts (``envs.rollout_params``: no per-episode
    bookkeeping that no training quantity reads; the same transitions)."""
    env, params = config.make_env()
    return env, envs.rollout_params(params)


def init_actor(key: jax.Array, config: Config, num_envs: int) -> agent.ActorCarry:
    env, env_params = rollout_env_and_params(config)
    obs, env_state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(key, num_envs), env_params)
    maps = agent.fresh_maps(config, num_envs)
    return agent.ActorCarry(
        env_state=env_state,
        obs=obs,
        map_state=maps,
        prev_z=jnp.zeros((num_envs, config.latent_dim)),
        prev_action=jnp.zeros((num_envs,), jnp.int32),
        first=jnp.ones((num_envs,), bool),
        u_dyn=jnp.zeros((num_envs,)),
    )


def init_ppo(key: jax.Array, wm_params: dict, config: Config) -> PPOState:
    k_agent, k_env, k_run = jax.random.split(key, 3)
    params = agent.init_agent_params(k_agent, config)
    if config.uses_world_model:
        actor = init_actor(k_env, config, config.num_envs)
    else:
        actor = baselines.init_carry(k_env, config, config.num_envs)
    rnd_state, opt_state = None, None
    if config.uses_rnd:  # its own key: the other variants' draws are unchanged
        rnd_state = rnd.init_rnd(jax.random.fold_in(key, 7), config)
        opt_state = rnd_optimizer(config).init({"agent": params, "rnd": rnd_state.predictor})
    return PPOState(
        agent_params=params,
        opt_state=make_optimizer(config).init(params) if opt_state is None else opt_state,
        wm_params=wm_params,
        actor=actor,
        key=k_run,
        updates_done=jnp.int32(0),
        wm_opt_state=world_model.joint_init(wm_params, config) if config.joint_training else None,
        int_stats=bonus.init_int_stats(config.num_envs) if agent.two_value_heads(config) else None,
        rnd=rnd_state,
    )


def rollout(state: PPOState, config: Config) -> tuple[PPOState, Transition]:
    """Collect ``rollout_steps`` x ``num_envs`` transitions from the carried runner state."""
    env, env_params = rollout_env_and_params(config)

    def one_env(c: agent.ActorCarry, key):
        k_z, k_act, k_env = jax.random.split(key, 3)
        z, u_enc, u_dyn, cell, map_after, out = agent.forward(
            state.agent_params, state.wm_params, c, k_z, state.updates_done, config, known_u_dyn=True
        )
        action = agent.sample_action(k_act, out.logits, out.eps)
        blp = agent.behaviour_log_prob(out.logits, action, out.eps)
        obs2, env_state2, reward, term, trunc, info = env.step(k_env, c.env_state, action, env_params)
        # U_dyn of the next observation (Eq. 14 from (z_t, a_t)): the next step's when the episode
        # goes on, and the bootstrap value's of the pre-reset observation either way.
        u_dyn_next = uncertainty.u_dyn(world_model.predict_next(state.wm_params, z, action, config))
        done = term | trunc
        new_c = agent.ActorCarry(env_state2, obs2, map_after, z, action, done, u_dyn_next)
        tr = Transition(
            z, u_enc, u_dyn, cell, c.first, action, blp, out.eps, out.value, reward, term, trunc,
            out.u_map, out.u_total, out.u_total_raw, out.map_norm, info["episode_return"],
            info["episode_length"], info["optimal_steps"], info["final_obs"], u_dyn_next, out.map_gain,
            c.obs if stores_obs(config) else None,
        )  # fmt: skip
        return new_c, tr

    def step(carry, key):
        keys = jax.random.split(key, config.num_envs)
        return jax.vmap(one_env)(carry, keys)

    key, k_roll = jax.random.split(state.key)
    actor, traj = jax.lax.scan(step, state.actor, jax.random.split(k_roll, config.rollout_steps))
    return state.replace(actor=actor, key=key), traj


def stores_obs(config: Config) -> bool:
    """Whether a ``Transition`` keeps the step's observation: joint training trains on it, and the
    heads' observation embedding (``obs_embed_dim`` > 0) is replayed from it."""
    return config.joint_training or config.obs_embed_dim > 0


def bootstrap_slots(config: Config) -> int:
    """How many next observations per env a segment's GAE needs valued: its truncations (at most
    ceil(T / max_steps): they are max_steps apart) and the segment end."""
    env, env_params = env_and_params(config)
    return -(-config.rollout_steps // int(env_params.max_steps)) + 1


def post_step(wm_params, traj: Transition, key, config: Config, index=None) -> agent.PostStep:
    """z, U_enc and U_dyn of the steps' next observations (batched encoder pass): all [T, E], or
    the steps ``index`` int[P, E] of every env ([P, E], ``PostStep.index`` set)."""
    t, e = traj.reward.shape
    obs, u_dyn = traj.next_obs, traj.u_dyn_next
    keys = None
    if config.policy_latent == "sample":  # one key per (t, env), whichever steps are encoded
        keys = jax.random.split(key, t * e)
        keys = keys.reshape((t, e, *keys.shape[1:]))
    if index is not None:
        cols = jnp.arange(e)[None, :]
        obs, u_dyn = obs[index, cols], u_dyn[index, cols]
        keys = None if keys is None else keys[index, cols]
    rows = obs.shape[0]
    flat = obs.reshape((rows * e, *obs.shape[2:]))

    def enc(o, kk):
        latent = world_model.encode(wm_params, o, config, kk)
        return latent.z, world_model.latent_u_enc(latent, config)

    if keys is None:
        z, u_enc = jax.vmap(lambda o: enc(o, None))(flat)
    else:
        z, u_enc = jax.vmap(enc)(flat, keys.reshape((rows * e, *keys.shape[2:])))
    post_obs = obs if config.obs_embed_dim > 0 else None
    return agent.PostStep(z.reshape(rows, e, -1), u_enc.reshape(rows, e), u_dyn, index, post_obs)


def bootstrap_values(
    agent_params, wm_params, init_map, traj: Transition, key, updates_done, config, plans=None
):
    """V(s_{t+1}) of every step [T, E] ([T, E, 2] with two value heads), the map after the write at t
    (GAE's next values).

    A step whose episode goes on is followed by s_{t+1} itself, whose value the rollout computed
    (``traj.value[t + 1]``), so only the truncations and the segment end are encoded and read
    (``bootstrap_slots`` per env, one closed-form replay); a terminated step's entry is unused.
    The literal "total" write replays densely and values every step's next observation.
    """
    if agent.sequential_writes(config):
        post = post_step(wm_params, traj, key, config)
        return replay(agent_params, init_map, traj, updates_done, config, post)[3]
    t, e = traj.reward.shape
    p = bootstrap_slots(config)

    def pick(trunc):  # [T] -> [P]: the truncated steps (padded with T - 1), then T - 1
        idx = jnp.nonzero(trunc, size=p - 1, fill_value=t - 1)[0]
        return jnp.concatenate([idx, jnp.full((1,), t - 1, idx.dtype)])

    index = jax.vmap(pick, in_axes=1, out_axes=1)(traj.truncated)
    post = post_step(wm_params, traj, key, config, index)
    post_values = replay(agent_params, init_map, traj, updates_done, config, post, plans)[3]  # [P, E]
    shifted = jnp.concatenate([traj.value[1:], traj.value[-1:]], axis=0)
    return shifted.at[index, jnp.arange(e)[None, :]].set(post_values)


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


def segment_plans(init_map, traj: Transition, config: Config):
    """The closed-form replay's parameter-free part (``neural_map.SegmentPlan``) of every env [B],
    built once per update and shared by its gradient steps; None when there is none to build (no
    map, or the sequential literal "total" write)."""
    if not config.use_map or agent.sequential_writes(config):
        return None
    m, k = agent.map_size_for(config), agent.max_init_cells(config)

    def fn(x, mp):
        return agent.segment_plan(x.u_enc, x.u_dyn, x.cell, x.first, m, config, mp, k)

    return jax.vmap(fn, in_axes=(1, 0))(traj, jax.lax.stop_gradient(init_map))


def replay(agent_params, init_map, traj: Transition, updates_done, config: Config, post=None, plans=None):
    """Re-run steps 3-6 over a segment [T, B] from the maps ``init_map`` [B] stored at its start.

    Returns (logits, values, smoothness, post values or None) [T, B, ...] (the smoothness of Eq. 23
    per env and segment [B] in closed form, per step [T, B] in the step-by-step replay; the loss
    takes its mean either way); ``post`` (an
    ``agent.PostStep`` [T, B] or [P, B]) asks for the value of next observations too, ``plans``
    (``segment_plans``, [B]) saves rebuilding the replay's plan.  In closed form by default
    (``agent.replay_segment``); the literal ``"total"`` write, whose written values depend on the
    reads, is replayed step by step on the dense map.
    """
    nets = agent.make_nets(config)
    m = agent.map_size_for(config)
    init_map = jax.lax.stop_gradient(init_map)  # truncated BPTT: no gradient into earlier segments
    if isinstance(init_map, neural_map.SlotMap) and agent.sequential_writes(config):
        init_map = jax.vmap(neural_map.to_dense)(init_map)  # the dense step-by-step replay below
    if not agent.sequential_writes(config):
        k = agent.max_init_cells(config)

        def fn(x, mp, ps, plan):
            return agent.replay_segment(
                agent_params, nets, x.z, x.u_enc, x.u_dyn, x.cell, x.first, m, config, mp, k, ps, plan,
                x.obs,
            )  # fmt: skip

        return jax.vmap(fn, in_axes=(1, 0, 1, 0), out_axes=(1, 1, 0, 1))(traj, init_map, post, plans)

    def one(map_state, x, ps):
        map_state = neural_map.reset_where(map_state, x.first, m, config.feature_dim)
        map_state, out = agent.map_step(
            agent_params, nets, map_state, x.cell, x.z, x.u_enc, x.u_dyn, updates_done, config, x.obs
        )
        pv = None if ps is None else agent.map_value(agent_params, nets, map_state, ps, config)
        return map_state, (out.logits, out.value, neural_map.smoothness_loss(map_state), pv)

    def step(maps, xs):
        x, ps = xs
        return jax.vmap(one)(maps, x, ps)

    _, (logits, values, smooth, post_values) = jax.lax.scan(step, init_map, (traj, post))
    return logits, values, smooth, post_values


def ppo_loss(
    agent_params, init_map, traj: Transition, adv, targets, updates_done, config: Config, plans=None
):
    logits, values, smooth, _ = replay(agent_params, init_map, traj, updates_done, config, plans=plans)
    new_logp = agent.behaviour_log_prob(logits, traj.action, traj.eps)
    total, aux = clipped_loss(new_logp, traj.behav_logp, adv, logits, values, targets, config)
    smooth = jnp.mean(smooth)
    aux["smooth_loss"] = smooth
    return total + config.map_smooth_weight * smooth, aux


def clipped_loss(new_logp, old_logp, adv, logits, values, targets, config: Config):
    """Eq. 26's clipped objective on minibatch-normalised advantages, + vf_coef x the value loss -
    ent_coef x pi's entropy: (total, {pg_loss, value_loss, entropy, approx_kl})."""
    ratio = jnp.exp(new_logp - old_logp)
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    pg = -jnp.mean(jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - config.clip_eps, 1 + config.clip_eps) * adv))
    extra = {}
    if values.ndim > adv.ndim:  # two value heads (V_ext, V_int): RND's sum of their losses
        v_int_loss = 0.5 * jnp.mean((values[..., 1] - targets[..., 1]) ** 2)
        v_loss = 0.5 * jnp.mean((values[..., 0] - targets[..., 0]) ** 2) + v_int_loss
        extra["value_loss_int"] = v_int_loss
    else:
        v_loss = 0.5 * jnp.mean((values - targets) ** 2)
    entropy = jnp.mean(distrax.Categorical(logits=logits).entropy())
    total = pg + config.vf_coef * v_loss - config.ent_coef * entropy
    aux = {
        "pg_loss": pg,
        "value_loss": v_loss,
        "entropy": entropy,
        "approx_kl": jnp.mean(old_logp - new_logp),
        **extra,
    }
    return total, aux


def sgd_epochs(loss_fn, params, opt_state, time_major, env_major, key, config: Config, opt=None, keyed=False):
    """``ppo_epochs`` epochs of ``num_minibatches`` Adam steps of ``loss_fn(params, time_major,
    env_major) -> (loss, aux)``; each epoch splits the envs into minibatches anew (env axis 1 of the
    ``time_major`` pytree, axis 0 of ``env_major``).  Returns (params, opt_state, mean aux + grad_norm).
    ``opt``: the optax transformation (default ``make_optimizer``); ``keyed``: ``loss_fn`` takes a
    fourth argument, a key of its own per minibatch (drawn apart from the permutations' keys)."""
    opt = make_optimizer(config) if opt is None else opt
    mb = config.num_envs // config.num_minibatches

    def minibatch(carry, xs):
        (params, opt_state), (idx, extra) = carry, xs  # extra: () or (this minibatch's key,)
        sub_t = jax.tree.map(lambda x: jnp.take(x, idx, axis=1), time_major)
        sub_e = jax.tree.map(lambda x: jnp.take(x, idx, axis=0), env_major)
        grads, aux = jax.grad(loss_fn, has_aux=True)(params, sub_t, sub_e, *extra)
        updates, opt_state = opt.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        aux["grad_norm"] = optax.tree.norm(grads)
        return (params, opt_state), aux

    def epoch(carry, k):
        perm = jax.random.permutation(k, config.num_envs).reshape(config.num_minibatches, mb)
        extra = (jax.random.split(jax.random.fold_in(k, 1), config.num_minibatches),) if keyed else ()
        return jax.lax.scan(minibatch, carry, (perm, extra))

    keys = jax.random.split(key, config.ppo_epochs)
    (params, opt_state), aux = jax.lax.scan(epoch, (params, opt_state), keys)
    return params, opt_state, {k: v.mean() for k, v in aux.items()}


U_TOTAL_BINS = 10  # histogram of U_total over [0, 1) in tenths, plus one bin for clipped steps


def u_total_health(traj: Transition) -> dict:
    """U_total statistics over the steps that are not an episode's first (on a first step the map
    is empty and U_map = 1 by construction).  ``u_total_clip_frac``: the fraction whose Eq. 15 sum
    left [0, 1] and was clipped (an exact 1 that needed no clip does not count);
    ``u_total_hist_k``: the fraction in [k/10, (k+1)/10) before the clip, ``u_total_hist_clip``: > 1."""
    keep = ~traj.first
    n = jnp.maximum(keep.sum(), 1)
    raw = traj.u_total_raw
    out = {"u_total_clip_frac": (keep & ((raw > 1.0) | (raw < 0.0))).sum() / n}
    b = jnp.clip(jnp.floor(raw * U_TOTAL_BINS), 0, U_TOTAL_BINS).astype(jnp.int32)
    b = jnp.where(raw > 1.0, U_TOTAL_BINS, jnp.minimum(b, U_TOTAL_BINS - 1))
    for i in range(U_TOTAL_BINS):
        out[f"u_total_hist_{i}"] = (keep & (b == i)).sum() / n
    out["u_total_hist_clip"] = (keep & (b == U_TOTAL_BINS)).sum() / n
    return out


def update(state: PPOState, config: Config) -> tuple[PPOState, dict]:
    """One PPO update: rollout, GAE, ``ppo_epochs`` x ``num_minibatches`` gradient steps."""
    if not config.uses_world_model:
        return baseline_update(state, config)
    init_map = state.actor.map_state  # the maps at the segment start (the loss replays from them)
    k_post, k_wm = jax.random.split(jax.random.fold_in(state.key, 1))
    state, traj = rollout(state, config)
    plans = segment_plans(init_map, traj, config)  # shared by the bootstrap and every gradient step
    next_values = bootstrap_values(
        state.agent_params, state.wm_params, init_map, traj, k_post, state.updates_done, config, plans
    )
    adv, targets, int_stats, bonus_metrics = advantages(traj, next_values, state.int_stats, config)
    # what the loss needs (the observations only for the heads' embedding)
    loss_traj = traj._replace(next_obs=None, obs=traj.obs if config.obs_embed_dim > 0 else None)

    def loss_fn(params, t, e):
        (sub_traj, sub_adv, sub_targets), (sub_map, sub_plans) = t, e
        return ppo_loss(
            params, sub_map, sub_traj, sub_adv, sub_targets, state.updates_done, config, sub_plans
        )

    key, k_ep = jax.random.split(state.key)
    params, opt_state, metrics = sgd_epochs(
        loss_fn,
        state.agent_params,
        state.opt_state,
        (loss_traj, adv, targets),
        (init_map, plans),
        k_ep,
        config,
    )
    if config.joint_training:
        state, wm_metrics = joint_world_model(state, traj, k_wm, config)
        metrics.update(wm_metrics)
    metrics.update(episode_stats(traj, _success(traj, config)))
    metrics.update(u_total_health(traj))
    metrics.update(
        {
            "reward": traj.reward.mean(),
            "u_enc": traj.u_enc.mean(),
            "u_dyn": traj.u_dyn.mean(),
            "u_map": traj.u_map.mean(),
            "u_total": traj.u_total.mean(),
            "eps": traj.eps.mean(),
            "map_norm": traj.map_norm.mean(),
            "value": traj.value.mean(),
        }
    )
    metrics.update(bonus_metrics)  # (and "value" is V_ext's mean with two value heads)
    state = state.replace(
        agent_params=params, opt_state=opt_state, key=key, updates_done=state.updates_done + 1
    )
    if int_stats is not None:
        state = state.replace(int_stats=int_stats)
    return state, metrics


def advantages(traj: Transition, next_values, int_stats, config: Config):
    """GAE's (advantages, value targets) of a segment with the bonus of ``config.bonus``
    (``shwm_jax.core.bonus``), the new ``int_stats`` (None but for the non-episodic form) and the
    bonus's metrics ({} for Eq. 27).

    ``"eq27"`` and ``"potential"``: one GAE on r + eta * U_total (Eq. 27) or r + F, episodic (a
    termination does not bootstrap, a truncation bootstraps).  ``"non-episodic"`` (RND): the GAE of r
    on V_ext, episodic, and that of the normalised intrinsic reward on V_int with ``int_discount``
    and no cut at all; advantage A_ext + eta * A_int, targets [T, E, 2] for both value heads.
    ``"disagreement"``: the same with U_dyn of each step's prediction (``u_dyn_next``, the current
    ensemble's, trained on by ``joint_training``) as the intrinsic reward instead of U_total.
    """
    gamma, lam = config.discount, config.gae_lambda
    if not agent.two_value_heads(config):
        rewards = bonus.episodic_rewards(
            traj.reward, traj.u_total, traj.terminated, traj.truncated, config, traj.map_gain
        )
        adv, targets = gae(
            rewards, traj.value, next_values, next_values[-1], traj.terminated, traj.truncated, gamma, lam
        )  # fmt: skip
        metrics = {}
        if config.bonus in ("potential", "map-gain"):
            metrics["bonus_shaping"] = (rewards - traj.reward).mean()
        return adv, targets, None, metrics
    u_int = traj.u_dyn_next if config.bonus == "disagreement" else traj.u_total
    return two_head_advantages(
        traj.reward, u_int, traj.value, next_values, traj.terminated, traj.truncated, int_stats, config
    )


def two_head_advantages(reward, u_int, v, nv, terminated, truncated, int_stats, config: Config):
    """RND's two value heads (the ``"non-episodic"`` bonus, and ``ppo-gru-rnd``): the episodic GAE of
    ``reward`` on V_ext and that of the intrinsic reward ``u_int`` [T, E], normalised by
    ``bonus.intrinsic_rewards``, on V_int with ``int_discount`` and no cut at all.  ``v``, ``nv``
    [T, E, 2]: (V_ext, V_int) of each step and of its next observation (``gae``'s ``final_values``;
    the last step's is the segment end's).  Returns (A_ext + eta * A_int, targets [T, E, 2], the new
    ``int_stats``, metrics)."""
    gamma, lam = config.discount, config.gae_lambda
    int_stats, r_int = bonus.intrinsic_rewards(int_stats, u_int, config.int_discount)
    adv_ext, tgt_ext = gae(reward, v[..., 0], nv[..., 0], nv[-1, :, 0], terminated, truncated, gamma, lam)
    never = jnp.zeros_like(terminated)  # the intrinsic return flows on across episodes
    adv_int, tgt_int = gae(r_int, v[..., 1], nv[..., 1], nv[-1, :, 1], never, never, config.int_discount, lam)
    metrics = {
        "value": v[..., 0].mean(),
        "value_int": v[..., 1].mean(),
        "int_reward": r_int.mean(),
        "int_return_std": jnp.sqrt(int_stats.var),
    }
    return adv_ext + config.eta * adv_int, jnp.stack([tgt_ext, tgt_int], axis=-1), int_stats, metrics


def baseline_update(state: PPOState, config: Config) -> tuple[PPOState, dict]:
    """``update`` of a baseline (``baselines``, docs/design.md §6): rollout of pi, GAE on r (no bonus), the
    clipped loss replayed from the segment's first hidden state, the same epochs and minibatches.

    ``ppo-gru-rnd`` (``rnd``): the observation moments take in the segment's next observations, RND's
    intrinsic reward of each step is the predictor's error on its next observation, normalised and
    learned by V_int (``two_head_advantages``); the predictor's masked MSE is added to the PPO loss,
    and ``rnd_optimizer`` steps both parameter groups in the same minibatch steps."""
    h0 = state.actor.hidden  # the GRU states at the segment start (the loss replays from them)
    key, k_roll, k_ep = jax.random.split(state.key, 3)
    actor, traj = baselines.rollout(state.agent_params, state.actor, k_roll, config)
    if config.uses_rnd:
        rnd_state, x, target_emb, i_t = rnd.segment_rewards(state.rnd, traj.next_obs, config)
        adv, targets, int_stats, rnd_metrics = two_head_advantages(
            traj.reward, i_t, traj.value, traj.next_value, traj.terminated, traj.truncated, state.int_stats,
            config,
        )  # fmt: skip
        rnd_metrics["intrinsic_reward"] = i_t.mean()  # before the normalisation (int_reward: after)
        traj = traj._replace(next_obs=x)  # what the predictor's loss reads: the normalised observations
        params = {"agent": state.agent_params, "rnd": rnd_state.predictor}
    else:
        adv, targets = gae(
            traj.reward, traj.value, traj.next_value, traj.next_value[-1], traj.terminated, traj.truncated,
            config.discount, config.gae_lambda,
        )  # fmt: skip
        target_emb, params, rnd_metrics = None, state.agent_params, {}

    def ppo_loss_fn(params, t, e):
        (tr, sub_adv, sub_targets, _), (sub_h0,) = t, e
        logits, values = baselines.replay(params, config, sub_h0, tr)
        logp = jnp.take_along_axis(jax.nn.log_softmax(logits), tr.action[..., None], axis=-1)[..., 0]
        return clipped_loss(logp, tr.log_prob, sub_adv, logits, values, sub_targets, config)

    def rnd_loss_fn(params, t, e, k):
        total, aux = ppo_loss_fn(params["agent"], t, e)
        aux["rnd_loss"] = rnd.predictor_loss(params["rnd"], t[0].next_obs, t[3], k, config)
        return total + aux["rnd_loss"], aux

    params, opt_state, metrics = sgd_epochs(
        rnd_loss_fn if config.uses_rnd else ppo_loss_fn, params, state.opt_state,
        (traj, adv, targets, target_emb), (h0,), k_ep, config,
        opt=rnd_optimizer(config) if config.uses_rnd else None, keyed=config.uses_rnd,
    )  # fmt: skip
    metrics.update(episode_stats(traj, _success(traj, config)))
    metrics.update({"reward": traj.reward.mean(), "value": traj.value.mean(), **rnd_metrics})
    if config.uses_rnd:  # (and "value" is V_ext's mean)
        state = state.replace(int_stats=int_stats, rnd=rnd_state.replace(predictor=params["rnd"]))
        params = params["agent"]
    state = state.replace(
        agent_params=params, opt_state=opt_state, actor=actor, key=key, updates_done=state.updates_done + 1
    )
    return state, metrics


def joint_world_model(state: PPOState, traj: Transition, key, config: Config):
    """``joint_training``: ``num_minibatches`` steps of Eq. 28 (``world_model.joint_update``), each on
    ``wm_batch_size`` transitions of the segment drawn without replacement; mean metrics."""
    n = traj.reward.size
    flat = lambda x: x.reshape((n, *x.shape[2:]))
    data = {
        "obs": flat(traj.obs),
        "next_obs": flat(traj.next_obs),
        "action": flat(traj.action),
        "reward": flat(traj.reward),
        "mask": jnp.ones((n,), jnp.float32),
    }
    b = min(config.wm_batch_size, n)

    def step(carry, k):
        params, opt_state = carry
        k_idx, k_step = jax.random.split(k)
        idx = jax.random.permutation(k_idx, n)[:b]
        batch = jax.tree.map(lambda x: x[idx], data)
        params, opt_state, m = world_model.joint_update(params, opt_state, batch, k_step, config)
        return (params, opt_state), m

    (wm_params, wm_opt), m = jax.lax.scan(
        step, (state.wm_params, state.wm_opt_state), jax.random.split(key, config.num_minibatches)
    )
    return state.replace(wm_params=wm_params, wm_opt_state=wm_opt), {k: v.mean() for k, v in m.items()}


def _success(traj, config: Config) -> jax.Array:
    """[T, E]: the steps of ``traj`` that ended an episode with success (``env.is_success``)."""
    env, _ = env_and_params(config)
    return env.is_success(traj.terminated, traj.reward)


def episode_stats(traj: Transition, success: jax.Array | None = None) -> dict:
    """Training-episode statistics of one segment ([T, num_envs] arrays of ``traj``).

    Episodes span segments (the runner state carries over), so each episode is counted once, in
    the segment where it ends, with its whole return and length (the env state accumulates them):
    ``success_rate`` = goal reached / episodes ended in the segment (0 when none ended, see
    ``episodes``), ``episode_return``, ``episode_length`` their means; ``episodes``: how many
    ended; ``episodes_cut``: how many were still running at the segment end (they go on).
    ``success`` [T, E]: the steps that ended an episode with success (``env.is_success``; default
    ``traj.terminated``, GridNav's).
    """
    done = traj.terminated | traj.truncated
    n_done = jnp.maximum(done.sum(), 1)
    return {
        "episodes": done.sum(),
        "episodes_cut": (~done[-1]).sum(),
        "success_rate": (traj.terminated if success is None else success).sum() / n_done,
        "episode_return": jnp.where(done, traj.episode_return, 0).sum() / n_done,
        "episode_length": jnp.where(done, traj.episode_length, 0).sum() / n_done,
    }


def run_updates(state: PPOState, config: Config, num_updates: int) -> tuple[PPOState, dict]:
    """``num_updates`` PPO updates as one ``lax.scan`` (a phase-3 chunk)."""
    return jax.lax.scan(lambda s, _: update(s, config), state, None, length=num_updates)
