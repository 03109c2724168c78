"""The tests' fault and pause injection: ``TestHooks`` (``NO_HOOKS``: none), which a ``SeedRunner``
takes as ``hooks=`` and which changes no compiled program.  The command-line front ends read them
from environment variables (``shwm_jax.run.cli.hooks_from_env``, docs/testing.md)."""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class TestHooks:
    """Fault and pause injection for the tests; the default injects nothing.

    ``nan_at_policy_update=u``: PPO update ``u`` (1-based) runs with eta = NaN (a NaN reward bonus,
    so that update's value and policy losses are NaN); the selection ``where(updates_done == u - 1,
    nan, eta)`` is compiled in always, so the hook changes no program.  ``nan_in_pretrain``: phase 2
    runs with kl_weight = NaN.  ``pause_at_step=k``: after saving checkpoint step ``k``, ``run``
    prints ``paused after checkpoint step k`` to stderr and waits until ``should_stop()`` (or a
    signal kills the process).  ``code_version`` replaces the code version in the checkpoint
    fingerprint (``shwm_jax.run.plan.run_fingerprint``), so that tests running beside edits of the
    source tree can resume their own checkpoints.  The command-line front ends read these from
    environment variables (``shwm_jax.run.cli.hooks_from_env``, docs/testing.md)."""

    __test__ = False  # not a pytest test class

    nan_at_policy_update: int | None = None
    nan_in_pretrain: bool = False
    pause_at_step: int | None = None
    code_version: str | None = None


NO_HOOKS = TestHooks()
