"""A learning test that could fail: Algorithm 1 with the full agent (map included) learns to reach
the goal on a tiny env, far more often than a random policy does.

The env is a 5x5 GridNav (3x3 interior, full view) with 6-step episodes, added to ``envs.PRESETS``
for this test only.  Measured on a 2-core CPU (30 updates of 32 envs x 6 steps = 5,760 env steps
per seed): greedy success 0.97, 1.00, 0.98 for seeds 0, 1, 2 (0.95-1.00 at 60 updates, 4 seeds);
the random policy succeeds in 0.34 of 2,000 episodes.  The thresholds (0.80, and random + 0.40)
leave a wide margin; an agent that learned nothing acts greedily like one fixed action and sits far
below them.
"""

import numpy as np
import pytest

import envs
from envs.grid_nav import EnvParams
from shwm_jax.core import algorithm, evaluate
from shwm_jax.core.config import get_preset

TINY = "GridNav-Tiny-5x5"


@pytest.fixture
def tiny_env(monkeypatch):
    monkeypatch.setitem(envs.PRESETS, TINY, EnvParams(size=5, max_steps=6, view_radius=None, layout="empty"))
    return TINY


def test_ppo_with_the_map_beats_a_random_policy_on_a_tiny_env(tiny_env):
    import jax

    cfg = get_preset(
        "smoke", env_id=tiny_env, collect_episodes=50, wm_epochs=3, wm_batch_size=64, num_envs=32,
        rollout_steps=6, num_updates=30, num_minibatches=2, policy_lr=3e-3, eval_episodes=200,
    ).validate()  # fmt: skip
    assert cfg.use_map and cfg.variant == "shwm-nm"
    out = jax.jit(algorithm.make_train(cfg))(jax.random.PRNGKey(0))
    greedy = float(out.eval["success_rate"])
    sampled = float(out.eval_sampled["success_rate"])
    random = evaluate.evaluate_reference(jax.random.PRNGKey(0), tiny_env, "random", 2000)["success_rate"]
    assert 0.2 < random < 0.5, random  # the env is not trivial for a random walk
    assert greedy >= 0.80 and greedy >= random + 0.40, (greedy, random)
    assert sampled >= 0.80, sampled
    # it learned from its own rollouts: the training success rose over the updates
    train_success = np.asarray(out.ppo_history["success_rate"])
    assert train_success[-5:].mean() > train_success[:5].mean() + 0.2, train_success
