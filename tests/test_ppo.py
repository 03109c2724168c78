"""Phase 3: GAE, the epsilon mixture, the PPO loss (map replay, gradients), a bandit probe, variants."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from shwm_jax import agent, neural_map, ppo, world_model
from shwm_jax.config import get_preset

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


@pytest.fixture(scope="module")
def rollout_data():
    obs_shape = (8, 8, 3)
    wm = world_model.init_world_model(jax.random.PRNGKey(3), CFG, obs_shape)
    state = ppo.init_ppo(jax.random.PRNGKey(4), wm, CFG)
    init_map = state.actor.map_state
    state2, traj, last = jax.jit(ppo.rollout)(state, CFG)
    return state, init_map, traj, last, state2


def test_rollout_shapes_and_map_is_written(rollout_data):
    state, init_map, traj, last, state2 = rollout_data
    assert traj.z.shape == (CFG.rollout_steps, CFG.num_envs, CFG.latent_dim)
    assert last.shape == (CFG.num_envs,)
    assert np.all(np.asarray(traj.u_total) >= 0) and np.all(np.asarray(traj.u_total) <= 1)
    assert float(jnp.abs(state2.actor.map_state.features).sum()) > 0  # the map is written
    # U_dyn is zero exactly on the first step of an episode.
    first = np.asarray(traj.first)
    assert np.all(np.asarray(traj.u_dyn)[first] == 0)
    assert np.all(np.asarray(traj.u_dyn)[~first] > 0)


def test_replay_reproduces_the_rollout(rollout_data):
    """Replaying the map recursion from the stored map gives the rollout's logits and values."""
    state, init_map, traj, last, _ = rollout_data
    logits, values, _ = ppo.replay(state.agent_params, init_map, traj, state.updates_done, CFG)
    blp = agent.behaviour_log_prob(logits, traj.action, traj.eps)
    np.testing.assert_allclose(np.asarray(blp), np.asarray(traj.behav_logp), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(values), np.asarray(traj.value), rtol=1e-4, atol=1e-5)


def test_ppo_loss_gradients_reach_projection_and_query(rollout_data):
    state, init_map, traj, last, _ = rollout_data
    rewards = traj.reward + CFG.eta * traj.u_total
    adv, targets = ppo.gae(
        rewards,
        traj.value,
        traj.final_value,
        last,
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
    m = ppo.map_size_for(cfg)
    one = neural_map.init(m, cfg.feature_dim)
    maps = jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *x.shape)), one)
    zeros = jnp.zeros((t_len, n))
    eps = jnp.full((t_len, n), 0.1)
    cells = jnp.full((t_len, n, 2), m // 2, jnp.int32)
    fields = dict.fromkeys(ppo.Transition._fields, zeros)
    fields.update(z=z, cell=cells, first=jnp.ones((t_len, n), bool), action=actions, eps=eps)
    fields.update(terminated=zeros > 0, truncated=zeros > 0)
    traj0 = ppo.Transition(**fields)
    logits, values, _ = ppo.replay(params, maps, traj0, 0, cfg)
    blp = agent.behaviour_log_prob(logits, actions, eps)
    traj = traj0._replace(behav_logp=blp, value=values)
    adv = jnp.where(actions == 2, 1.0, -1.0)
    opt = optax.adam(1e-3)
    opt_state = opt.init(params)

    def prob2(p):
        lg, _, _ = ppo.replay(p, maps, traj, 0, cfg)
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
    _, traj, _ = jax.jit(ppo.rollout)(state, cfg)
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
    _, traj, _ = jax.jit(ppo.rollout)(state, cfg)
    # the rollout's first observations are the fresh reset's: re-encode them to compare
    actor = ppo.init_actor(jax.random.split(state.key, 4)[1], cfg, cfg.num_envs)
    mean = world_model.encode(state.wm_params, actor.obs, cfg).z
    z0 = np.asarray(traj.z[0])
    if mode == "mean":
        np.testing.assert_allclose(z0, np.asarray(mean), rtol=1e-5, atol=1e-6)
    else:
        d = CFG.det_dim
        np.testing.assert_allclose(z0[:, :d], np.asarray(mean)[:, :d], rtol=1e-5, atol=1e-6)
        assert np.abs(z0[:, d:] - np.asarray(mean)[:, d:]).min() > 0  # s is a sample, not mu
    # greedy evaluation's step: the same observation under two keys gives the same z only for "mean"
    from shwm_jax import evaluate

    act = evaluate.agent_act_fn(state.agent_params, state.wm_params, cfg)
    carry = evaluate.agent_carry_init(cfg)
    env_state0 = jax.tree.map(lambda x: x[0], actor.env_state)
    z_a, z_b = (act(carry, jax.random.PRNGKey(k), actor.obs[0], env_state0, True)[1][1] for k in (0, 1))
    assert np.array_equal(np.asarray(z_a), np.asarray(z_b)) == (mode == "mean")
    d = cfg.det_dim
    np.testing.assert_allclose(np.asarray(z_a)[:d], np.asarray(mean)[0, :d], rtol=1e-4, atol=1e-5)


def test_policy_latent_is_validated():
    with pytest.raises(ValueError, match="policy_latent"):
        CFG.replace(policy_latent="median").validate()


def test_episode_stats_count_each_segments_first_episode():
    from collections import namedtuple

    Segment = namedtuple("Segment", "terminated truncated episode_return episode_length")
    t, n = 6, 4
    term = np.zeros((t, n), bool)
    trunc = np.zeros((t, n), bool)
    ret = np.zeros((t, n), np.float32)
    length = np.zeros((t, n), np.float32)
    term[1, 0], ret[1, 0], length[1, 0] = True, 10.0, 2  # success, then a new episode cut by the end
    trunc[2, 1], ret[2, 1], length[2, 1] = True, -0.03, 3  # first episode times out ...
    term[4, 1], ret[4, 1], length[4, 1] = True, 9.0, 2  # ... the second succeeds: not the first
    # env 2 never finishes (cut); env 3 succeeds on the segment's last step
    term[5, 3], ret[5, 3], length[5, 3] = True, 8.0, 6
    traj = Segment(
        terminated=jnp.asarray(term),
        truncated=jnp.asarray(trunc),
        episode_return=jnp.asarray(ret),
        episode_length=jnp.asarray(length),
    )
    s = jax.jit(ppo.episode_stats)(traj)
    assert float(s["success_rate"]) == pytest.approx(2 / 4)
    assert float(s["completed_success_rate"]) == pytest.approx(3 / 4)
    assert int(s["episodes"]) == 4 and int(s["episodes_cut"]) == 3
    assert float(s["episode_return"]) == pytest.approx((10 - 0.03 + 9 + 8) / 4, rel=1e-6)
    assert float(s["episode_length"]) == pytest.approx(13 / 4)
