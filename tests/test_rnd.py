"""The RND baseline ``ppo-gru-rnd`` (``shwm_jax.core.rnd``; docs/design.md §6, docs/design-choices.md,
"The RND baseline").

What is checked: the variant and its Config fields (defaults, validation of every new field, naming
the field and what is allowed); the predictor's error falls on observations it is trained on and
stays high on unseen ones; the target's parameters never change across updates while the
predictor's and the intrinsic value head's do; the observation moments are numpy's mean and
variance of every observation seen, and the normalisation clips to [-5, 5]; the same config and
seed give identical metrics; ``train.py --variant ppo-gru-rnd`` end to end on GridNav and MiniGrid
(metrics, history columns, the saved agent's evaluation, the policy object), and an interrupted run
resumes to the same bits (the checkpoint carries the RND state).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from test_baselines import interrupt_and_resume
from test_policy import functional_episodes, policy_episodes
from train_runs import SMOKE, load, run_train

import envs
from shwm_jax import load_policy, load_run
from shwm_jax.analysis import report
from shwm_jax.core import algorithm, baselines, ppo, rnd
from shwm_jax.core.config import BASELINES, PAPER_VARIANTS, RND_ETA, VARIANTS, get_preset
from shwm_jax.run import evaluate as run_evaluate
from shwm_jax.run import experiments, sweep
from shwm_jax.run.plan import build_config

RND = "ppo-gru-rnd"
RND_METRICS = ("intrinsic_reward", "rnd_loss", "value_int", "int_reward", "int_return_std")


def smoke(**fields):
    return get_preset("smoke", **fields).for_variant(RND).validate()


# ----------------------------------------------------------------------------- config
def test_rnd_is_a_baseline_variant_run_only_where_asked_for():
    cfg = smoke()
    assert RND in VARIANTS and RND in BASELINES and RND not in PAPER_VARIANTS
    assert cfg.uses_rnd and not cfg.uses_world_model and not cfg.use_map
    assert not get_preset("smoke").for_variant("ppo-gru").uses_rnd
    assert float(cfg.eta) == RND_ETA == 0.5 and cfg.bonus == "non-episodic"
    assert float(cfg.eps_max) == 0.0 and float(cfg.eps_min) == 0.0 and cfg.obs_embed_dim == 0
    assert (cfg.rnd_hidden, cfg.rnd_embed_dim, float(cfg.rnd_update_proportion)) == (128, 64, 0.25)
    assert RND not in experiments.variants_for([3, 4, 5])  # no table's default rows
    assert experiments.variants_for([3, 4, 5], [RND, "ppo-gru"]) == ["ppo-gru", RND]
    # the GRU net with a second value head; the RND networks are Dense(H)-Dense(H)-Dense(K)
    shapes = jax.tree.map(
        lambda x: x.shape, jax.eval_shape(baselines.init_params, jax.random.PRNGKey(0), cfg)
    )
    assert shapes["v_int"]["kernel"] == (128, 1) and "gru" in shapes
    gru = get_preset("smoke").for_variant("ppo-gru")
    assert "v_int" not in jax.eval_shape(baselines.init_params, jax.random.PRNGKey(0), gru)
    cfg = smoke(rnd_hidden=32, rnd_embed_dim=8)
    state = jax.eval_shape(rnd.init_rnd, jax.random.PRNGKey(0), cfg)
    n_in = math.prod(cfg.env_params.obs_shape)
    assert state.target["dense_0"]["kernel"].shape == (n_in, 32)
    assert state.predictor["out"]["kernel"].shape == (32, 8)
    assert state.obs_mean.shape == state.obs_var.shape == cfg.env_params.obs_shape
    assert sweep.parse_set(["rnd_hidden=32 rnd_update_proportion=1"]) == {
        "rnd_hidden": 32,
        "rnd_update_proportion": 1.0,
    }


def test_the_update_traces_on_every_env_and_observation():
    """One update of ``ppo-gru-rnd`` traces on every env preset and MiniGrid observation
    (``jax.eval_shape``: no compile): RND's moments have the observation's shape, V is [T, E, 2]."""
    cases = [(e, "") for e in envs.PRESETS] + [
        (e, o) for e in envs.PRESETS if e.startswith("MiniGrid-") for o in ("grid", "egocentric-transparent")
    ]
    for env_id, observation in cases:
        cfg = smoke(env_id=env_id, observation=observation)
        state, metrics = jax.eval_shape(
            lambda k, cfg=cfg: ppo.update(ppo.init_ppo(k, {}, cfg), cfg), jax.random.PRNGKey(0)
        )
        assert state.rnd.obs_mean.shape == cfg.env_params.obs_shape, (env_id, observation)
        assert set(RND_METRICS) <= set(metrics) and metrics["value_int"].shape == ()


BAD_VALUES = [
    (RND, {"rnd_hidden": 0}, r"Config.rnd_hidden=0 is invalid; allowed: an integer >= 1"),
    (RND, {"rnd_embed_dim": -1}, r"Config.rnd_embed_dim=-1 is invalid; allowed: an integer >= 1"),
    (RND, {"rnd_embed_dim": 2.5}, r"Config.rnd_embed_dim=2.5 is invalid; allowed: an integer >= 1"),
    (RND, {"rnd_update_proportion": 0.0}, r"Config.rnd_update_proportion=0.0 is invalid; allowed: \(0, 1\]"),
    (RND, {"rnd_update_proportion": 1.5}, r"Config.rnd_update_proportion=1.5 is invalid; allowed: \(0, 1\]"),
    (RND, {"rnd_update_proportion": math.nan}, r"rnd_update_proportion=nan is invalid; allowed: \(0, 1\]"),
    (RND, {"bonus": "eq27"}, r"Config.bonus='eq27' is invalid; allowed: 'non-episodic' for 'ppo-gru-rnd'"),
    (RND, {"eps_max": 0.1}, r"Config.eps_max=0.1 is invalid; allowed: 0 for 'ppo-gru-rnd'"),
    (RND, {"int_discount": 1.0}, r"Config.int_discount=1.0 is invalid; allowed: \[0, 1\)"),
    ("ppo-gru", {"rnd_hidden": 64}, r"rnd_hidden=64 is invalid; allowed: 128 for variant 'ppo-gru' \(it "
     r"applies to ppo-gru-rnd only\)"),
    ("shwm-nm", {"rnd_update_proportion": 0.5}, r"rnd_update_proportion=0.5 is invalid; allowed: 0.25 for "
     r"variant 'shwm-nm'"),
]  # fmt: skip


@pytest.mark.parametrize("variant, fields, message", BAD_VALUES)
def test_bad_values_of_the_rnd_fields_are_refused_naming_the_field_and_what_is_allowed(
    variant, fields, message
):
    with pytest.raises(ValueError, match=message):
        build_config("smoke", variant, "GridNav-Paper-8x8", overrides=fields)  # what train.py --set does


# ----------------------------------------------------------------------------- the predictor
def test_predictor_error_falls_below_that_of_unseen_observations_on_the_observations_it_learns():
    """64 GridNav starts (the moments of all 64): 300 steps of the predictor's own optimiser chain on
    the first 32 bring its error there far below where it started and below the other 32's."""
    cfg = smoke(rnd_update_proportion=1.0, policy_lr=1e-3)
    env, env_params = cfg.make_env()
    obs = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(jax.random.PRNGKey(0), 64), env_params)[0]
    state = rnd.update_obs_moments(rnd.init_rnd(jax.random.PRNGKey(1), cfg), obs[None])
    x = rnd.normalise(state, obs)
    target = rnd.embed(state.target, x, cfg)
    opt = ppo.make_optimizer(cfg)

    def step(carry, k):
        params, opt_state = carry
        grads = jax.grad(rnd.predictor_loss)(params, x[None, :32], target[None, :32], k, cfg)
        updates, opt_state = opt.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), None

    keys = jax.random.split(jax.random.PRNGKey(2), 300)
    (trained, _), _ = jax.jit(lambda c: jax.lax.scan(step, c, keys))(
        (state.predictor, opt.init(state.predictor))
    )
    before = np.asarray(rnd.errors(rnd.embed(state.predictor, x, cfg), target))
    after = np.asarray(rnd.errors(rnd.embed(trained, x, cfg), target))
    seen, unseen = after[:32].mean(), after[32:].mean()
    assert 0.5 < before[:32].mean() / before[32:].mean() < 2.0  # untrained: alike
    assert seen < 0.1 * before[:32].mean(), (seen, before[:32].mean())
    assert seen < 0.5 * unseen, (seen, unseen)
    # the mask: all samples at proportion 1; a proportion < 1 averages a strict subset
    full = rnd.predictor_loss(state.predictor, x[None], target[None], jax.random.PRNGKey(3), cfg)
    np.testing.assert_allclose(float(full), before.mean(), rtol=1e-6)
    part = rnd.predictor_loss(
        state.predictor, x[None], target[None], jax.random.PRNGKey(3), cfg.replace(rnd_update_proportion=0.25)
    )
    assert float(part) != float(full) and before.min() <= float(part) <= before.max()


def test_target_never_changes_while_the_predictor_and_intrinsic_value_head_train():
    cfg = smoke()
    state0 = ppo.init_ppo(jax.random.PRNGKey(0), {}, cfg)
    state, metrics = jax.jit(ppo.run_updates, static_argnums=(1, 2))(state0, cfg, 3)
    same = jax.tree.map(np.array_equal, state.rnd.target, state0.rnd.target)
    assert all(jax.tree.leaves(same)) and len(jax.tree.leaves(same)) == 6
    assert not any(jax.tree.leaves(jax.tree.map(np.array_equal, state.rnd.predictor, state0.rnd.predictor)))
    for head in ("v_int", "v_int_hidden", "gru"):
        changed = jax.tree.map(np.array_equal, state.agent_params[head], state0.agent_params[head])
        assert not any(jax.tree.leaves(changed)), head
    n = 3 * cfg.rollout_steps * cfg.num_envs
    assert float(state.rnd.obs_count) == n and float(state.int_stats.count) == n
    for k in RND_METRICS:
        assert np.asarray(metrics[k]).shape == (3,) and np.isfinite(np.asarray(metrics[k])).all(), k
    assert (np.asarray(metrics["intrinsic_reward"]) > 0).all() and (np.asarray(metrics["rnd_loss"]) > 0).all()


def test_observation_moments_are_numpys_mean_and_variance_of_the_observations_seen():
    """Three updates: the moments in the state are numpy's mean and (population) variance of the
    three segments' next observations (``baseline_update``'s rollout, replayed here with its key)."""
    cfg = smoke()
    state = ppo.init_ppo(jax.random.PRNGKey(0), {}, cfg)
    update, rollout = jax.jit(ppo.update, static_argnums=1), jax.jit(baselines.rollout, static_argnums=3)
    seen = []
    for _ in range(3):
        k_roll = jax.random.split(state.key, 3)[1]  # baseline_update's rollout key
        traj = rollout(state.agent_params, state.actor, k_roll, cfg)[1]
        seen.append(np.asarray(traj.next_obs, np.float64).reshape(-1, *cfg.env_params.obs_shape))
        state, _ = update(state, cfg)
    seen = np.concatenate(seen)
    assert seen.shape[0] == float(state.rnd.obs_count) == 3 * 16 * 4
    np.testing.assert_allclose(np.asarray(state.rnd.obs_mean), seen.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(state.rnd.obs_var), seen.var(0), rtol=1e-4, atol=1e-6)
    assert seen.var(0).max() > 0 and (seen.var(0) == 0).any()  # moving entries and constant ones
    # batches of unequal sizes (Chan et al.'s combination), and the clip of the normalisation
    obs = jax.random.normal(jax.random.PRNGKey(4), (9, 3, 2, 2, 1)) * 3.0 + 1.0
    s = rnd.init_rnd(jax.random.PRNGKey(5), smoke())
    s = s.replace(obs_mean=jnp.zeros((2, 2, 1)), obs_var=jnp.ones((2, 2, 1)))
    for part in (obs[:2], obs[2:7], obs[7:]):
        s = rnd.update_obs_moments(s, part)
    flat = np.asarray(obs, np.float64).reshape(-1, 2, 2, 1)
    np.testing.assert_allclose(np.asarray(s.obs_mean), flat.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(s.obs_var), flat.var(0), rtol=1e-5)
    x = np.asarray(rnd.normalise(s, obs * 100.0))
    assert x.min() == -5.0 and x.max() == 5.0


def test_same_config_and_seed_give_identical_metrics():
    cfg = smoke(eval_episodes=8)
    keys = algorithm.seed_keys([0, 1])
    a = jax.jit(jax.vmap(algorithm.make_train(cfg)))(keys)
    b = jax.jit(jax.vmap(algorithm.make_train(cfg)))(keys)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert set(RND_METRICS) <= set(a.ppo_history)
    ir = np.asarray(a.ppo_history["intrinsic_reward"])
    assert ir.shape == (2, 4) and not np.array_equal(ir[0], ir[1])  # the seeds differ


# ----------------------------------------------------------------------------- end to end
ARGS = (*SMOKE, "--variant", RND, "--devices", "1")
RUNS = {
    "gridnav": ("--env", "GridNav-Paper-8x8", "--num-seeds", "2"),
    "minigrid": ("--env", "MiniGrid-Memory-S8", "--num-seeds", "1"),
}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("rnd")
    made = {}

    def get(name):
        if name not in made:
            run_train(*ARGS, *RUNS[name], "--out", str(base / name))
            made[name] = base / name
        return made[name]

    return get


@pytest.mark.parametrize("name", list(RUNS))
def test_train_cli_runs_rnd_and_its_saved_agent_reevaluates_exactly(runs, name):
    out = runs(name)
    m = load(out / "metrics.json")
    assert m["variant"] == RND and m["timing"]["pretrain_s"] == 0
    with open(out / "history.csv") as fh:
        header = fh.readline().strip().split(",")
        rows = [line.split(",") for line in fh]
    assert set(RND_METRICS) <= set(header) and len(rows) == 4 * len(m["seeds"])
    for k in RND_METRICS:
        assert all(math.isfinite(float(r[header.index(k)])) for r in rows), k
    run = load_run(out)
    assert "v_int" in run.agent_params and run.wm_params == {}
    got = run_evaluate.evaluate_seeds(run, run.config, run.seeds, 16, False)
    for g, p in zip(got, m["per_seed"], strict=True):
        assert g["success_rate"] == pytest.approx(p["eval"]["success_rate"], abs=1e-7)
        assert g["avg_reward"] == pytest.approx(p["eval"]["avg_reward"], rel=1e-6, abs=1e-7)


@pytest.mark.parametrize("sampled", [False, True])
def test_policy_object_of_an_rnd_agent_plays_the_functional_episodes(runs, sampled):
    out = runs("gridnav")
    a, w = load_run(out).params(1)
    policy = load_policy(out, seed=1, sampled=sampled)
    key = jax.random.PRNGKey(7)
    ref, _ = functional_episodes(key, a, w, load_run(out).config, "GridNav-Paper-8x8", sampled, 32)
    got, got_aux = policy_episodes(key, policy, "GridNav-Paper-8x8", 32)
    for field, x, y in zip(ref._fields, ref, got, strict=True):
        np.testing.assert_array_equal(np.asarray(y), np.asarray(x), err_msg=field)
    assert int(np.sum(ref.length)) > 32 and np.isnan(np.asarray(got_aux["u_total"])).all()


def test_interrupted_rnd_run_resumes_to_the_same_bits(tmp_path, runs):
    """SIGTERM after the first phase-3 checkpoint (2 of 4 updates), then --resume: the same
    metrics.json, history.csv (its RND columns depend on the predictor, the target, the observation
    moments and the reward normalisation restored from the checkpoint) and saved agent."""
    interrupt_and_resume((*ARGS, *RUNS["gridnav"]), tmp_path / "rnd", runs("gridnav"))


# ----------------------------------------------------------------------------- the report
def test_report_has_the_rnd_row_only_where_it_ran(tmp_path, monkeypatch):
    """Tables 3 and 4 and the headline add ``ppo-gru-rnd``'s row after the PPO baselines' where it ran
    (tests/test_report.py's fixture), and no row where it did not; no calibration row (no world model)."""
    import test_report

    monkeypatch.setitem(test_report.SUCCESS, RND, [0.7, 0.8, 0.75, 0.85])
    monkeypatch.setitem(test_report.SAMPLED_SUCCESS, RND, [0.8, 0.85, 0.8, 0.9])
    monkeypatch.setattr(test_report, "BASELINES", (*test_report.BASELINES, RND))
    for variants in (("shwm-nm", "ppo-gru", RND), ("shwm-nm", "ppo-gru")):
        d = test_report.write_fixture(tmp_path / str(len(variants)), variants=variants)
        report.write_report(d)
        t3 = [r["row"] for r in test_report.read_csv(d / "table3.csv")]
        t4 = [r["row"] for r in test_report.read_csv(d / "table4.csv")]
        calibrated = [r["variant"] for r in test_report.read_csv(d / "table5_variants.csv")]
        if RND in variants:
            assert t3[-3:] == ["ppo-gru", RND, "oracle"] and t4[-2:] == ["ppo-gru", RND]
            assert "(`ppo-gru-rnd`; not in the paper)" in (d / "headline.md").read_text()
        else:
            assert RND not in t3 + t4 and RND not in (d / "headline.md").read_text()
        assert RND not in calibrated and "shwm-nm" in calibrated
