"""The online-disagreement bonus (``Config.bonus = "disagreement"``, variant ``shwm-obs-disagree``):
the ensemble trained on in phase 3 (``joint_training``) disagrees less on the transitions it has
been trained on than on others, the bonus feeds U_dyn of each step's prediction to RND's
non-episodic scheme, and the config refuses it where it cannot decay."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from shwm_jax.core import agent, algorithm, bonus, ppo, uncertainty, world_model
from shwm_jax.core.config import RND_ETA, get_preset

CFG = get_preset("smoke", env_id="GridNav-Paper-8x8", num_envs=4, rollout_steps=8, num_minibatches=1)


def _transitions(n: int, seed: int):
    """``n`` one-step transitions of the random policy from fresh GridNav-Paper-8x8 episodes, and the
    row of the agent's cell before each step."""
    env, params = envs.make("GridNav-Paper-8x8")
    k_reset, k_act, k_step = jax.random.split(jax.random.PRNGKey(seed), 3)
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, n), params)
    action = jax.random.randint(k_act, (n,), 0, params.num_actions)
    step = jax.vmap(env.step_env, in_axes=(0, 0, 0, None))
    _, _, reward, _, _, info = step(jax.random.split(k_step, n), state, action, params)
    batch = {"obs": obs, "next_obs": info["final_obs"], "action": action, "reward": reward}
    return batch, np.asarray(state.agent_pos[:, 0])


def _mean_u_dyn(params, batch, config) -> float:
    z = world_model.encode(params, batch["obs"], config).z
    return float(jnp.mean(uncertainty.u_dyn(world_model.predict_next(params, z, batch["action"], config))))


@pytest.mark.parametrize("parts", ["ensemble", "all"])
def test_online_disagreement_falls_where_the_ensemble_has_been_trained(parts):
    """Joint steps (``world_model.joint_update``, phase 3's ``joint_training``) on the transitions from
    the top half of the grid only.  ``joint_parts="ensemble"`` (the encoder fixed): their U_dyn falls
    well below its start and below that of the bottom half's, never trained on (ratio from about 1
    to below 0.8; benchmarks/disagreement_decay.py measures 0.55-0.68 at 600 steps over 3 seeds).
    ``"all"`` (Eq. 28, the encoder trains too; 300 steps): U_dyn falls more than tenfold on both sets
    alike, as the encoder's latents contract (the benchmark's ratio 0.76-1.02), which is why the
    online disagreement trains the ensemble alone."""
    cfg = CFG.replace(joint_training=True, joint_parts=parts).validate()
    batch, row = _transitions(1024, seed=0)
    top, bottom = row <= 3, row >= 5  # the interior is rows 1..6; row 4 is left out as a margin
    visited = {k: v[top] for k, v in batch.items()}
    never = {k: v[bottom] for k, v in batch.items()}
    assert top.sum() > 200 and bottom.sum() > 200
    params = world_model.init_world_model(jax.random.PRNGKey(1), cfg, batch["obs"].shape[1:])
    opt = world_model.joint_init(params, cfg)
    train = {**visited, "mask": jnp.ones(int(top.sum()))}

    @jax.jit
    def steps(params, opt, key):
        def body(carry, k):
            p, o = carry
            p, o, _ = world_model.joint_update(p, o, train, k, cfg)
            return (p, o), None

        return jax.lax.scan(body, (params, opt), jax.random.split(key, 600 if parts == "ensemble" else 300))[
            0
        ]

    before = (_mean_u_dyn(params, visited, cfg), _mean_u_dyn(params, never, cfg))
    new, _ = steps(params, opt, jax.random.PRNGKey(2))
    after = (_mean_u_dyn(new, visited, cfg), _mean_u_dyn(new, never, cfg))
    assert before[0] > 0.9 * before[1], (before, after)
    if parts == "ensemble":
        assert all(jnp.array_equal(a, b) for a, b in zip(
            jax.tree.leaves(new["encoder"]), jax.tree.leaves(params["encoder"]), strict=True
        ))  # fmt: skip
        assert after[0] < 0.5 * before[0], (before, after)
        assert after[0] < 0.8 * after[1], (before, after)
    else:
        assert after[0] < 0.1 * before[0] and after[1] < 0.1 * before[1], (before, after)


def test_the_variant_and_its_checks():
    cfg = get_preset("smoke").for_variant("shwm-obs-disagree").validate()
    assert cfg.bonus == "disagreement" and cfg.joint_training and cfg.eta == RND_ETA
    assert cfg.obs_embed_dim == 64 and agent.two_value_heads(cfg) and cfg.joint_parts == "ensemble"
    with pytest.raises(ValueError, match=r"joint_training.*True with bonus='disagreement'"):
        cfg.replace(joint_training=False, joint_parts="all").validate()
    with pytest.raises(ValueError, match=r"joint_parts='ensemble' is invalid; allowed: 'all' without"):
        cfg.replace(joint_training=False).validate()
    with pytest.raises(ValueError, match=r"joint_parts='encoder' is invalid; allowed: all, ensemble"):
        cfg.replace(joint_parts="encoder").validate()
    with pytest.raises(ValueError, match=r"bonus.*not 'disagreement' for 'ppo-gru'"):
        gru = get_preset("smoke").for_variant("ppo-gru")
        gru.replace(bonus="disagreement", joint_training=True).validate()


def test_the_intrinsic_reward_is_u_dyn_of_each_prediction():
    """``ppo.advantages`` under ``"disagreement"`` is RND's two-head GAE of ``u_dyn_next`` (the current
    ensemble's disagreement on each step's prediction), not of U_total as ``"non-episodic"``'s."""
    cfg = CFG.for_variant("shwm-obs-disagree").validate()
    wm = world_model.init_world_model(jax.random.PRNGKey(3), cfg, envs.PRESETS[cfg.env_id].obs_shape)
    state = ppo.init_ppo(jax.random.PRNGKey(4), wm, cfg)
    _, traj = jax.jit(ppo.rollout, static_argnums=1)(state, cfg)
    nv = traj.value  # any next values: the same on both sides
    stats = bonus.init_int_stats(cfg.num_envs)
    adv, targets, _, _ = ppo.advantages(traj, nv, stats, cfg)
    args = (traj.reward, traj.value, nv, traj.terminated, traj.truncated, stats, cfg)
    adv_dyn, tgt_dyn, _, _ = ppo.two_head_advantages(args[0], traj.u_dyn_next, *args[1:])
    adv_tot, _, _, _ = ppo.two_head_advantages(args[0], traj.u_total, *args[1:])
    np.testing.assert_array_equal(np.asarray(adv), np.asarray(adv_dyn))
    np.testing.assert_array_equal(np.asarray(targets), np.asarray(tgt_dyn))
    assert not np.allclose(np.asarray(adv), np.asarray(adv_tot))
    assert float(jnp.min(traj.u_dyn_next)) > 0.0


def test_algorithm_1_trains_the_ensemble_in_phase_3_and_logs_its_disagreement():
    cfg = get_preset("smoke", env_id="GridNav-Paper-8x8").for_variant("shwm-obs-disagree").validate()
    out = jax.jit(algorithm.make_train(cfg))(jax.random.PRNGKey(0))
    hist = {k: np.asarray(v) for k, v in out.ppo_history.items()}
    assert np.all(np.isfinite(hist["u_dyn"])) and np.all(hist["u_dyn"] > 0)
    assert np.all(np.isfinite(hist["wm_loss"])) and np.all(np.isfinite(hist["int_reward"]))
    assert 0.0 <= float(out.eval["success_rate"]) <= 1.0
