"""From results to statistics, tables, figures and replays: stats, report (Tables 3-5), plots,
trajectory, replay.  Imports only ``shwm_jax.core`` and itself (tests/test_layout.py)."""
