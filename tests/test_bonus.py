"""The bonus's three forms (``shwm_jax.core.bonus``, ``Config.bonus``; docs/design-choices.md,
"The bonus's form"): potential-based shaping telescopes over a real rollout's terminated episodes,
the non-episodic intrinsic return is cut by no episode end, on a chain where Eq. 27's bonus pays the
agent to avoid the goal both new forms prefer the goal, Eq. 27 is bit for bit the old formula, RND's
running statistics are numpy's moments, and bad values are refused."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from shwm_jax.core import bonus, ppo
from shwm_jax.core.config import BONUS_FORMS, INTRINSIC_FORMS, Config, get_preset

CFG = get_preset("smoke", num_envs=2, rollout_steps=6, num_minibatches=1).validate()


def fake_traj(reward, u_total, terminated, truncated, two_heads: bool, map_gain=None):
    """A ``ppo.Transition`` with the fields ``ppo.advantages`` reads ([T, E]); values all 0; U_dyn of
    each prediction (``u_dyn_next``, the ``"disagreement"`` form's signal) = ``u_total``."""
    value = jnp.zeros(reward.shape + ((2,) if two_heads else ()))
    fields = dict.fromkeys(ppo.Transition._fields)
    gain = jnp.zeros_like(jnp.asarray(reward, jnp.float32)) if map_gain is None else jnp.asarray(map_gain)
    fields.update(
        reward=jnp.asarray(reward, jnp.float32), u_total=jnp.asarray(u_total, jnp.float32),
        u_dyn_next=jnp.asarray(u_total, jnp.float32), terminated=jnp.asarray(terminated),
        truncated=jnp.asarray(truncated), value=value, map_gain=gain,
    )  # fmt: skip
    return ppo.Transition(**fields), jnp.zeros_like(value)


def random_walk(env_id: str, steps: int, num_envs: int, seed: int = 0):
    """terminated, truncated, first [T, E] of a uniform random policy on ``env_id`` (auto-reset)."""
    env, params = envs.make(env_id)
    n_act = envs.PRESETS[env_id].num_actions
    k_reset, k_run = jax.random.split(jax.random.PRNGKey(seed))
    _, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, num_envs), params)

    def step(state, key):
        k_act, k_env = jax.random.split(key)
        action = jax.random.randint(k_act, (num_envs,), 0, n_act)
        keys = jax.random.split(k_env, num_envs)
        _, state, _, term, trunc, _ = jax.vmap(env.step, in_axes=(0, 0, 0, None))(keys, state, action, params)
        return state, (term, trunc)

    _, (term, trunc) = jax.jit(lambda s: jax.lax.scan(step, s, jax.random.split(k_run, steps)))(state)
    term, trunc = np.asarray(term), np.asarray(trunc)
    first = np.concatenate([np.ones((1, num_envs), bool), (term | trunc)[:-1]], axis=0)
    return term, trunc, first


def test_potential_shaping_telescopes_to_minus_eta_phi0_on_every_terminated_episode():
    """(a) Ng et al. 1999 with Phi = 0 at termination: over every episode that starts and
    terminates within a real GridNav random-walk segment, sum_t gamma^t F_t = -eta * Phi(s_0)."""
    t_len, n_env = 300, 16
    term, trunc, first = random_walk("GridNav-Paper-8x8", t_len, n_env)
    phi = np.asarray(jax.random.uniform(jax.random.PRNGKey(1), (t_len, n_env)))
    eta, gamma = 0.1, 0.99
    f = np.asarray(jax.jit(bonus.potential_shaping)(jnp.asarray(phi), term, trunc, eta, gamma), np.float64)
    checked = 0
    for e in range(n_env):
        starts = np.flatnonzero(first[:, e])
        for t0 in starts:
            ends = np.flatnonzero((term | trunc)[t0:, e])
            if not ends.size or not term[t0 + ends[0], e]:
                continue  # still running at the segment end, or truncated
            t1 = t0 + ends[0]
            disc = gamma ** np.arange(t1 - t0 + 1)
            np.testing.assert_allclose((disc * f[t0 : t1 + 1, e]).sum(), -eta * phi[t0, e], atol=1e-5)
            checked += 1
    assert checked >= 20, checked  # a random walk reaches the 8x8 goal in about half its episodes
    # where the episode goes on, Phi(s_{t+1}) is the next step's U_total; after a truncation and at
    # the segment end, Phi(s_t) stands in: F = -eta (1 - gamma) Phi(s_t)
    nxt = np.asarray(bonus.next_potential(jnp.asarray(phi), term, trunc))
    go_on = ~(term | trunc)[:-1]
    np.testing.assert_array_equal(nxt[:-1][go_on], phi[1:][go_on])
    stand_in = trunc & ~term
    stand_in[-1] |= ~term[-1]
    assert trunc.any()
    np.testing.assert_array_equal(nxt[stand_in], phi[stand_in])
    np.testing.assert_array_equal(nxt[term], 0.0)


def test_termination_cuts_the_extrinsic_return_but_not_the_intrinsic_one():
    """(b) The non-episodic form (RND): with V = 0 and lambda = 1 the value targets are the discounted
    returns; a termination (or truncation) at step 3 cuts the extrinsic one and leaves the intrinsic
    return exactly as without any episode end."""
    t_len = 8
    cfg = CFG.replace(bonus="non-episodic", gae_lambda=1.0, eta=0.5, int_discount=0.9).validate()
    reward = np.ones((t_len, 1), np.float32)
    u = np.asarray(jax.random.uniform(jax.random.PRNGKey(2), (t_len, 1)))
    none = np.zeros((t_len, 1), bool)
    cut = none.copy()
    cut[3] = True
    stats = bonus.init_int_stats(1)
    fn = jax.jit(lambda tr, nv: ppo.advantages(tr, nv, stats, cfg))
    results = {}
    for name, term, trunc in (("none", none, none), ("terminated", cut, none), ("truncated", none, cut)):
        traj, nv = fake_traj(reward, u, term, trunc, two_heads=True)
        adv, targets, new_stats, metrics = fn(traj, nv)
        results[name] = (np.asarray(adv), np.asarray(targets))
    _, r_int = bonus.intrinsic_rewards(stats, jnp.asarray(u), cfg.int_discount)
    r_int = np.asarray(r_int)[:, 0]
    g, gi = 0.99, 0.9
    ret_int = [sum(gi ** (j - t) * r_int[j] for j in range(t, t_len)) for t in range(t_len)]
    for name in results:  # the intrinsic return: one stream, whatever ended
        np.testing.assert_allclose(results[name][1][:, 0, 1], ret_int, rtol=1e-5)
    ext_none = [sum(g ** (j - t) for j in range(t, t_len)) for t in range(t_len)]
    ext_cut = [sum(g ** (j - t) for j in range(t, 4)) if t <= 3 else ext_none[t] for t in range(t_len)]
    np.testing.assert_allclose(results["none"][1][:, 0, 0], ext_none, rtol=1e-5)
    np.testing.assert_allclose(results["terminated"][1][:, 0, 0], ext_cut, rtol=1e-5)
    np.testing.assert_allclose(results["truncated"][1][:, 0, 0], ext_cut, rtol=1e-5)  # V(s_4) = 0
    # the advantage is A_ext + eta * A_int
    adv, tg = results["terminated"]
    np.testing.assert_allclose(adv[:, 0], tg[:, 0, 0] + cfg.eta * tg[:, 0, 1], rtol=1e-5)


def chain_stream(policy: str, t_len: int, goal_steps: int, limit: int):
    """A chain MDP's stream of steps under ``policy``: "reach" walks to the goal in ``goal_steps``
    steps (reward 1, terminated) again and again; "avoid" never enters it and is truncated every
    ``limit`` steps.  Returns reward, terminated, truncated [T, 1]."""
    reward = np.zeros((t_len, 1), np.float32)
    term = np.zeros((t_len, 1), bool)
    trunc = np.zeros((t_len, 1), bool)
    if policy == "reach":
        term[goal_steps - 1 :: goal_steps] = True
        reward[term] = 1.0
    else:
        trunc[limit - 1 :: limit] = True
    return reward, term, trunc


@pytest.mark.parametrize("form", BONUS_FORMS)
def test_on_a_chain_eq27_pays_to_avoid_the_goal_and_the_new_forms_prefer_it(form):
    """(c) A chain whose goal, 5 steps away, pays 1 and ends the episode (step limit 50, U_total = 0.5
    in every state, eta = 0.1, gamma = 0.99).  The objective of the first step (V = 0, lambda = 1:
    ``ppo.advantages`` gives the discounted return) under Eq. 27 is larger for the policy that stays
    away from the goal (1.98 against 1.21); potential shaping and the non-episodic return rank
    reaching the goal first, and so does the map's gain (``"map-gain"``: the reaching policy writes a
    new cell each step, (1 - beta)(1 - u) = 0.35; the avoiding one goes back and forth between two
    cells, whose gains fall by beta = 0.3 a visit), and the online disagreement (RND's scheme on
    U_dyn, here = U_total)."""
    t_len, goal_steps, limit, u = 200, 5, 50, 0.5
    joint = form == "disagreement"  # it needs the ensemble trained on (Config.validate)
    cfg = CFG.replace(bonus=form, eta=0.1, gae_lambda=1.0, joint_training=joint).validate()
    two = form in INTRINSIC_FORMS
    stats = bonus.init_int_stats(1) if two else None
    value = {}
    for policy in ("reach", "avoid"):
        reward, term, trunc = chain_stream(policy, t_len, goal_steps, limit)
        ends = np.asarray(term | trunc)[:, 0]
        t_in = np.zeros(t_len, int)  # each step's index in its episode
        for t in range(1, t_len):
            t_in[t] = 0 if ends[t - 1] else t_in[t - 1] + 1
        visit = t_in if policy == "reach" else t_in // 2  # the how-manieth visit of its cell, from 0
        gain = 0.7 * (1 - u) * 0.3 ** np.where(policy == "reach", 0, visit)
        traj, nv = fake_traj(
            reward, np.full((t_len, 1), u), term, trunc, two_heads=two, map_gain=gain[:, None]
        )
        adv, *_ = jax.jit(lambda tr, nv: ppo.advantages(tr, nv, stats, cfg))(traj, nv)
        value[policy] = float(adv[0, 0])
    g = 0.99
    if form == "eq27":  # the closed forms: the bonus of every step alive, + the goal's reward
        reach = sum(g**t * cfg.eta * u for t in range(goal_steps)) + g ** (goal_steps - 1)
        avoid = sum(g**t * cfg.eta * u for t in range(limit))
        assert value["reach"] == pytest.approx(reach, rel=1e-5)
        assert value["avoid"] == pytest.approx(avoid, rel=1e-5)
        assert value["avoid"] > value["reach"] + 0.5, value  # Eq. 27 pays for staying alive
    else:
        assert value["reach"] > value["avoid"] + 0.5, value
    if form == "potential":  # the telescoped sums: -eta Phi(s_0) at the goal, the stand-in at the limit
        assert value["reach"] == pytest.approx(g ** (goal_steps - 1) - cfg.eta * u, rel=1e-5)
        assert value["avoid"] == pytest.approx(cfg.eta * u * (g**limit - 1), rel=1e-4)


def test_eq27_is_bit_for_bit_the_old_formula():
    """(d) ``"eq27"``: the rewards and GAE of ``ppo.advantages`` are the old update's
    ``gae(r + eta * U_total, ...)`` exactly, and nothing else changes (no second value head, no
    normalisation state)."""
    t_len, n = 16, 4
    ks = jax.random.split(jax.random.PRNGKey(5), 5)
    reward = jax.random.normal(ks[0], (t_len, n))
    u = jax.random.uniform(ks[1], (t_len, n))
    term = jax.random.uniform(ks[2], (t_len, n)) < 0.1
    trunc = (jax.random.uniform(ks[3], (t_len, n)) < 0.1) & ~term
    traj, _ = fake_traj(reward, u, term, trunc, two_heads=False)
    traj = traj._replace(value=jax.random.normal(ks[4], (t_len, n)))
    nv = jax.random.normal(jax.random.PRNGKey(6), (t_len, n))
    cfg = CFG  # the default form
    assert cfg.bonus == "eq27"

    def old(traj, nv, cfg):
        rewards = traj.reward + cfg.eta * traj.u_total
        return ppo.gae(
            rewards, traj.value, nv, nv[-1], traj.terminated, traj.truncated, cfg.discount, cfg.gae_lambda
        )

    def new(traj, nv, cfg):
        adv, targets, stats, metrics = ppo.advantages(traj, nv, None, cfg)
        assert stats is None and metrics == {}
        return adv, targets

    for a, b in zip(jax.jit(old)(traj, nv, cfg), jax.jit(new)(traj, nv, cfg), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    r_old = jax.jit(lambda r, u, e: r + e * u)(reward, u, cfg.eta)
    r_new = jax.jit(lambda r, u: bonus.episodic_rewards(r, u, term, trunc, cfg))(reward, u)
    np.testing.assert_array_equal(np.asarray(r_old), np.asarray(r_new))
    from shwm_jax.core import agent, world_model

    params = agent.init_agent_params(jax.random.PRNGKey(0), cfg)
    assert "value_int" not in params
    wm = world_model.init_world_model(jax.random.PRNGKey(3), cfg, (8, 8, 3))
    assert ppo.init_ppo(jax.random.PRNGKey(4), wm, cfg).int_stats is None


def test_running_stats_are_numpys_moments_of_the_forward_filter():
    """(e) RND's reward forward filter (never reset) and running mean/var over several segments equal
    numpy's on the concatenated stream; the intrinsic reward is U_total / that std."""
    n_env, t_len, segments, gamma = 3, 7, 4, 0.9
    u = np.asarray(jax.random.uniform(jax.random.PRNGKey(7), (segments, t_len, n_env)), np.float64)
    stats = bonus.init_int_stats(n_env)
    step = jax.jit(bonus.intrinsic_rewards)
    rff_np, seen = np.zeros(n_env), []
    for s in range(segments):
        stats, r_int = step(stats, jnp.asarray(u[s], jnp.float32), gamma)
        for t in range(t_len):
            rff_np = gamma * rff_np + u[s, t]
            seen.append(rff_np.copy())
        allv = np.concatenate(seen)
        assert float(stats.count) == allv.size
        np.testing.assert_allclose(float(stats.mean), allv.mean(), rtol=1e-5)
        np.testing.assert_allclose(float(stats.var), allv.var(), rtol=1e-4)
        np.testing.assert_allclose(np.asarray(stats.rff), rff_np, rtol=1e-5)
        np.testing.assert_allclose(np.asarray(r_int), u[s] / math.sqrt(allv.var()), rtol=1e-4)
    # Chan et al.'s combination itself, on batches of unequal sizes
    rng = np.random.default_rng(0)
    xs = [rng.normal(2.0, 3.0, size=k) for k in (1, 5, 17)]
    c, m, v = jnp.float32(0), jnp.float32(0), jnp.float32(1)
    for x in xs:
        c, m, v = bonus.update_moments(c, m, v, jnp.asarray(x, jnp.float32))
    allx = np.concatenate(xs)
    assert float(c) == allx.size
    np.testing.assert_allclose([float(m), float(v)], [allx.mean(), allx.var()], rtol=1e-5)


@pytest.mark.parametrize(
    ("field", "value", "needle"),
    [
        ("bonus", "eq28", "Config.bonus='eq28' is invalid; allowed: eq27, potential, non-episodic"),
        ("bonus", "", "Config.bonus='' is invalid; allowed: eq27, potential, non-episodic"),
        ("int_discount", 1.0, "Config.int_discount=1.0 is invalid; allowed: [0, 1)"),
        ("int_discount", -0.5, "Config.int_discount=-0.5 is invalid; allowed: [0, 1)"),
        ("int_discount", float("nan"), "Config.int_discount=nan is invalid; allowed: [0, 1)"),
    ],
)
def test_bad_bonus_values_are_refused_naming_them(field, value, needle):
    """(f) ``validate`` names the field, the value and what is allowed."""
    with pytest.raises(ValueError) as e:
        CFG.replace(**{field: value}).validate()
    assert needle in str(e.value)
    for form in BONUS_FORMS:  # every form is accepted (the online disagreement with joint training)
        CFG.replace(bonus=form, joint_training=form == "disagreement").validate()
    assert Config().bonus == "eq27" and Config().int_discount == 0.99


def test_a_baseline_refuses_a_bonus_form():
    cfg = CFG.for_variant("ppo-mlp")
    assert cfg.bonus == "eq27"
    needle = r"Config.bonus='potential' is invalid; allowed: 'eq27' for the baseline"
    with pytest.raises(ValueError, match=needle):
        cfg.replace(bonus="potential").validate()


# ------------------------------------------------------------------ the episodic map-gain form
def _gains(cells, u_write, map_size=9, slots=None):
    """g_t of writing ``cells`` [T, 2] with ``u_write`` [T] into a fresh map, dense and as slots."""
    from shwm_jax.core import neural_map

    def run(state):
        def step(st, x):
            cell, u = x
            before = neural_map.uncertainty_at(st, cell)
            st = neural_map.write(st, cell, jnp.ones((4,)), u, 0.5, 0.3)
            return st, before - neural_map.uncertainty_at(st, cell)

        return jax.lax.scan(step, state, (cells, u_write))

    dense = run(neural_map.init(map_size, 4))
    slot = run(neural_map.init_slots(map_size, 4, slots or len(cells)))
    return dense, slot


def test_map_gain_of_an_episode_is_bounded_by_the_maps_initial_uncertainty():
    """Random walks with random write uncertainties: the gains of each cell telescope, so an
    episode's sum is sum over written cells of (1 - U_end) <= the cells written <= the map's initial
    uncertainty (its cell count); the slot map gives the same gains as the dense one."""
    key = jax.random.PRNGKey(0)
    for _ in range(5):
        key, k1, k2 = jax.random.split(key, 3)
        cells = jax.random.randint(k1, (200, 2), 0, 9)
        u = jax.random.uniform(k2, (200,))
        (dense, g), (_, g_slot) = _gains(cells, u)
        np.testing.assert_allclose(np.asarray(g), np.asarray(g_slot), atol=1e-6)
        written = np.asarray(dense.written)
        end = np.asarray(dense.uncertainty)
        assert float(g.sum()) == pytest.approx(float((1.0 - end)[written].sum()), abs=1e-4)
        assert float(g.sum()) <= written.sum() <= 9 * 9


def test_map_gain_pays_a_policy_that_circles_visited_cells_nothing():
    """Two cells visited in turn for 100 steps: the gains fall geometrically (beta = 0.3) and the
    last 60 steps earn < 1e-6 together, while first visits earn (1 - beta)(1 - u)."""
    cells = jnp.asarray([[4, 4], [4, 5]] * 50, jnp.int32)
    u = jnp.full((100,), 0.2)
    (_, g), _ = _gains(cells, u)
    g = np.asarray(g)
    np.testing.assert_allclose(g[:2], (1 - 0.3) * (1 - 0.2), rtol=1e-6)
    assert g[40:].sum() < 1e-6 and g.sum() <= 2.0


def test_map_gain_rewards_enter_the_advantages():
    """``bonus="map-gain"``: the GAE's rewards are r + eta * g (the rollout's ``map_gain``), a variant
    without the map refuses the form, and the rollout's gains are > 0 on an episode's first step."""
    cfg = CFG.replace(bonus="map-gain", eta=0.5).validate()
    reward = jnp.zeros((4, 2))
    gain = jnp.asarray([[0.7, 0.0], [0.1, 0.7], [0.0, 0.0], [0.7, 0.2]])
    term = jnp.zeros((4, 2), bool)
    r = bonus.episodic_rewards(reward, jnp.zeros((4, 2)), term, term, cfg, gain)
    np.testing.assert_allclose(np.asarray(r), 0.5 * np.asarray(gain))
    with pytest.raises(ValueError, match="map_gain"):
        bonus.episodic_rewards(reward, jnp.zeros((4, 2)), term, term, cfg)
    with pytest.raises(ValueError, match="no map to gain from"):
        CFG.for_variant("no-map").replace(bonus="map-gain").validate()
    from shwm_jax.core import world_model

    wm = world_model.init_world_model(jax.random.PRNGKey(1), cfg, (8, 8, 3))
    state = ppo.init_ppo(jax.random.PRNGKey(2), wm, cfg)
    _, traj = jax.jit(ppo.rollout, static_argnums=1)(state, cfg)
    g, first = np.asarray(traj.map_gain), np.asarray(traj.first)
    assert (g[first] > 0.3).all() and (g >= -1e-6).all() and (g <= 1.0).all()
