"""The tiny env of the learning tests: a 5x5 GridNav (3x3 interior, full view) with 6-step
episodes, added to ``envs.PRESETS`` by the ``tiny_env`` fixture (tests/conftest.py) for one test,
and Algorithm 1 on it at the learning tests' budget (30 updates of 32 envs x 6 steps = 5,760 env
steps per seed)."""

import jax
import numpy as np

from envs.grid_nav import EnvParams
from shwm_jax.core import algorithm, evaluate
from shwm_jax.core.config import get_preset

TINY = "GridNav-Tiny-5x5"
TINY_PARAMS = EnvParams(size=5, max_steps=6, view_radius=None, layout="empty")


def tiny_config(env_id: str, variant: str | None = None):
    cfg = get_preset(
        "smoke", env_id=env_id, collect_episodes=50, wm_epochs=3, wm_batch_size=64, num_envs=32,
        rollout_steps=6, num_updates=30, num_minibatches=2, policy_lr=3e-3, eval_episodes=200,
    )  # fmt: skip
    return (cfg.for_variant(variant) if variant else cfg).validate()


def learn(cfg, seed: int = 0):
    """(greedy success, sampled success, the random policy's success on 2,000 episodes, the
    per-update training success) of one seed of ``cfg``."""
    out = jax.jit(algorithm.make_train(cfg))(jax.random.PRNGKey(seed))
    random = evaluate.evaluate_reference(jax.random.PRNGKey(seed), cfg.env_id, "random", 2000)["success_rate"]
    train_success = np.asarray(out.ppo_history["success_rate"])
    return float(out.eval["success_rate"]), float(out.eval_sampled["success_rate"]), random, train_success
