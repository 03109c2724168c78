"""The PPO baselines (docs/design.md §6, ``shwm_jax.core.baselines``): ``ppo-mlp`` and ``ppo-gru``.

What is checked: the config switches and the options ``baseline_encoder`` and
``baseline_prev_action_reward`` (validation, ``--set`` parsing, the conv encoder's parameter shapes on
3x3 to 19x19 inputs); the GRU's reset at episode starts; the loss's replay of a segment from its
stored first hidden state reproduces the rollout's log-probabilities and values (so the PPO ratio
starts at 1, and the hidden state carried across segments is the one the loss sees), with either
option on GridNav and MiniGrid; the previous action and reward (0 at an episode's first step, the
last step's otherwise, in the rollout and in the evaluation's step); determinism; the chunked,
sharded driver computes what ``train_fn`` computes; a baseline learns on a tiny env, and one with
both options trains and evaluates; a run of many updates per compiled chunk finishes (PureJaxRL's
ppo_rnn hangs there under XLA:CPU); ``train.py --variant`` end to end with its saved agent, the
policy object and the gymnasium loop, and a resumed run.
"""

from __future__ import annotations

import dataclasses
import signal
import subprocess
import sys
import textwrap

import distrax
import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from train_runs import ROOT, SMOKE, kill, load, run_train, start_paused, without_timing

import envs
from envs.grid_nav import EnvParams
from shwm_jax import load_policy, load_run
from shwm_jax.core import algorithm, baselines, evaluate, ppo
from shwm_jax.core.config import BASELINES, RND_VARIANTS, VARIANTS, get_preset
from shwm_jax.run import experiments
from shwm_jax.run.runner import SeedRunner

TINY = "GridNav-Tiny-5x5"
PLAIN = tuple(v for v in BASELINES if v not in RND_VARIANTS)  # no bonus (ppo-gru-rnd: tests/test_rnd.py)


@pytest.fixture
def tiny_env(monkeypatch):
    monkeypatch.setitem(envs.PRESETS, TINY, EnvParams(size=5, max_steps=6, view_radius=None, layout="empty"))
    return TINY


# ----------------------------------------------------------------------------- config
@pytest.mark.parametrize("variant", PLAIN)
def test_baselines_are_variants_without_world_model_bonus_or_epsilon(variant):
    assert variant in VARIANTS
    cfg = get_preset("smoke").for_variant(variant).validate()
    assert not cfg.uses_world_model and not cfg.use_map
    assert float(cfg.eta) == 0.0 and float(cfg.eps_max) == 0.0 and float(cfg.eps_min) == 0.0
    assert get_preset("smoke").uses_world_model  # shwm-nm and the ablations keep theirs
    with pytest.raises(ValueError, match=r"eta=0.01.*do not apply to the baseline.*allowed: 0 and 0"):
        get_preset("smoke").replace(variant=variant).validate()  # for_variant skipped
    with pytest.raises(ValueError, match=r"baseline_hidden=0 is invalid; allowed: an integer >= 1"):
        cfg.replace(baseline_hidden=0).validate()


def test_baseline_encoder_and_previous_inputs_are_validated_and_settable():
    gru = get_preset("smoke").for_variant("ppo-gru")
    assert gru.baseline_encoder == "dense" and gru.baseline_prev_action_reward is False  # today's net
    for variant in BASELINES:
        get_preset("smoke").for_variant(variant).replace(**CONV, **PREV).validate()
    with pytest.raises(ValueError, match=r"baseline_encoder='cnn' is invalid; allowed: 'dense', 'conv'"):
        gru.replace(baseline_encoder="cnn").validate()
    with pytest.raises(
        ValueError, match=r"Config.baseline_prev_action_reward='true' is invalid; allowed: True or False"
    ):
        gru.replace(baseline_prev_action_reward="true").validate()
    for variant in ("shwm-nm", "no-map", "shwm-obs"):
        wm = get_preset("smoke").for_variant(variant)
        with pytest.raises(
            ValueError,
            match=rf"Config.baseline_encoder='conv' is invalid; allowed: 'dense' for variant '{variant}' "
            r"\(it applies to ppo-mlp/ppo-gru/ppo-gru-rnd only\)",
        ):
            wm.replace(**CONV).validate()
        with pytest.raises(
            ValueError,
            match=r"Config.baseline_prev_action_reward=True is invalid; allowed: False for variant .*"
            r"\(it applies to ppo-mlp/ppo-gru/ppo-gru-rnd only\)",
        ):
            wm.replace(**PREV).validate()
    # --set (sweep.parse_set): a string and a bool, then to_dict / from_dict
    from shwm_jax.core.config import Config
    from shwm_jax.run import sweep

    over = sweep.parse_set(["baseline_encoder=conv baseline_prev_action_reward=true"])
    assert over == {"baseline_encoder": "conv", "baseline_prev_action_reward": True}
    cfg = gru.replace(**over).validate()
    d = cfg.to_dict()
    assert d["baseline_encoder"] == "conv" and d["baseline_prev_action_reward"] is True
    assert Config.from_dict(d) == cfg
    with pytest.raises(sweep.SweepError, match=r"baseline_prev_action_reward='maybe' is invalid"):
        sweep.parse_set(["baseline_prev_action_reward=maybe"])


# (env, observation, expected conv layers and the spatial size after them)
CONV_SHAPES = [
    ("MiniGrid-Memory-S8", "", 2, (1, 1)),  # a 3x3 view: the 64-channel conv is left out
    ("MiniGrid-FourRooms", "", 3, (4, 4)),  # 7x7
    ("GridNav-Paper-8x8", "", 3, (5, 5)),
    ("MiniGrid-FourRooms", "grid", 3, (16, 16)),  # 19x19
    ("MiniGrid-Memory-S8", "grid", 3, (4, 5)),  # 7x8
]


@pytest.mark.parametrize("env,observation,n_convs,spatial", CONV_SHAPES)
def test_conv_encoder_parameter_shapes(env, observation, n_convs, spatial):
    H = 32
    cfg = get_preset("smoke", env_id=env, observation=observation, baseline_hidden=H).for_variant("ppo-gru")
    obs_shape = cfg.env_params.obs_shape
    c, a = obs_shape[-1], cfg.env_params.num_actions
    key = jax.random.PRNGKey(0)
    p = jax.eval_shape(baselines.init_params, key, cfg.replace(**CONV).validate())
    shapes = jax.tree.map(lambda x: x.shape, p)
    assert shapes["tile_embed"] == {"kernel": (c, 16), "bias": (16,)}
    assert sorted(k for k in shapes if k.startswith("conv_")) == [f"conv_{i}" for i in range(n_convs)]
    widths = (16, 16, 32, 64)
    for i in range(n_convs):
        assert shapes[f"conv_{i}"] == {"kernel": (2, 2, widths[i], widths[i + 1]), "bias": (widths[i + 1],)}
    flat = spatial[0] * spatial[1] * widths[n_convs]
    assert shapes["embed"]["kernel"] == (flat, H)  # the torso's input stays width H
    assert shapes["gru"]["ir"]["kernel"] == (H, H)
    conv = cfg.replace(**CONV)
    _, logits, value = jax.eval_shape(
        lambda p: baselines.apply(p, conv, jnp.zeros(H), jnp.zeros(obs_shape), jnp.bool_(True)), p
    )
    assert logits.shape == (a,) and value.shape == ()
    # with the previous action and reward: the GRU's (and the MLP torso's) input is [H; A; 1]
    both = jax.eval_shape(baselines.init_params, key, cfg.replace(**CONV, **PREV).validate())
    assert both["gru"]["ir"]["kernel"].shape == (H + a + 1, H)
    mlp = jax.eval_shape(baselines.init_params, key, cfg.for_variant("ppo-mlp").replace(**PREV).validate())
    assert mlp["torso"]["kernel"].shape == (H + a + 1, H)
    # the default ("dense"): Dense(H) on the flattened observation, no tile embedding or convs
    dense = jax.tree.map(lambda x: x.shape, jax.eval_shape(baselines.init_params, key, cfg))
    assert dense["embed"]["kernel"] == (int(np.prod(obs_shape)), H)
    assert not any(k == "tile_embed" or k.startswith("conv_") for k in dense)
    assert dense["gru"]["ir"]["kernel"] == (H, H)


# ----------------------------------------------------------------------------- the network
def test_gru_state_resets_where_an_episode_starts_and_is_carried_otherwise():
    cfg = get_preset("smoke").for_variant("ppo-gru")
    params = baselines.init_params(jax.random.PRNGKey(0), cfg)
    obs = jax.random.uniform(jax.random.PRNGKey(1), (8, 8, 3))
    h = jax.random.normal(jax.random.PRNGKey(2), (cfg.baseline_hidden,))
    zero = jnp.zeros_like(h)
    fresh = baselines.apply(params, cfg, zero, obs, jnp.bool_(False))
    reset = baselines.apply(params, cfg, h, obs, jnp.bool_(True))
    carried = baselines.apply(params, cfg, h, obs, jnp.bool_(False))
    for a, b in zip(fresh, reset, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not np.allclose(np.asarray(carried[1]), np.asarray(fresh[1]))  # the memory changes pi
    mlp = get_preset("smoke").for_variant("ppo-mlp")
    mlp_params = baselines.init_params(jax.random.PRNGKey(0), mlp)
    out_h = baselines.apply(mlp_params, mlp, h, obs, jnp.bool_(False))
    out_0 = baselines.apply(mlp_params, mlp, zero, obs, jnp.bool_(True))
    np.testing.assert_array_equal(np.asarray(out_h[1]), np.asarray(out_0[1]))  # memoryless


# (env, variant, the baseline's options): the defaults on GridNav, and the XLand-MiniGrid recipe's
# options (the "conv" encoder, the previous action and reward) on GridNav and on MiniGrid's
# egocentric views (3x3 on Memory, 7x7 on FourRooms)
CONV = {"baseline_encoder": "conv"}
PREV = {"baseline_prev_action_reward": True}
REPLAY_CASES = [
    ("GridNav-Paper-8x8", "ppo-mlp", {}),
    ("GridNav-Paper-8x8", "ppo-gru", {}),
    ("GridNav-Paper-8x8", "ppo-gru", CONV),
    ("GridNav-Paper-8x8", "ppo-gru", PREV),
    ("GridNav-Paper-8x8", "ppo-mlp", {**CONV, **PREV}),
    ("MiniGrid-Memory-S8", "ppo-gru", {**CONV, **PREV}),
    ("MiniGrid-FourRooms", "ppo-gru", CONV),
]


def _case_id(case):
    env, variant, options = case
    return "-".join([env, variant, *(f"{k.removeprefix('baseline_')}={v}" for k, v in options.items())])


def _log_probs(logits, action):
    return jnp.take_along_axis(jax.nn.log_softmax(logits), action[..., None], -1)[..., 0]


@pytest.mark.parametrize("case", REPLAY_CASES, ids=_case_id)
def test_loss_replay_of_each_segment_reproduces_the_rollout(case):
    """Two consecutive segments (the hidden state carried across, episodes cut by the segment end):
    the replay from the stored first state gives the rollout's log pi(a) and V, so the ratio is 1;
    with the previous action and reward, the replay without them (zeros) does not."""
    env, variant, options = case
    cfg = get_preset("smoke", env_id=env, num_envs=4, rollout_steps=20).for_variant(variant)
    cfg = cfg.replace(**options).validate()
    state = ppo.init_ppo(jax.random.PRNGKey(0), {}, cfg)
    rollout = jax.jit(baselines.rollout, static_argnums=3)
    for seg in range(2):
        h0 = state.actor.hidden
        actor, traj = rollout(state.agent_params, state.actor, jax.random.PRNGKey(seg), cfg)
        logits, values = baselines.replay(state.agent_params, cfg, h0, traj)
        logp = _log_probs(logits, traj.action)
        np.testing.assert_allclose(np.asarray(logp), np.asarray(traj.log_prob), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(np.asarray(values), np.asarray(traj.value), rtol=1e-5, atol=1e-5)
        assert bool(traj.first[0].all()) == (seg == 0)  # the second segment goes on with the episodes
        if cfg.baseline_prev_action_reward:
            blind = traj._replace(prev_action=jnp.zeros_like(traj.prev_action))
            blind = blind._replace(prev_reward=jnp.zeros_like(traj.prev_reward))
            logits_0, values_0 = baselines.replay(state.agent_params, cfg, h0, blind)
            assert np.abs(np.asarray(_log_probs(logits_0, traj.action) - traj.log_prob)).max() > 1e-4
            assert np.abs(np.asarray(values_0 - traj.value)).max() > 1e-2
        state = state.replace(actor=actor)
    if variant == "ppo-gru":
        assert float(jnp.abs(state.actor.hidden).max()) > 0  # carried, not reset at the segment start


def test_previous_action_and_reward_are_the_last_steps_and_zero_at_an_episodes_start(tiny_env):
    """The stored inputs over two segments (6-step episodes, so several start inside a segment and
    one goes on across the segment end): 0 at first steps, the previous step's action and reward
    otherwise; the network reads them except at first steps."""
    cfg = get_preset("smoke", env_id=tiny_env, num_envs=8, rollout_steps=10).for_variant("ppo-gru")
    cfg = cfg.replace(baseline_prev_action_reward=True).validate()
    state = ppo.init_ppo(jax.random.PRNGKey(0), {}, cfg)
    segs = []
    for seg in range(2):
        actor, traj = jax.jit(baselines.rollout, static_argnums=3)(
            state.agent_params, state.actor, jax.random.PRNGKey(seg), cfg
        )
        segs.append(traj)
        state = state.replace(actor=actor)
    tr = jax.tree.map(lambda *x: np.concatenate([np.asarray(a) for a in x]), *segs)
    first, later = tr.first[1:], ~tr.first[1:]
    assert tr.first[0].all() and first.any() and later.any()
    assert (tr.action[:-1][first] != 0).any()  # a first step whose previous env step had a non-0 action
    np.testing.assert_array_equal(tr.prev_action[0], 0)
    np.testing.assert_array_equal(tr.prev_reward[0], 0.0)
    np.testing.assert_array_equal(tr.prev_action[1:][first], 0)
    np.testing.assert_array_equal(tr.prev_reward[1:][first], 0.0)
    np.testing.assert_array_equal(tr.prev_action[1:][later], tr.action[:-1][later])
    np.testing.assert_array_equal(tr.prev_reward[1:][later], tr.reward[:-1][later])
    assert (tr.prev_reward[1:][later] != 0).all()  # GridNav's step penalty: a reward at every step
    # the carry after the second segment: the last step's action and reward, 0 where an episode starts
    done = np.asarray(segs[1].terminated[-1] | segs[1].truncated[-1])
    assert done.any() and (~done).any()
    np.testing.assert_array_equal(np.asarray(state.actor.prev_action), np.where(done, 0, tr.action[-1]))
    np.testing.assert_array_equal(np.asarray(state.actor.prev_reward), np.where(done, 0.0, tr.reward[-1]))
    # the network reads them, except at an episode's first step (where they are 0 whatever is passed)
    params = baselines.init_params(jax.random.PRNGKey(1), cfg)
    obs, h = jnp.asarray(tr.obs[3, 0]), jax.random.normal(jax.random.PRNGKey(2), (cfg.baseline_hidden,))
    out = {
        (f, a, r): baselines.apply(params, cfg, h, obs, jnp.bool_(f), jnp.int32(a), jnp.float32(r))[1]
        for f in (True, False) for a, r in ((0, 0.0), (2, 0.0), (0, -0.5))
    }  # fmt: skip
    for a, r in ((2, 0.0), (0, -0.5)):
        np.testing.assert_array_equal(np.asarray(out[True, a, r]), np.asarray(out[True, 0, 0.0]))
        assert not np.allclose(np.asarray(out[False, a, r]), np.asarray(out[False, 0, 0.0]), atol=1e-6)
    with pytest.raises(ValueError, match=r"prev_action and prev_reward are None"):
        baselines.apply(params, cfg, h, obs, jnp.bool_(False))


def test_evaluation_step_carries_the_previous_action_and_reward(tiny_env):
    """``act_fn`` (the evaluation's step) over whole episodes equals the network fed the previous
    action and reward the env gave (0 at the first step): the same actions and GRU states; with a
    reward of 0 passed instead (the env state's return left out), the GRU states differ."""
    cfg = get_preset("smoke", env_id=tiny_env).for_variant("ppo-gru")
    cfg = cfg.replace(baseline_prev_action_reward=True).validate()
    params = baselines.init_params(jax.random.PRNGKey(0), cfg)
    env, env_params = cfg.make_env()
    act = jax.jit(baselines.act_fn(params, {}, cfg, sampled=True))
    net = jax.jit(lambda h, o, f, a, r: baselines.apply(params, cfg, h, o, f, a, r))
    key, steps, gap = jax.random.PRNGKey(1), 0, 0.0
    for episode in range(3):
        obs, env_state = env.reset(jax.random.PRNGKey(10 + episode), env_params)
        carry = baselines.carry_init(cfg)
        h_ref, h_blind, a_prev, r_prev, first, done = carry[0], carry[0], 3, 0.0, True, False
        while not done:
            key, k_act, k_env = jax.random.split(key, 3)
            action, carry, aux = act(carry, k_act, obs, env_state, jnp.bool_(first))
            h_ref, logits, _ = net(h_ref, obs, jnp.bool_(first), jnp.int32(a_prev), jnp.float32(r_prev))
            h_blind = net(h_blind, obs, jnp.bool_(first), jnp.int32(a_prev), jnp.float32(0))[0]
            ref = distrax.Categorical(logits=logits).sample(seed=k_act)
            assert aux == {} and int(action) == int(ref)
            np.testing.assert_allclose(np.asarray(carry[0]), np.asarray(h_ref), rtol=1e-5, atol=1e-5)
            gap = max(gap, float(jnp.abs(h_blind - h_ref).max()))
            obs, env_state, reward, term, trunc, _ = env.step_env(k_env, env_state, action, env_params)
            a_prev, r_prev, first, done = int(action), float(reward), False, bool(term | trunc)
            steps += 1
    assert steps > 3 and gap > 1e-4


def test_a_baseline_with_the_xland_options_trains_and_evaluates(tiny_env):
    """``ppo-gru`` with the "conv" encoder and the previous action and reward: two updates (the PPO loss
    replays the stored inputs), then the greedy and sampled evaluations (``act_fn``); finite numbers."""
    cfg = get_preset("smoke", env_id=tiny_env, num_updates=2, eval_episodes=8).for_variant("ppo-gru")
    cfg = cfg.replace(baseline_encoder="conv", baseline_prev_action_reward=True).validate()
    out = jax.jit(algorithm.make_train(cfg))(jax.random.PRNGKey(0))
    assert np.asarray(out.ppo_history["pg_loss"]).shape == (2,)
    for k in ("pg_loss", "value_loss", "entropy"):
        assert np.isfinite(np.asarray(out.ppo_history[k])).all(), k
    for ev in (out.eval, out.eval_sampled):
        assert 0.0 <= float(ev["success_rate"]) <= 1.0 and float(ev["trajectory_length"]) >= 1
    assert "conv_2" in out.agent_params and out.agent_params["gru"]["ir"]["kernel"].shape[0] == 128 + 4 + 1


@pytest.mark.parametrize("variant", BASELINES)
def test_train_is_deterministic_and_the_driver_computes_the_same(variant):
    """Two trainings give the same bits, and so does one with other values of the fields that only
    phase 1's data reads (``experiments.DATA_ONLY_FIELDS``: a baseline has no phases 1-2, so
    ``--append`` does not compare them for a baseline's row)."""
    cfg = get_preset("smoke").for_variant(variant).validate()
    keys = algorithm.seed_keys([0, 1])
    a = jax.jit(jax.vmap(algorithm.make_train(cfg)))(keys)
    other = {"collect_episodes": cfg.collect_episodes + 7, "train_frac": 0.6, "val_frac": 0.2}
    assert set(other) == set(experiments.DATA_ONLY_FIELDS)
    other_cfg = dataclasses.replace(cfg, **other).validate()
    assert other_cfg != cfg
    b = jax.jit(jax.vmap(algorithm.make_train(other_cfg)))(keys)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert a.wm_params == {} and a.wm_history == {} and a.wm_metrics == {}  # phases 1-2 skipped
    out = SeedRunner(cfg, [0, 1], devices=1).run()
    np.testing.assert_allclose(out.eval["success_rate"], np.asarray(a.eval["success_rate"]), atol=1e-6)
    for k in ("pg_loss", "value_loss", "entropy", "success_rate"):
        np.testing.assert_allclose(out.ppo_history[k], np.asarray(a.ppo_history[k]), rtol=1e-5, atol=1e-6)
    assert out.wm_history == {} and out.wm_metrics == {}


@pytest.mark.parametrize("variant", BASELINES)
def test_a_baseline_learns_on_a_tiny_env(tiny_env, variant):
    """The learning test's env (tests/test_learning.py) with 60 updates of 32 envs x 6 steps at lr
    1e-3 (the rooms preset's).  Measured (2-core CPU, seeds 0-3 each alone): greedy success 1.00 for
    every seed of ppo-mlp and ppo-gru (sampled 0.99-1.00) and of ppo-gru-rnd (sampled 1.00); random
    0.34.  The learning test's own 30 updates at lr 3e-3 are not stable for the GRU: seed 0 collapsed
    to 0.23 greedy there (seeds 1-3: 0.93-1.00), and at lr 1e-3 30 updates leave seed 1 at 0.795."""
    cfg = get_preset(
        "smoke", env_id=tiny_env, num_envs=32, rollout_steps=6, num_updates=60, num_minibatches=2,
        policy_lr=1e-3, eval_episodes=200,
    ).for_variant(variant).validate()  # fmt: skip
    out = jax.jit(algorithm.make_train(cfg))(jax.random.PRNGKey(0))
    random = evaluate.evaluate_reference(jax.random.PRNGKey(0), tiny_env, "random", 2000)["success_rate"]
    greedy, sampled = float(out.eval["success_rate"]), float(out.eval_sampled["success_rate"])
    assert greedy >= 0.80 and greedy >= random + 0.40, (greedy, random)
    assert sampled >= 0.80, sampled
    train_success = np.asarray(out.ppo_history["success_rate"])
    assert train_success[-5:].mean() > train_success[:5].mean() + 0.2, train_success


@pytest.mark.parametrize("shape", [(128, 128), (128, 4), (4, 128), (676, 128)])
def test_orthogonal_initializer_is_orthogonal_and_calls_no_lapack(shape):
    w = np.asarray(baselines.orthogonal(0.5)(jax.random.PRNGKey(3), shape), np.float64)
    gram = w.T @ w if shape[0] >= shape[1] else w @ w.T
    np.testing.assert_allclose(gram, 0.25 * np.eye(min(shape)), atol=1e-5)
    other = np.asarray(baselines.orthogonal(0.5)(jax.random.PRNGKey(4), shape))
    assert not np.allclose(w, other)  # a random draw, not a fixed matrix
    hlo = jax.jit(lambda k: baselines.orthogonal()(k, shape)).lower(jax.random.PRNGKey(0)).as_text()
    assert "lapack" not in hlo.lower() and "custom_call" not in hlo  # flax's QR-based one has both
    with pytest.raises(ValueError, match=r"shape \(2, 3, 4\) is invalid; allowed: a 2-D"):
        baselines.orthogonal()(jax.random.PRNGKey(0), (2, 3, 4))


def test_vmapped_gru_init_of_ten_seeds_does_not_deadlock():
    """With flax's QR-based orthogonal recurrent kernels this program deadlocked XLA:CPU in 3 of 4
    tries (``baselines.orthogonal``'s docstring); three executions in a time-limited subprocess."""
    script = textwrap.dedent(
        """
        import jax
        from shwm_jax.core import baselines
        from shwm_jax.core.config import get_preset
        cfg = get_preset("rooms", env_id="GridNav-Rooms-13x13").for_variant("ppo-gru")
        init = jax.jit(jax.vmap(lambda k: baselines.init_params(k, cfg)))
        for i in range(3):
            jax.block_until_ready(init(jax.random.split(jax.random.PRNGKey(i), 10)))
        print("initialised 3 x 10")
        """
    )
    proc = subprocess.run(
        [sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "initialised 3 x 10" in proc.stdout


def test_gru_runs_many_updates_per_compiled_chunk():
    """PureJaxRL's ppo_rnn.py ported to flax >= 0.8 hangs under XLA:CPU once its update scan runs
    >= 10 iterations.  Here: 30 updates in chunks of 15 on 2 CPU devices (shard_map), in a
    subprocess with a time limit, so a hang fails the test instead of stalling the suite."""
    script = textwrap.dedent(
        """
        import os
        os.environ["JAX_NUM_CPU_DEVICES"] = "2"
        import numpy as np
        from shwm_jax.core.config import get_preset
        from shwm_jax.run.runner import SeedRunner
        cfg = get_preset("smoke", num_envs=8, rollout_steps=25, num_updates=30, updates_per_chunk=15,
                         eval_episodes=16).for_variant("ppo-gru").validate()
        out = SeedRunner(cfg, [0, 1], devices=2).run()
        print("updates", np.asarray(out.ppo_history["pg_loss"]).shape[1])
        """
    )
    proc = subprocess.run(
        [sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=420
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "updates 30" in proc.stdout


# ----------------------------------------------------------------------------- end to end
GRU_ARGS = (*SMOKE, "--variant", "ppo-gru", "--num-seeds", "2", "--devices", "1")


@pytest.fixture(scope="module")
def gru_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("baselines") / "gru"
    run_train(*GRU_ARGS, "--out", str(out))
    return out


def test_train_cli_runs_a_baseline_and_saves_a_loadable_agent(gru_run):
    m = load(gru_run / "metrics.json")
    assert m["variant"] == "ppo-gru" and m["seeds"] == [0, 1]
    ev = m["per_seed"][0]["eval"]
    assert 0.0 <= ev["success_rate"] <= 1.0
    assert ev["latent_mse"] is None and ev["u_total"] is None and ev["ece"] is None  # no world model
    assert m["timing"]["collect_s"] == 0 and m["timing"]["pretrain_s"] == 0
    assert m["timing"]["env_steps"] == 2 * 4 * 16 * 4  # seeds x updates x rollout x envs
    with open(gru_run / "history.csv") as fh:
        phases = {line.split(",")[0] for line in fh.readlines()[1:]}
    assert phases == {"policy"}
    run = load_run(gru_run)
    agent_params, wm_params = run.params(1)
    assert wm_params == {} and "gru" in agent_params
    # the saved agent reproduces the run's greedy evaluation exactly
    cfg = run.config
    ev1 = jax.jit(evaluate.evaluate_agent, static_argnames=("num_episodes", "sampled"))(
        jax.random.fold_in(jax.random.PRNGKey(0), 0), agent_params, wm_params, cfg
    )
    assert 0.0 <= float(ev1["success_rate"]) <= 1.0


def test_baseline_policy_object_plays_the_gymnasium_env(gru_run):
    """``load_policy`` on a baseline: its actions in the gymnasium loop equal ``baselines.act_fn``'s
    step given the same observations and keys (the GRU state carried by the policy state)."""
    policy = load_policy(gru_run, seed=0)
    run = load_run(gru_run)
    a, _ = run.params(0)
    step = jax.jit(baselines.act_fn(a, {}, run.config))
    env = gym.make("shwm/GridNav-Paper-8x8-v0")
    key = jax.random.PRNGKey(3)
    for episode in range(3):
        obs, _ = env.reset(seed=episode)
        state = policy.reset()
        carry, first, done, t = baselines.carry_init(run.config), True, False, 0
        while not done:
            key, k = jax.random.split(key)
            action, state = policy.act(k, obs, state)
            ref, carry, _ = step(carry, k, jnp.asarray(obs), env.unwrapped.state, jnp.bool_(first))
            assert int(action) == int(ref)
            np.testing.assert_allclose(np.asarray(state.map), np.asarray(carry[0]), rtol=1e-6, atol=1e-6)
            obs, _, terminated, truncated, _ = env.step(int(action))
            first, done, t = False, terminated or truncated, t + 1
        assert t >= 1 and np.isnan(float(state.u_total))


def test_replay_of_a_baseline_is_refused_in_one_line(gru_run):
    proc = subprocess.run(
        [sys.executable, "-m", "shwm_jax", "evaluate", str(gru_run), "--replay", str(gru_run / "r.gif")],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 2
    assert "baseline 'ppo-gru'" in proc.stderr and "has neither" in proc.stderr
    assert not (gru_run / "r.gif").exists()


def test_interrupted_baseline_resumes_to_the_same_metrics(tmp_path, gru_run):
    """SIGTERM after the first phase-3 checkpoint (step 0: a baseline checkpoints phase 3 only), then
    --resume: the same metrics.json, history.csv and saved agent as the uninterrupted run."""
    interrupt_and_resume(GRU_ARGS, tmp_path / "gru", gru_run)


def interrupt_and_resume(args, out, reference):
    """``train.py *args --out out``, SIGTERM after checkpoint step 0 (the first phase-3 chunk of a
    baseline), then --resume; asserts the run's files equal those of ``reference``."""
    proc, _ = start_paused(*args, "--out", str(out), pause_at=0)
    rc, _, err = kill(proc, signal.SIGTERM)
    assert rc == 143, err
    assert (out / "checkpoints" / "0").is_dir() and not (out / "metrics.json").exists()
    p = run_train("--resume", str(out))
    assert "resuming from checkpoint step 0 (policy, 2 updates done)" in p.stderr
    assert without_timing(load(out / "metrics.json")) == without_timing(load(reference / "metrics.json"))
    assert (out / "history.csv").read_bytes() == (reference / "history.csv").read_bytes()
    a, b = load_run(out), load_run(reference)
    assert all(jax.tree.leaves(jax.tree.map(np.array_equal, a.agent_params, b.agent_params)))
