"""A run's checkpoints by phase: ``Phase`` (what a checkpoint ends), ``Restored`` (what resuming
starts from), ``PhaseCheckpoints`` (the saves of one ``SeedRunner.run``) and ``restore``.

Checkpoint steps count 0, 1, ... across the phases of a run (a resumed run goes on from the step it
restored); each step's meta holds ``phase``, ``updates_done``, ``epochs_done`` (``pretrain_epochs``
only) and the row ``layout``.  With several processes every process counts the steps and polls
``should_stop`` (or-ed over processes, so all stop together); process 0 writes.
"""

from __future__ import annotations

import enum
import sys
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import numpy as np

from shwm_jax.run.errors import Interrupted
from shwm_jax.run.sharding import any_process


class Phase(enum.StrEnum):
    """The phases a checkpoint can end, in run order (``PRETRAIN_EPOCHS``: pre-training partly done).
    A ``str``: equal to its name in the checkpoint's meta (``Phase.POLICY == "policy"``)."""

    COLLECT = "collect"
    PRETRAIN_EPOCHS = "pretrain_epochs"
    PRETRAIN = "pretrain"
    POLICY = "policy"


CHECKPOINT_PHASES = tuple(p.value for p in Phase)


class Restored(NamedTuple):
    """Where a run starts: after checkpoint ``step`` (None: not from a checkpoint, e.g. a world model
    passed in), at the end of ``phase``, with ``carry`` (host numpy of all real rows)."""

    step: int | None
    phase: Phase
    updates_done: int
    carry: dict
    epochs_done: int = 0  # phase "pretrain_epochs": pre-training epochs done


class PhaseCheckpoints:
    """The checkpoints of one run.  ``checkpointer``: a ``checkpoint.Checkpointer`` or None (no
    checkpoints; ``should_stop`` is still polled after every phase and chunk); ``layout``: the row
    layout every step's meta records (``SeedRunner.checkpoint_layout``); ``last_step``: the step the
    run resumed from (None: none yet); ``writer``: whether this process writes (process 0);
    ``pause_at``: the test hook ``TestHooks.pause_at_step``."""

    def __init__(
        self,
        checkpointer,
        layout: dict,
        *,
        last_step: int | None = None,
        writer: bool = True,
        pause_at: int | None = None,
        should_stop: Callable[[], bool] | None = None,
    ):
        self.checkpointer, self.layout, self.last_step = checkpointer, layout, last_step
        self.writer = checkpointer is not None and writer
        self.pause_at = pause_at
        self.should_stop = should_stop or (lambda: False)
        self.directory = None if checkpointer is None else str(checkpointer.directory)

    def save(
        self,
        phase: Phase,
        carry: dict,
        *,
        updates_done: int = 0,
        epochs_done: int | None = None,
        label: str | None = None,
    ) -> None:
        """Save ``carry`` as the next step (if checkpointing), then raise ``Interrupted`` if
        ``should_stop()`` (``label``: what the message says was done, default the phase)."""
        if self.checkpointer is not None:
            step = 0 if self.last_step is None else self.last_step + 1
            if self.writer:
                meta = {"phase": phase.value, "updates_done": int(updates_done), "layout": self.layout}
                if epochs_done is not None:
                    meta["epochs_done"] = int(epochs_done)
                self.checkpointer.save(step, carry, meta=meta)
            self.last_step = step
            if self.pause_at is not None and step == self.pause_at:
                print(f"paused after checkpoint step {step}", file=sys.stderr, flush=True)
                while not self.should_stop():
                    time.sleep(0.05)
        if any_process(self.should_stop()):
            raise Interrupted(self.last_step, label or phase.value)


def restore(checkpointer, layout: dict, like: Callable[[Phase, int, int], Any]) -> Restored:
    """The latest checkpoint of ``checkpointer`` (``CheckpointError`` if absent, of another
    ``layout``, or corrupt); ``like(phase, updates_done, epochs_done)``: the carry's shapes."""
    from shwm_jax.run.checkpoint import CheckpointError  # orbax is imported only where checkpoints are

    step = checkpointer.latest_step()
    if step is None:
        raise CheckpointError(f"no checkpoint found in {checkpointer.directory}; nothing to resume")
    meta = checkpointer.read_meta(step)
    if meta.get("layout") != layout or meta.get("phase") not in CHECKPOINT_PHASES:
        raise CheckpointError(
            f"checkpoint step {step} in {checkpointer.directory} holds {meta.get('layout')}, this run "
            f"has {layout}; resume with the arguments the run was started with"
        )
    updates, epochs = int(meta.get("updates_done", 0)), int(meta.get("epochs_done", 0))
    carry, meta = checkpointer.restore(like(Phase(meta["phase"]), updates, epochs), step)
    carry = jax.tree.map(np.asarray, carry)
    return Restored(step, Phase(meta["phase"]), updates, carry, epochs)
