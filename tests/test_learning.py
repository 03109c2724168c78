"""A learning test that could fail: Algorithm 1 with the full agent (map included) learns to reach
the goal on a tiny env, far more often than a random policy does.

The env is a 5x5 GridNav (3x3 interior, full view) with 6-step episodes (tests/tiny_env.py).
Measured on a 2-core CPU (30 updates of 32 envs x 6 steps = 5,760 env steps per seed): greedy
success 0.97, 1.00, 0.98 for seeds 0, 1, 2 (0.95-1.00 at 60 updates, 4 seeds); the random policy
succeeds in 0.34 of 2,000 episodes.  The thresholds (0.80, and random + 0.40)
leave a wide margin; an agent that learned nothing acts greedily like one fixed action and sits far
below them.
"""

from tiny_env import learn, tiny_config


def test_ppo_with_the_map_beats_a_random_policy_on_a_tiny_env(tiny_env):
    cfg = tiny_config(tiny_env)
    assert cfg.use_map and cfg.variant == "shwm-nm"
    greedy, sampled, random, train_success = learn(cfg)
    assert 0.2 < random < 0.5, random  # the env is not trivial for a random walk
    assert greedy >= 0.80 and greedy >= random + 0.40, (greedy, random)
    assert sampled >= 0.80, sampled
    # it learned from its own rollouts: the training success rose over the updates
    assert train_success[-5:].mean() > train_success[:5].mean() + 0.2, train_success
