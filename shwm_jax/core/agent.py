"""The SHWM-NM agent's per-step computation: the one owner of perceive, map step and act.

Per step (docs/design.md §3, paper §3.2.2-3.2.3): 1. z_t = [d_t; s_t] and U_enc (Eq. 8-11); 2. U_dyn of
the ensemble's prediction of z_t from (z_{t-1}, a_{t-1}) (Eq. 12-14; 0 on a first step);
3. read the map with q = MLP_query(z_t): context c_t and U_map (Eq. 19-22); 4. U_total
(Eq. 7, 15); 5. write f(z_t) at the agent's cell (Eq. 17-18, write uncertainty of
``config.map_write_uncertainty``); 6. policy and value on [z_t; c_t; U_total] (Eq. 24), epsilon
(Eq. 25).  ``perceive`` is steps 1-2, ``map_step`` steps 3-6, ``forward`` all six on an
``ActorCarry`` (one env; the rollout vmaps it), ``act_fn``/``carry_init`` the evaluation's
policy step.  PPO replays steps 3-6 from the segment's first map (``replay_segment``), which is
how gradients reach f and MLP_query.  Variants switch parts off (``Config.for_variant``;
docs/design-choices.md, "shwm_jax.core.agent").
"""

from __future__ import annotations

from typing import NamedTuple

import distrax
import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

import envs
from shwm_jax.core import baselines, neural_map, uncertainty, world_model
from shwm_jax.core.config import INTRINSIC_FORMS, Config


class PolicyNet(nn.Module):
    """MLP(97 -> 128 -> 128 -> A) with LayerNorm + ReLU (Eq. 24, §3.3.2); A = the env's actions (4 on
    GridNav)."""

    num_actions: int = 4

    @nn.compact
    def __call__(self, x):
        for _ in range(2):
            x = nn.relu(nn.LayerNorm()(nn.Dense(128)(x)))
        return nn.Dense(self.num_actions, kernel_init=nn.initializers.orthogonal(0.01))(x)


class ValueNet(nn.Module):
    """MLP(97 -> 128 -> 64 -> 1) (§3.3.2); with ``Config.bonus == "non-episodic"`` a second one,
    ``value_int``, learns the intrinsic return (``shwm_jax.core.bonus``)."""

    @nn.compact
    def __call__(self, x):
        x = nn.relu(nn.Dense(128)(x))
        x = nn.relu(nn.Dense(64)(x))
        return nn.Dense(1, kernel_init=nn.initializers.orthogonal(1.0))(x)[..., 0]


class ObsEmbed(nn.Module):
    """ReLU(Dense(width)) of the flattened observation: the heads' trainable view of it beside
    [z; c; U_total] when ``Config.obs_embed_dim`` > 0 (not in the paper)."""

    width: int

    @nn.compact
    def __call__(self, obs):
        return nn.relu(nn.Dense(self.width)(obs.reshape(*obs.shape[:-3], -1)))


class AgentNets(NamedTuple):
    policy: PolicyNet
    value: ValueNet
    proj: nn.Module
    query: nn.Module
    obs_embed: nn.Module | None = None
    value_int: nn.Module | None = None  # the intrinsic value head (``Config.bonus == "non-episodic"``)


def two_value_heads(config: Config) -> bool:
    """Whether the agent has the intrinsic value head ``value_int`` beside ``value`` (the
    non-episodic bonus, ``shwm_jax.core.bonus``): its value outputs are then [..., 2] = (V_ext, V_int)."""
    return config.bonus in INTRINSIC_FORMS


def make_nets(config: Config) -> AgentNets:
    return AgentNets(
        PolicyNet(num_actions=config.env_params.num_actions),
        ValueNet(),
        neural_map.MapProjection(config.feature_dim),
        neural_map.QueryMLP(feature_dim=config.feature_dim),
        ObsEmbed(config.obs_embed_dim) if config.obs_embed_dim > 0 else None,
        ValueNet() if two_value_heads(config) else None,
    )


def init_agent_params(key: jax.Array, config: Config) -> dict:
    if not config.uses_world_model:
        return baselines.init_params(key, config)
    nets = make_nets(config)
    k1, k2, k3, k4 = jax.random.split(key, 4)
    x = jnp.zeros((config.latent_dim + config.feature_dim + 1 + config.obs_embed_dim,))
    z = jnp.zeros((map_input_dim(config),))
    params = {
        "policy": nets.policy.init(k1, x)["params"],
        "value": nets.value.init(k2, x)["params"],
        "proj": nets.proj.init(k3, z)["params"],
        "query": nets.query.init(k4, z)["params"],
    }
    if nets.obs_embed is not None:  # its own key: the paper's parameters are drawn as without it
        obs = jnp.zeros(config.env_params.obs_shape)
        params["obs_embed"] = nets.obs_embed.init(jax.random.fold_in(key, 5), obs)["params"]
    if nets.value_int is not None:  # its own key too: the other parameters are drawn as without it
        params["value_int"] = nets.value_int.init(jax.random.fold_in(key, 6), x)["params"]
    return params


def map_input_dim(config: Config) -> int:
    """Width of what f and MLP_query see (``Config.map_input``): z, or [z; the obs embedding]."""
    return config.latent_dim + (config.obs_embed_dim if config.map_input == "z+obs" else 0)


def map_input(params, nets, z, obs, config: Config):
    """What the map's write f (Eq. 17) and query (Eq. 19) see: z, or [z; ObsEmbed(obs)] with
    ``config.map_input == "z+obs"`` (``obs`` [..., H, W, C] is then required)."""
    if config.map_input != "z+obs":
        return z
    if obs is None:
        raise ValueError("Config.map_input='z+obs': the map needs the observation")
    return jnp.concatenate([z, nets.obs_embed.apply({"params": params["obs_embed"]}, obs)], axis=-1)


class MapStepOut(NamedTuple):
    logits: jax.Array  # [A]
    value: jax.Array  # [], or [2] = (V_ext, V_int) with two value heads (``two_value_heads``)
    u_map: jax.Array
    u_total: jax.Array
    eps: jax.Array
    map_norm: jax.Array  # mean feature norm of the map after the write
    u_total_raw: jax.Array  # Eq. 15 before the clip to [0, 1]
    map_gain: jax.Array  # U of the written cell before the write minus after it (0 without the map)


def write_uncertainty(u_enc, u_dyn, u_total, config: Config):
    """The u of Eq. 17-18: "local" = clip(U_enc/10 + U_dyn/10, 0, 1), "total" = U_total, 0 without
    uncertainty propagation."""
    if not config.propagate_uncertainty:
        return jnp.zeros_like(u_enc)
    if config.map_write_uncertainty == "total":
        return u_total
    return uncertainty.u_local(u_enc, u_dyn, config)


def epsilon(u_total, updates_done, config: Config):
    """Eq. 25 (docs/design.md §3); the un-modulated schedule without uncertainty propagation."""
    if not config.propagate_uncertainty:
        return jnp.maximum(config.eps_min, config.eps_max * config.eps_decay**updates_done)
    return uncertainty.exploration_epsilon(u_total, updates_done, config)


def _read(params, nets, map_state, x, config: Config):
    """Step 3 (Eq. 19-22) with the query of ``x`` = ``map_input``: (c, U_map); zeros without the map."""
    if not config.use_map:
        return jnp.zeros((config.feature_dim,), x.dtype), jnp.zeros((), x.dtype)
    q = nets.query.apply({"params": params["query"]}, x)
    gamma = config.map_gamma if config.propagate_uncertainty else 0.0
    context, u_map, _ = neural_map.read(map_state, q, gamma, config.map_read)
    return context, u_map


def map_value(params, nets, map_state, post, config: Config):
    """V of the observation ``post`` (a ``PostStep`` of one agent) read from ``map_state``, no write."""
    context, u_map = _read(params, nets, map_state, map_input(params, nets, post.z, post.obs, config), config)
    u_tot = uncertainty.u_total(post.u_enc, post.u_dyn, u_map, config)
    return _heads(params, nets, post.z, context, u_tot, config, post.obs)[1]


def map_step(
    params: dict,
    nets: AgentNets,
    map_state: neural_map.MapState,
    cell: jax.Array,
    z: jax.Array,
    u_enc: jax.Array,
    u_dyn: jax.Array,
    updates_done: jax.Array,
    config: Config,
    obs: jax.Array | None = None,
) -> tuple[neural_map.MapState, MapStepOut]:
    """Steps 3-6 for one agent: read, U_total, write, policy/value heads (``obs``: the step's
    observation, which the heads see only when ``config.obs_embed_dim`` > 0)."""
    x = map_input(params, nets, z, obs, config)
    context, u_map = _read(params, nets, map_state, x, config)
    u_raw = uncertainty.u_total_raw(u_enc, u_dyn, u_map, config)
    u_tot = jnp.clip(u_raw, 0.0, 1.0)
    map_gain = jnp.zeros((), z.dtype)
    if config.use_map:
        value_feature = nets.proj.apply({"params": params["proj"]}, x)
        u_write = write_uncertainty(u_enc, u_dyn, u_tot, config)
        u_before = neural_map.uncertainty_at(map_state, cell)
        map_state = neural_map.write(
            map_state, cell, value_feature, u_write, config.map_alpha, config.map_beta
        )
        map_gain = u_before - neural_map.uncertainty_at(map_state, cell)
    logits, value = _heads(params, nets, z, context, u_tot, config, obs)
    eps = epsilon(u_tot, updates_done, config)
    map_norm = neural_map.mean_feature_norm(map_state)
    return map_state, MapStepOut(logits, value, u_map, u_tot, eps, map_norm, u_raw, map_gain)


def behaviour_log_prob(logits, action, eps):
    """log[(1 - eps) pi(a) + eps / A]: the epsilon-mixture that actually chose the action."""
    num_actions = logits.shape[-1]
    p = jax.nn.softmax(logits)
    pa = jnp.take_along_axis(p, action[..., None], axis=-1)[..., 0]
    return jnp.log((1.0 - eps) * pa + eps / num_actions)


def mixture_probs(logits, eps):
    """The full behaviour distribution (1 - eps) pi + eps / A (sums to 1)."""
    num_actions = logits.shape[-1]
    return (1.0 - eps)[..., None] * jax.nn.softmax(logits) + (eps / num_actions)[..., None]


def sample_action(key, logits, eps):
    """With probability eps a uniform action, else a ~ pi (Eq. 25)."""
    k_eps, k_unif, k_pi = jax.random.split(key, 3)
    a_pi = distrax.Categorical(logits=logits).sample(seed=k_pi)
    a_unif = jax.random.randint(k_unif, (), 0, logits.shape[-1])
    return jnp.where(jax.random.uniform(k_eps) < eps, a_unif, a_pi).astype(jnp.int32)


def perceive(wm_params, obs, prev_z, prev_action, first, key, config: Config):
    """Steps 1-2: z_t (sampled when ``key`` is given), U_enc and U_dyn (0 on a first step).

    Depends on the world model only, which is frozen in phase 3.
    """
    latent = world_model.encode(wm_params, obs, config, key)
    u_enc = world_model.latent_u_enc(latent, config)
    members = world_model.predict_next(wm_params, prev_z, prev_action, config)
    u_dyn = jnp.where(first, 0.0, uncertainty.u_dyn(members))
    return latent.z, u_enc, u_dyn


def sequential_writes(config: Config) -> bool:
    """Whether the map's written values depend on its reads (the literal ``"total"`` Eq. 18)."""
    return config.use_map and config.propagate_uncertainty and config.map_write_uncertainty == "total"


def _heads(params, nets, z, context, u_tot, config: Config, obs=None):
    """pi and V on [z; c; U_total] (Eq. 24), and the observation's embedding when
    ``config.obs_embed_dim`` > 0 (``obs`` [..., H, W, C] is then required).  With the intrinsic
    value head (``two_value_heads``) V is [..., 2] = (V_ext, V_int) on the same input."""
    u_in = u_tot if config.propagate_uncertainty else jnp.zeros_like(u_tot)
    parts = [z, context, u_in[..., None]]
    if nets.obs_embed is not None:
        if obs is None:
            raise ValueError("Config.obs_embed_dim > 0: the policy heads need the observation")
        parts.append(nets.obs_embed.apply({"params": params["obs_embed"]}, obs))
    x = jnp.concatenate(parts, axis=-1)
    logits = nets.policy.apply({"params": params["policy"]}, x)
    value = nets.value.apply({"params": params["value"]}, x)
    if nets.value_int is not None:
        value = jnp.stack([value, nets.value_int.apply({"params": params["value_int"]}, x)], axis=-1)
    return logits, value


def segment_plan(
    u_enc, u_dyn, cells, first, map_size: int, config: Config, init_map=None, max_init_cells=None
):
    """``neural_map.segment_plan`` of a segment [T] of one agent (no agent parameter enters it)."""
    u_write = write_uncertainty(u_enc, u_dyn, None, config)
    return neural_map.segment_plan(
        u_write, cells, first, config.map_alpha, config.map_beta, map_size,
        init=init_map, max_init_cells=max_init_cells,
    )  # fmt: skip


class PostStep(NamedTuple):
    """The observation after each step of a segment (its value bootstraps GAE): [T, ...], or after
    the steps ``index`` int[P] only ([P, ...])."""

    z: jax.Array
    u_enc: jax.Array
    u_dyn: jax.Array
    index: jax.Array | None = None
    obs: jax.Array | None = None  # the next observations themselves (``Config.obs_embed_dim`` > 0)


def replay_segment(
    params: dict,
    nets: AgentNets,
    z,
    u_enc,
    u_dyn,
    cells,
    first,
    map_size: int,
    config: Config,
    init_map: neural_map.MapState | None = None,
    max_init_cells: int | None = None,
    post: PostStep | None = None,
    plan: neural_map.SegmentPlan | None = None,
    obs: jax.Array | None = None,
):
    """Steps 3-6 for a whole segment [T] of one agent at once (``neural_map.segment_replay``;
    ``plan`` = ``segment_plan(...)`` of the same arguments, built here if None; ``obs`` [T, ...]
    the segment's observations, used only when ``config.obs_embed_dim`` > 0).

    Same numbers as running ``map_step`` over the segment from ``init_map`` (a fresh map if
    None), for every configuration but the literal ``"total"`` write (``sequential_writes``).
    With ``post`` also the value of ``post`` observation t read from the map after write t.
    Returns (logits [T, A], values [T], smooth [] (Eq. 23's mean over the segment: what the loss
    needs, at a fraction of the per-step cost), post values [T] or None).
    """
    if sequential_writes(config):
        raise ValueError(
            "replay_segment needs map_write_uncertainty='local' (the 'total' write is sequential)"
        )
    post_ctx = post_u_map = None
    if config.use_map:
        x = map_input(params, nets, z, obs, config)
        q = nets.query.apply({"params": params["query"]}, x)
        gamma = config.map_gamma if config.propagate_uncertainty else 0.0
        u_write = write_uncertainty(u_enc, u_dyn, None, config)
        feats = nets.proj.apply({"params": params["proj"]}, x)
        values = (1.0 - config.map_alpha) * (1.0 - u_write)[:, None] * feats
        if plan is None:
            plan = segment_plan(u_enc, u_dyn, cells, first, map_size, config, init_map, max_init_cells)
        reads = neural_map.segment_reads(
            plan, values, q, gamma, map_size, mode=config.map_read,
            post_queries=None if post is None else nets.query.apply(
                {"params": params["query"]}, map_input(params, nets, post.z, post.obs, config)
            ),
            post_index=None if post is None else post.index, per_step_smooth=False,
        )  # fmt: skip
        context, u_map, smooth = reads.context, reads.u_map, reads.smooth_mean
        post_ctx, post_u_map = reads.post_context, reads.post_u_map
    else:
        context = jnp.zeros(z.shape[:-1] + (config.feature_dim,), z.dtype)
        u_map = jnp.zeros(z.shape[:-1], z.dtype)
        smooth = jnp.zeros((), z.dtype)
        if post is not None:
            post_ctx = jnp.zeros(post.z.shape[:-1] + (config.feature_dim,), z.dtype)
            post_u_map = jnp.zeros(post.z.shape[:-1], z.dtype)
    u_tot = uncertainty.u_total(u_enc, u_dyn, u_map, config)
    logits, values_out = _heads(params, nets, z, context, u_tot, config, obs)
    post_values = None
    if post is not None:
        post_tot = uncertainty.u_total(post.u_enc, post.u_dyn, post_u_map, config)
        post_values = _heads(params, nets, post.z, post_ctx, post_tot, config, post.obs)[1]
    return logits, values_out, smooth, post_values


# --------------------------------------------------------------------- one agent step
@struct.dataclass
class ActorCarry:
    """Per-environment recurrent state carried between steps (leading axis = env)."""

    env_state: envs.EnvState
    obs: jax.Array
    map_state: neural_map.SlotMap  # the written cells only (``neural_map.SlotMap``: K = max_init_cells)
    prev_z: jax.Array
    prev_action: jax.Array
    first: jax.Array  # the current obs is an episode's first
    u_dyn: jax.Array  # U_dyn of the current obs, from the ensemble's prediction at the previous step


def map_size_for(config: Config) -> int:
    return config.resolved_map_size(config.env_params.size)


def max_init_cells(config: Config) -> int:
    """At most how many cells the map carried into a segment holds: one per step of the episode."""
    m = map_size_for(config)
    return min(m * m, int(config.env_params.max_steps))


def fresh_maps(config: Config, num_envs: int) -> neural_map.SlotMap:
    one = neural_map.init_slots(map_size_for(config), config.feature_dim, max_init_cells(config))
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (num_envs, *x.shape)), one)


def forward(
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
    nets = make_nets(config)
    # the latent the policy sees, in training and evaluation alike (config.policy_latent)
    k = key if config.policy_latent == "sample" else None
    if known_u_dyn:
        latent = world_model.encode(wm_params, c.obs, config, k)
        z, u_enc = latent.z, world_model.latent_u_enc(latent, config)
        u_dyn = jnp.where(c.first, 0.0, c.u_dyn)
    else:
        z, u_enc, u_dyn = perceive(wm_params, c.obs, c.prev_z, c.prev_action, c.first, k, config)
    m = map_size_for(config)
    map_state = neural_map.reset_where(c.map_state, c.first, m, config.feature_dim)
    cell = neural_map.cell_index(c.env_state.agent_pos, c.env_state.start_pos, m)
    map_state, out = map_step(
        agent_params, nets, map_state, cell, z, u_enc, u_dyn, updates_done, config, c.obs
    )
    return z, u_enc, u_dyn, cell, map_state, out


def act_fn(agent_params, wm_params, config, sampled: bool = False):
    """SHWM-NM policy step for ``run_episodes``, no epsilon, the latent of ``config.policy_latent``
    (the mean by default, as in training).

    Greedy (``sampled=False``, docs/design.md §5's ``eval``): the argmax of pi; the step's key goes to
    ``forward`` as is (it is used only for a sampled latent).  Sampled
    (``sampled=True``, ``eval_sampled``): the key is split in two, one for the latent and one
    for the action, drawn from ``distrax.Categorical(logits)`` (pi itself, not the
    epsilon-mixture of training).

    The carry is (map state, previous latent, previous action); aux holds the
    uncertainty components of each step and the map's mean feature norm.  A baseline's step is
    ``baselines.act_fn``'s.
    """
    if not config.uses_world_model:
        return baselines.act_fn(agent_params, wm_params, config, sampled)

    def act(carry, key, obs, env_state, first):
        map_state, prev_z, prev_action = carry
        c = ActorCarry(env_state, obs, map_state, prev_z, prev_action, first, jnp.float32(0))
        if sampled:
            k_z, k_act = jax.random.split(key)
        else:
            k_z, k_act = key, None  # greedy: the key exactly as before (the latent's only)
        z, u_enc, u_dyn, _, map_after, out = forward(agent_params, wm_params, c, k_z, jnp.int32(0), config)
        if sampled:
            action = distrax.Categorical(logits=out.logits).sample(seed=k_act).astype(jnp.int32)
        else:
            action = jnp.argmax(out.logits).astype(jnp.int32)
        aux = {
            "u_enc": u_enc,
            "u_dyn": u_dyn,
            "u_map": out.u_map,
            "u_total": out.u_total,
            "map_norm": out.map_norm,
        }
        return action, (map_after, z, action), aux

    return act


def carry_init(config, slots: bool = False):
    """(empty map, previous latent, previous action) of an episode's start; ``slots`` holds the map as
    a ``neural_map.SlotMap`` (its written cells only: the same numbers, far less memory per episode),
    else as the dense ``MapState`` that ``trajectory`` and ``policy`` show (a baseline's:
    ``baselines.carry_init``)."""
    if not config.uses_world_model:
        return baselines.carry_init(config)
    m = map_size_for(config)
    if slots:
        empty = neural_map.init_slots(m, config.feature_dim, max_init_cells(config))
    else:
        empty = neural_map.init(m, config.feature_dim)
    return (empty, jnp.zeros((config.latent_dim,)), jnp.int32(0))
