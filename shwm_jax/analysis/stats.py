"""Seed-level statistics for every results table (docs/design.md §1, §5).

All functions are plain NumPy/SciPy (not jitted) and deterministic given ``seed``.

* ``summarize``: mean, sample std (ddof=1), a bootstrap confidence interval of the mean and the
  interquartile mean (IQM, ``scipy.stats.trim_mean(values, 0.25)``), the ``summary`` schema of
  ``metrics.json``.  The interval is the **percentile** bootstrap by default (``method="BCa"``
  is available); with fewer than 2 values or zero variance it is the point ``[mean, mean]``.
* ``welch_t_test``: two-sided Welch t-test p-value, made total for constant samples.
* ``permutation_test``: two-sided permutation test of the difference of means.
* ``format_mean_ci`` / ``markdown_table`` / ``write_csv``: table output.

Why percentile and not BCa, why not rliable: docs/design-choices.md, "shwm_jax.analysis.stats".
"""

from __future__ import annotations

import csv
import math
import os
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
import scipy.stats

__all__ = [
    "summarize",
    "welch_t_test",
    "permutation_test",
    "holm",
    "format_mean_ci",
    "markdown_table",
    "write_csv",
]


def _as_1d(values, name: str = "values") -> np.ndarray:
    x = np.asarray(values, dtype=np.float64)
    if x.ndim == 0:
        x = x.reshape(1)
    if x.ndim != 1:
        raise ValueError(f"{name} must be 1-D (one value per seed), got shape {x.shape}")
    return x


def _is_constant(x: np.ndarray) -> bool:
    return x.size > 0 and bool(np.all(x == x[0]))


def summarize(
    values,
    *,
    confidence: float = 0.95,
    n_resamples: int = 10_000,
    seed: int = 0,
    method: str = "percentile",
) -> dict[str, Any]:
    """Summary of one metric across seeds: ``{"mean", "std", "ci95", "iqm", "n"}``.

    * ``mean``: arithmetic mean;
    * ``std``: sample standard deviation (``ddof=1``), 0.0 for a single value;
    * ``ci95``: ``[lo, hi]``, a ``confidence`` bootstrap interval of the mean
      (``scipy.stats.bootstrap``, ``method`` = ``"percentile"`` by default, see
      docs/design-choices.md; resampling from ``np.random.default_rng(seed)``, so deterministic given
      ``seed``).  ``[mean, mean]`` for fewer than 2 values or zero variance.  The key is
      ``ci95`` whatever ``confidence`` is (the schema of ``metrics.json``);
    * ``iqm``: interquartile mean, ``scipy.stats.trim_mean(values, 0.25)`` (25 % cut from
      each end after sorting; for n not divisible by 4 SciPy cuts ``floor(0.25 n)``);
    * ``n``: number of values.

    All numbers are Python floats (JSON-ready).  An empty input gives NaNs and ``n = 0``.
    """
    x = _as_1d(values)
    n = int(x.size)
    if n == 0:
        nan = float("nan")
        return {"mean": nan, "std": nan, "ci95": [nan, nan], "iqm": nan, "n": 0}
    mean = float(np.mean(x))
    std = float(np.std(x, ddof=1)) if n > 1 else 0.0
    iqm = float(scipy.stats.trim_mean(x, 0.25))
    if n < 2 or _is_constant(x) or not np.all(np.isfinite(x)):
        ci = [mean, mean]
    else:
        res = scipy.stats.bootstrap(
            (x,),
            np.mean,
            n_resamples=n_resamples,
            confidence_level=confidence,
            method=method,
            vectorized=True,
            rng=np.random.default_rng(seed),
        )
        ci = [float(res.confidence_interval.low), float(res.confidence_interval.high)]
    return {"mean": mean, "std": std, "ci95": ci, "iqm": iqm, "n": n}


WELCH_ALTERNATIVES = ("two-sided", "less", "greater")


def welch_t_test(a, b, alternative: str = "two-sided") -> float:
    """p-value of Welch's t-test (``scipy.stats.ttest_ind(equal_var=False)``): two-sided by default,
    ``"less"`` for the alternative mean(a) < mean(b), ``"greater"`` for mean(a) > mean(b).

    NaN-safe where the test statistic is not defined: both samples constant and equal
    -> 1.0; both constant and different -> 0.0 when the difference is in the alternative's
    direction (no within-sample noise, so the difference is certain), else 1.0.  Otherwise, if
    either sample has fewer than 2 values the variance is undefined and the result is NaN.
    """
    if alternative not in WELCH_ALTERNATIVES:
        raise ValueError(f"alternative={alternative!r} is invalid; allowed: {', '.join(WELCH_ALTERNATIVES)}")
    x, y = _as_1d(a, "a"), _as_1d(b, "b")
    if _is_constant(x) and _is_constant(y):
        if x[0] == y[0]:
            return 1.0
        hit = {"two-sided": True, "less": x[0] < y[0], "greater": x[0] > y[0]}[alternative]
        return 0.0 if hit else 1.0
    if x.size < 2 or y.size < 2:
        return float("nan")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return float(scipy.stats.ttest_ind(x, y, equal_var=False, alternative=alternative).pvalue)


def _mean_diff(x, y, axis=-1):
    return np.mean(x, axis=axis) - np.mean(y, axis=axis)


def permutation_test(a, b, *, n_resamples: int = 10_000, seed: int = 0) -> float:
    """Two-sided permutation-test p-value of ``mean(a) - mean(b)``.

    ``scipy.stats.permutation_test`` with ``permutation_type="independent"`` (labels
    shuffled between the samples) and ``rng=np.random.default_rng(seed)``.  When the
    number of distinct relabellings is at most ``n_resamples`` SciPy enumerates them
    all (exact test); otherwise it samples ``n_resamples`` of them, deterministically
    given ``seed``.  Identical samples give 1.0.
    """
    x, y = _as_1d(a, "a"), _as_1d(b, "b")
    if x.size == 0 or y.size == 0:
        return float("nan")
    res = scipy.stats.permutation_test(
        (x, y),
        _mean_diff,
        permutation_type="independent",
        vectorized=True,
        n_resamples=n_resamples,
        alternative="two-sided",
        rng=np.random.default_rng(seed),
    )
    return float(min(1.0, res.pvalue))


def holm(p_values) -> np.ndarray:
    """Holm-Bonferroni adjusted p-values of a family (step-down; Holm 1979).

    With the m finite p-values sorted ascending, p_(1) <= ... <= p_(m), the adjusted value is
    ``max_{j <= i} min(1, (m - j + 1) p_(j))``, returned in the input's order; rejecting where the
    adjusted value is <= alpha controls the family-wise error rate at alpha.  NaN entries (a test
    that could not be made) stay NaN and do not count towards m.  Values outside [0, 1] raise
    ``ValueError``.
    """
    p = np.asarray(p_values, dtype=np.float64).reshape(-1)
    finite = ~np.isnan(p)
    if np.any((p[finite] < 0) | (p[finite] > 1)):
        raise ValueError(f"holm: p-values must lie in [0, 1]; got {p[finite].tolist()}")
    out = np.full(p.shape, np.nan)
    idx = np.nonzero(finite)[0]
    m = idx.size
    if m == 0:
        return out
    order = idx[np.argsort(p[idx], kind="stable")]
    scaled = np.minimum(1.0, (m - np.arange(m)) * p[order])
    out[order] = np.maximum.accumulate(scaled)
    return out


def _fixed(v, digits: int) -> str:
    v = float(v)
    return "nan" if math.isnan(v) else f"{v:.{digits}f}"


def format_mean_ci(summary: dict[str, Any], digits: int = 3) -> str:
    """``"mean ± std [lo, hi]"``, e.g. ``"0.512 ± 0.034 [0.48, 0.55]"``.

    Mean and std (the ``±`` is the sample std across seeds, not the CI half-width) with
    ``digits`` decimals, the interval bounds with ``digits - 1`` (at least 0).
    """
    lo, hi = summary["ci95"]
    d_ci = max(digits - 1, 0)
    return (
        f"{_fixed(summary['mean'], digits)} ± {_fixed(summary['std'], digits)} "
        f"[{_fixed(lo, d_ci)}, {_fixed(hi, d_ci)}]"
    )


def _cell(v, float_format: str) -> str:
    if v is None:
        return ""
    if isinstance(v, bool | np.bool_):
        return str(bool(v))
    if isinstance(v, int | np.integer):
        return str(int(v))
    if isinstance(v, float | np.floating):
        return float_format.format(float(v))
    return str(v)


def markdown_table(
    rows: Sequence[dict[str, Any]], columns: Sequence[str], *, float_format: str = "{:.4g}"
) -> str:
    """A GitHub-flavoured Markdown table of ``rows`` restricted to ``columns`` (in order).

    Strings are written as they are (pre-format numbers with ``format_mean_ci`` for
    ``mean ± std [ci]`` cells), floats with ``float_format``, missing keys as empty
    cells; ``|`` inside a cell is escaped.  Ends without a trailing newline.
    """

    def esc(s: str) -> str:
        return s.replace("|", "\\|").replace("\n", " ")

    lines = [
        "| " + " | ".join(esc(str(c)) for c in columns) + " |",
        "|" + "|".join("---" for _ in columns) + "|",
    ]
    for row in rows:
        lines.append("| " + " | ".join(esc(_cell(row.get(c), float_format)) for c in columns) + " |")
    return "\n".join(lines)


def write_csv(path, rows: Sequence[dict[str, Any]], columns: Sequence[str]) -> None:
    """Write ``rows`` as CSV with header ``columns``; extra keys dropped, missing ones empty.

    Parent directories are created.  Floats keep full precision (``repr``); lists (a
    ``ci95``) are written as their string form, quoted.
    """
    path = os.fspath(path)
    parent = os.path.dirname(path)
    if parent:
        os.makedirs(parent, exist_ok=True)
    with open(path, "w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(columns), extrasaction="ignore", restval="")
        writer.writeheader()
        for row in rows:
            writer.writerow({c: ("" if row.get(c) is None else _csv_value(row.get(c))) for c in columns})


def _csv_value(v):
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return str(v.tolist())
    return v
