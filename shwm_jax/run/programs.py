"""A runner's compiled programs: one ``jit(shard_map(vmap(row_fn)))`` per name
(``sharding.SeedMesh.map``), lowered and compiled once for the arguments' shapes, timed, counted,
and analysed for memory (``preflight.program_memory``) without running."""

from __future__ import annotations

import time
from typing import Any

import jax

from shwm_jax.run import preflight
from shwm_jax.run.sharding import RowLayout

TIMING_KEYS = ("compile_s", "collect_s", "pretrain_s", "policy_s", "eval_s")


class Programs:
    """The programs of one row layout, by name (``chunk<n>`` and ``pretrain<k>`` per length).

    ``timing``: compile seconds (``compile_s``) and run seconds per phase (``<phase>_s``, as ``call``
    is told); ``compiles``: compilations per name (each name compiles once)."""

    def __init__(self, layout: RowLayout):
        self.layout = layout
        self.timing = dict.fromkeys(TIMING_KEYS, 0.0)
        self.compiles: dict[str, int] = {}
        self._programs: dict[str, Any] = {}
        self._shapes: dict[str, Any] = {}

    def _program(self, name: str, row_fn, num_args: int) -> dict:
        if name not in self._programs:
            self._programs[name] = {"mapped": self.layout.mesh.map(row_fn, num_args), "compiled": None}
        return self._programs[name]

    def compiled(self, name: str, row_fn, args):
        """The compiled program ``name`` for ``args`` (arrays or row-sharded shapes), compiled once."""
        prog = self._program(name, row_fn, len(args))
        if prog["compiled"] is None:
            t0 = time.perf_counter()
            prog["compiled"] = prog["mapped"].lower(*args).compile()
            self.timing["compile_s"] += time.perf_counter() - t0
            self.compiles[name] = self.compiles.get(name, 0) + 1
        return prog["compiled"]

    def call(self, name: str, timing_key: str | None, row_fn, *args):
        """(outputs, seconds) of running ``name`` on ``args``, its seconds added to ``timing[timing_key]``."""
        fn = self.compiled(name, row_fn, args)
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        dt = time.perf_counter() - t0
        if timing_key is not None:
            self.timing[timing_key] += dt
        return out, dt

    def shape(self, name: str, row_fn, *args):
        """The output shapes of ``name`` on ``args`` (``jax.eval_shape``: nothing is computed), kept."""
        if name not in self._shapes:
            self._shapes[name] = jax.eval_shape(self._program(name, row_fn, len(args))["mapped"], *args)
        return self._shapes[name]

    def shapes(self, name: str):
        """The shapes ``shape`` kept for ``name``."""
        return self._shapes[name]

    def memory(self, name: str, row_fn, args) -> dict[str, int] | None:
        """``preflight.program_memory`` of ``name`` (compiled here if not yet) over this process's
        devices; None where the backend has no memory analysis."""
        return preflight.program_memory(self.compiled(name, row_fn, args), self.layout.local_devices)
