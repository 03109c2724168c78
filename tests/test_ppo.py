"""Phase 3: GAE, the epsilon mixture, the PPO loss (map replay, gradients), a bandit probe, variants."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from shwm_jax.core import agent, neural_map, ppo, world_model
from shwm_jax.core.config import get_preset

CFG = get_preset("smoke", num_envs=2, rollout_steps=6, num_minibatches=1).validate()


def numpy_gae(rewards, values, final_values, last_value, terminated, truncated, gamma, lam):
    t_len, n = rewards.shape
    adv = np.zeros((t_len, n))
    for e in range(n):
        acc = 0.0
        for t in reversed(range(t_len)):
            if terminated[t, e]:
                nv = 0.0
            elif truncated[t, e]:
                nv = final_values[t, e]
            else:
                nv = values[t + 1, e] if t + 1 < t_len else last_value[e]
            delta = rewards[t, e] + gamma * nv - values[t, e]
            done = terminated[t, e] or truncated[t, e]
            acc = delta + gamma * lam * (0.0 if done else 1.0) * acc
            adv[t, e] = acc
    return adv


def test_gae_matches_numpy_with_terminations_and_truncations():
    rng = np.random.default_rng(0)
    t_len, n = 12, 3
    rewards = rng.normal(size=(t_len, n)).astype(np.float32)
    values = rng.normal(size=(t_len, n)).astype(np.float32)
    final_values = rng.normal(size=(t_len, n)).astype(np.float32)
    last = rng.normal(size=(n,)).astype(np.float32)
    term = np.zeros((t_len, n), bool)
    trunc = np.zeros((t_len, n), bool)
    term[3, 0] = term[7, 1] = True
    trunc[5, 0] = trunc[11, 2] = trunc[2, 1] = True
    adv, ret = ppo.gae(*map(jnp.asarray, (rewards, values, final_values, last, term, trunc)), 0.99, 0.95)
    ref = numpy_gae(rewards, values, final_values, last, term, trunc, 0.99, 0.95)
    np.testing.assert_allclose(np.asarray(adv), ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(ret), ref + values, rtol=1e-5, atol=1e-5)
    # A truncation bootstraps from final_values: changing it changes that step's advantage only
    # through the bootstrapped value; a termination ignores it.
    fv2 = final_values.copy()
    fv2[3, 0] += 5.0  # terminated step: no effect
    adv2, _ = ppo.gae(*map(jnp.asarray, (rewards, values, fv2, last, term, trunc)), 0.99, 0.95)
    np.testing.assert_allclose(np.asarray(adv2), np.asarray(adv))
    fv2[5, 0] += 5.0  # truncated step: effect
    adv3, _ = ppo.gae(*map(jnp.asarray, (rewards, values, fv2, last, term, trunc)), 0.99, 0.95)
    assert abs(float(adv3[5, 0] - adv[5, 0]) - 0.99 * 5.0) < 1e-4


def test_epsilon_mixture_is_a_distribution_and_matches_log_prob():
    logits = jax.random.normal(jax.random.PRNGKey(0), (7, 4)) * 3
    eps = jnp.linspace(0.0, 1.0, 7)
    p = agent.mixture_probs(logits, eps)
    np.testing.assert_allclose(np.asarray(p.sum(-1)), 1.0, rtol=1e-6)
    for a in range(4):
        lp = agent.behaviour_log_prob(logits, jnp.full((7,), a), eps)
        np.testing.assert_allclose(np.exp(np.asarray(lp)), np.asarray(p[:, a]), rtol=1e-5)
    # eps = 1 is uniform whatever the logits
    np.testing.assert_allclose(np.asarray(p[-1]), 0.25, rtol=1e-6)


def test_sample_action_frequencies_follow_the_mixture():
    logits = jnp.array([4.0, 0.0, 0.0, 0.0])
    eps = jnp.float32(0.4)
    keys = jax.random.split(jax.random.PRNGKey(1), 20000)
    acts = jax.vmap(lambda k: agent.sample_action(k, logits, eps))(keys)
    freq = np.bincount(np.asarray(acts), minlength=4) / len(keys)
    expect = np.asarray(agent.mixture_probs(logits, eps))
    np.testing.assert_allclose(freq, expect, atol=0.015)


def _next_values(state, init_map, traj, cfg=CFG):
    post = ppo.post_step(state.wm_params, traj, jax.random.PRNGKey(9), cfg)
    return ppo.replay(state.agent_params, init_map, traj, state.updates_done, cfg, post)[3]


@pytest.fixture(scope="module")
def rollout_data():
    obs_shape = (8, 8, 3)
    wm = world_model.init_world_model(jax.random.PRNGKey(3), CFG, obs_shape)
    state = ppo.init_ppo(jax.random.PRNGKey(4), wm, CFG)
    init_map = state.actor.map_state
    state2, traj = jax.jit(ppo.rollout)(state, CFG)
    next_values = _next_values(state, init_map, traj)
    return state, init_map, traj, next_values, state2


def test_rollout_shapes_and_map_is_written(rollout_data):
    state, init_map, traj, next_values, state2 = rollout_data
    assert traj.z.shape == (CFG.rollout_steps, CFG.num_envs, CFG.latent_dim)
    assert next_values.shape == (CFG.rollout_steps, CFG.num_envs)
    raw = np.asarray(traj.u_total_raw)
    np.testing.assert_array_equal(np.asarray(traj.u_total), np.clip(raw, 0, 1))
    first = np.asarray(traj.first)
    # the pooled read: an empty map reads U_map = 1, a written one far less (literally ~0.99)
    np.testing.assert_allclose(np.asarray(traj.u_map)[first], 1.0, atol=1e-5)
    assert np.asarray(traj.u_map)[~first].max() < 0.9
    assert int(state2.actor.map_state.used.sum()) > 0  # the map is written
    assert (
        float(
            jnp.abs(neural_map.to_dense(jax.tree.map(lambda x: x[0], state2.actor.map_state)).features).sum()
        )
        > 0
    )
    # U_dyn is zero exactly on the first step of an episode.
    first = np.asarray(traj.first)
    assert np.all(np.asarray(traj.u_dyn)[first] == 0)
    assert np.all(np.asarray(traj.u_dyn)[~first] > 0)


def test_replay_reproduces_the_rollout(rollout_data):
    """Replaying the map recursion from the stored map gives the rollout's logits and values."""
    state, init_map, traj, next_values, _ = rollout_data
    logits, values, _, _ = ppo.replay(state.agent_params, init_map, traj, state.updates_done, CFG)
    blp = agent.behaviour_log_prob(logits, traj.action, traj.eps)
    np.testing.assert_allclose(np.asarray(blp), np.asarray(traj.behav_logp), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(values), np.asarray(traj.value), rtol=1e-4, atol=1e-5)
    # the bootstrap value of s_{t+1} (map after the write at t) is the rollout's value at t+1
    cont = ~np.asarray(traj.terminated | traj.truncated)[:-1]
    assert cont.sum() > 0
    np.testing.assert_allclose(
        np.asarray(next_values)[:-1][cont], np.asarray(traj.value)[1:][cont], rtol=1e-4, atol=1e-5
    )


def test_ppo_loss_gradients_reach_projection_and_query(rollout_data):
    state, init_map, traj, next_values, _ = rollout_data
    rewards = traj.reward + CFG.eta * traj.u_total
    adv, targets = ppo.gae(
        rewards,
        traj.value,
        next_values,
        next_values[-1],
        traj.terminated,
        traj.truncated,
        CFG.discount,
        CFG.gae_lambda,
    )
    grads, _ = jax.grad(ppo.ppo_loss, has_aux=True)(
        state.agent_params, init_map, traj, adv, targets, state.updates_done, CFG
    )
    for name in ("proj", "query", "policy", "value"):
        norm = float(optax.tree.norm(grads[name]))
        assert np.isfinite(norm) and norm > 0, name


def test_clipped_objective_improves_a_bandit():
    """A one-step bandit through ppo_loss: action 2 has advantage +1, the rest -1."""
    cfg = CFG.replace(ent_coef=0.0, vf_coef=0.0, map_smooth_weight=0.0)
    params = agent.init_agent_params(jax.random.PRNGKey(0), cfg)
    t_len, n = 8, 4
    z = jax.random.normal(jax.random.PRNGKey(1), (t_len, n, cfg.latent_dim))
    actions = jnp.tile(jnp.arange(4), (t_len, 1))[:, :n]
    m = agent.map_size_for(cfg)
    one = neural_map.init(m, cfg.feature_dim)
    maps = jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *x.shape)), one)
    zeros = jnp.zeros((t_len, n))
    eps = jnp.full((t_len, n), 0.1)
    cells = jnp.full((t_len, n, 2), m // 2, jnp.int32)
    fields = dict.fromkeys(ppo.Transition._fields, zeros)
    fields.update(z=z, cell=cells, first=jnp.ones((t_len, n), bool), action=actions, eps=eps)
    fields.update(terminated=zeros > 0, truncated=zeros > 0)
    traj0 = ppo.Transition(**fields)
    logits, values, _, _ = ppo.replay(params, maps, traj0, 0, cfg)
    blp = agent.behaviour_log_prob(logits, actions, eps)
    traj = traj0._replace(behav_logp=blp, value=values)
    adv = jnp.where(actions == 2, 1.0, -1.0)
    opt = optax.adam(1e-3)
    opt_state = opt.init(params)

    def prob2(p):
        lg = ppo.replay(p, maps, traj, 0, cfg)[0]
        return float(jnp.mean(jax.nn.softmax(lg)[..., 2]))

    before = prob2(params)
    step = jax.jit(lambda p, s: jax.grad(ppo.ppo_loss, has_aux=True)(p, maps, traj, adv, zeros, 0, cfg)[0])
    for _ in range(5):
        g = step(params, opt_state)
        upd, opt_state = opt.update(g, opt_state, params)
        params = optax.apply_updates(params, upd)
    after = prob2(params)
    assert after > before + 0.05, (before, after)


@pytest.mark.parametrize(
    "variant", ["no-map", "no-uncertainty-propagation", "no-ensemble", "no-bonus", "deterministic-latent"]
)
def test_variant_changes_what_it_says(variant, rollout_data):
    base_state, _, base, _, _ = rollout_data
    cfg = CFG.for_variant(variant).validate()
    wm = world_model.init_world_model(jax.random.PRNGKey(3), cfg, (8, 8, 3))
    state = ppo.init_ppo(jax.random.PRNGKey(4), wm, cfg)
    _, traj = jax.jit(ppo.rollout)(state, cfg)
    u_map, u_dyn, u_enc, eps = (np.asarray(x) for x in (traj.u_map, traj.u_dyn, traj.u_enc, traj.eps))
    first = np.asarray(traj.first)
    if variant == "no-map":
        assert np.all(u_map == 0) and np.all(np.asarray(traj.map_norm) == 0)
        assert np.all(u_enc > 0) and np.all(u_dyn[~first] > 0)
    elif variant == "no-uncertainty-propagation":
        expect = max(cfg.eps_min, cfg.eps_max)  # updates_done = 0
        np.testing.assert_allclose(eps, expect, rtol=1e-6)
        assert cfg.map_gamma == 0.0 and np.all(u_map > 0)
    elif variant == "no-ensemble":
        assert cfg.ensemble_size == 1 and np.all(u_dyn == 0) and np.all(u_map > 0)
    elif variant == "no-bonus":
        assert cfg.eta == 0.0 and CFG.eta > 0
        np.testing.assert_allclose(u_dyn, np.asarray(base.u_dyn))  # same world model, same data
    elif variant == "deterministic-latent":
        assert np.all(u_enc == 0) and np.all(u_dyn[~first] > 0)
    # The full agent has all components active.
    assert np.all(np.asarray(base.u_enc) > 0) and np.all(np.asarray(base.u_map) > 0)


@pytest.mark.parametrize("mode", ["mean", "sample"])
def test_policy_latent_is_the_same_kind_in_training_and_evaluation(mode, rollout_data):
    """``policy_latent`` picks the z of the policy input in the rollout and in greedy evaluation."""
    state = rollout_data[0]
    cfg = CFG.replace(policy_latent=mode)
    _, traj = jax.jit(ppo.rollout)(state, cfg)
    # the rollout starts from the carried runner state: re-encode its observations to compare
    actor = state.actor
    mean = world_model.encode(state.wm_params, actor.obs, cfg).z
    z0 = np.asarray(traj.z[0])
    if mode == "mean":
        np.testing.assert_allclose(z0, np.asarray(mean), rtol=1e-5, atol=1e-6)
    else:
        d = CFG.det_dim
        np.testing.assert_allclose(z0[:, :d], np.asarray(mean)[:, :d], rtol=1e-5, atol=1e-6)
        assert np.abs(z0[:, d:] - np.asarray(mean)[:, d:]).min() > 0  # s is a sample, not mu
    # greedy evaluation's step: the same observation under two keys gives the same z only for "mean"

    act = agent.act_fn(state.agent_params, state.wm_params, cfg)
    carry = agent.carry_init(cfg)
    env_state0 = jax.tree.map(lambda x: x[0], actor.env_state)
    z_a, z_b = (act(carry, jax.random.PRNGKey(k), actor.obs[0], env_state0, True)[1][1] for k in (0, 1))
    assert np.array_equal(np.asarray(z_a), np.asarray(z_b)) == (mode == "mean")
    d = cfg.det_dim
    np.testing.assert_allclose(np.asarray(z_a)[:d], np.asarray(mean)[0, :d], rtol=1e-4, atol=1e-5)


def test_policy_latent_is_validated():
    with pytest.raises(ValueError, match="policy_latent"):
        CFG.replace(policy_latent="median").validate()


def test_episode_stats_count_an_episode_once_in_the_segment_where_it_ends():
    from collections import namedtuple

    Segment = namedtuple("Segment", "terminated truncated episode_return episode_length")

    def segment(ends):
        t, n = 4, 3
        arr = {k: np.zeros((t, n), d) for k, d in (("term", bool), ("trunc", bool), ("ret", np.float32))}
        length = np.zeros((t, n), np.float32)
        for (tt, e), (kind, ret, ln) in ends.items():
            arr[kind][tt, e], arr["ret"][tt, e], length[tt, e] = True, ret, ln
        return Segment(*(jnp.asarray(x) for x in (arr["term"], arr["trunc"], arr["ret"], length)))

    # segment 1: env 0 succeeds at t=1 (2 steps); env 1's episode runs on; env 2 times out at t=3
    s1 = segment({(1, 0): ("term", 10.0, 2), (3, 2): ("trunc", -0.04, 4)})
    # segment 2: env 1's episode, begun in segment 1, succeeds at t=2 after 7 steps in all
    s2 = segment({(2, 1): ("term", 9.94, 7)})
    a, b = (jax.jit(ppo.episode_stats)(x) for x in (s1, s2))
    assert int(a["episodes"]) == 2 and int(a["episodes_cut"]) == 2  # envs 0 (new episode) and 1 run on
    assert float(a["success_rate"]) == pytest.approx(1 / 2)
    assert float(a["episode_length"]) == pytest.approx(3.0)
    assert int(b["episodes"]) == 1 and float(b["success_rate"]) == 1.0  # counted once, where it ends
    assert float(b["episode_return"]) == pytest.approx(9.94, rel=1e-6) and float(b["episode_length"]) == 7


def test_u_total_health_counts_only_clipped_steps_after_the_first():
    raw = jnp.array([[1.3, 0.95], [1.0, 0.42], [1.2, 0.05]])  # [T=3, E=2]
    first = jnp.array([[True, True], [False, False], [False, False]])
    h = ppo.u_total_health(ppo.Transition(**{**dict.fromkeys(ppo.Transition._fields), "u_total_raw": raw,
                                              "first": first}))  # fmt: skip
    # non-first steps: 1.0 (exact, not clipped), 0.42, 1.2 (clipped), 0.05 -> 1 of 4
    assert float(h["u_total_clip_frac"]) == pytest.approx(0.25)
    assert float(h["u_total_hist_clip"]) == pytest.approx(0.25)
    assert float(h["u_total_hist_9"]) == pytest.approx(0.25)  # the exact 1.0 falls in the top bin
    assert float(h["u_total_hist_4"]) == pytest.approx(0.25) and float(h["u_total_hist_0"]) == pytest.approx(
        0.25
    )
    total = sum(float(h[f"u_total_hist_{i}"]) for i in range(ppo.U_TOTAL_BINS)) + float(
        h["u_total_hist_clip"]
    )
    assert total == pytest.approx(1.0)


@pytest.fixture(scope="module")
def two_segments():
    """Two consecutive rollouts of 2 envs x 6 steps on Rooms-13x13 (100-step episodes): every
    episode of the first segment runs on into the second."""
    cfg = get_preset("smoke", env_id="GridNav-Rooms-13x13", num_envs=2, rollout_steps=6,
                     num_minibatches=1).validate()  # fmt: skip
    wm = world_model.init_world_model(jax.random.PRNGKey(3), cfg, (13, 13, 4))
    s0 = ppo.init_ppo(jax.random.PRNGKey(5), wm, cfg)
    roll = jax.jit(ppo.rollout, static_argnums=1)
    s1, t1 = roll(s0, cfg)
    s2, t2 = roll(s1, cfg)
    return cfg, s0, s1, t1, s2, t2


def test_runner_state_carries_episodes_across_segments(two_segments):
    cfg, s0, s1, t1, s2, t2 = two_segments
    assert not np.any(np.asarray(t1.terminated | t1.truncated))  # nothing ends in 6 of 100 steps
    assert np.all(np.asarray(t2.first)[0] == False)  # noqa: E712  the episode goes on
    np.testing.assert_array_equal(np.asarray(s1.actor.env_state.time), cfg.rollout_steps)
    np.testing.assert_array_equal(np.asarray(s2.actor.env_state.time), 2 * cfg.rollout_steps)
    assert int(s1.actor.map_state.used.sum()) > 0
    # U_dyn of segment 2's first step is the ensemble's prediction from segment 1's last step
    np.testing.assert_allclose(np.asarray(t2.u_dyn[0]), np.asarray(t1.u_dyn_next[-1]), rtol=1e-6)


def _dense_replay(params, init_map, traj, cfg):
    """Step-by-step reference: agent.map_step on the dense map, from the stored map."""
    nets = agent.make_nets(cfg)
    init_map = jax.vmap(neural_map.to_dense)(init_map)  # the rollout's slot maps as dense maps

    def one(ms, x):
        ms = neural_map.reset_where(ms, x.first)
        ms, out = agent.map_step(params, nets, ms, x.cell, x.z, x.u_enc, x.u_dyn, 0, cfg)
        return ms, (out.logits, out.value)

    _, (logits, values) = jax.lax.scan(lambda ms, x: jax.vmap(one)(ms, x), init_map, traj)
    return logits, values


def test_segment_spanning_episode_replays_like_the_dense_scan_with_gradients(two_segments):
    cfg, s0, s1, t1, s2, t2 = two_segments
    init_map = s1.actor.map_state  # what segment 2 starts from
    logits, values, _, _ = ppo.replay(s1.agent_params, init_map, t2, 0, cfg)
    d_logits, d_values = _dense_replay(s1.agent_params, init_map, t2, cfg)
    blp = agent.behaviour_log_prob(logits, t2.action, t2.eps)
    np.testing.assert_allclose(np.asarray(blp), np.asarray(t2.behav_logp), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(values), np.asarray(t2.value), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(logits), np.asarray(d_logits), rtol=1e-4, atol=1e-5)
    # a fresh map would read differently: the carried one matters
    fresh = agent.fresh_maps(cfg, cfg.num_envs)
    assert float(jnp.abs(ppo.replay(s1.agent_params, fresh, t2, 0, cfg)[1] - values).max()) > 1e-4
    w = jax.random.normal(jax.random.PRNGKey(0), logits.shape)

    def loss_closed(p):
        lg, v, _, _ = ppo.replay(p, init_map, t2, 0, cfg)
        return jnp.sum(lg * w) + jnp.sum(v)

    def loss_dense(p):
        lg, v = _dense_replay(p, init_map, t2, cfg)
        return jnp.sum(lg * w) + jnp.sum(v)

    gc, gd = jax.grad(loss_closed)(s1.agent_params), jax.grad(loss_dense)(s1.agent_params)
    for name in ("proj", "query", "policy", "value"):
        assert float(optax.tree.norm(gd[name])) > 0, name
    for a, b in zip(jax.tree.leaves(gd), jax.tree.leaves(gc), strict=True):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=2e-3, atol=2e-5)


def test_a_segment_that_ends_every_episode_starts_the_next_like_a_reset():
    """The paper preset (one env, rollout = max_steps): when the segment's last step ends the
    episode, the carried runner state starts the next segment exactly as the old per-update reset
    did: a fresh episode and an empty map, whatever the stored map holds."""
    cfg = get_preset("smoke", num_envs=2, rollout_steps=6, num_minibatches=1).validate()
    wm = world_model.init_world_model(jax.random.PRNGKey(3), cfg, (8, 8, 3))
    s0 = ppo.init_ppo(jax.random.PRNGKey(6), wm, cfg)
    # every episode is 44 steps old: it times out on the segment's last step unless it succeeds earlier
    env_state = s0.actor.env_state.replace(time=jnp.full((2,), 50 - cfg.rollout_steps, jnp.int32))
    s0 = s0.replace(actor=s0.actor.replace(env_state=env_state, first=jnp.zeros((2,), bool)))
    roll = jax.jit(ppo.rollout, static_argnums=1)
    s1, t1 = roll(s0, cfg)
    s2, t2 = roll(s1, cfg)
    ended = np.asarray(t1.truncated[-1])
    assert ended.any() and int(s1.actor.map_state.used.sum()) > 0  # the stored map is not empty
    np.testing.assert_array_equal(np.asarray(t2.first[0]), ended)
    np.testing.assert_allclose(np.asarray(t2.u_map[0])[ended], 1.0, atol=1e-5)  # an empty map
    fresh = agent.fresh_maps(cfg, cfg.num_envs)
    carried = ppo.replay(s1.agent_params, s1.actor.map_state, t2, 0, cfg)
    reset = ppo.replay(s1.agent_params, fresh, t2, 0, cfg)
    for a, b in zip(carried[:2], reset[:2], strict=True):  # logits [T, B, A] and values [T, B]
        np.testing.assert_array_equal(np.asarray(a)[:, ended], np.asarray(b)[:, ended])
    # the closed form's Eq. 23 term: one mean per env and segment [B]
    assert carried[2].shape == (cfg.num_envs,)
    np.testing.assert_array_equal(np.asarray(carried[2])[ended], np.asarray(reset[2])[ended])


@pytest.mark.parametrize("joint", [False, True])
def test_joint_training_trains_the_world_model_only_when_on(joint):
    cfg = CFG.replace(joint_training=joint).validate()
    wm = world_model.init_world_model(jax.random.PRNGKey(3), cfg, (8, 8, 3))
    s0 = ppo.init_ppo(jax.random.PRNGKey(4), wm, cfg)
    s1, metrics = jax.jit(ppo.update, static_argnums=1)(s0, cfg)
    changed = {
        name: float(optax.tree.norm(jax.tree.map(lambda a, b: a - b, s1.wm_params[name], wm[name])))
        for name in wm
    }
    if joint:
        assert all(v > 0 for v in changed.values()), changed  # encoder, decoder, ensemble, reward head
        n = min(cfg.wm_batch_size, cfg.rollout_steps * cfg.num_envs)
        assert np.isfinite(float(metrics["wm_loss"])) and float(metrics["wm_valid"]) == n
        # and the next rollout encodes with the updated world model
        s2, traj = jax.jit(ppo.rollout, static_argnums=1)(s1, cfg)
        z_new = world_model.encode(s1.wm_params, s1.actor.obs, cfg).z
        np.testing.assert_allclose(np.asarray(traj.z[0]), np.asarray(z_new), rtol=1e-5, atol=1e-6)
    else:
        assert all(v == 0 for v in changed.values()), changed
        assert "wm_loss" not in metrics and s1.wm_opt_state is None


@pytest.mark.parametrize(("rollout_steps", "variant"), [(6, "shwm-nm"), (6, "no-map"), (120, "shwm-nm")])
def test_bootstrap_values_equal_the_value_of_every_next_observation(rollout_steps, variant):
    """GAE's next values come from the rollout's own values where the episode goes on, and from
    encoding + reading only the truncations and the segment end (``bootstrap_slots``): the same
    numbers as valuing every step's next observation.  120 steps of 50-step episodes truncate up to
    3 times per env; the 6-step segment truncates mid-segment in one env only."""
    cfg = get_preset("smoke", num_envs=2, rollout_steps=rollout_steps, num_minibatches=1)
    cfg = cfg.for_variant(variant).validate()
    assert ppo.bootstrap_slots(cfg) == (2 if rollout_steps == 6 else 4)
    wm = world_model.init_world_model(jax.random.PRNGKey(3), cfg, (8, 8, 3))
    s0 = ppo.init_ppo(jax.random.PRNGKey(7), wm, cfg)
    if rollout_steps == 6:  # env 0 is 47 steps old: it times out at step 2 unless it succeeds first
        env_state = s0.actor.env_state.replace(time=jnp.array([47, 0], jnp.int32))
        s0 = s0.replace(actor=s0.actor.replace(env_state=env_state, first=jnp.zeros((2,), bool)))
    s1, traj = jax.jit(ppo.rollout, static_argnums=1)(s0, cfg)
    trunc = np.asarray(traj.truncated)
    assert trunc[:-1].any()  # a truncation before the segment end is exercised
    key = jax.random.PRNGKey(9)
    sparse = ppo.bootstrap_values(s0.agent_params, wm, s0.actor.map_state, traj, key, 0, cfg)
    full = _next_values(s0, s0.actor.map_state, traj, cfg)
    keep = ~np.asarray(traj.terminated)
    np.testing.assert_allclose(np.asarray(sparse)[keep], np.asarray(full)[keep], rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("schedule", ["constant", "linear", "cosine"])
def test_lr_schedule_runs_over_the_phase(schedule):
    cfg = CFG.replace(lr_schedule=schedule, policy_lr=1e-3).validate()
    lr = ppo.learning_rate(cfg)
    steps = cfg.num_updates * cfg.ppo_epochs * cfg.num_minibatches
    if schedule == "constant":
        assert lr == pytest.approx(1e-3)
        return
    assert float(lr(0)) == pytest.approx(1e-3)
    assert float(lr(steps // 2)) == pytest.approx(5e-4, rel=1e-5)  # linear and cosine meet half-way
    assert float(lr(steps)) == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(ValueError, match="lr_schedule"):
        CFG.replace(lr_schedule="step").validate()


@pytest.mark.parametrize("map_input", ["z", "z+obs"])
def test_obs_embed_gives_the_heads_a_trainable_view_that_replays_like_the_rollout(map_input):
    """``obs_embed_dim`` > 0: the heads see ReLU(Dense(obs)) beside [z; c; U]; the paper's
    parameters are drawn exactly as without it, the rollout's logits/values are replayed (dense
    bootstrap included), PPO's gradient reaches the embedding, and a baseline refuses the field.
    ``map_input="z+obs"``: the map's write f and query see [z; the embedding] too, and replay alike."""
    cfg = CFG.replace(obs_embed_dim=16, map_input=map_input).validate()
    base = agent.init_agent_params(jax.random.PRNGKey(0), CFG)
    params = agent.init_agent_params(jax.random.PRNGKey(0), cfg)
    assert "obs_embed" not in base and params["obs_embed"]["Dense_0"]["kernel"].shape == (8 * 8 * 3, 16)
    width = cfg.latent_dim + (16 if map_input == "z+obs" else 0)
    assert params["proj"]["dense"]["kernel"].shape == (width, cfg.feature_dim)
    assert params["query"]["hidden"]["kernel"].shape[0] == width
    for name in base:  # the paper's parameters: the same draws (the heads' first layers are wider)
        if name not in ("policy", "value") and not (map_input == "z+obs" and name in ("proj", "query")):
            jax.tree.map(np.testing.assert_array_equal, params[name], base[name])
    wm = world_model.init_world_model(jax.random.PRNGKey(3), cfg, (8, 8, 3))
    state = ppo.init_ppo(jax.random.PRNGKey(4), wm, cfg)
    # env 0 is 47 steps old: it times out at step 2 unless it succeeds first (a mid-segment bootstrap)
    env_state = state.actor.env_state.replace(time=jnp.array([47, 0], jnp.int32))
    state = state.replace(actor=state.actor.replace(env_state=env_state, first=jnp.zeros((2,), bool)))
    init_map = state.actor.map_state
    _, traj = jax.jit(ppo.rollout, static_argnums=1)(state, cfg)
    assert traj.obs.shape == (6, 2, 8, 8, 3)

    @jax.jit
    def check(params, traj):
        logits, values, _, _ = ppo.replay(params, init_map, traj, state.updates_done, cfg)
        blp = agent.behaviour_log_prob(logits, traj.action, traj.eps)
        sparse = ppo.bootstrap_values(params, wm, init_map, traj, jax.random.PRNGKey(9), 0, cfg)
        post = ppo.post_step(wm, traj, jax.random.PRNGKey(9), cfg)
        full = ppo.replay(params, init_map, traj, state.updates_done, cfg, post)[3]
        grads, _ = jax.grad(ppo.ppo_loss, has_aux=True)(
            params, init_map, traj, jnp.ones_like(traj.reward), traj.value + 1.0, state.updates_done, cfg
        )
        return blp, values, sparse, full, optax.tree.norm(grads["obs_embed"])

    blp, values, sparse, full, grad_norm = check(state.agent_params, traj)
    np.testing.assert_allclose(np.asarray(blp), np.asarray(traj.behav_logp), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(values), np.asarray(traj.value), rtol=1e-4, atol=1e-5)
    assert np.asarray(traj.truncated)[:-1].any()
    keep = ~np.asarray(traj.terminated)
    np.testing.assert_allclose(np.asarray(sparse)[keep], np.asarray(full)[keep], rtol=1e-4, atol=1e-5)
    assert float(grad_norm) > 0  # PPO's gradient reaches the embedding
    # the observation changes pi with z, c and U fixed (the heads do see it)
    z, c, u = traj.z[0, 0], jnp.zeros((cfg.feature_dim,)), jnp.float32(0.5)
    nets = agent.make_nets(cfg)
    la = agent._heads(params, nets, z, c, u, cfg, traj.obs[0, 0])[0]
    lb = agent._heads(params, nets, z, c, u, cfg, jnp.zeros_like(traj.obs[0, 0]))[0]
    assert float(jnp.abs(la - lb).max()) > 0
    with pytest.raises(ValueError, match="obs_embed_dim"):
        CFG.for_variant("ppo-mlp").replace(obs_embed_dim=8).validate()
    with pytest.raises(ValueError, match="obs_embed_dim"):
        CFG.replace(obs_embed_dim=-1).validate()
    with pytest.raises(ValueError, match="map_input"):  # 'z+obs' needs the embedding
        CFG.replace(map_input="z+obs").validate()
    with pytest.raises(ValueError, match="map_input"):
        CFG.replace(obs_embed_dim=16, map_input="obs").validate()
