"""Seeds and sweep points sharded over devices: one mesh axis ``"seed"``, ``vmap`` inside each shard.

A run is a list of *rows* (sweep point x seed).  ``SeedMesh`` lays them out on a 1-D mesh
(``jax.make_mesh((D,), ("seed",))``): the row count is padded to a multiple of D by repeating the
last row (a padded row is an exact copy of it and is dropped from every result), device d holds
rows ``[d*R'/D, (d+1)*R'/D)``, and every phase function runs as

    jax.jit(jax.shard_map(jax.vmap(fn), mesh=mesh, in_specs=P("seed"), out_specs=P("seed")))

so no data crosses devices; one device is a 1-device mesh (one code path).  ``RowLayout`` is a
runner's rows on the mesh: the padding, this process's rows and every move of row arrays between
the host and the devices (``put``, ``host``, ``gather``, ``local_view``).  ``set_cpu_device_count``
must run before JAX initialises its backends; ``cap_devices`` lowers a device count above the rows
to the row count.  ``initialize_distributed`` wraps ``jax.distributed.initialize``: inputs are
built with ``jax.make_array_from_callback``, and ``local_rows`` reads back each process's own rows,
in order.  Details: docs/design-choices.md, "shwm_jax.run.sharding".
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Callable
from typing import Any

import numpy as np

SEED_AXIS = "seed"


# --------------------------------------------------------------------------- device setup


def set_cpu_device_count(n: int) -> None:
    """Ask for ``n`` CPU devices; call before the first JAX operation.

    Raises ``RuntimeError`` if JAX's backends are already initialised with another count.
    """
    n = int(n)
    os.environ["JAX_NUM_CPU_DEVICES"] = str(n)
    if "jax" in sys.modules:
        import jax

        try:
            jax.config.update("jax_num_cpu_devices", n)
        except RuntimeError:  # backends already up: fine if they already have enough devices
            if jax.default_backend() == "cpu" and jax.local_device_count() < n:
                raise RuntimeError(
                    f"JAX is already initialised with {jax.local_device_count()} CPU device(s); "
                    f"{n} were asked for (set JAX_NUM_CPU_DEVICES={n} before starting Python)"
                ) from None


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity mask; ``os.cpu_count()`` elsewhere)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def auto_cpu_devices(rows: int) -> int | None:
    """The default device count of a run: on CPU one XLA device per usable core, at most ``rows``.

    XLA:CPU runs a batched matmul (the ensemble's, and every vmapped layer's) on one thread, so a
    single CPU device leaves the other cores idle; with one device per core the seed rows are
    split between them (measured on the 2-core CI machine: 10 seeds of pre-training 1.5x faster,
    ``benchmarks/world_model_throughput.py``).  Does nothing (and returns the count in force) when
    ``JAX_NUM_CPU_DEVICES`` or ``XLA_FLAGS=--xla_force_host_platform_device_count`` is already
    set (returning that ``JAX_NUM_CPU_DEVICES``, or None for ``XLA_FLAGS``), or when JAX's backends
    are already up (returning their device count).  Per-seed results on another device count agree
    to float tolerance, not bitwise (docs/cli.md, "Sweeps and clusters").
    """
    if os.environ.get("JAX_NUM_CPU_DEVICES"):
        return int(os.environ["JAX_NUM_CPU_DEVICES"])
    if "device_count" in os.environ.get("XLA_FLAGS", ""):
        return None
    n = max(1, min(usable_cores(), int(rows)))
    try:
        set_cpu_device_count(n)
    except RuntimeError:  # already initialised: keep what is there
        import jax

        return jax.local_device_count()
    return n


def configure_cpu_devices(devices: int | None, rows: int) -> None:
    """``devices`` CPU devices (``set_cpu_device_count``), or for None the ``auto_cpu_devices(rows)``
    default; call before the first JAX operation (``RuntimeError`` as ``set_cpu_device_count``)."""
    if devices is None:
        auto_cpu_devices(rows)
    else:
        set_cpu_device_count(devices)


def cap_devices(devices: int | None, rows: int, processes: int = 1) -> int | None:
    """``devices`` (per process) capped at the rows each process can hold, ``ceil(rows / processes)``.

    More devices than rows add no speed: the extra devices would run padding rows (copies of the
    last row, dropped from every result), e.g. 2 rows on 99 devices are padded to 99 and cost about
    50x the work.  Prints a one-line notice on stderr when it caps; None (the default device count)
    is returned as is.
    """
    if devices is None:
        return None
    most = max(1, math.ceil(int(rows) / max(1, int(processes))))
    if devices <= most:
        return devices
    what = "the number of rows"
    if processes > 1:
        what += f" per process: {rows} over {processes}"
    print(f"--devices {devices} capped at {most} ({what})", file=sys.stderr, flush=True)
    return most


def initialize_distributed(coordinator: str, num_processes: int, process_id: int) -> None:
    """``jax.distributed.initialize`` for a multi-host run (a no-op for one process)."""
    import jax

    if num_processes <= 1:
        return
    jax.distributed.initialize(
        coordinator_address=coordinator, num_processes=num_processes, process_id=process_id
    )


# --------------------------------------------------------------------------- the mesh


class SeedMesh:
    """A 1-D ``"seed"`` mesh over ``devices_per_process`` local devices of every process (default all)."""

    def __init__(self, devices_per_process: int | None = None):
        import jax
        from jax.sharding import NamedSharding, PartitionSpec

        procs = sorted({d.process_index for d in jax.devices()})
        devices = []
        for p in procs:
            local = [d for d in jax.devices() if d.process_index == p]
            n = len(local) if devices_per_process is None else int(devices_per_process)
            if n < 1 or n > len(local):
                raise ValueError(
                    f"devices={n} is invalid; allowed: 1..{len(local)} (the devices of process {p})"
                )
            devices += local[:n]
        self.devices = devices
        self.size = len(devices)
        self.mesh = jax.make_mesh((self.size,), (SEED_AXIS,), devices=devices)
        self.spec = PartitionSpec(SEED_AXIS)
        self.sharding = NamedSharding(self.mesh, self.spec)
        self.process_index = jax.process_index()
        self.process_count = jax.process_count()

    # ------------------------------------------------------------- row layout
    def padded(self, rows: int) -> int:
        """The smallest multiple of the device count >= ``rows``."""
        return int(math.ceil(rows / self.size) * self.size)

    def block(self, padded_rows: int) -> int:
        """Rows per device."""
        return padded_rows // self.size

    def local_row_ids(self, padded_rows: int) -> list[int]:
        """Global row indices held by this process, ascending (padding rows included)."""
        b = self.block(padded_rows)
        out = []
        for i, d in enumerate(self.devices):
            if d.process_index == self.process_index:
                out += list(range(i * b, (i + 1) * b))
        return out

    # ------------------------------------------------------------- programs
    def map(self, fn: Callable, num_args: int) -> Callable:
        """``jit(shard_map(vmap(fn)))`` with every argument and output split along rows."""
        import jax

        specs = tuple(self.spec for _ in range(num_args))
        # check_vma=False: the rows never communicate, and the model code (scans with constant initial
        # carries) would otherwise need pcast annotations for shard_map's varying-axis type check.
        return jax.jit(
            jax.shard_map(jax.vmap(fn), mesh=self.mesh, in_specs=specs, out_specs=self.spec, check_vma=False)
        )

    # ------------------------------------------------------------- data movement
    def put(self, host_tree: Any) -> Any:
        """Global row-sharded arrays from full host arrays (leading axis = padded rows)."""
        import jax

        def one(x):
            x = np.asarray(x)
            return jax.make_array_from_callback(x.shape, self.sharding, lambda idx: x[idx])

        return jax.tree.map(one, host_tree)

    def local_rows(self, tree: Any) -> Any:
        """Host numpy copies of this process's rows of every leaf (padding included), ascending."""
        import jax

        def one(x):
            if not isinstance(x, jax.Array):
                return np.asarray(x)
            if x.ndim == 0:
                return np.asarray(x.addressable_data(0))
            shards = {}
            for s in x.addressable_shards:
                start = s.index[0].start or 0
                shards.setdefault(start, s)  # replicas (none on this mesh) would repeat a start
            return np.concatenate([np.asarray(shards[k].data) for k in sorted(shards)], axis=0)

        return jax.tree.map(one, tree)


def pad_rows(host_tree: Any, padded_rows: int) -> Any:
    """Repeat the last row of every leaf up to ``padded_rows`` rows."""
    import jax

    def one(x):
        x = np.asarray(x)
        extra = padded_rows - x.shape[0]
        if extra <= 0:
            return x
        return np.concatenate([x, np.repeat(x[-1:], extra, axis=0)], axis=0)

    return jax.tree.map(one, host_tree)


class RowLayout:
    """``num_rows`` rows on a ``SeedMesh``: the padding, this process's rows, and every move of row
    arrays between the host and the devices (the one place a runner touches the mesh's rows).

    ``padded_rows``: the rows the programs see (a multiple of the device count; padding rows repeat
    the last row); ``local_ids``: the global rows this process holds, padding included, ascending;
    ``local_real``: those of them that are real rows.  *Host arrays of all real rows* (leading axis
    ``num_rows``) are what checkpoints hold and ``gather`` returns; *global arrays* are row-sharded
    ``jax.Array``s of the padded rows, what the programs take and return.
    """

    def __init__(self, mesh: SeedMesh, num_rows: int):
        self.mesh = mesh
        self.num_rows = int(num_rows)
        self.padded_rows = mesh.padded(self.num_rows)
        self.local_ids = mesh.local_row_ids(self.padded_rows)
        self.local_real = [i for i in self.local_ids if i < self.num_rows]
        self._real_pos = np.array([i for i, g in enumerate(self.local_ids) if g < self.num_rows], dtype=int)

    @property
    def local_devices(self) -> int:
        """This process's devices of the mesh."""
        return sum(1 for d in self.mesh.devices if d.process_index == self.mesh.process_index)

    def pad(self, tree: Any) -> Any:
        """Host arrays of the real rows -> of the padded rows (repeat the last row)."""
        return pad_rows(tree, self.padded_rows)

    def put(self, tree: Any) -> Any:
        """Global row-sharded arrays from host arrays of all real rows (as returned by ``gather``)."""
        return self.mesh.put(self.pad(tree))

    def host(self, tree: Any) -> Any:
        """Numpy copies of this process's real rows of global arrays (padding dropped)."""
        import jax

        return jax.tree.map(lambda x: x[self._real_pos], self.mesh.local_rows(tree))

    def gather(self, tree: Any) -> Any:
        """Numpy copies of all real rows of global arrays, on every process (a collective with several
        processes)."""
        import jax

        block = self.mesh.local_rows(tree)
        if self.mesh.process_count > 1:
            from jax.experimental import multihost_utils

            block = jax.tree.map(np.asarray, multihost_utils.process_allgather(block, tiled=True))
        return jax.tree.map(lambda x: x[: self.num_rows], block)

    def local_view(self, tree: Any) -> Any:
        """This process's real rows of host arrays of all real rows."""
        import jax

        idx = np.asarray(self.local_real, dtype=int)
        return jax.tree.map(lambda x: np.asarray(x)[idx], tree)

    def like(self, shapes: Any) -> Any:
        """``ShapeDtypeStruct``s of host arrays of all real rows, from shapes of padded rows."""
        import jax

        return jax.tree.map(lambda s: jax.ShapeDtypeStruct((self.num_rows, *s.shape[1:]), s.dtype), shapes)

    def abstract(self, shapes: Any) -> Any:
        """Row-sharded ``ShapeDtypeStruct``s of shapes of padded rows (what ``lower`` needs, nothing
        allocated)."""
        import jax

        sharding = self.mesh.sharding
        return jax.tree.map(
            lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sharding, weak_type=s.weak_type), shapes
        )


def all_finite(tree: Any):
    """Jittable: True iff every floating leaf of ``tree`` is finite."""
    import jax
    import jax.numpy as jnp

    flags = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.all(jnp.stack(flags)) if flags else jnp.bool_(True)


def barrier(name: str) -> None:
    """Wait for every process (no-op for one process)."""
    import jax

    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def any_process(flag: bool) -> bool:
    """``flag`` or-ed over processes, so that every process takes the same decision (a collective with
    several processes)."""
    import jax

    if jax.process_count() == 1:
        return bool(flag)
    from jax.experimental import multihost_utils

    return bool(np.any(multihost_utils.process_allgather(np.array([bool(flag)]))))


# --------------------------------------------------------------------------- per-process checkpoints


def checkpointer(directory, *, fingerprint: str, max_to_keep: int = 2):
    """A ``shwm_jax.run.checkpoint.Checkpointer`` usable from every process of a multi-host run.

    With one process it is the plain ``Checkpointer``.  With several, ``SeedRunner.run`` gathers all
    rows onto every process and only process 0 calls ``save`` (orbax writes host numpy arrays from
    process 0 only anyway); every process reads.  orbax's default multi-process mode would make all
    processes meet at barriers inside ``save``, so the managers are opened with
    ``MultiprocessingOptions(primary_host=<this process>, active_processes={<this process>})`` (and
    item handlers with the same options: ``Checkpointer(process_local=True)``).  Everything else
    (atomic steps, fingerprints, checksums) is unchanged.  The directory must be on a filesystem
    that every process can read.
    """
    import jax

    from shwm_jax.run import checkpoint as ck

    return ck.Checkpointer(
        directory, fingerprint=fingerprint, max_to_keep=max_to_keep, process_local=jax.process_count() > 1
    )
