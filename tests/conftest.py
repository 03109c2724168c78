"""Test-session setup: a persistent XLA compilation cache shared by the test process and the
``train.py`` subprocesses it starts, so the same program is compiled once per session; and XLA:CPU's
LLVM backend at ``-O0`` for the same processes, because the suite compiles far more than it runs
(docs/testing.md, "Compilation")."""

import os
import tempfile

# LLVM -O0 compiles each XLA:CPU program about 2-3x faster and changes floating-point results only
# at rounding level; every test compares two computations made under the same flags, or checks a
# threshold, never a number recorded at another optimisation level.  An XLA_FLAGS that already
# sets the level (for example --xla_backend_optimization_level=3) is kept as it is.
_FLAGS = os.environ.get("XLA_FLAGS", "")
if "xla_backend_optimization_level" not in _FLAGS:
    os.environ["XLA_FLAGS"] = f"{_FLAGS} --xla_backend_optimization_level=0".strip()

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
