"""The runner's non-finite checks: after every pre-training chunk and every PPO chunk, the first
NaN/inf loss term (in the order of ``PRETRAIN_LOSS_TERMS`` / ``POLICY_LOSS_TERMS``) or, failing
that, non-finite parameters raise ``errors.NonFiniteError`` naming the phase, the epoch or
update, the terms and the rows, before the bad carry is checkpointed."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from shwm_jax.run.errors import NonFiniteError

PRETRAIN_LOSS_TERMS = (
    "train_loss",
    "recon",
    "kl",
    "dyn",
    "reward",
    "val_loss",
    "val_recon",
    "val_kl",
    "val_dyn",
    "val_reward",
    "val_latent_mse",
)
POLICY_LOSS_TERMS = ("pg_loss", "value_loss", "entropy", "smooth_loss", "approx_kl", "grad_norm")


def first_nonfinite(hist: dict[str, np.ndarray], order: Sequence[str]):
    """(index along axis 1, keys non-finite there, row positions) of the first non-finite entry, or None."""
    bad = {
        k: ~np.isfinite(np.asarray(v, np.float64))
        for k, v in hist.items()
        if np.issubdtype(np.asarray(v).dtype, np.floating)
    }
    if not bad or not any(b.any() for b in bad.values()):
        return None
    n = next(iter(bad.values())).shape[1]
    for t in range(n):
        keys = [k for k, b in bad.items() if b[:, t].any()]
        if keys:
            keys.sort(key=lambda k: (order.index(k) if k in order else len(order), k))
            rows = sorted({int(r) for k in keys for r in np.nonzero(bad[k][:, t])[0]})
            return t, keys, rows
    return None


class NonFiniteCheck:
    """The checks of one runner: ``labels`` names every real row (``SeedRunner.row_labels``).  Each
    check gets the run's ``checkpoints`` (``phase_checkpoints.PhaseCheckpoints``: its ``directory``,
    None when checkpointing is off, and ``last_step``), which the error names as the last good one."""

    def __init__(self, labels: Sequence[str]):
        self.labels = list(labels)

    def pretrain(self, hist: dict, finite, done_before: int, epochs: int, checkpoints: Any) -> None:
        """A chunk of pre-training epochs ``done_before + 1 ..`` of ``epochs``."""
        n = next(iter(hist.values())).shape[1]
        self._raise(
            "phase 2 (pretrain)",
            {k: hist[k] for k in PRETRAIN_LOSS_TERMS if k in hist},
            PRETRAIN_LOSS_TERMS,
            lambda t: f"epoch {done_before + t + 1} of {epochs}",
            finite,
            f"the end of epoch {done_before + n}",
            "world-model parameters",
            checkpoints,
        )

    def chunk(self, metrics: dict, finite, done_before: int, total: int, checkpoints: Any) -> None:
        """A chunk of PPO updates ``done_before + 1 ..`` of ``total``."""
        n = next(iter(metrics.values())).shape[1]
        self._raise(
            "phase 3 (policy)",
            metrics,
            POLICY_LOSS_TERMS,
            lambda t: f"update {done_before + t + 1} of {total}",
            finite,
            f"update {done_before + n} of {total}",
            "agent parameters",
            checkpoints,
        )

    def _raise(self, phase, hist, terms, at, finite, at_end, params_name, checkpoints) -> None:
        """``NonFiniteError`` for the first non-finite loss term of ``hist`` (its step t is ``at(t)``),
        else for non-finite parameters (``finite`` False for a row) at ``at_end``; else nothing."""
        found = first_nonfinite(hist, terms)
        if found is not None:
            t, keys, rows = found
            where = at(t)
        elif not np.all(finite):
            keys, rows, where = [params_name], [int(i) for i in np.nonzero(~np.asarray(finite))[0]], at_end
        else:
            return
        labels = [self.labels[r] for r in rows]
        raise NonFiniteError(phase, where, keys, labels, checkpoints.last_step, checkpoints.directory)
