"""TensorBoard scalars of a run: what ``history.csv`` holds, one TensorBoard run per seed.

``TBLog(base_dirs)`` writes, for every row (sweep point x seed) of a ``runner.SeedRunner``, the
scalars of ``history.csv`` to ``<base>/tb/seed_<s>/`` (``base``: the run directory, a sweep point's
directory or an experiments variant's ``runs/<row>``), so ``tensorboard --logdir runs/``
compares seeds and variants:

* ``policy/<column>`` at step = the PPO update number (1, 2, ...): every per-update column of
  ``history.csv`` (return, success rate, entropy, losses, U_enc / U_dyn / U_map / U_total, the
  U_total clip fraction, ...), written from ``SeedRunner.run``'s ``on_chunk`` (host numpy the runner
  already has at the end of a chunk: no extra device sync);
* ``perf/env_steps_per_s`` at the last update of each chunk (the chunk's env steps / wall seconds);
* ``pretrain/<key>`` at step = the pre-training epoch (1, 2, ...): the ``wm_<key>`` columns
  (training and validation losses, U_enc / U_dyn on the validation split, ...), written when
  phase 2 ends (``on_phase_end("pretrain", info)``, whose ``info["history"]`` is the per-epoch
  history) or, when phase 2 was not run here (a shared or stored world model, a resumed run),
  from the history ``finish`` gets.

Keys that a variant does not have are simply absent; non-finite values are skipped.  Writing never
stops a run: the first failure (tensorboardX missing, an unwritable directory, ...) prints one
warning on stderr and turns the log off.  ``TBLog(None)`` (``--no-tensorboard``) writes nothing.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

TB_DIR = "tb"


def seed_dir(base: Path | str, seed: int) -> Path:
    """Where the TensorBoard run of ``seed`` goes: ``<base>/tb/seed_<seed>``."""
    return Path(base) / TB_DIR / f"seed_{int(seed)}"


def scalar_columns(hist: dict) -> dict[str, np.ndarray]:
    """History arrays ``[rows, steps, ...]`` -> one ``[rows, steps]`` column per element (``key_0``, ...),
    the columns of ``history.csv``."""
    out = {}
    for k, v in hist.items():
        v = np.asarray(v)
        if v.ndim < 2:
            continue
        if v.ndim == 2:
            out[k] = v
        else:
            flat = v.reshape(*v.shape[:2], -1)
            out.update({f"{k}_{j}": flat[:, :, j] for j in range(flat.shape[-1])})
    return out


class EventFile:
    """One TensorBoard event file in ``logdir``, written synchronously (``tensorboardX``'s record
    writer and protobufs; its ``SummaryWriter`` queues events for a background thread, so a killed
    run could lose what a flush had not yet reached).  The name carries the process id and a counter,
    so files of a run and of its ``--resume`` never collide."""

    _count = 0

    def __init__(self, logdir: Path):
        from tensorboardX.event_file_writer import EventsWriter

        Path(logdir).mkdir(parents=True, exist_ok=True)
        EventFile._count += 1
        self._events = EventsWriter(str(Path(logdir) / "events"), f".{os.getpid()}.{EventFile._count}")

    def add_scalar(self, tag: str, value: float, step: int) -> None:
        from tensorboardX.proto import event_pb2
        from tensorboardX.summary import scalar

        event = event_pb2.Event(wall_time=time.time(), step=int(step), summary=scalar(tag, float(value)))
        self._events.write_event(event)

    def flush(self) -> None:
        self._events.flush()

    def close(self) -> None:
        self._events.close()


class TBLog:
    """One ``EventFile`` per local row, opened on first use.

    ``row_dirs``: the TensorBoard directory of each local row, in the order of the runner's host
    arrays (``runner.local_real``), or None to write nothing.  ``resumed_updates``: PPO updates a
    resumed run has already logged (their steps are not written again)."""

    def __init__(
        self, row_dirs: Sequence[Path] | None, resumed_updates: int = 0, warn: Callable | None = None
    ):
        self.row_dirs = None if row_dirs is None else [Path(d) for d in row_dirs]
        self.resumed_updates = int(resumed_updates)
        self._writers: dict[int, object] = {}
        self._warn = warn or (lambda msg: print(msg, file=sys.stderr, flush=True))
        self.pretrain_written = False
        self.failed: str | None = None

    @property
    def enabled(self) -> bool:
        return self.row_dirs is not None and self.failed is None

    # ------------------------------------------------------------------ guarded writes
    def _guard(self, fn, *args) -> None:
        if not self.enabled:
            return
        try:
            fn(*args)
        except Exception as e:  # noqa: BLE001 - a log must never stop a run
            self.failed = f"{type(e).__name__}: {e}"
            self._warn(f"warning: TensorBoard logging is off for the rest of this run ({self.failed})")
            self._close_all()

    def _writer(self, i: int):
        w = self._writers.get(i)
        if w is None:
            w = self._writers[i] = EventFile(self.row_dirs[i])
        return w

    def _scalars(self, prefix: str, columns: dict, first_step: int, skip_through: int = 0) -> None:
        if not columns:
            return
        for i in range(len(self.row_dirs)):
            w = self._writer(i)
            for k, v in columns.items():
                for j, x in enumerate(np.asarray(v)[i]):
                    step = first_step + j
                    if step > skip_through and np.isfinite(x):
                        w.add_scalar(f"{prefix}/{k}", float(x), step)

    # ------------------------------------------------------------------ the runner's callbacks
    def chunk(self, done: int, metrics: dict, env_steps_per_s: float | None = None) -> None:
        """After a phase-3 chunk: ``metrics`` ``{key: [rows, n, ...]}`` of updates ``done-n+1 .. done``."""
        self._guard(self._chunk, done, metrics, env_steps_per_s)

    def _chunk(self, done, metrics, env_steps_per_s):
        cols = scalar_columns(metrics)
        if not cols:
            return
        n = next(iter(cols.values())).shape[1]
        self._scalars("policy", cols, done - n + 1, self.resumed_updates)
        if env_steps_per_s is not None and done > self.resumed_updates and np.isfinite(env_steps_per_s):
            for i in range(len(self.row_dirs)):
                self._writer(i).add_scalar("perf/env_steps_per_s", float(env_steps_per_s), done)
        for w in self._writers.values():
            w.flush()

    def pretrain(self, history: dict) -> None:
        """The per-epoch world-model history ``{key: [rows, epochs, ...]}`` (epoch 1 first)."""
        self._guard(self._pretrain, history)

    def _pretrain(self, history):
        self.pretrain_written = True
        self._scalars("pretrain", scalar_columns(history or {}), 1)
        for w in self._writers.values():
            w.flush()

    def phase_end(self, name: str, info: dict) -> None:
        if name == "pretrain" and "history" in info:
            self.pretrain(info["history"])

    def finish(self, wm_history: dict | None = None) -> None:
        """End of the run: the pre-training scalars if phase 2 was not run here, then close."""
        if wm_history is not None and not self.pretrain_written:
            self.pretrain(wm_history)
        self.close()

    def close(self) -> None:
        """Flush and close every writer (idempotent; a failing close is ignored)."""
        self._close_all()

    def _close_all(self) -> None:
        writers, self._writers = self._writers, {}
        for w in writers.values():
            try:
                w.close()
            except Exception:  # noqa: BLE001 - a log must never stop a run
                pass
