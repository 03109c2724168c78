"""Hyperparameter overrides and sweeps: ``--set KEY=VALUE`` and ``--sweep KEY=V1,V2,...``.

Keys are ``Config`` field names (``policy_lr``, ``eta``, ``ensemble_size``, ``map_size``,
``variant``, ...; dashes may replace underscores) or one of the ``ALIASES`` (``ppo.lr`` ->
``policy_lr``, ``wm.lr`` -> ``wm_lr``, ``ensemble`` -> ``ensemble_size``, ``map.size`` ->
``map_size``, ...).  ``preset`` cannot be swept (use ``--preset``).  Values are parsed with the
field's type (int, float or str).

A sweep is the Cartesian product of its axes, in the order given (the first key varies slowest).
Points whose configs differ only in numeric leaves form one *group*: one ``SeedRunner``, one
compilation per phase, every (point, seed) a row of the vmapped/sharded batch.  Keys that change
static fields (shapes, budgets, the variant, the env) split the points into several groups, each
compiled on its own.
"""

from __future__ import annotations

import dataclasses
import itertools
import re
from typing import Any, NamedTuple

from shwm_jax.core.config import Config

ALIASES = {
    "lr": "policy_lr",
    "ppo.lr": "policy_lr",
    "policy.lr": "policy_lr",
    "wm.lr": "wm_lr",
    "world_model.lr": "wm_lr",
    "ensemble": "ensemble_size",
    "M": "ensemble_size",
    "map.size": "map_size",
    "map.alpha": "map_alpha",
    "map.beta": "map_beta",
    "map.gamma": "map_gamma",
    "kl": "kl_weight",
    "beta_kl": "kl_weight",
    "ppo.clip": "clip_eps",
    "ppo.epochs": "ppo_epochs",
    "ppo.gamma": "discount",
    "ppo.lambda": "gae_lambda",
    "ppo.ent": "ent_coef",
    "ppo.vf": "vf_coef",
    "env": "env_id",
}
FORBIDDEN = {"preset": "use --preset"}


class SweepError(ValueError):
    """A bad ``--set``/``--sweep`` entry; the message names the entry, the value and what is allowed."""


def field_names() -> list[str]:
    return [f.name for f in dataclasses.fields(Config)]


def static_field_names() -> list[str]:
    return [f.name for f in dataclasses.fields(Config) if not f.metadata.get("pytree_node", True)]


def allowed_keys_text() -> str:
    aliases = ", ".join(f"{a} ({t})" for a, t in ALIASES.items())
    names = ", ".join(n for n in field_names() if n not in FORBIDDEN)
    return f"Config field names ({names}) or aliases {aliases}"


def resolve_key(key: str, flag: str = "--sweep") -> str:
    """The Config field a key names; ``SweepError`` if none."""
    k = key.strip()
    name = ALIASES.get(k, k.replace("-", "_"))
    if name in FORBIDDEN:
        raise SweepError(f"{flag} key {key!r} is not allowed ({FORBIDDEN[name]})")
    if name not in field_names():
        raise SweepError(f"{flag} key {key!r} is unknown; allowed: {allowed_keys_text()}")
    return name


_DEFAULTS = Config()


def parse_value(name: str, raw: str, flag: str = "--sweep") -> Any:
    """``raw`` parsed with the type of Config field ``name``."""
    default = getattr(_DEFAULTS, name)
    s = raw.strip()
    if isinstance(default, bool):
        if s.lower() in ("1", "true", "yes"):
            return True
        if s.lower() in ("0", "false", "no"):
            return False
        raise SweepError(f"{flag} {name}={raw!r} is invalid; allowed: true or false")
    if isinstance(default, int):
        try:
            return int(s)
        except ValueError:
            raise SweepError(f"{flag} {name}={raw!r} is invalid; allowed: an integer") from None
    if isinstance(default, float):
        try:
            return float(s)
        except ValueError:
            raise SweepError(f"{flag} {name}={raw!r} is invalid; allowed: a number") from None
    if not s:
        raise SweepError(f"{flag} {name}={raw!r} is invalid; allowed: a non-empty string")
    return s


def tokens(entries) -> list[str]:
    out = []
    for e in entries:
        out += str(e).split()
    return out


def parse_set(entries) -> dict[str, Any]:
    """``["policy_lr=3e-4", "eta=0"]`` (or one space-separated string) -> {field: value}."""
    out: dict[str, Any] = {}
    for tok in tokens(entries):
        if "=" not in tok:
            raise SweepError(f"--set entry {tok!r} is invalid; allowed: KEY=VALUE (e.g. policy_lr=3e-4)")
        key, raw = tok.split("=", 1)
        name = resolve_key(key, "--set")
        if name in out:
            raise SweepError(f"--set key {key!r} is given twice; allowed: each key once")
        out[name] = parse_value(name, raw, "--set")
    return out


class Axis(NamedTuple):
    name: str  # Config field
    raw: list[str]  # the values as typed
    values: list[Any]


def parse_sweep(entries) -> list[Axis]:
    """``["policy_lr=1e-4,3e-4", "eta=0,0.01"]`` (or one space-separated string) -> axes."""
    axes: list[Axis] = []
    for tok in tokens(entries):
        if "=" not in tok:
            raise SweepError(f"--sweep entry {tok!r} is invalid; allowed: KEY=V1,V2,... (e.g. eta=0,0.01)")
        key, raw = tok.split("=", 1)
        name = resolve_key(key, "--sweep")
        if any(a.name == name for a in axes):
            raise SweepError(f"--sweep key {key!r} is given twice; allowed: each key once")
        raws = [r for r in raw.split(",")]
        if not raw or any(not r.strip() for r in raws):
            raise SweepError(f"--sweep {key}={raw!r} is invalid; allowed: a comma-separated list of values")
        values = [parse_value(name, r, "--sweep") for r in raws]
        if len(set(map(repr, values))) != len(values):
            raise SweepError(f"--sweep {key}={raw!r} repeats a value; allowed: distinct values")
        axes.append(Axis(name, [r.strip() for r in raws], values))
    return axes


class Point(NamedTuple):
    index: int
    assign: dict[str, Any]  # field -> value
    label: str  # "policy_lr=1e-4 eta=0"
    dirname: str  # "000-policy_lr=1e-4-eta=0"


def points(axes: list[Axis]) -> list[Point]:
    """The Cartesian product (first axis slowest); one point with no assignment if there are no axes."""
    if not axes:
        return [Point(0, {}, "", "")]
    out = []
    for i, combo in enumerate(itertools.product(*[list(zip(a.raw, a.values, strict=True)) for a in axes])):
        assign = {a.name: v for a, (_, v) in zip(axes, combo, strict=True)}
        label = " ".join(f"{a.name}={r}" for a, (r, _) in zip(axes, combo, strict=True))
        safe = re.sub(r"[^A-Za-z0-9_.=+-]", "_", "-".join(label.split()))
        out.append(Point(i, assign, label, f"{i:03d}-{safe}"))
    return out


def static_key(cfg: Config) -> tuple:
    """Configs with equal static keys share one compilation (their numeric leaves may differ)."""
    return tuple((n, getattr(cfg, n)) for n in static_field_names())


def groups(configs: list[Config]) -> list[list[int]]:
    """Indices of ``configs`` grouped by ``static_key``, groups in order of first appearance."""
    by: dict[tuple, list[int]] = {}
    for i, c in enumerate(configs):
        by.setdefault(static_key(c), []).append(i)
    return list(by.values())
