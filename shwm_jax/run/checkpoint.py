"""Checkpoint and resume of an arbitrary training carry with orbax's ``CheckpointManager``.

A *carry* is any JAX pytree: flax param dicts, optax optimizer states, ``flax.struct`` dataclasses,
PRNG keys (raw ``uint32`` keys from ``jax.random.PRNGKey`` or typed keys from ``jax.random.key``),
``int32`` counters, and host-side leaves such as a "history so far" list of dicts of numpy arrays.

    ckpt = Checkpointer("runs/x/ckpt", fingerprint=fingerprint(cfg.to_dict(), code_version()))
    step = ckpt.latest_step()
    if step is not None:
        carry, meta = ckpt.restore(like=jax.eval_shape(init_carry, key))
    ...
    ckpt.save(step, carry, meta={"phase": "ppo", "updates_done": n})
    ckpt.close()

Layout of one step (orbax composite checkpoint, one directory per step, the last ``max_to_keep`` kept)::

    <directory>/<step>/state/...   the carry's leaves as a flat dict {"leaf_00000": array, ...}
                                   (orbax StandardSave: OCDBT/zarr via tensorstore)
    <directory>/<step>/meta/...    JSON (orbax JsonSave): format version, fingerprint, one spec per
                                   leaf (key path, shape, dtype, kind, sha256 of its bytes) and the
                                   caller's ``meta`` dict

Design notes:

* **Atomicity.** orbax writes a step into ``<step>.orbax-checkpoint-tmp`` (older orbax versions add a
  ``-<timestamp>`` suffix) and renames it to ``<step>`` only once every item is written (its
  ``AtomicRenameTemporaryPath`` finalize, which also drops a ``commit_success.txt``).  Only
  finalized step directories are listed by ``latest_step``/``restore``, so a step whose save was
  interrupted (even by SIGKILL) is never picked up.  Saves are synchronous
  (``enable_async_checkpointing=False`` plus ``wait_until_finished``): when :meth:`Checkpointer.save`
  returns, the step is on disk and finalized.  Leftover tmp directories are removed by orbax
  (``cleanup_tmp_directories=True``) the first time a :class:`Checkpointer` saves; reading never
  touches the directory.
* **Refuse before reading arrays.** ``restore`` reads the small JSON item first and checks the
  fingerprint and the leaf specs (key paths, shapes, dtypes) against ``like``; only then are arrays
  read.  After reading, every leaf's sha256 is compared with the stored one, so a corrupt or
  truncated file can never produce a silently wrong carry.  A refused restore neither deletes nor
  writes anything (the read path uses a ``read_only`` manager).
* **Flat storage.** The carry is flattened with ``jax.tree_util`` and saved as a flat dict of numpy
  arrays; the tree structure comes from ``like`` at restore time.  This sidesteps orbax's handling of
  empty nodes (``optax.EmptyState()``, ``None``), NamedTuples and custom dataclasses, and makes the
  round trip bitwise exact (NaN payloads, ``-0.0``, bfloat16 included).
* **Leaf kinds.** ``jax.Array`` leaves are restored as ``jax.Array`` (placed with the sharding of the
  ``like`` leaf when it is not a plain single-device array), numpy arrays/scalars as numpy, Python
  ``int``/``float``/``bool`` as the same Python type, and ``jax.ShapeDtypeStruct`` leaves (from
  ``jax.eval_shape``) as ``jax.Array``.  Leading "seed" axes (e.g. a ``vmap``-ed init) need nothing
  special: they are just part of the shapes.
* **PRNG keys.** Raw ``uint32`` keys (``jax.random.PRNGKey``) are ordinary ``uint32`` arrays.  Typed
  keys (``jax.random.key``, dtype ``key<impl>``) cannot be serialized directly: they are saved as
  ``jax.random.key_data(k)`` with the implementation name recorded, and restored with
  ``jax.random.wrap_key_data(data, impl=...)``.  A raw key and a typed key are different leaves: a
  checkpoint with one does not restore into a ``like`` with the other.  With ``jax.eval_shape`` a
  typed key becomes a ``ShapeDtypeStruct`` with a key dtype, which is understood.
* **Counters.** Keep counters as ``jnp.int32`` arrays: ``jax.eval_shape`` turns a Python ``int`` into
  an ``int32`` ShapeDtypeStruct while the saved Python ``int`` is ``int64``, which is refused as a dtype
  mismatch.  Likewise keep host-side (numpy, Python) leaves concrete in ``like``: ``jax.eval_shape``
  would turn float64 numpy arrays into float32.
* **Variable-length host data.** ``like`` must have the saved structure, so for a history list that
  grows, record its length in ``meta`` and read it with :meth:`Checkpointer.read_meta` (which checks
  the fingerprint but reads no array) before building ``like``.
* **Mixing runs.** ``save`` refuses to write into a directory whose latest checkpoint carries
  another fingerprint (start a fresh directory or delete the old one), and refuses a step that is not
  larger than the latest saved step (orbax would otherwise refuse or mis-order them).
* **Logging.** orbax logs through absl (the ``"absl"`` Python logger), which by default prints
  warnings to stderr (e.g. "Given directory is read only").  ``Checkpointer(..., quiet=True)`` (the
  default) calls :func:`quiet_orbax_logging`, which raises the ``"absl"`` logger's level to ERROR
  (this affects every absl user in the process); pass ``quiet=False`` to keep absl as configured, or
  call ``logging.getLogger("absl").setLevel(logging.INFO)`` afterwards to see orbax's chatter.
* **One writer per directory.** The first save of a :class:`Checkpointer` deletes every
  ``*.orbax-checkpoint-tmp*`` directory it finds, so do not let two processes save into one directory.
* **Corrupt files.** When tensorstore fails to read a damaged file, orbax abandons its event loop while
  other reads are in flight; asyncio may then log "Task exception was never retrieved" / "Event loop is
  closed".  That is noise: the :class:`CheckpointError` raised is what matters.
* **Durability.** A completed save survives the death of the process (SIGKILL; tested).  Surviving a
  power loss is not verified: tensorstore writes the array files with ``file_io_sync``, but whether the
  JSON item and the final rename reach the disk is up to orbax and the filesystem.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import json
import logging
import pathlib
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

__all__ = [
    "CheckpointError",
    "Checkpointer",
    "code_version",
    "fingerprint",
    "quiet_orbax_logging",
]

FORMAT_VERSION = 1
_STATE = "state"
_META = "meta"
_ITEMS = (_STATE, _META)


class CheckpointError(Exception):
    """A checkpoint cannot be saved or restored; the message says what, where and what to do."""


# --------------------------------------------------------------------------- fingerprints


def _canonical(obj: Any, where: str = "config") -> Any:
    """Convert ``obj`` to plain JSON types (dicts with ``str`` keys, lists, str, int, float, bool, None)."""
    if obj is None or isinstance(obj, bool | str):
        return obj
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        return float(obj)
    if isinstance(obj, enum.Enum):
        return _canonical(obj.value, where)
    if isinstance(obj, np.generic):
        return _canonical(obj.item(), where)
    if isinstance(obj, np.ndarray | jax.Array):
        return _canonical(np.asarray(obj).tolist(), where)
    if isinstance(obj, pathlib.PurePath):
        return str(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        obj = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        out: dict[str, Any] = {}
        for k, v in obj.items():
            if isinstance(k, bool) or not isinstance(k, str | int):
                raise TypeError(f"{where}: dict key {k!r} is not a str or int; use string keys")
            key = str(k)
            if key in out:
                raise TypeError(f"{where}: dict keys collide after conversion to str: {key!r}")
            out[key] = _canonical(v, f"{where}[{key!r}]")
        return out
    if isinstance(obj, list | tuple):
        return [_canonical(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, set | frozenset):
        items = [_canonical(v, f"{where}{{}}") for v in obj]
        return sorted(items, key=lambda v: json.dumps(v, sort_keys=True))
    raise TypeError(
        f"{where}: value of type {type(obj).__name__} is not JSON-able; "
        "pass plain numbers, strings, lists and dicts"
    )


def _canonical_json(obj: Any, where: str) -> str:
    return json.dumps(_canonical(obj, where), sort_keys=True, separators=(",", ":"), ensure_ascii=True)


def fingerprint(config_dict: dict, code_version: str) -> str:
    """Return a stable hash (sha256 hex of canonical JSON) of a config dict and a code version string.

    Canonical JSON: sorted keys, no whitespace, ASCII; tuples become lists, numpy scalars/arrays become
    Python numbers/lists, dataclasses become dicts, int keys become strings.  Floats are written with
    Python's shortest round-trip ``repr``, so the hash is identical across processes and machines.
    """
    if hasattr(config_dict, "to_dict") and not isinstance(config_dict, Mapping):
        config_dict = config_dict.to_dict()
    payload = _canonical_json({"config": config_dict, "code_version": str(code_version)}, "config")
    return hashlib.sha256(payload.encode("utf-8")).hexdigest()


def code_version() -> str:
    """Return ``"<package version>+src.<hash>"``: the hash covers every ``.py`` file of ``shwm_jax`` and
    ``envs`` (located through their ``__file__``), so edited code does not resume an old checkpoint."""
    import envs
    import shwm_jax

    h = hashlib.sha256()
    for pkg in (shwm_jax, envs):
        root = pathlib.Path(pkg.__file__).resolve().parent
        files = sorted(p for p in root.rglob("*.py") if "__pycache__" not in p.relative_to(root).parts)
        for path in files:
            rel = f"{pkg.__name__}/{path.relative_to(root).as_posix()}".encode()
            data = path.read_bytes()
            h.update(len(rel).to_bytes(8, "little") + rel + len(data).to_bytes(8, "little") + data)
    version = getattr(shwm_jax, "__version__", None)
    if version is None:
        try:
            from importlib.metadata import version as _dist_version

            version = _dist_version("shwm-jax")
        except Exception:  # noqa: BLE001 - not installed: the source hash still identifies the code
            version = "0+unknown"
    return f"{version}+src.{h.hexdigest()[:16]}"


def quiet_orbax_logging(level: int = logging.ERROR) -> None:
    """Raise the ``"absl"`` logger (which orbax logs through) to at least ``level``; never lowers it."""
    logger = logging.getLogger("absl")
    if logger.getEffectiveLevel() < level:
        logger.setLevel(level)


# --------------------------------------------------------------------------- leaf handling


def _is_key_dtype(dtype: Any) -> bool:
    try:
        return jnp.issubdtype(dtype, jax.dtypes.prng_key)
    except TypeError:
        return False


def _key_impl_name(leaf: Any) -> str:
    """The PRNG implementation name of a typed-key array or ShapeDtypeStruct, e.g. ``"threefry2x32"``."""
    if isinstance(leaf, jax.Array):
        return str(jax.random.key_impl(leaf))
    names: list[str] = []

    def probe(x):  # key_impl needs a (traced) array; eval_shape provides one without computing anything
        names.append(str(jax.random.key_impl(x)))
        return jax.random.key_data(x)

    jax.eval_shape(probe, leaf)
    return names[0]


def _leaf_spec(path: str, leaf: Any) -> dict[str, Any]:
    """Kind, shape and dtype of one carry or ``like`` leaf (no data is touched)."""
    if isinstance(leaf, jax.ShapeDtypeStruct):
        kind = "jax"
        shape, dtype = tuple(leaf.shape), leaf.dtype
    elif isinstance(leaf, jax.Array):
        kind = "jax"
        shape, dtype = tuple(leaf.shape), leaf.dtype
    elif isinstance(leaf, np.ndarray | np.generic):
        kind = "numpy"
        shape, dtype = tuple(np.shape(leaf)), np.asarray(leaf).dtype
    elif isinstance(leaf, bool | int | float | complex):
        kind = "python"
        shape, dtype = (), np.asarray(leaf).dtype
    else:
        raise CheckpointError(
            f"carry leaf {path or '<root>'} has unsupported type {type(leaf).__name__}; "
            "use jax/numpy arrays or Python numbers (mark other fields pytree_node=False)"
        )
    if _is_key_dtype(dtype):
        impl = _key_impl_name(leaf)
        return {"path": path, "kind": "key", "shape": list(shape), "dtype": "key", "impl": impl}
    # The dtype *name* ("float32", "bfloat16"): ``np.dtype(...).str`` is "<V2" for bfloat16 and does not
    # round-trip; ``jnp.dtype(name)`` does.
    return {"path": path, "kind": kind, "shape": list(shape), "dtype": str(np.dtype(dtype))}


def _flatten(tree: Any) -> tuple[list[str], list[Any], Any]:
    flat, treedef = jax.tree_util.tree_flatten_with_path(tree)
    paths = [jax.tree_util.keystr(p) for p, _ in flat]
    return paths, [leaf for _, leaf in flat], treedef


def _to_host(spec: dict[str, Any], leaf: Any) -> np.ndarray:
    """The numpy array actually written for one leaf (typed keys as their ``uint32`` key data)."""
    if spec["kind"] == "key":
        leaf = jax.random.key_data(leaf)
    arr = np.asarray(jax.device_get(leaf))
    if not arr.dtype.isnative:
        arr = arr.astype(arr.dtype.newbyteorder("="))
    return arr


def _digest(arr: np.ndarray) -> str:
    flat = np.ascontiguousarray(arr).reshape(-1)
    return hashlib.sha256(flat.view(np.uint8)).hexdigest()


def _describe(spec: dict[str, Any]) -> str:
    dtype = f"key<{spec['impl']}>" if spec["kind"] == "key" else spec["dtype"]
    return f"shape {tuple(spec['shape'])} dtype {dtype}"


def _from_host(arr: np.ndarray, like_leaf: Any, spec: dict[str, Any]) -> Any:
    """Turn a restored numpy array into the same kind of leaf as ``like_leaf``."""
    if spec["kind"] == "key":
        arr = jax.random.wrap_key_data(jnp.asarray(arr), impl=spec["impl"])
        if isinstance(like_leaf, jax.Array) and not _is_plain_single_device(like_leaf.sharding):
            arr = jax.device_put(arr, like_leaf.sharding)
        return arr
    if isinstance(like_leaf, jax.ShapeDtypeStruct | jax.Array):
        sharding = getattr(like_leaf, "sharding", None)
        if sharding is not None and not _is_plain_single_device(sharding):
            return jax.device_put(arr, sharding)
        return jnp.asarray(arr)
    if isinstance(like_leaf, np.generic):
        return arr[()]
    if isinstance(like_leaf, np.ndarray):
        return arr
    return type(like_leaf)(arr.item())  # Python bool/int/float/complex


def _stored_placeholder(spec: dict[str, Any]) -> np.ndarray:
    """A zero array with the shape/dtype actually stored for one leaf (the restore target)."""
    if spec["kind"] == "key":
        return np.zeros(tuple(spec["data_shape"]), dtype=jnp.dtype(spec["data_dtype"]))
    return np.zeros(tuple(spec["shape"]), dtype=jnp.dtype(spec["dtype"]))


def _is_plain_single_device(sharding: Any) -> bool:
    """True for a single-device sharding on the default device (restore uncommitted, like ``jnp.asarray``)."""
    if not isinstance(sharding, jax.sharding.SingleDeviceSharding):
        return False
    return next(iter(sharding.device_set)) == jax.devices()[0]


def _one_line(exc: BaseException, limit: int = 240) -> str:
    text = " ".join(str(exc).split()) or repr(exc)
    if len(text) > limit:
        text = text[: limit - 3] + "..."
    return f"{type(exc).__name__}: {text}"


# --------------------------------------------------------------------------- the checkpointer


class Checkpointer:
    """Save/restore a training carry to ``directory`` (one orbax step directory per saved step).

    Args:
        directory: the checkpoint root (created on the first save; restoring never creates it).
        fingerprint: identifies the config and code (see :func:`fingerprint`, :func:`code_version`);
            a checkpoint with another fingerprint is refused.
        max_to_keep: how many of the most recent steps orbax keeps (older ones are deleted on save).
        quiet: silence orbax's absl logging below ERROR (see :func:`quiet_orbax_logging`).
        process_local: for multi-process runs (``sharding.checkpointer``): orbax's managers and item
            handlers treat this process as the primary and only active one
            (``MultiprocessingOptions(primary_host=<this process>, active_processes={<this
            process>})``), so ``save`` on process 0 alone meets no cross-process barrier and every
            process may read.  The caller makes sure only one process writes.
    """

    def __init__(
        self,
        directory,
        *,
        fingerprint: str,
        max_to_keep: int = 2,
        quiet: bool = True,
        process_local: bool = False,
    ):
        if not isinstance(fingerprint, str) or not fingerprint:
            raise CheckpointError(f"fingerprint must be a non-empty str, got {fingerprint!r}")
        if max_to_keep < 1:
            raise CheckpointError(f"max_to_keep must be >= 1, got {max_to_keep}")
        if quiet:
            quiet_orbax_logging()
        self.directory = pathlib.Path(directory).expanduser().absolute()
        self.fingerprint = fingerprint
        self.max_to_keep = int(max_to_keep)
        self._reader: ocp.CheckpointManager | None = None
        self._writer: ocp.CheckpointManager | None = None
        self._mp = None
        if process_local:
            import jax

            pid = jax.process_index()
            self._mp = ocp.options.MultiprocessingOptions(
                primary_host=pid, active_processes={pid}, barrier_sync_key_prefix=f"shwm-process-{pid}"
            )

    # ------------------------------------------------------------------ managers

    def _manager(self, **options) -> ocp.CheckpointManager:
        """An orbax manager of the two items (process-local ones with ``process_local``)."""
        if self._mp is None:
            return ocp.CheckpointManager(
                self.directory, options=ocp.CheckpointManagerOptions(**options), item_names=_ITEMS
            )
        handlers = {
            _STATE: ocp.StandardCheckpointHandler(multiprocessing_options=self._mp),
            _META: ocp.JsonCheckpointHandler(multiprocessing_options=self._mp),
        }
        opts = ocp.CheckpointManagerOptions(multiprocessing_options=self._mp, **options)
        return ocp.CheckpointManager(self.directory, options=opts, item_handlers=handlers)

    def _read_manager(self) -> ocp.CheckpointManager | None:
        """A read-only manager (writes, deletes, cleans up nothing), or None if the directory is absent."""
        if not self.directory.is_dir():
            return None
        if self._writer is not None:
            self._writer.reload()  # pick up step directories deleted by hand since the last call
            return self._writer
        if self._reader is None:
            try:
                self._reader = self._manager(
                    read_only=True,
                    create=False,
                    save_interval_steps=0,
                    max_to_keep=None,
                    enable_async_checkpointing=False,
                    save_root_metadata=False,
                )
            except Exception as e:  # noqa: BLE001 - orbax raises many types
                raise CheckpointError(
                    f"cannot open checkpoint directory {self.directory} ({_one_line(e)}); "
                    "check that it is an orbax checkpoint directory"
                ) from e
        else:
            self._reader.reload()
        return self._reader

    def _write_manager(self) -> ocp.CheckpointManager:
        if self._writer is None:
            if self.directory.exists() and not self.directory.is_dir():
                raise CheckpointError(f"checkpoint path {self.directory} exists and is not a directory")
            self._check_dir_fingerprint()
            if self._reader is not None:
                self._reader.close()
                self._reader = None
            try:
                self._writer = self._manager(
                    max_to_keep=self.max_to_keep,
                    enable_async_checkpointing=False,
                    cleanup_tmp_directories=True,
                    create=True,
                )
            except Exception as e:  # noqa: BLE001
                raise CheckpointError(
                    f"cannot open checkpoint directory {self.directory} for writing ({_one_line(e)}); "
                    "check the path and its permissions"
                ) from e
        return self._writer

    def _check_dir_fingerprint(self) -> None:
        """Refuse to add checkpoints to a directory whose latest checkpoint is another run's."""
        step = self.latest_step()
        if step is None:
            return
        stored = self._read_meta_raw(step).get("fingerprint")
        if stored != self.fingerprint:
            raise CheckpointError(
                f"{self.directory} holds checkpoints written by another config or code version "
                f"(step {step}: stored {stored}, current {self.fingerprint}); "
                "save into a fresh directory or delete the old one"
            )

    def _step_dir(self, step: int) -> pathlib.Path:
        return self.directory / str(step)

    # ------------------------------------------------------------------ public API

    def all_steps(self) -> list[int]:
        """All finalized steps in the directory, ascending (unfinished tmp directories excluded)."""
        mngr = self._read_manager()
        return [] if mngr is None else sorted(int(s) for s in mngr.all_steps())

    def latest_step(self) -> int | None:
        """The most recent finalized step, or None if there is none."""
        steps = self.all_steps()
        return steps[-1] if steps else None

    def save(self, step: int, carry: Any, *, meta: dict | None = None) -> None:
        """Write ``carry`` (and the JSON-able ``meta`` dict) as ``step``; returns once it is finalized.

        ``meta`` is stored as plain JSON (numpy scalars become Python numbers, tuples become lists).
        """
        if isinstance(step, bool) or not isinstance(step, int | np.integer) or step < 0:
            raise CheckpointError(f"step must be a non-negative int, got {step!r}")
        step = int(step)
        try:
            user_meta = _canonical(meta if meta is not None else {}, "meta")
        except TypeError as e:
            raise CheckpointError(f"cannot save step {step} to {self.directory}: {e}") from e
        if not isinstance(user_meta, dict):
            raise CheckpointError(f"meta must be a dict, got {type(meta).__name__}")

        paths, leaves, _ = _flatten(carry)
        specs, arrays = [], {}
        for i, (path, leaf) in enumerate(zip(paths, leaves, strict=True)):
            spec = _leaf_spec(path, leaf)
            if isinstance(leaf, jax.ShapeDtypeStruct):
                raise CheckpointError(f"carry leaf {path} is a ShapeDtypeStruct (no data); save real arrays")
            arr = _to_host(spec, leaf)
            if spec["kind"] == "key":  # what is stored: the key data, e.g. uint32 (..., 2) for threefry
                spec["data_shape"], spec["data_dtype"] = list(arr.shape), str(arr.dtype)
            spec["sha256"] = _digest(arr)
            specs.append(spec)
            arrays[f"leaf_{i:05d}"] = arr
        record = {
            "format": FORMAT_VERSION,
            "fingerprint": self.fingerprint,
            "step": step,
            "leaves": specs,
            "meta": user_meta,
        }

        mngr = self._write_manager()
        latest = self.latest_step()
        if latest is not None and step <= latest:
            raise CheckpointError(
                f"cannot save step {step} to {self.directory}: step {latest} is already saved there; "
                "save increasing steps (or delete the newer step directories to go back)"
            )
        args = ocp.args.Composite(**{_STATE: ocp.args.StandardSave(arrays), _META: ocp.args.JsonSave(record)})
        try:
            saved = mngr.save(step, args=args)
            mngr.wait_until_finished()
        except Exception as e:  # noqa: BLE001
            raise CheckpointError(
                f"saving step {step} to {self.directory} failed ({_one_line(e)}); "
                "check disk space and permissions"
            ) from e
        if not saved:
            raise CheckpointError(f"orbax skipped saving step {step} to {self.directory}; this is a bug")

    def read_meta(self, step: int | None = None) -> dict:
        """The ``meta`` dict saved with ``step`` (default: the latest), after checking the fingerprint.

        Reads no array: use it to size variable-length parts of ``like`` (e.g. history rows).
        """
        step = self._resolve_step(step)
        record = self._read_meta_raw(step)
        self._check_record(step, record)
        return record["meta"]

    def read_record(self, step: int | None = None) -> dict:
        """The stored JSON record of ``step`` (default: the latest) *without* any check: ``format``,
        ``fingerprint``, ``leaves`` (one spec per leaf: path, shape, dtype, ...) and ``meta``.

        Reads no array.  For callers that want to say precisely why a checkpoint does not fit (another
        format, another fingerprint, other leaves) before :meth:`restore` refuses it.
        """
        return self._read_meta_raw(self._resolve_step(step))

    def restore(self, like: Any, step: int | None = None) -> tuple[Any, dict]:
        """Restore ``step`` (default: the latest) into the structure of ``like``; return ``(carry, meta)``.

        ``like`` gives the tree structure, shapes and dtypes (a freshly initialised carry or
        ``jax.eval_shape`` of the init).  The saved arrays are restored bitwise.  Raises
        :class:`CheckpointError` if there is no checkpoint, the fingerprint differs, the structure,
        shapes or dtypes differ from ``like``, or the files are corrupt or truncated; the directory is
        left untouched in every case.
        """
        step = self._resolve_step(step)
        step_dir = self._step_dir(step)
        record = self._read_meta_raw(step)
        self._check_record(step, record)

        paths, like_leaves, treedef = _flatten(like)
        stored = record["leaves"]
        self._check_structure(step, stored, paths, like_leaves)

        target = {f"leaf_{i:05d}": _stored_placeholder(s) for i, s in enumerate(stored)}
        mngr = self._read_manager()
        try:
            out = mngr.restore(step, args=ocp.args.Composite(**{_STATE: ocp.args.StandardRestore(target)}))
            restored = out[_STATE]
        except Exception as e:  # noqa: BLE001 - tensorstore/orbax raise many types
            raise CheckpointError(
                f"checkpoint step {step} in {step_dir} is corrupt or truncated: its arrays cannot be read "
                f"({_one_line(e)}); delete {step_dir} to fall back to an older step"
            ) from e

        leaves = []
        for i, (spec, like_leaf) in enumerate(zip(stored, like_leaves, strict=True)):
            name = f"leaf_{i:05d}"
            arr = restored.get(name) if isinstance(restored, Mapping) else None
            arr = None if arr is None else np.asarray(arr)
            want = target[name]
            intact = arr is not None and arr.shape == want.shape and arr.dtype == want.dtype
            if not intact or _digest(arr) != spec["sha256"]:
                raise CheckpointError(
                    f"checkpoint step {step} in {step_dir} is corrupt: leaf {spec['path']} does not match "
                    f"its stored checksum/shape; delete {step_dir} to fall back to an older step"
                )
            leaves.append(_from_host(arr, like_leaf, spec))
        return jax.tree_util.tree_unflatten(treedef, leaves), record["meta"]

    def close(self) -> None:
        """Finish pending work and release orbax's resources (idempotent)."""
        for name in ("_writer", "_reader"):
            mngr = getattr(self, name)
            if mngr is not None:
                try:
                    mngr.wait_until_finished()
                finally:
                    mngr.close()
                setattr(self, name, None)

    def __enter__(self) -> Checkpointer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return (
            f"Checkpointer({str(self.directory)!r}, fingerprint={self.fingerprint[:12]}..., "
            f"max_to_keep={self.max_to_keep})"
        )

    # ------------------------------------------------------------------ helpers

    def _resolve_step(self, step: int | None) -> int:
        steps = self.all_steps()
        if not steps:
            raise CheckpointError(
                f"no checkpoint found in {self.directory}; train from scratch or point to another directory"
            )
        if step is None:
            return steps[-1]
        if int(step) not in steps:
            raise CheckpointError(
                f"no checkpoint for step {step} in {self.directory} (available: {steps}); pick one of those"
            )
        return int(step)

    def _read_meta_raw(self, step: int) -> dict:
        mngr = self._read_manager()
        meta_dir = self._step_dir(step) / _META
        try:
            out = mngr.restore(step, args=ocp.args.Composite(**{_META: ocp.args.JsonRestore()}))
            record = out[_META]
        except Exception as e:  # noqa: BLE001 - JSON decode errors, missing files, orbax errors
            raise CheckpointError(
                f"checkpoint metadata in {meta_dir} is corrupt or missing ({_one_line(e)}); "
                f"delete {self._step_dir(step)} to fall back to an older step"
            ) from e
        if not isinstance(record, dict) or not isinstance(record.get("leaves"), list) or "meta" not in record:
            raise CheckpointError(
                f"checkpoint metadata in {meta_dir} is not in the expected format; "
                f"delete {self._step_dir(step)} to fall back to an older step"
            )
        return record

    def _check_record(self, step: int, record: dict) -> None:
        if record.get("format") != FORMAT_VERSION:
            raise CheckpointError(
                f"checkpoint step {step} in {self._step_dir(step)} has format {record.get('format')!r}, "
                f"this code reads format {FORMAT_VERSION}; use the code that wrote it"
            )
        stored = record.get("fingerprint")
        if stored != self.fingerprint:
            raise CheckpointError(
                f"checkpoint was written by another config or code version: stored {stored}, "
                f"current {self.fingerprint} (in {self._step_dir(step)}); "
                "use the matching config/code or a fresh checkpoint directory"
            )

    def _check_structure(self, step: int, stored: list, paths: list[str], like_leaves: list) -> None:
        where = self._step_dir(step)
        stored_paths = [s.get("path") for s in stored]
        if stored_paths != paths:
            missing = [p for p in stored_paths if p not in set(paths)]
            extra = [p for p in paths if p not in set(stored_paths)]
            detail = []
            if missing:
                detail.append(f"saved but not in like: {', '.join(map(str, missing[:3]))}")
            if extra:
                detail.append(f"in like but not saved: {', '.join(extra[:3])}")
            if not detail:
                detail.append("same leaves in another order")
            raise CheckpointError(
                f"tree structure of like differs from checkpoint step {step} in {where} "
                f"({len(paths)} leaves vs {len(stored_paths)} saved; {'; '.join(detail)}); "
                "build like with the same structure as the saved carry"
            )
        for s, path, leaf in zip(stored, paths, like_leaves, strict=True):
            want = _leaf_spec(path, leaf)
            if any(want.get(k) != s.get(k) for k in ("shape", "dtype", "impl")):
                raise CheckpointError(
                    f"leaf {path} of like has {_describe(want)} but checkpoint step {step} in {where} has "
                    f"{_describe(s)}; build like with the saved shapes/dtypes"
                )
