"""Presets are data: ``config.PRESET_OVERRIDES`` (preset -> the fields it sets) is what
``get_preset`` reads and what ``PRESETS`` lists, and every docstring that lists the presets names
exactly those."""

from __future__ import annotations

import ast
import dataclasses
import re
from pathlib import Path

import pytest

from shwm_jax.core import config
from shwm_jax.core.config import PRESET_OVERRIDES, PRESETS, Config, get_preset
from shwm_jax.run import cli

ROOT = Path(__file__).resolve().parents[1]


def named_presets(text: str) -> set[str]:
    """The preset names that ``text`` mentions as words (``rooms`` inside ``rooms-obs`` does not count)."""
    return {p for p in PRESET_OVERRIDES if re.search(rf"(?<![\w-]){re.escape(p)}(?![\w-])", text)}


def field_doc(cls, field: str) -> str:
    """The docstring under a dataclass field (what tyro shows as its ``--help``)."""
    tree = ast.parse(Path(cli.__file__).read_text())
    node = next(n for n in ast.walk(tree) if isinstance(n, ast.ClassDef) and n.name == cls.__name__)
    body = node.body
    for a, b in zip(body, body[1:], strict=False):
        if isinstance(a, ast.AnnAssign) and a.target.id == field and isinstance(b, ast.Expr):
            return b.value.value
    raise AssertionError(f"{cls.__name__}.{field} has no docstring")


def test_presets_is_the_mapping_and_get_preset_reads_it():
    assert PRESETS == tuple(PRESET_OVERRIDES) == ("paper", "full", "rooms", "rooms-obs", "smoke")
    defaults = {f.name: f.default for f in dataclasses.fields(Config)}
    for name, fields in PRESET_OVERRIDES.items():
        cfg = get_preset(name)
        assert cfg.preset == name
        for f, default in defaults.items():
            assert getattr(cfg, f) == fields.get(f, default if f != "preset" else name), (name, f)
        cfg.validate()
    assert get_preset("smoke", num_updates=6).num_updates == 6
    with pytest.raises(
        ValueError, match="unknown preset 'nope'; allowed: paper, full, rooms, rooms-obs, smoke"
    ):
        get_preset("nope")


@pytest.mark.parametrize(
    "where, text",
    [
        ("shwm_jax.core.config", config.__doc__),
        ("get_preset", get_preset.__doc__),
        ("train.py", ast.get_docstring(ast.parse((ROOT / "train.py").read_text()))),
        ("train --preset", field_doc(cli.TrainArgs, "preset")),
        ("experiments --preset", field_doc(cli.ExperimentsArgs, "preset")),
    ],
)
def test_docstrings_that_list_the_presets_list_every_preset(where, text):
    assert named_presets(text) == set(PRESETS), f"{where} lists {sorted(named_presets(text))}"
