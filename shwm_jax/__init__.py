"""shwm-jax: SHWM-NM (stochastic hybrid world model + uncertainty-aware neural map + PPO) in JAX.

    from shwm_jax import get_preset, load_run, load_policy

``load_run(run_dir)`` (``shwm_jax.run.saved_agent``) and ``load_policy(run_dir, seed=0)``
(``shwm_jax.run.policy``) are imported on first use, so ``import shwm_jax`` stays light.
"""

from shwm_jax.core.config import Config, get_preset

__all__ = ["Config", "get_preset", "load_policy", "load_run"]
__version__ = "0.1.0"

_LAZY = {"load_run": "shwm_jax.run.saved_agent", "load_policy": "shwm_jax.run.policy"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'shwm_jax' has no attribute {name!r}")
