"""Tests for shwm_jax.analysis.stats against hand-computed values."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest
import scipy.stats

from shwm_jax.analysis import stats


def test_summarize_mean_std_known_sample():
    s = stats.summarize([2, 4, 4, 4, 5, 5, 7, 9])
    assert s["n"] == 8
    assert s["mean"] == pytest.approx(5.0)
    # sum of squared deviations = 9+1+1+1+0+0+4+16 = 32, ddof=1 -> sqrt(32/7)
    assert s["std"] == pytest.approx(math.sqrt(32 / 7))
    assert all(isinstance(s[k], float) for k in ("mean", "std", "iqm"))
    assert isinstance(s["ci95"], list) and len(s["ci95"]) == 2


def test_summarize_iqm_hand_computed():
    # [1..8]: drop 2 from each end -> mean(3, 4, 5, 6) = 4.5 (order of input irrelevant)
    assert stats.summarize([8, 1, 7, 2, 6, 3, 5, 4])["iqm"] == pytest.approx(4.5)
    # robust to one outlier: [1, 2, 3, 4, 5, 6, 7, 1000] -> mean(3, 4, 5, 6) = 4.5; mean is 128.5
    s = stats.summarize([1, 2, 3, 4, 5, 6, 7, 1000])
    assert s["iqm"] == pytest.approx(4.5) and s["mean"] == pytest.approx(128.5)


def test_bootstrap_ci_contains_mean_within_range_deterministic_and_shrinks():
    rng = np.random.default_rng(123)
    small = rng.normal(0.5, 0.1, size=10)
    s = stats.summarize(small, seed=7)
    lo, hi = s["ci95"]
    assert lo < s["mean"] < hi
    assert small.min() <= lo and hi <= small.max()
    assert stats.summarize(small, seed=7)["ci95"] == s["ci95"]  # deterministic given seed
    assert stats.summarize(small, seed=8)["ci95"] != s["ci95"]  # and the seed is used
    large = rng.normal(0.5, 0.1, size=400)
    lo2, hi2 = stats.summarize(large, seed=7)["ci95"]
    assert hi2 - lo2 < 0.5 * (hi - lo)  # width ~ 1/sqrt(n): sqrt(40) ~ 6x narrower
    # a 95 % CI of a normal mean is roughly mean ± 1.96 sd / sqrt(n)
    half = 1.96 * small.std(ddof=1) / math.sqrt(small.size)
    assert (hi - lo) == pytest.approx(2 * half, rel=0.35)
    # a 50 % interval is narrower than the 95 % one
    lo50, hi50 = stats.summarize(small, seed=7, confidence=0.5)["ci95"]
    assert lo < lo50 < hi50 < hi


def test_summarize_constant_and_single_value():
    s = stats.summarize([0.25, 0.25, 0.25])
    assert s["ci95"] == [0.25, 0.25] and s["std"] == 0.0 and s["iqm"] == 0.25
    one = stats.summarize([0.7])
    assert one == {"mean": 0.7, "std": 0.0, "ci95": [0.7, 0.7], "iqm": 0.7, "n": 1}
    empty = stats.summarize([])
    assert empty["n"] == 0 and math.isnan(empty["mean"])


def test_welch_t_test_hand_computed():
    a = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    b = np.array([2.0, 4.0, 6.0, 8.0, 10.0, 12.0])
    va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size  # 2.5/5 = 0.5, 14/6
    assert va == pytest.approx(0.5) and vb == pytest.approx(14 / 6)
    t = (a.mean() - b.mean()) / math.sqrt(va + vb)  # (3 - 7) / sqrt(0.5 + 2.333...)
    df = (va + vb) ** 2 / (va**2 / (a.size - 1) + vb**2 / (b.size - 1))  # Welch–Satterthwaite
    p = 2 * scipy.stats.t.sf(abs(t), df)
    assert t == pytest.approx(-4 / math.sqrt(0.5 + 14 / 6))
    assert stats.welch_t_test(a, b) == pytest.approx(p, rel=1e-10)
    assert stats.welch_t_test(b, a) == pytest.approx(p, rel=1e-10)
    assert 0.01 < p < 0.05  # sanity on the hand-computed number itself
    # one-sided: mean(a) < mean(b) (t < 0) gets half the two-sided p, the other direction 1 - that
    assert stats.welch_t_test(a, b, "less") == pytest.approx(p / 2, rel=1e-10)
    assert stats.welch_t_test(a, b, "greater") == pytest.approx(1 - p / 2, rel=1e-10)
    assert stats.welch_t_test(b, a, "greater") == pytest.approx(p / 2, rel=1e-10)
    with pytest.raises(ValueError, match="alternative='below' is invalid; allowed: two-sided, less, greater"):
        stats.welch_t_test(a, b, "below")


def test_welch_t_test_constant_samples():
    assert stats.welch_t_test([1.0, 1.0, 1.0], [1.0, 1.0]) == 1.0
    assert stats.welch_t_test([1.0, 1.0, 1.0], [0.0, 0.0]) == 0.0
    assert stats.welch_t_test([1.0, 1.0, 1.0], [0.0, 0.0], "greater") == 0.0  # certain, that way
    assert stats.welch_t_test([1.0, 1.0, 1.0], [0.0, 0.0], "less") == 1.0  # certain, the other way
    p = stats.welch_t_test([1.0, 1.0, 1.0], [0.0, 0.5, 1.0])  # one constant: still defined
    assert 0.0 < p < 1.0
    assert math.isnan(stats.welch_t_test([1.0], [0.0, 0.5, 1.0]))


def test_permutation_test():
    rng = np.random.default_rng(0)
    a = rng.normal(size=20)
    # identical samples: observed difference 0 sits at the centre of the symmetric null, so the
    # two-sided p is 1 up to Monte Carlo noise (2 * min(P(T <= 0), P(T >= 0)) with 10k resamples)
    assert stats.permutation_test(a, a.copy()) > 0.95
    assert stats.permutation_test([1.0, 1.0, 1.0], [1.0, 1.0]) == 1.0
    far = stats.permutation_test(a, a + 10.0)
    assert far < 1e-3
    noisy_b = rng.normal(0.3, 1.0, size=20)
    p1 = stats.permutation_test(a, noisy_b, seed=1)
    assert p1 == stats.permutation_test(a, noisy_b, seed=1)  # deterministic given seed
    assert p1 != stats.permutation_test(a, noisy_b, seed=2)
    assert 0.0 < p1 <= 1.0
    # small samples: exact enumeration, p of [0,1] vs [10,11]: 2 of C(4,2)=6 splits as extreme -> 1/3
    assert stats.permutation_test([0.0, 1.0], [10.0, 11.0]) == pytest.approx(1 / 3)


def test_format_mean_ci():
    summary = {"mean": 0.512, "std": 0.034, "ci95": [0.48, 0.55], "iqm": 0.5, "n": 5}
    assert stats.format_mean_ci(summary) == "0.512 ± 0.034 [0.48, 0.55]"
    assert stats.format_mean_ci(summary, digits=2) == "0.51 ± 0.03 [0.5, 0.6]"
    assert stats.format_mean_ci(stats.summarize([1.0])) == "1.000 ± 0.000 [1.00, 1.00]"


def test_markdown_table_and_csv(tmp_path):
    rows = [
        {"variant": "shwm-nm", "success": 0.91234, "n": 5, "extra": "x"},
        {"variant": "no|map", "success": 0.5},
    ]
    table = stats.markdown_table(rows, ["variant", "success", "n"])
    assert table.splitlines() == [
        "| variant | success | n |",
        "|---|---|---|",
        "| shwm-nm | 0.9123 | 5 |",
        "| no\\|map | 0.5 |  |",
    ]
    path = tmp_path / "sub" / "t.csv"
    rows[0]["ci"] = [0.1, 0.2]
    stats.write_csv(path, rows, ["variant", "success", "n", "ci"])
    with open(path, newline="") as fh:
        got = list(csv.DictReader(fh))
    assert got == [
        {"variant": "shwm-nm", "success": "0.91234", "n": "5", "ci": "[0.1, 0.2]"},
        {"variant": "no|map", "success": "0.5", "n": "", "ci": ""},
    ]


def test_holm_adjusts_by_hand():
    from shwm_jax.analysis import stats as st

    # m = 4, sorted 0.01 0.02 0.03 0.04: times 4 3 2 1 = 0.04 0.06 0.06 0.04, then the running max
    got = st.holm([0.03, 0.01, 0.04, 0.02])
    np.testing.assert_allclose(got, [0.06, 0.04, 0.06, 0.06])
    # capped at 1, NaN kept and not counted (m = 2): 2*0.3=0.6, 1*0.8=0.8
    got = st.holm([0.8, float("nan"), 0.3])
    np.testing.assert_allclose(got, [0.8, np.nan, 0.6])
    np.testing.assert_allclose(st.holm([0.6, 0.7]), [1.0, 1.0])
    assert st.holm([]).shape == (0,)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        st.holm([0.5, 1.5])
