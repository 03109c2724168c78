"""shwm-jax: SHWM-NM (stochastic hybrid world model + uncertainty-aware neural map + PPO) in JAX."""

from shwm_jax.config import Config, get_preset

__all__ = ["Config", "get_preset"]
__version__ = "0.1.0"
