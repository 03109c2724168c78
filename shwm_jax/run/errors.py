"""The errors of a run, and the one way the command-line front ends (``shwm_jax.run.cli``) and what
they drive report one.

``fail``: a bad command-line or config value, an unusable checkpoint or saved agent: one line
``error: ...`` on stderr naming the field, the value and what is allowed, then exit status ``code``
(2 by default; 3 a non-finite loss, 1 an I/O failure), before anything is written.  The exceptions
a ``SeedRunner`` raises: ``NonFiniteError`` (a loss or the parameters became NaN/inf),
``Interrupted`` (``should_stop``), ``InsufficientMemoryError`` (``shwm_jax.run.preflight``).  Kept
in a module of its own, with nothing but the standard library, so that the front ends can use it
without starting JAX.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import NoReturn


def fail(msg: str, code: int = 2) -> NoReturn:
    """Print ``error: msg`` on stderr and exit with ``code``."""
    print(f"error: {msg}", file=sys.stderr)
    raise SystemExit(code)


class NonFiniteError(RuntimeError):
    """A loss or the parameters became NaN/inf; the message names the phase, step, terms and seeds."""

    def __init__(
        self,
        phase: str,
        where: str,
        terms: Sequence[str],
        rows: Sequence[str],
        last_step: int | None,
        checkpoint_dir: str | None,
    ):
        self.phase, self.where, self.terms, self.rows = phase, where, list(terms), list(rows)
        self.last_step = last_step
        if checkpoint_dir is None:
            saved = "no checkpoint was written (checkpointing is off)"
        elif last_step is None:
            saved = f"no good checkpoint exists yet in {checkpoint_dir}"
        else:
            saved = f"the last good checkpoint is step {last_step} in {checkpoint_dir}"
        msg = (
            f"non-finite {', '.join(self.terms)} in {phase} at {where} ({', '.join(self.rows)}); "
            f"the run was stopped and {saved}"
        )
        super().__init__(msg)


class Interrupted(Exception):
    """``should_stop()`` became true; ``step`` is the checkpoint just saved (None if none)."""

    def __init__(self, step: int | None, phase: str):
        self.step, self.phase = step, phase
        super().__init__(f"interrupted after {phase} (checkpoint step {step})")


class InsufficientMemoryError(ValueError):
    """A program of a run needs more memory than there is (``shwm_jax.run.preflight``)."""
