"""Ctrl-C and SIGTERM during a train run: ``Interrupt``, the ``should_stop`` flag of
``SeedRunner.run`` (the current phase or chunk is finished and checkpointed first)."""

from __future__ import annotations

import os
import signal
import sys


class Interrupt:
    """Ctrl-C (SIGINT) or SIGTERM (how a cluster scheduler preempts a job): the first sets a flag (the
    runner finishes the current phase or chunk, saves its checkpoint and stops; the exit status is
    then ``status``: 130 after Ctrl-C, 143 after SIGTERM); a second signal aborts at once."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.signum: int | None = None
        self._old = {s: signal.signal(s, self._handle) for s in self.SIGNALS}

    @property
    def flag(self) -> bool:
        return self.signum is not None

    @property
    def status(self) -> int:
        """128 + the signal number: 143 after SIGTERM, else 130 (Ctrl-C)."""
        return 128 + int(signal.SIGTERM if self.signum == signal.SIGTERM else signal.SIGINT)

    def describe(self) -> str:
        return "terminated (SIGTERM)" if self.signum == signal.SIGTERM else "interrupted"

    def _handle(self, signum, frame):
        if self.flag:
            if signum == signal.SIGINT:
                raise KeyboardInterrupt
            signal.signal(signum, signal.SIG_DFL)  # a second SIGTERM: die as if unhandled (status 143)
            os.kill(os.getpid(), signum)
            return
        self.signum = signum
        if signum == signal.SIGTERM:
            notice = "\nSIGTERM: finishing the current step and saving a checkpoint (a second SIGTERM aborts)"
        else:
            notice = "\ninterrupt: finishing the current step and saving a checkpoint (Ctrl-C again to abort)"
        print(notice, file=sys.stderr, flush=True)

    def __call__(self) -> bool:
        return self.flag

    def restore(self):
        for s, old in self._old.items():
            signal.signal(s, old)
