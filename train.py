"""Train SHWM-NM: ``python train.py [--preset full|paper|rooms|rooms-obs|smoke] ...`` (``--help``
lists the flags).

The same command as ``shwm-train`` and ``python -m shwm_jax train``; the front end is
``shwm_jax.run.cli`` (arguments) and the work ``shwm_jax.run.driver`` (docs/cli.md).
"""

from shwm_jax.run.cli import train_main

if __name__ == "__main__":
    raise SystemExit(train_main())
