"""Checkpoints of a training carry (any pytree of arrays and numbers) with orbax's ``CheckpointManager``.

    ck = Checkpointer("runs/x/ckpt", fingerprint=fingerprint(cfg.to_dict(), code_version()))
    carry, meta = ck.restore(like=jax.eval_shape(init_carry, key))  # the latest step
    ck.save(step, carry, meta={"phase": "ppo", "updates_done": n})

One directory per step, the last ``max_to_keep`` kept: ``<step>/state`` holds the carry (orbax
``StandardSave``; typed PRNG keys included) and ``<step>/meta/metadata`` one JSON record (orbax
``JsonSave``: format, fingerprint, sha256 of the carry's bytes, the caller's ``meta``).  Invariants: a
step is listed only once orbax has finalized it (saves are synchronous and atomic); ``restore`` gives
the saved bits in the structure and leaf types of ``like``, or raises :class:`CheckpointError` (one
line: what, where, what to do) for another fingerprint or format, a tree, shape or dtype that is not
``like``'s, and missing, corrupt or truncated files; reading never writes.  Why it is built this way:
docs/design-choices.md, "Checkpoints".
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import json
import logging
import os
import pathlib
import sys
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

__all__ = ["CheckpointError", "Checkpointer", "code_version", "fingerprint", "quiet_orbax_logging"]

FORMAT_VERSION = 3  # 1: a flat dict of leaves and one spec per leaf in the JSON record; 2: no files.json
_STATE, _META = "state", "meta"
_FILES = "files.json"  # <step>/files.json: size and sha256 of every file under <step>/state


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


def quiet_closed_loop_noise() -> None:
    """Drop the "Event loop is closed" errors that tensorstore's reader threads raise after orbax has
    given up on a corrupt checkpoint (``Checkpointer.restore``); the CheckpointError is what counts."""
    default = sys.unraisablehook

    def hook(u):
        if isinstance(u.exc_value, RuntimeError) and "Event loop is closed" in str(u.exc_value):
            return
        default(u)

    sys.unraisablehook = hook


# --------------------------------------------------------------------------- leaves


def _is_key(x: Any) -> bool:
    return jax.dtypes.issubdtype(getattr(x, "dtype", None), jax.dtypes.prng_key)


def _spec(x: Any) -> tuple[tuple[int, ...], Any]:
    """(shape, dtype) of a carry or ``like`` leaf; a Python number has the dtype numpy gives it."""
    if isinstance(x, jax.ShapeDtypeStruct | jax.Array | np.ndarray):
        return tuple(x.shape), x.dtype
    a = np.asarray(x)
    return a.shape, a.dtype


def _describe(spec: tuple[tuple[int, ...], Any]) -> str:
    return f"shape {spec[0]} dtype {spec[1]}"


def _storable(path, x: Any) -> Any:
    """A carry leaf as orbax saves it (numpy scalars as 0-d arrays); other types are refused."""
    if isinstance(x, np.generic):
        return np.asarray(x)
    if isinstance(x, jax.Array | np.ndarray) or type(x) in (int, float):
        return x
    if isinstance(x, jax.ShapeDtypeStruct):
        raise CheckpointError(
            f"carry leaf {jax.tree_util.keystr(path)} is a ShapeDtypeStruct (no data); save arrays"
        )
    raise CheckpointError(
        f"carry leaf {jax.tree_util.keystr(path)} has unsupported type {type(x).__name__}; use jax/numpy "
        "arrays or Python ints and floats (mark other fields pytree_node=False)"
    )


def _target(x: Any) -> Any:
    """A ``like`` leaf as orbax's restore target: numpy scalars as 0-d arrays, and shape-only leaves on
    this process's first device (orbax would use the sharding saved with them)."""
    if isinstance(x, np.generic):
        return np.asarray(x)
    if isinstance(x, jax.ShapeDtypeStruct) and x.sharding is None:
        device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device)
    return x


def _digest(tree: Any) -> str:
    """sha256 of every leaf's path, dtype, shape and bytes (typed keys as their key data)."""
    h = hashlib.sha256()
    for path, x in sorted(ocp.tree.to_flat_dict(tree).items()):
        a = np.asarray(jax.device_get(jax.random.key_data(x) if _is_key(x) else x))
        h.update(repr((path, str(a.dtype), a.shape)).encode())
        h.update(np.ascontiguousarray(a).reshape(-1).view(np.uint8))
    return h.hexdigest()


def _one_line(exc: BaseException, limit: int = 240) -> str:
    text = " ".join(str(exc).split()) or repr(exc)
    if len(text) > limit:
        text = text[: limit - 3] + "..."
    return f"{type(exc).__name__}: {text}"


def _file_table(state_dir: pathlib.Path) -> dict[str, list]:
    """``{relative path: [size, sha256]}`` of every file under ``state_dir``."""
    table = {}
    for f in sorted(p for p in state_dir.rglob("*") if p.is_file()):
        table[f.relative_to(state_dir).as_posix()] = [
            f.stat().st_size,
            hashlib.sha256(f.read_bytes()).hexdigest(),
        ]
    return table


# --------------------------------------------------------------------------- the checkpointer


class Checkpointer:
    """Save/restore a training carry to ``directory`` (one orbax step directory per saved step).

    Args:
        directory: the checkpoint root (created on the first save; restoring never creates it).
        fingerprint: identifies the config and code (see :func:`fingerprint`, :func:`code_version`);
            a checkpoint with another fingerprint is refused.
        max_to_keep: how many of the most recent steps orbax keeps (older ones are deleted on save).
        quiet: silence orbax's absl logging below ERROR (see :func:`quiet_orbax_logging`).
        process_local: for multi-process runs (``sharding.checkpointer``): orbax treats this process
            as the primary and only active one, so ``save`` on process 0 alone meets no cross-process
            barrier and every process may read.  The caller makes sure only one process writes.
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
        self._mp = ocp.options.MultiprocessingOptions()
        if process_local:
            pid = jax.process_index()
            self._mp = ocp.options.MultiprocessingOptions(
                primary_host=pid, active_processes={pid}, barrier_sync_key_prefix=f"shwm-process-{pid}"
            )

    # ------------------------------------------------------------------ managers

    def _manager(self, **options) -> ocp.CheckpointManager:
        handlers = {
            _STATE: ocp.StandardCheckpointHandler(multiprocessing_options=self._mp),
            _META: ocp.JsonCheckpointHandler(multiprocessing_options=self._mp),
        }
        opts = ocp.CheckpointManagerOptions(
            multiprocessing_options=self._mp, enable_async_checkpointing=False, **options
        )
        return ocp.CheckpointManager(self.directory, options=opts, item_handlers=handlers)

    def _read_manager(self) -> ocp.CheckpointManager | None:
        """A read-only manager (writes, deletes, cleans up nothing), or None if the directory is absent."""
        if not self.directory.is_dir():
            return None
        if self._writer is not None:
            self._writer.reload()  # pick up step directories deleted by hand since the last call
            return self._writer
        if self._reader is not None:
            self._reader.reload()
            return self._reader
        try:
            self._reader = self._manager(
                read_only=True,
                create=False,
                save_interval_steps=0,
                max_to_keep=None,
                save_root_metadata=False,
            )
        except Exception as e:  # noqa: BLE001 - orbax raises many types
            raise CheckpointError(
                f"cannot open checkpoint directory {self.directory} ({_one_line(e)}); "
                "check that it is an orbax checkpoint directory"
            ) from e
        return self._reader

    def _write_manager(self) -> ocp.CheckpointManager:
        if self._writer is None:
            if self.directory.exists() and not self.directory.is_dir():
                raise CheckpointError(f"checkpoint path {self.directory} exists and is not a directory")
            step = self.latest_step()  # refuse to add checkpoints to another run's directory
            if step is not None and (stored := self._read_json(step).get("fingerprint")) != self.fingerprint:
                raise CheckpointError(
                    f"{self.directory} holds checkpoints written by another config or code version "
                    f"(step {step}: stored {stored}, current {self.fingerprint}); "
                    "save into a fresh directory or delete the old one"
                )
            if self._reader is not None:
                self._reader.close()
                self._reader = None
            try:
                self._writer = self._manager(max_to_keep=self.max_to_keep, cleanup_tmp_directories=True)
            except Exception as e:  # noqa: BLE001
                raise CheckpointError(
                    f"cannot open checkpoint directory {self.directory} for writing ({_one_line(e)}); "
                    "check the path and its permissions"
                ) from e
        return self._writer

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
        state = jax.tree_util.tree_map_with_path(_storable, carry)
        record = {
            "format": FORMAT_VERSION,
            "fingerprint": self.fingerprint,
            "step": step,
            "sha256": _digest(state),
            "meta": user_meta,
        }
        mngr = self._write_manager()
        latest = self.latest_step()
        if latest is not None and step <= latest:
            raise CheckpointError(
                f"cannot save step {step} to {self.directory}: step {latest} is already saved there; "
                "save increasing steps (or delete the newer step directories to go back)"
            )
        args = ocp.args.Composite(**{_STATE: ocp.args.StandardSave(state), _META: ocp.args.JsonSave(record)})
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
        files = self._step_dir(step) / _FILES
        tmp = files.with_name(files.name + ".tmp")
        tmp.write_text(json.dumps(_file_table(self._step_dir(step) / _STATE), indent=0))
        os.replace(tmp, files)  # atomic: a step without files.json was interrupted here

    def read_meta(self, step: int | None = None) -> dict:
        """The ``meta`` dict saved with ``step`` (default: the latest), after checking the fingerprint.

        Reads no array: use it to size variable-length parts of ``like`` (e.g. history rows).
        """
        step = self._resolve_step(step)
        return self._checked_json(step)["meta"]

    def read_record(self, step: int | None = None) -> dict:
        """The JSON record of ``step`` (default: the latest) *without* any check: ``format``,
        ``fingerprint``, ``sha256`` and ``meta``.  Reads no array; for callers that want to say
        precisely why a checkpoint does not fit before :meth:`restore` refuses it."""
        return self._read_json(self._resolve_step(step))

    def mismatch(self, like: Any, step: int | None = None) -> str | None:
        """How the tree, shapes or dtypes of ``like`` differ from those saved as ``step`` (default: the
        latest), from orbax's metadata of the step (no array is read); None if they agree."""
        step = self._resolve_step(step)
        try:
            stored = ocp.tree.to_flat_dict(self._read_manager().item_metadata(step)[_STATE].tree)
        except Exception as e:  # noqa: BLE001 - tensorstore/orbax raise many types
            raise CheckpointError(
                f"checkpoint step {step} in {self._step_dir(step)} is corrupt or truncated: its array "
                f"metadata cannot be read ({_one_line(e)}); delete {self._step_dir(step)} to fall back "
                "to an older step"
            ) from e
        flat = jax.tree_util.tree_flatten_with_path(like)[0]
        names = dict(
            zip(ocp.tree.to_flat_dict(like), (jax.tree_util.keystr(p) for p, _ in flat), strict=True)
        )
        missing = ["".join(f"[{k!r}]" for k in p) for p in stored if p not in names]
        extra = [s for p, s in names.items() if p not in stored]
        if missing or extra:
            detail = [f"saved but not in like: {', '.join(missing[:3])}"] if missing else []
            detail += [f"in like but not saved: {', '.join(extra[:3])}"] if extra else []
            return (
                f"tree structure of like differs from step {step} ({len(names)} leaves vs {len(stored)} "
                f"saved; {'; '.join(detail)})"
            )
        for p, leaf in ocp.tree.to_flat_dict(like).items():
            want = _spec(jax.eval_shape(jax.random.key_data, leaf) if _is_key(leaf) else leaf)
            have = (tuple(stored[p].shape), np.dtype(stored[p].dtype))
            if want != have:
                got = _describe(_spec(leaf))
                return f"leaf {names[p]} of like has {got} but step {step} has {_describe(have)}"
        return None

    def restore(self, like: Any, step: int | None = None) -> tuple[Any, dict]:
        """Restore ``step`` (default: the latest) into the structure of ``like``; return ``(carry, meta)``.

        ``like`` gives the tree structure, shapes and dtypes (a freshly initialised carry or
        ``jax.eval_shape`` of the init; keep numpy and Python leaves concrete, since ``eval_shape``
        makes float64 float32 and ``int`` int32).  Leaves come back as the type of their ``like`` leaf
        (``ShapeDtypeStruct``: ``jax.Array``), bit for bit.  Raises :class:`CheckpointError` if there
        is no checkpoint, the fingerprint differs, the structure, shapes or dtypes differ from
        ``like``, or the files are corrupt or truncated; the directory is left untouched in every case.
        """
        step = self._resolve_step(step)
        step_dir = self._step_dir(step)
        record = self._checked_json(step)
        problem = self.mismatch(like, step)
        if problem is not None:
            raise CheckpointError(
                f"{problem} (checkpoint {step_dir}); build like with the saved structure, shapes and dtypes"
            )
        self._check_files(step)
        target = jax.tree.map(_target, like)
        try:
            out = self._read_manager().restore(
                step, args=ocp.args.Composite(**{_STATE: ocp.args.StandardRestore(target)})
            )[_STATE]
        except Exception as e:  # noqa: BLE001 - tensorstore/orbax raise many types
            raise CheckpointError(
                f"checkpoint step {step} in {step_dir} is corrupt or truncated: its arrays cannot be read "
                f"({_one_line(e)}); delete {step_dir} to fall back to an older step"
            ) from e
        for (path, got), want in zip(
            jax.tree_util.tree_flatten_with_path(out)[0], jax.tree.leaves(like), strict=True
        ):  # typed keys: orbax restores the kind of key that was saved, whatever like says
            if _spec(got) != _spec(want):
                raise CheckpointError(
                    f"leaf {jax.tree_util.keystr(path)} of like has {_describe(_spec(want))} but checkpoint "
                    f"step {step} in {step_dir} has {_describe(_spec(got))}; build like with the saved "
                    "shapes/dtypes"
                )
        if _digest(out) != record.get("sha256"):
            raise CheckpointError(
                f"checkpoint step {step} in {step_dir} is corrupt: its arrays do not match the checksum "
                f"saved with them; delete {step_dir} to fall back to an older step"
            )
        out = jax.tree.map(lambda w, x: x[()] if isinstance(w, np.generic) else x, like, out)
        return out, record["meta"]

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

    def _read_json(self, step: int) -> dict:
        meta_dir = self._step_dir(step) / _META
        try:
            record = self._read_manager().restore(
                step, args=ocp.args.Composite(**{_META: ocp.args.JsonRestore()})
            )[_META]
        except Exception as e:  # noqa: BLE001 - JSON decode errors, missing files, orbax errors
            raise CheckpointError(
                f"checkpoint metadata in {meta_dir} is corrupt or missing ({_one_line(e)}); "
                f"delete {self._step_dir(step)} to fall back to an older step"
            ) from e
        if not isinstance(record, dict) or not isinstance(record.get("meta"), dict):
            raise CheckpointError(
                f"checkpoint metadata in {meta_dir} is not in the expected format; "
                f"delete {self._step_dir(step)} to fall back to an older step"
            )
        return record

    def _check_files(self, step: int) -> None:
        """Refuse a step whose array files are not byte for byte those saved (before orbax reads them:
        orbax's failed reads leave tracebacks on stderr at exit, after the one-line error)."""
        step_dir = self._step_dir(step)
        fix = f"delete {step_dir} to fall back to an older step"
        try:
            saved = json.loads((step_dir / _FILES).read_text())
        except FileNotFoundError:
            raise CheckpointError(
                f"checkpoint step {step} in {step_dir} is incomplete: it has no {_FILES} (the save was "
                f"interrupted); {fix}"
            ) from None
        except (OSError, ValueError) as e:
            raise CheckpointError(
                f"checkpoint step {step} in {step_dir} is corrupt: {_FILES} cannot be read "
                f"({_one_line(e)}); {fix}"
            ) from e
        have = _file_table(step_dir / _STATE)
        for name, (size, digest) in saved.items():
            if name not in have:
                raise CheckpointError(
                    f"checkpoint step {step} in {step_dir} is corrupt or truncated: state/{name} is "
                    f"missing; {fix}"
                )
            if have[name][0] != size:
                raise CheckpointError(
                    f"checkpoint step {step} in {step_dir} is corrupt or truncated: state/{name} has "
                    f"{have[name][0]} bytes, {size} were saved; {fix}"
                )
            if have[name][1] != digest:
                raise CheckpointError(
                    f"checkpoint step {step} in {step_dir} is corrupt: state/{name} does not match the "
                    f"checksum saved with it; {fix}"
                )

    def _checked_json(self, step: int) -> dict:
        record = self._read_json(step)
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
        return record
