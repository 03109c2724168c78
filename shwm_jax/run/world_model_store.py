"""Pre-trained world models kept in an experiments directory, so ``--append`` skips phases 1-2.

``OUT/pretrained/<key>.npz`` holds ``{"wm_params", "wm_hist", "wm_metrics"}`` of every seed (the
``SeedRunner.run(pretrained=...)`` input, host numpy, nested dicts flattened to ``a/b/c`` names);
``<key>.json`` beside it holds the file's size and sha256 and what the key covers.  The key hashes
the variant's ``algorithm.pretrain_signature``, the seeds and ``checkpoint.code_version()``, so
edited code or another signature pre-trains again.  Both files are written under temporary names
and renamed, the record last; ``load`` checks size and checksum before reading and returns None,
with the reason, for a missing, incomplete or corrupt entry (the caller then pre-trains).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from shwm_jax.core.algorithm import pretrain_signature
from shwm_jax.run import checkpoint

DIRNAME = "pretrained"
FORMAT = 1


def entry(out: Path, cfg, seeds: Sequence[int]) -> tuple[Path, dict]:
    """(path of the ``.npz``, the record of what its key covers) for ``cfg``'s pre-training of ``seeds``."""
    covers = {
        "pretrain_signature": [list(x) for x in pretrain_signature(cfg)],
        "seeds": [int(s) for s in seeds],
        "code_version": checkpoint.code_version(),
    }
    key = checkpoint.fingerprint(covers, str(FORMAT))[:20]
    return Path(out) / DIRNAME / f"{key}.npz", covers


def _flatten(tree: Mapping, prefix: str = "") -> dict[str, np.ndarray]:
    flat = {}
    for k, v in tree.items():
        if "/" in str(k):
            raise ValueError(f"cannot store the key {k!r}: names may not contain '/'")
        name = f"{prefix}{k}"
        if isinstance(v, Mapping):
            flat.update(_flatten(v, name + "/"))
        else:
            flat[name] = np.asarray(v)
    return flat


def _unflatten(flat: Mapping[str, np.ndarray]) -> dict:
    tree: dict = {}
    for name, v in flat.items():
        *parents, leaf = name.split("/")
        node = tree
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = v
    return tree


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def save(path: Path, pretrained: Mapping, covers: dict) -> None:
    """Write ``pretrained`` (nested dicts of arrays) to ``path`` and its record, each atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **_flatten(pretrained))
    os.replace(tmp, path)
    record = {"format": FORMAT, "bytes": path.stat().st_size, "sha256": _sha256(path), **covers}
    rec_tmp = path.with_suffix(".json.tmp")
    rec_tmp.write_text(json.dumps(record, indent=1) + "\n")
    os.replace(rec_tmp, path.with_suffix(".json"))


def load(path: Path) -> tuple[dict | None, str]:
    """(the stored ``pretrained`` dict, "") or (None, why not) for ``path`` written by ``save``."""
    path = Path(path)
    rec_path = path.with_suffix(".json")
    if not path.exists() and not rec_path.exists():
        return None, f"no stored world models at {path}"
    if not rec_path.exists():
        return None, f"{path} has no record {rec_path.name} (an interrupted save)"
    try:
        record = json.loads(rec_path.read_text())
    except (OSError, ValueError) as e:
        return None, f"{rec_path} is unreadable ({e})"
    if record.get("format") != FORMAT:
        return None, f"{rec_path} is format {record.get('format')!r}; this code reads format {FORMAT}"
    if not path.exists():
        return None, f"{path} is missing (its record {rec_path.name} is there)"
    if path.stat().st_size != record.get("bytes") or _sha256(path) != record.get("sha256"):
        return None, f"{path} is corrupt or truncated (size or sha256 differs from {rec_path.name})"
    with np.load(path, allow_pickle=False) as data:
        flat = {k: data[k] for k in data.files}
    tree = _unflatten(flat)
    missing = {"wm_params", "wm_hist", "wm_metrics"} - set(tree)
    if missing:
        return None, f"{path} lacks {', '.join(sorted(missing))}"
    return tree, ""
