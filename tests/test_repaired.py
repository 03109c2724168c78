"""The repaired agent (``shwm-obs``, ``shwm-obs-no-bonus``, ``shwm-obs-no-map``; docs/design-choices.md,
"The repaired agent"): the variants' switches, its update on every env preset, the non-episodic value
head, a learning test that could fail, and ``train.py --variant shwm-obs`` end to end with the
saved agent's replay."""

import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from tiny_env import learn, tiny_config

import envs
from shwm_jax.core import algorithm, evaluate, ppo, world_model
from shwm_jax.core.config import (
    NO_MAP_VARIANTS,
    PAPER_VARIANTS,
    REPAIRED_VARIANTS,
    RND_ETA,
    VARIANTS,
    get_preset,
)
from shwm_jax.run import experiments

ROOT = Path(__file__).resolve().parents[1]
TINY_SIZES = dict(num_envs=2, rollout_steps=4, num_minibatches=1)


def small(env_id: str, variant: str = "shwm-obs", **fields):
    return get_preset("smoke", env_id=env_id, **TINY_SIZES).for_variant(variant).replace(**fields).validate()


@pytest.mark.parametrize("preset", ["paper", "full", "rooms", "rooms-obs", "smoke"])
def test_the_variants_switch_the_same_settings_on_every_env(preset):
    for env_id in envs.PRESETS:
        base = get_preset(preset, env_id=env_id)
        for v in REPAIRED_VARIANTS:
            cfg = base.for_variant(v).validate()
            form = {"shwm-obs-gain": "map-gain", "shwm-obs-disagree": "disagreement"}.get(v, "potential")
            assert (cfg.obs_embed_dim, cfg.bonus) == (64, form), (v, env_id)
            eta = {"shwm-obs-no-bonus": 0.0, "shwm-obs-disagree": RND_ETA}.get(v, 0.1)
            assert cfg.eta == eta and cfg.joint_training == (v == "shwm-obs-disagree")
            assert cfg.joint_parts == ("ensemble" if v == "shwm-obs-disagree" else "all")
            assert cfg.use_map == (v != "shwm-obs-no-map")
            # everything else is the preset's: the same phase 1-2 (they reuse shwm-nm's world model)
            assert algorithm.pretrain_signature(cfg) == algorithm.pretrain_signature(base)
            left = {
                k: x
                for k, x in cfg.to_dict().items()
                if k not in ("variant", "obs_embed_dim", "bonus", "eta", "joint_training", "joint_parts")
            }
            assert left == {k: x for k, x in base.to_dict().items() if k in left}
    assert set(REPAIRED_VARIANTS) <= set(VARIANTS) and not set(REPAIRED_VARIANTS) & set(PAPER_VARIANTS)
    assert set(NO_MAP_VARIANTS) == {"no-map", "shwm-obs-no-map"}
    # experiments' default tables keep the paper's variants; --variants runs the repaired ones
    assert experiments.variants_for([3, 4, 5]) == [v for v in VARIANTS if v in PAPER_VARIANTS]
    assert experiments.variants_for([4], ["shwm-obs-no-map", "shwm-obs"]) == ["shwm-obs", "shwm-obs-no-map"]


def test_the_eta_probe_settings_are_the_repaired_agent_with_only_eta_changed():
    """benchmarks/rooms_tuning.py's ``obs-rooms*`` settings (the η probes of
    docs/experiments/minigrid.md) are ``shwm-obs`` at the ``rooms`` preset, η set and nothing else."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("rooms_tuning", ROOT / "benchmarks" / "rooms_tuning.py")
    tuning = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tuning)
    for env_id in ("MiniGrid-FourRooms", "MiniGrid-DoorKey-8x8"):
        ref = get_preset("rooms", env_id=env_id).for_variant("shwm-obs").replace(collect_episodes=150)
        for name, eta in [
            ("obs-rooms", 0.1),
            ("obs-rooms-eta003", 0.03),
            ("obs-rooms-eta001", 0.01),
            ("obs-rooms-eta0", 0.0),
        ]:
            cfg = tuning.setting_config(name, env_id, {"collect_episodes": 150})
            assert cfg.eta == eta, name
            diff = {k for k, x in cfg.to_dict().items() if ref.to_dict()[k] != x}
            assert diff <= {"eta", "variant"}, (name, diff)
            assert algorithm.pretrain_signature(cfg) == algorithm.pretrain_signature(ref)


@pytest.mark.parametrize("variant", ["shwm-obs", "shwm-obs-no-map"])
def test_the_update_traces_on_every_env_preset(variant):
    """One PPO update of the repaired agent traces on every env preset (``jax.eval_shape``: no
    compile); it reports the potential bonus's shaping and keeps one value head."""
    for env_id in envs.PRESETS:
        cfg = small(env_id, variant)
        obs_shape = envs.PRESETS[env_id].obs_shape

        def one(key, cfg=cfg, obs_shape=obs_shape):
            wm = world_model.init_world_model(key, cfg, obs_shape)
            return ppo.update(ppo.init_ppo(key, wm, cfg), cfg)

        state, metrics = jax.eval_shape(one, jax.random.PRNGKey(0))
        assert "bonus_shaping" in metrics and "value_int" not in metrics, env_id
        assert state.int_stats is None and "obs_embed" in state.agent_params


def _init(cfg, seed=4):
    wm = world_model.init_world_model(jax.random.PRNGKey(3), cfg, envs.PRESETS[cfg.env_id].obs_shape)
    return ppo.init_ppo(jax.random.PRNGKey(seed), wm, cfg)


@pytest.mark.parametrize("env_id", ["GridNav-Paper-8x8", "MiniGrid-Memory-S8"])
def test_the_non_episodic_value_head_runs_and_learns(env_id):
    """``bonus="non-episodic"``: a second value head ``value_int`` (drawn with its own key: the other
    parameters are the potential form's), values [T, E, 2] that the loss's replay reproduces, two
    updates that train both heads and carry RND's statistics (count = the steps seen)."""
    cfg = small(env_id, bonus="non-episodic")
    state = _init(cfg)
    ref = _init(small(env_id)).agent_params
    assert set(state.agent_params) == set(ref) | {"value_int"}
    for name in ref:  # the same draws as without the intrinsic head
        jax.tree.map(np.testing.assert_array_equal, state.agent_params[name], ref[name])
    init_map = state.actor.map_state
    _, traj = jax.jit(ppo.rollout, static_argnums=1)(state, cfg)
    assert traj.value.shape == (cfg.rollout_steps, cfg.num_envs, 2)
    logits, values, _, _ = jax.jit(ppo.replay, static_argnums=4)(
        state.agent_params, init_map, traj, state.updates_done, cfg
    )
    np.testing.assert_allclose(np.asarray(values), np.asarray(traj.value), rtol=1e-4, atol=1e-5)
    update = jax.jit(ppo.update, static_argnums=1)
    s1, m1 = update(state, cfg)
    s2, m2 = update(s1, cfg)
    n = cfg.rollout_steps * cfg.num_envs
    assert float(s1.int_stats.count) == n and float(s2.int_stats.count) == 2 * n
    for m in (m1, m2):
        for k in ("value_int", "int_reward", "int_return_std", "value_loss", "value_loss_int"):
            assert np.isfinite(float(m[k])), (k, m[k])
        assert float(m["int_reward"]) > 0
    for head in ("value", "value_int"):
        moved = optax.tree.norm(
            jax.tree.map(lambda a, b: a - b, s2.agent_params[head], state.agent_params[head])
        )
        assert float(moved) > 0, head


def test_a_non_episodic_agent_is_saved_loaded_evaluated_and_replayed(tmp_path):
    """``agent/`` of a non-episodic agent (its ``value_int`` included) loads with ``load_run`` and
    plays: the greedy evaluation and the replay of ``shwm_jax.analysis.replay``."""
    from shwm_jax.analysis import replay
    from shwm_jax.run import saved_agent

    cfg = small("GridNav-Paper-8x8", bonus="non-episodic", eval_episodes=4)
    states = [_init(cfg, seed) for seed in (0, 1)]
    stack = lambda *xs: jnp.stack(xs)  # noqa: E731
    a = jax.tree.map(stack, *(s.agent_params for s in states))
    w = jax.tree.map(stack, *(s.wm_params for s in states))
    saved_agent.save_agent(tmp_path / "agent", cfg, [0, 1], a, w)
    (tmp_path / "config.json").write_text(json.dumps({"config": cfg.to_dict(), "seeds": [0, 1]}))
    run = saved_agent.load_run(tmp_path)
    assert run.config == cfg and "value_int" in run.agent_params
    a1, w1 = run.params(seed=1)
    jax.tree.map(np.testing.assert_array_equal, a1, states[1].agent_params)
    ev = evaluate.evaluate_agent(jax.random.PRNGKey(0), a1, w1, run.config)
    assert 0.0 <= float(ev["success_rate"]) <= 1.0
    eps = replay.record_replay(jax.random.PRNGKey(0), a1, w1, run.config, num_episodes=1)
    out = replay.write_replay(eps, tmp_path / "r.gif")
    assert Path(out).stat().st_size > 0


def test_shwm_obs_beats_a_random_policy_on_a_tiny_env(tiny_env):
    """tests/test_learning.py's env and budget (30 updates of 32 envs x 6 steps) with ``shwm-obs``.
    Measured on a 2-core CPU: greedy success 1.00, 0.945, 1.00 for seeds 0, 1, 2 (the training
    success rose from 0.35-0.46 over the first 5 updates to 0.93-0.96 over the last 5); the random
    policy succeeds in 0.34 of 2,000 episodes.  An agent that learned nothing acts greedily like one
    fixed action and sits far below the thresholds."""
    cfg = tiny_config(tiny_env, "shwm-obs")
    assert cfg.bonus == "potential" and cfg.obs_embed_dim == 64 and cfg.use_map
    greedy, sampled, random, train_success = learn(cfg)
    assert 0.2 < random < 0.5, random
    assert greedy >= 0.80 and greedy >= random + 0.40, (greedy, random)
    assert sampled >= 0.80, sampled
    assert train_success[-5:].mean() > train_success[:5].mean() + 0.2, train_success


def _run(*argv, timeout=900):
    proc = subprocess.run(
        [sys.executable, *argv], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )  # fmt: skip
    assert proc.returncode == 0, f"{argv} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
    return proc


def test_train_py_shwm_obs_end_to_end_and_the_replay_of_its_saved_agent(tmp_path):
    """``train.py --preset smoke --variant shwm-obs`` (2 seeds) writes its run directory and saved
    agent; ``shwm-evaluate RUN --replay`` replays it."""
    run = tmp_path / "obs"
    args = ["--preset", "smoke", "--variant", "shwm-obs", "--num-seeds", "2", "--eval-episodes", "16"]
    p = _run(str(ROOT / "train.py"), *args, "--quiet", "--no-tensorboard", "--out", str(run))
    assert "| shwm-obs (greedy) |" in p.stdout
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["variant"] == "shwm-obs" and metrics["seeds"] == [0, 1]
    cfg = json.loads((run / "config.json").read_text())["config"]
    assert (cfg["obs_embed_dim"], cfg["bonus"], cfg["eta"]) == (64, "potential", 0.1)
    header = (run / "history.csv").read_text().splitlines()[0].split(",")
    assert "bonus_shaping" in header
    gif = run / "replay.gif"
    _run("-m", "shwm_jax", "evaluate", str(run), "--replay", str(gif), "--episodes", "1")
    assert gif.stat().st_size > 0
