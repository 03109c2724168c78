"""The paper: env-agnostic maths and Algorithm 1 as a pure function of a PRNG key.

config, networks, world_model (Eq. 8-14, 28-32), pretrain (Eq. 28-35), uncertainty (Eq. 7, 11-15,
25), neural_map (Eq. 16-23), agent (the per-step agent, Eq. 24), ppo (Eq. 26-27), data (phase 1),
evaluate, calibration, algorithm (``make_train(config) -> train(key)``).  Imports only itself and
``envs`` (tests/test_layout.py).
"""
