"""Saved agents (``<run>/agent/``, ``shwm_jax.load_run``), the policy object (``shwm_jax.load_policy``) in
functional and gymnasium loops, the re-evaluation CLI (``shwm-evaluate``) and replays.

Everything uses one smoke run (4 seeds, 16 evaluation episodes, 1 device), shared with test_resume and
test_sharding through ``train_runs.shared_run``.
"""

from __future__ import annotations

import functools
import json
import shutil
import subprocess
import sys

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from train_runs import ROOT, SMOKE, load, shared_run

import envs
from envs.gym_adapter import GridNavVectorEnv
from shwm_jax import load_policy, load_run
from shwm_jax.analysis import replay
from shwm_jax.core import agent, algorithm, evaluate
from shwm_jax.core.config import Config
from shwm_jax.run import cli, saved_agent
from shwm_jax.run import evaluate as run_evaluate

ARGS = (*SMOKE, "--num-seeds", "4", "--devices", "1")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return shared_run(tmp_path_factory, "d1-s4", *ARGS)


@pytest.fixture(scope="module")
def saved(run_dir):
    return load_run(run_dir)


@pytest.fixture()
def run_copy(tmp_path, run_dir):
    dst = tmp_path / "copy"
    shutil.copytree(run_dir, dst, ignore=shutil.ignore_patterns("evaluations"))
    return dst


def one_line_error(excinfo) -> str:
    msg = str(excinfo.value)
    assert "\n" not in msg and msg, msg
    return msg


# ----------------------------------------------------------------------------- saved agents
def test_run_directory_holds_the_agent_of_every_seed(run_dir, saved):
    body = load(run_dir / "config.json")
    assert (run_dir / "agent" / "0").is_dir()
    assert saved.seeds == body["seeds"] == [0, 1, 2, 3]
    assert saved.config == Config.from_dict(body["config"])
    for tree in (saved.agent_params, saved.wm_params):
        leaves = jax.tree.leaves(tree)
        assert leaves and all(x.shape[0] == 4 and bool(jnp.all(jnp.isfinite(x))) for x in leaves)
    assert set(saved.agent_params) == {"policy", "value", "proj", "query"}
    assert set(saved.wm_params) == {"encoder", "decoder", "ensemble", "reward"}
    assert saved.meta["agent_format"] == saved_agent.AGENT_FORMAT and saved.meta["code_version"]
    a1, w1 = saved.params(seed=1)
    assert jax.tree.all(jax.tree.map(lambda x, y: bool(jnp.array_equal(x, y[1])), a1, saved.agent_params))
    assert load_run(run_dir / "agent").seeds == saved.seeds  # the agent/ directory itself is accepted too


def test_loaded_parameters_reproduce_the_runs_evaluation_exactly(run_dir, saved):
    """Re-evaluating the saved parameters on the training run's evaluation keys gives metrics.json's
    per-seed ``eval`` and ``eval_sampled`` (vmapped over seeds on one device, as the run was)."""
    metrics = load(run_dir / "metrics.json")
    for sampled, block in ((False, "eval"), (True, "eval_sampled")):
        got = run_evaluate.evaluate_seeds(saved, saved.config, saved.seeds, 16, sampled)
        for g, p in zip(got, metrics["per_seed"], strict=True):
            for k in (
                "avg_reward",
                "success_rate",
                "trajectory_length",
                "path_efficiency",
                "u_map",
                "u_total",
            ):
                assert g[k] == pytest.approx(p[block][k], rel=1e-6, abs=1e-7), (block, p["seed"], k)


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # orbax/asyncio noise
@pytest.mark.parametrize(
    "damage, needle",
    [
        ("remove", "has no saved agent"),
        ("unfinished", "holds no finished save"),
        ("truncate", "corrupt or truncated"),
        ("meta", "corrupt or truncated"),
        ("format", "incompatible code version"),
        ("seeds", "does not belong to"),
        ("config", "does not belong to"),
        ("sweep", "is a sweep"),
    ],
)
def test_a_damaged_or_foreign_agent_gets_a_one_line_error(run_copy, damage, needle):
    agent = run_copy / "agent"
    step = agent / "0"
    if damage == "remove":
        shutil.rmtree(agent)
    elif damage == "unfinished":  # the save was killed before orbax's final rename
        step.rename(agent / "0.orbax-checkpoint-tmp-123")
    elif damage == "truncate":
        biggest = max((p for p in (step / "state").rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
        biggest.write_bytes(biggest.read_bytes()[: biggest.stat().st_size // 2])
    elif damage == "meta":
        (step / "meta" / "metadata").write_text("{not json")
    elif damage == "format":
        rec = json.loads((step / "meta" / "metadata").read_text())
        rec["meta"]["agent_format"] = 99
        (step / "meta" / "metadata").write_text(json.dumps(rec))
    elif damage in ("seeds", "config", "sweep"):
        body = load(run_copy / "config.json")
        if damage == "seeds":
            body["seeds"] = [0, 1, 2, 5]
        elif damage == "config":
            body["config"]["policy_lr"] = 1.0
        else:
            body["sweep"] = [{"label": "x", "dir": "points/000-x", "assign": {}}]
        (run_copy / "config.json").write_text(json.dumps(body))
    with pytest.raises(saved_agent.AgentLoadError) as e:
        load_run(run_copy)
    assert needle in one_line_error(e) and str(run_copy) in str(e.value)


def test_networks_of_another_shape_are_an_incompatible_code_version(run_dir, monkeypatch):
    real = saved_agent.params_like

    def wider(config, n):  # as if the policy MLP had grown a unit in a newer version of the code
        like = real(config, n)
        k = like["agent_params"]["policy"]["Dense_0"]["kernel"]
        like["agent_params"]["policy"]["Dense_0"]["kernel"] = jax.ShapeDtypeStruct(
            (*k.shape[:-1], 129), k.dtype
        )
        return like

    monkeypatch.setattr(saved_agent, "params_like", wider)
    with pytest.raises(saved_agent.AgentLoadError) as e:
        load_run(run_dir)
    msg = one_line_error(e)
    assert "incompatible code version" in msg and "Dense_0" in msg and "129" in msg


def test_bad_seed_is_refused(run_dir):
    with pytest.raises(saved_agent.AgentLoadError) as e:
        load_policy(run_dir, seed=9)
    assert "seed 9" in one_line_error(e) and "[0, 1, 2, 3]" in str(e.value)


# ----------------------------------------------------------------------------- the policy
def policy_act_fn(policy):
    """The policy as a ``run_episodes`` step that ignores the privileged env state."""

    def act(pstate, key, obs, env_state, first):
        del env_state, first  # the policy tracks episode starts itself (its state is fresh per episode)
        action, pstate = policy.act(key, obs, pstate)
        return action, pstate, {"u_total": pstate.u_total, "u_map": pstate.u_map}

    return act


@functools.partial(jax.jit, static_argnames=("env_id", "sampled", "n"))
def functional_episodes(key, agent_params, wm_params, config, env_id, sampled, n):
    """``run_episodes`` with the functional evaluation's step (``agent.act_fn``)."""
    env, params = envs.make(env_id)
    act = agent.act_fn(agent_params, wm_params, config, sampled=sampled)
    return evaluate.run_episodes(key, env, params, act, agent.carry_init(config), n)


@functools.partial(jax.jit, static_argnames=("env_id", "n"))
def policy_episodes(key, policy, env_id, n):
    """``run_episodes`` with the policy object, which sees nothing but the observations."""
    env, params = envs.make(env_id)
    return evaluate.run_episodes(key, env, params, policy_act_fn(policy), policy.reset(), n)


@pytest.mark.parametrize("env_id, sampled", [("GridNav-Paper-8x8", False), ("GridNav-PO-8x8", True)])
def test_policy_reproduces_the_functional_evaluation_episode_by_episode(run_dir, saved, env_id, sampled):
    """Same keys -> the same episodes: every per-episode outcome equal, the uncertainties to float
    rounding.  On PO-8x8 (view radius 1, slip) the start and the cell come from the observations."""
    policy = load_policy(run_dir, seed=2, sampled=sampled)
    assert policy.sampled is sampled and policy.obs_shape == (8, 8, 3)
    a, w = saved.params(2)
    cfg = saved.config.replace(env_id=env_id)
    key = jax.random.PRNGKey(11)
    ref, ref_aux = functional_episodes(key, a, w, cfg, env_id, sampled, 64)
    got, got_aux = policy_episodes(key, policy, env_id, 64)
    for name, x, y in zip(ref._fields, ref, got, strict=True):
        np.testing.assert_array_equal(np.asarray(y), np.asarray(x), err_msg=name)
    for k in ("u_total", "u_map"):
        np.testing.assert_allclose(np.asarray(got_aux[k]), np.asarray(ref_aux[k]), rtol=1e-5, atol=1e-6)
    assert 0 < int(np.sum(ref.length)) and len(set(np.asarray(ref.optimal_length).tolist())) > 1


def _functional_step(agent_params, wm_params, config, carry, key, obs, env_state, first):
    """The functional evaluation's policy step, given the env's privileged state."""
    return agent.act_fn(agent_params, wm_params, config)(carry, key, obs, env_state, first)


functional_step = jax.jit(_functional_step)
batched_functional_step = jax.jit(jax.vmap(_functional_step, in_axes=(None, None, None, 0, 0, 0, 0, 0)))
jit_evaluate_agent = jax.jit(evaluate.evaluate_agent, static_argnames=("num_episodes", "sampled"))


def test_policy_is_pure_and_jittable(run_dir):
    policy = load_policy(run_dir, seed=0)
    obs, _ = envs.make("GridNav-Paper-8x8")[0].reset(jax.random.PRNGKey(0), envs.PRESETS["GridNav-Paper-8x8"])
    s0 = policy.reset(jax.random.PRNGKey(0))
    a1, s1 = policy.act(jax.random.PRNGKey(1), obs, s0)
    a2, s2 = jax.jit(type(policy).act)(policy, jax.random.PRNGKey(1), obs, s0)
    assert int(a1) == int(a2) and bool(s0.first) and not bool(s1.first)
    assert jax.tree.all(jax.tree.map(lambda x, y: bool(jnp.allclose(x, y)), s1, s2))
    assert int(s1.map.written.sum()) == 1 and float(s1.u_total) > 0  # one write, U of the step kept
    np.testing.assert_array_equal(np.asarray(s1.start), np.argwhere(np.asarray(obs[..., 0]) == 1)[0])
    with pytest.raises(ValueError, match="does not fit this policy"):
        policy.act(jax.random.PRNGKey(1), jnp.zeros((13, 13, 4)), s0)


def test_gymnasium_loop_matches_the_functional_step_and_success(run_dir, saved):
    """``shwm/<preset>-v0`` with the loaded policy: at every step the action equals the functional
    evaluation's step (``agent.act_fn``, given the env's privileged state and the same key),
    so the loop plays the functional policy exactly; its success over the episodes is the functional
    one's within binomial noise (16 episodes here vs metrics.json's 16: |diff| <= 0.5)."""
    seed = 0
    policy = load_policy(run_dir, seed=seed)
    a, w = saved.params(seed)
    env = gym.make("shwm/GridNav-Paper-8x8-v0")
    key = jax.random.PRNGKey(5)
    wins = []
    for episode in range(16):
        obs, _ = env.reset(seed=1000 + episode)
        state = policy.reset(key)
        carry, first, done = agent.carry_init(saved.config), True, False
        while not done:
            key, k = jax.random.split(key)
            action, state = policy.act(k, obs, state)
            ref, carry, _ = functional_step(
                a, w, saved.config, carry, k, jnp.asarray(obs), env.unwrapped.state, jnp.bool_(first)
            )
            assert int(action) == int(ref)
            obs, reward, terminated, truncated, _ = env.step(action)
            first, done = False, terminated or truncated
        wins.append(terminated)
    functional = load(run_dir / "metrics.json")["per_seed"][seed]["eval"]["success_rate"]
    assert abs(np.mean(wins) - functional) <= 0.5


def test_vector_env_loop_reproduces_the_functional_success_within_binomial_tolerance(run_dir, saved):
    """Batched on ``GridNavVectorEnv`` (same-step autoreset + ``reset_done``), seeds 0 and 1: each step's
    actions equal the functional step's; the first episode of each of 256 envs succeeds as often as
    ``evaluate.evaluate_agent`` on 256 episodes, within 4 standard errors of the difference."""
    n = 256
    for seed in saved.seeds[:2]:
        policy = load_policy(run_dir, seed=seed)
        a, w = saved.params(seed)
        vec = GridNavVectorEnv(n, "GridNav-Paper-8x8")
        obs, _ = vec.reset(seed=seed)
        state = policy.reset(num_envs=n)
        carry = jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *x.shape)), agent.carry_init(saved.config))
        first = np.ones(n, bool)
        outcome = np.full(n, -1)  # first episode of every env: 1 success, 0 timeout
        key = jax.random.PRNGKey(100 + seed)
        while np.any(outcome < 0):
            key, k = jax.random.split(key)
            actions, state = policy.act(k, obs, state)
            ref, carry, _ = batched_functional_step(
                a,
                w,
                saved.config,
                carry,
                jax.random.split(k, n),
                jnp.asarray(obs),
                vec.state,
                jnp.asarray(first),
            )
            np.testing.assert_array_equal(np.asarray(actions), np.asarray(ref))
            obs, _, term, trunc, _ = vec.step(np.asarray(actions))
            done = term | trunc
            outcome = np.where((outcome < 0) & done, term.astype(int), outcome)
            state = policy.reset_done(state, done)
            first = done
        p_gym = outcome.mean()
        ev = jit_evaluate_agent(algorithm.phase_keys(jax.random.PRNGKey(seed)).eval, a, w, saved.config, n)
        p_fun = float(ev["success_rate"])
        pbar = (p_gym + p_fun) / 2
        tol = 4 * np.sqrt(max(pbar * (1 - pbar), 0.01) * 2 / n)
        assert abs(p_gym - p_fun) <= tol, (seed, p_gym, p_fun, tol)


# ----------------------------------------------------------------------------- the CLI
def test_cli_reevaluates_like_training_and_writes_json(run_dir, tmp_path, capsys):
    out = tmp_path / "e.json"
    assert cli.evaluate_main([str(run_dir), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| shwm-nm (greedy) |" in printed and "| random |" in printed and "| oracle |" in printed
    body = load(out)
    metrics = load(run_dir / "metrics.json")
    assert body["env"] == body["trained_env"] == "GridNav-Paper-8x8" and body["episodes"] == 16
    assert [p["eval"]["success_rate"] for p in body["per_seed"]] == [
        p["eval"]["success_rate"] for p in metrics["per_seed"]
    ]
    assert body["references"]["oracle"]["summary"]["success_rate"]["mean"] == 1.0
    for k in ("mean", "std", "ci95"):
        assert k in body["summary"]["success_rate"]


def test_cli_transfer_to_another_preset_with_the_same_observation_shape(run_dir, tmp_path, capsys):
    out = tmp_path / "po.json"
    args = [str(run_dir), "--env", "GridNav-PO-8x8", "--episodes", "8", "--seeds", "1", "3", "--sampled"]
    assert cli.evaluate_main([*args, "--out", str(out)]) == 0
    body = load(out)
    assert body["env"] == "GridNav-PO-8x8" and body["trained_env"] == "GridNav-Paper-8x8"
    assert body["seeds"] == [1, 3] and body["policy"] == "sampled" and body["episodes"] == 8
    assert "trained on GridNav-Paper-8x8" in capsys.readouterr().out


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--env", "GridNav-Rooms-13x13"], "(13, 13, 4)"),
        (["--env", "GridNav-Nope"], "allowed: GridNav-Paper-8x8"),
        (["--seeds", "7"], "not a seed"),
        (["--episodes", "0"], "--episodes 0"),
        (["--episodes", "x"], "--episodes 'x' is invalid; allowed: an integer"),
        (["--bogus"], "unknown option '--bogus'"),
        (["--replay", "a.png"], "allowed: a path ending in .gif"),
    ],
)
def test_cli_bad_arguments_exit_2_with_one_line(run_dir, capsys, args, needle):
    with pytest.raises(SystemExit) as e:
        cli.evaluate_main([str(run_dir), *args])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("error: ") and needle in err, err


def test_cli_refuses_a_missing_agent_with_exit_2(run_copy, capsys):
    shutil.rmtree(run_copy / "agent")
    with pytest.raises(SystemExit) as e:
        cli.evaluate_main([str(run_copy)])
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and "\n" not in err and "has no saved agent" in err


def test_python_m_shwm_jax_evaluate_runs(run_dir, tmp_path):
    """``python -m shwm_jax evaluate`` (what ``shwm-evaluate`` runs, without depending on PATH)."""
    out = tmp_path / "m.json"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "shwm_jax",
            "evaluate",
            str(run_dir),
            "--episodes",
            "4",
            "--seeds",
            "0",
            "--out",
            str(out),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    assert "| shwm-nm (greedy) |" in proc.stdout and load(out)["episodes"] == 4


# ----------------------------------------------------------------------------- replays
def test_replay_gif_has_fixed_frames_and_rate(saved, tmp_path):
    from PIL import Image

    a, w = saved.params(0)
    eps = replay.record_replay(jax.random.PRNGKey(3), a, w, saved.config, 2)
    cut = [cut_episode(ep, 6) for ep in eps]  # six steps each keeps the test fast
    path = replay.write_replay(cut, tmp_path / "r.gif")
    h, w_px = replay.frame_pixel_size()
    assert (h, w_px) == (540, 960) and replay.frame_count(cut) == 2 * (6 + replay.HOLD_FRAMES)
    with Image.open(path) as im:
        assert im.size == (w_px, h) and im.is_animated
        durations, n = [], 0
        for i in range(im.n_frames):
            im.seek(i)
            durations.append(im.info["duration"])
            n += 1
    # Pillow merges identical consecutive frames (the held final frame) and adds up their durations
    assert sum(durations) == replay.frame_count(cut) * 1000 // replay.REPLAY_FPS
    png = replay.replay_frame(eps[0], 2, tmp_path / "f.png")
    with Image.open(png) as im:
        assert im.size == (w_px, h)
    rgb = replay.replay_frame(eps[0], 0)
    assert rgb.shape == (h, w_px, 3) and rgb.dtype == np.uint8
    grey = rgb.astype(float) @ [0.299, 0.587, 0.114]
    assert grey.std() > 20  # not a blank frame
    with pytest.raises(ValueError, match="allowed: .gif"):
        replay.write_replay(cut, tmp_path / "r.avi")


def cut_episode(ep: dict, t: int) -> dict:
    """The first ``t`` steps of a recorded episode, as an episode of its own."""
    out = dict(ep)
    for k in (
        "action",
        "reward",
        "u_enc",
        "u_dyn",
        "u_map",
        "u_total",
        "map_uncertainty",
        "map_features",
        "obs",
    ):
        out[k] = ep[k][:t]
    out["pos"] = ep["pos"][: t + 1]
    out["length"] = t
    return out
