"""The one way the command-line front ends (``shwm_jax.run.cli``) and what they drive report an error.

A bad command-line or config value, an unusable checkpoint or saved agent: one line ``error: ...``
on stderr naming the field, the value and what is allowed, then exit status ``code`` (2 by default;
3 a non-finite loss, 1 an I/O failure), before anything is written.  Kept in a module of its own,
with no imports, so that the front ends can use it without starting JAX.
"""

from __future__ import annotations

import sys
from typing import NoReturn


def fail(msg: str, code: int = 2) -> NoReturn:
    """Print ``error: msg`` on stderr and exit with ``code``."""
    print(f"error: {msg}", file=sys.stderr)
    raise SystemExit(code)
