"""``python -m shwm_jax.experiments ...``: the same as ``shwm-experiments``.

The front end is ``shwm_jax.run.cli.experiments_main``, the work ``shwm_jax.run.experiments``.
"""

from shwm_jax.run.cli import experiments_main

if __name__ == "__main__":
    raise SystemExit(experiments_main(prog="python -m shwm_jax.experiments"))
