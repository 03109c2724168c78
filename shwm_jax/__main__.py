"""``python -m shwm_jax {train,experiments,evaluate,report} ...`` (``shwm_jax.run.cli.main``)."""

from shwm_jax.run.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
