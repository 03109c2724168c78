"""Test-session setup: a persistent XLA compilation cache shared by the test process and the
``train.py`` subprocesses it starts, so the same program is compiled once per session."""

import os
import tempfile

_CACHE = os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR", os.path.join(tempfile.gettempdir(), "shwm-jax-xla-cache")
)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


import pytest  # noqa: E402


@pytest.fixture
def tiny_env(monkeypatch):
    """The learning tests' 5x5 env (tests/tiny_env.py), in ``envs.PRESETS`` for one test."""
    from tiny_env import TINY, TINY_PARAMS

    import envs

    monkeypatch.setitem(envs.PRESETS, TINY, TINY_PARAMS)
    return TINY
