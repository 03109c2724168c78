"""Row names of an experiment directory: a variant, or a variant with overrides of its own.

A results directory holds one table per (env, budget).  Most rows are a variant run with the
directory's own ``--set`` overrides (``experiment.json``'s ``overrides``); a row that differs from
them in some setting (a tuned baseline width, a bonus switched off) is named
``<variant>@<key>=<value>[,<key>=<value>...]`` (keys sorted, values as typed on the command line),
for example ``ppo-gru@baseline_hidden=256``.  That name is its ``runs/`` directory and its row key
in the tables, which label it with the variant's row and the overrides.  No JAX here.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

SEP = "@"

__all__ = ["SEP", "row_id", "split_row", "variant_of", "overrides_text", "order"]


def row_id(variant: str, overrides: Mapping[str, str] | None = None) -> str:
    """The row name of ``variant`` run with ``overrides`` ({key: value as typed}) beyond the
    directory's own; the variant alone when there are none."""
    if not overrides:
        return variant
    return variant + SEP + ",".join(f"{k}={overrides[k]}" for k in sorted(overrides))


def split_row(row: str) -> tuple[str, dict[str, str]]:
    """``"no-map@eta=0"`` -> ``("no-map", {"eta": "0"})``; a plain variant -> ``(variant, {})``.
    A malformed name raises ValueError naming it."""
    variant, sep, rest = row.partition(SEP)
    if not sep:
        return row, {}
    out: dict[str, str] = {}
    for tok in rest.split(","):
        key, eq, value = tok.partition("=")
        if not eq or not key or key in out:
            raise ValueError(
                f"row name {row!r} is malformed; allowed: VARIANT or VARIANT@KEY=VALUE[,KEY=VALUE...] "
                "with each key once"
            )
        out[key] = value
    return variant, out


def variant_of(row: str) -> str:
    """The variant of a row name (``"ppo-gru@baseline_hidden=256"`` -> ``"ppo-gru"``)."""
    return row.partition(SEP)[0]


def overrides_text(row: str) -> str:
    """The row's own overrides as Markdown (``"`eta=0`"``); ``""`` for a plain variant."""
    _, ov = split_row(row)
    return ", ".join(f"`{k}={v}`" for k, v in sorted(ov.items()))


def order(rows: Iterable[str], variants: Iterable[str]) -> list[str]:
    """``rows`` without repeats, by their variant's place in ``variants`` (unknown ones last), each
    variant's plain row before its rows with overrides, those by name."""
    rank = {v: i for i, v in enumerate(variants)}
    return sorted(set(rows), key=lambda r: (rank.get(variant_of(r), len(rank)), SEP in r, r))
