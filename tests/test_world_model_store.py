"""``shwm_jax.run.world_model_store``: the world models that ``experiments --append`` reuses."""

from __future__ import annotations

import json

import numpy as np
import pytest

from shwm_jax.core.config import get_preset
from shwm_jax.run import world_model_store as store


def _pretrained():
    rng = np.random.default_rng(0)
    f32 = np.float32
    return {
        "wm_params": {"encoder": {"conv0": {"kernel": rng.normal(size=(4, 3, 3, 2, 8)).astype(f32)}}},
        "wm_hist": {"loss": rng.normal(size=(4, 5)).astype(f32), "steps": np.arange(4, dtype=np.int32)},
        "wm_metrics": {"recon_mse": rng.uniform(size=(4,)), "u_enc": rng.uniform(size=(4,)).astype(f32)},
    }


def _saved(tmp_path):
    cfg = get_preset("smoke")
    path, covers = store.entry(tmp_path, cfg, [0, 1, 2, 3])
    tree = _pretrained()
    store.save(path, tree, covers)
    return path, tree


def test_round_trip_is_exact_and_the_record_says_what_the_key_covers(tmp_path):
    path, tree = _saved(tmp_path)
    assert path.parent == tmp_path / "pretrained" and path.suffix == ".npz"
    got, why = store.load(path)
    assert why == ""
    flat_in, flat_out = store._flatten(tree), store._flatten(got)
    assert flat_in.keys() == flat_out.keys()
    for k, v in flat_in.items():
        assert flat_out[k].dtype == v.dtype and np.array_equal(flat_out[k], v), k
    record = json.loads(path.with_suffix(".json").read_text())
    assert record["seeds"] == [0, 1, 2, 3] and record["code_version"] and record["pretrain_signature"]
    assert not list(path.parent.glob("*.tmp"))


def test_the_key_follows_the_pretraining_and_the_seeds_not_the_policy_variant(tmp_path):
    cfg = get_preset("smoke")
    key = lambda c, seeds: store.entry(tmp_path, c, seeds)[0].name  # noqa: E731
    base = key(cfg.for_variant("shwm-nm"), [0, 1])
    assert key(cfg.for_variant("no-map"), [0, 1]) == base  # no-map shares shwm-nm's phases 1-2
    assert key(cfg.for_variant("no-bonus"), [0, 1]) == base
    assert key(cfg.for_variant("deterministic-latent"), [0, 1]) != base
    assert key(cfg.for_variant("no-ensemble"), [0, 1]) != base
    assert key(cfg.replace(wm_epochs=3), [0, 1]) != base
    assert key(cfg, [1, 2]) != base


@pytest.mark.parametrize(
    "damage, msg",
    [
        ("truncate", "corrupt or truncated"),
        ("flip", "corrupt or truncated"),
        ("no_record", "an interrupted save"),
        ("no_file", "is missing"),
        ("format", "this code reads format 1"),
        ("nothing", "no stored world models"),
    ],
)
def test_a_damaged_entry_is_refused_with_the_reason(tmp_path, damage, msg):
    path, _ = _saved(tmp_path)
    rec = path.with_suffix(".json")
    if damage == "truncate":
        path.write_bytes(path.read_bytes()[:-100])
    elif damage == "flip":
        data = bytearray(path.read_bytes())
        data[len(data) // 2] ^= 0xFF
        path.write_bytes(bytes(data))
    elif damage == "no_record":
        rec.unlink()
    elif damage == "no_file":
        path.unlink()
    elif damage == "format":
        rec.write_text(json.dumps({**json.loads(rec.read_text()), "format": 0}))
    elif damage == "nothing":
        path.unlink()
        rec.unlink()
    got, why = store.load(path)
    assert got is None and msg in why, why


def test_a_key_with_a_slash_cannot_be_stored(tmp_path):
    path, covers = store.entry(tmp_path, get_preset("smoke"), [0])
    with pytest.raises(ValueError, match="may not contain '/'"):
        store.save(path, {"wm_params": {"a/b": np.zeros(2)}}, covers)
