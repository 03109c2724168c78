"""Tests for shwm_jax.analysis.plots: each figure is a PNG of the documented size; bad shapes raise."""

from __future__ import annotations

import os
import shutil

import matplotlib.image
import numpy as np
import pytest
import scipy.stats

from shwm_jax.analysis import plots

S, T, N = 3, 20, 8  # seeds, updates / epochs, grid size
MAP = 2 * N + 1

# The documented pixel sizes (height, width); a change here is a change of the public contract.
EXPECTED_PX = {
    "fig2": (650, 1200),
    "fig3": (650, 800),
    "fig4": (560, 640),
    "fig5": (480, 1100),
    "fig6": (450, 1000),
    "fig7": (500, 1200),
    "fig8": (600, 600),
    "fig9": (450, 800),
    "fig10": (500, 800),
}


# ----------------------------------------------------------------------------- inputs


def _rng():
    return np.random.default_rng(0)


def _history():
    rng = _rng()
    return {
        "wm_u_enc": 0.24 + 0.001 * rng.standard_normal((S, T)),
        "wm_u_dyn": 0.002 + 0.005 * np.exp(-np.arange(T) / 5)[None] + 1e-4 * rng.random((S, T)),
        "u_enc": 0.24 + 0.002 * rng.standard_normal((S, T)),
        "u_dyn": 0.003 + 5e-4 * rng.standard_normal((S, T)),
        "u_map": 0.34 + 0.002 * rng.standard_normal((S, T)),
        "u_total": 0.12 + 0.001 * rng.standard_normal((S, T)),
        "unrelated_key": "ignored",
    }


def _curves():
    rng = _rng()
    x = np.arange(T)
    return {
        name: k * (1 - np.exp(-x / 5))[None] + 0.3 * rng.standard_normal((S, T))
        for name, k in (("shwm-nm", 4.6), ("ensemble", 2.9), ("deterministic", 1.6))
    }


def _grid():
    walls = np.zeros((N, N), bool)
    walls[0] = walls[-1] = walls[:, 0] = walls[:, -1] = True
    walls[3, 2:5] = True
    start, goal = (1, 1), (6, 5)
    path = [(1, 1), (1, 2), (1, 3), (2, 3), (2, 4), (2, 5), (3, 5), (4, 5), (5, 5), (6, 5)]
    return walls, start, goal, path


def _u_map():
    return _rng().uniform(0.2, 1.0, (MAP, MAP))


def _obs():
    rng = _rng()
    k = 4
    obs = np.zeros((k, N, N, 4))
    for i in range(k):
        a, g = rng.choice(36, 2, replace=False)
        obs[i, 1 + a // 6, 1 + a % 6, 0] = 1.0
        obs[i, 1 + g // 6, 1 + g % 6, 1] = 1.0
    obs[..., 2] = rng.uniform(0, 0.1, (k, N, N))
    obs[..., 3] = _grid()[0]
    recon = np.clip(0.9 * obs + 0.02 * rng.standard_normal(obs.shape), 0, 1)
    return obs, recon


def _calib():
    rng = _rng()
    var = np.exp(rng.normal(-5, 1.5, 500))
    return var, var * rng.chisquare(1, 500)


def _make(name: str, out: str) -> str:
    """Draw figure ``name`` from the fixed synthetic inputs into ``out``."""
    walls, start, goal, path = _grid()
    if name == "fig2":
        return plots.fig2_uncertainty(_history(), out)
    if name == "fig3":
        eps = 0.05 + 0.25 * 0.995 ** np.arange(T)
        return plots.fig3_learning_curves(_curves(), np.tile(eps, (S, 1)), out)
    if name == "fig4":
        offset = (MAP // 2 - start[0], MAP // 2 - start[1])
        return plots.fig4_uncertainty_heatmap(_u_map(), walls, start, goal, path, offset, out)
    if name == "fig5":
        t = len(path)
        rng = _rng()
        comps = {
            "u_enc": 0.24 + 0.01 * rng.random(t),
            "u_dyn": 0.005 * rng.random(t),
            "u_map": 0.07 * rng.random(t),
        }
        u_total = 0.1 + 0.05 * rng.random(t)
        return plots.fig5_trajectory_uncertainty(walls, path, u_total, out, goal=goal, components=comps)
    if name == "fig6":
        u = _u_map()
        feats = _rng().standard_normal((MAP, MAP, 16)) * (1 - u)[..., None]
        return plots.fig6_map_features(feats, u, out)
    if name == "fig7":
        return plots.fig7_reconstructions(*_obs(), out)
    if name == "fig8":
        return plots.fig8_reliability(*_calib(), out)
    if name == "fig9":
        return plots.fig9_u_total_histogram(_u_total_hist(), out)
    if name == "fig10":
        curves = {k: np.clip(v / 5, 0, 1) for k, v in _curves().items()}
        return plots.fig10_success_vs_env_steps(curves, {k: (25_000, 12_800) for k in curves}, out)
    raise KeyError(name)


def _u_total_hist():
    frac = _rng().dirichlet(np.ones(11), size=(S, T))  # [seeds, updates, 11 bins]
    keys = [f"u_total_hist_{i}" for i in range(10)] + ["u_total_hist_clip"]
    return {k: frac[..., i] for i, k in enumerate(keys)}


def _check_png(path: str, name: str) -> np.ndarray:
    assert os.path.isfile(path) and os.path.getsize(path) > 0
    img = matplotlib.image.imread(path)
    w_in, h_in = plots.FIGSIZES[name]
    assert img.shape[:2] == (round(h_in * plots.DPI), round(w_in * plots.DPI))
    assert img.shape[:2] == plots.pixel_size(name) == EXPECTED_PX[name]
    assert img[..., :3].std() > 0.01  # something was drawn
    return img


# ----------------------------------------------------------------------------- every figure


@pytest.mark.parametrize("name", sorted(EXPECTED_PX))
def test_figure_writes_png_of_fixed_pixel_size(name, tmp_path):
    out = str(tmp_path / "sub" / f"{name}.png")  # parent created on demand
    assert _make(name, out) == out
    _check_png(out, name)
    keep = os.environ.get("SHWM_PLOTS_DIR")  # e.g. SHWM_PLOTS_DIR=/tmp/plots_check to eyeball them
    if keep:
        os.makedirs(keep, exist_ok=True)
        shutil.copy(out, os.path.join(keep, f"{name}.png"))


def test_optional_parts_keep_the_pixel_size(tmp_path):
    walls, start, goal, path = _grid()
    # fig2: only the PPO group; fig3: no eps and 1-D eps; fig5: path with the final cell, no extras.
    h = {k: v for k, v in _history().items() if not k.startswith("wm_")}
    _check_png(plots.fig2_uncertainty(h, tmp_path / "a.png"), "fig2")
    _check_png(plots.fig3_learning_curves(_curves(), None, tmp_path / "b.png"), "fig3")
    _check_png(
        plots.fig3_learning_curves({"one": np.ones((1, T))}, np.linspace(0.3, 0.05, T), tmp_path / "c.png"),
        "fig3",
    )
    u = np.linspace(0.1, 0.2, len(path) - 1)
    _check_png(plots.fig5_trajectory_uncertainty(walls, path, u, tmp_path / "d.png"), "fig5")
    # fig7: K larger than max_examples, 3 channels (no walls channel).
    obs, recon = _obs()
    _check_png(
        plots.fig7_reconstructions(obs[..., :3], recon[..., :3], tmp_path / "e.png", max_examples=2), "fig7"
    )
    # fig8: linear axes (narrow range) and fewer points than bins.
    _check_png(plots.fig8_reliability([0.5, 0.6, 0.7], [0.4, 0.9, 0.6], tmp_path / "f.png"), "fig8")


def test_fig4_default_offset_is_start_relative_frame(tmp_path):
    walls, start, goal, path = _grid()
    u = _u_map()
    offset = (MAP // 2 - start[0], MAP // 2 - start[1])
    a = plots.fig4_uncertainty_heatmap(u, walls, start, goal, path, offset, tmp_path / "a.png")
    b = plots.fig4_uncertainty_heatmap(u, walls, start, goal, path, None, tmp_path / "b.png")
    np.testing.assert_array_equal(matplotlib.image.imread(a), matplotlib.image.imread(b))


# ----------------------------------------------------------------------------- numerics


def test_crop_to_grid_follows_the_offset():
    u = np.arange(25.0).reshape(5, 5)
    crop = plots._crop_to_grid(u, (3, 3), (1, 2))  # grid (r, c) -> map (r + 1, c + 2)
    assert crop[0, 0] == u[1, 2] and crop[2, 2] == u[3, 4]
    assert np.isnan(plots._crop_to_grid(u, (3, 3), (3, 3))[2, 2])  # map cell (5, 5) is outside


def test_t_band_matches_scipy_t_interval():
    x = np.array([[1.0, 2.0, np.nan], [2.0, 2.0, 5.0], [4.0, 2.0, np.nan]])
    mean, lo, hi = plots._t_band(x)
    ref = scipy.stats.t.interval(0.95, 2, loc=np.mean(x[:, 0]), scale=scipy.stats.sem(x[:, 0]))
    np.testing.assert_allclose([mean[0], lo[0], hi[0]], [7 / 3, *ref])
    assert lo[1] == hi[1] == 2.0  # zero variance
    assert lo[2] == hi[2] == mean[2] == 5.0  # one finite seed: band collapses


def test_reliability_bins_and_ece_hand_computed():
    # bins {1, 2} and {3, 4}: mean var 1.5 / 3.5, mean err 1.5 / 4.5 -> ECE = 0.5 * 0 + 0.5 * 1
    mv, me, _, nb, ece = plots._reliability_bins(np.array([4.0, 1, 3, 2]), np.array([4.0, 1, 5, 2]), 2)
    np.testing.assert_allclose(mv, [1.5, 3.5])
    np.testing.assert_allclose(me, [1.5, 4.5])
    assert list(nb) == [2, 2] and ece == pytest.approx(0.5)


def test_ece_agrees_with_calibration_module():
    calibration = pytest.importorskip("shwm_jax.core.calibration")
    var, err = _calib()
    assert plots._reliability_bins(var, err, 10)[-1] == pytest.approx(calibration._ece(var, err, 10))


# ----------------------------------------------------------------------------- bad inputs


def _bad_cases():
    walls, start, goal, path = _grid()
    u, hist, obs = _u_map(), _history(), _obs()[0]
    t = len(path)
    return [
        (
            "1-D history",
            lambda o: plots.fig2_uncertainty({"u_total": np.ones(T)}, o),
            r"history\['u_total'\].*\[seeds, steps\]",
        ),
        (
            "mismatched group",
            lambda o: plots.fig2_uncertainty({**hist, "u_map": np.ones((S, T - 1))}, o),
            r"history\['u_map'\].*\[3, 20\]",
        ),
        ("empty history", lambda o: plots.fig2_uncertainty({}, o), r"history.*\[seeds, steps\]"),
        (
            "1-D curve",
            lambda o: plots.fig3_learning_curves({"a": np.ones(T)}, None, o),
            r"curves\['a'\].*\[seeds, updates\]",
        ),
        ("eps length", lambda o: plots.fig3_learning_curves(_curves(), np.ones(T + 1), o), r"eps.*\[20\]"),
        (
            "1-D u_map",
            lambda o: plots.fig4_uncertainty_heatmap(np.ones(5), walls, start, goal, path, None, o),
            r"u_map.*\[H, W\]",
        ),
        (
            "path cells",
            lambda o: plots.fig4_uncertainty_heatmap(u, walls, start, goal, np.ones((3, 3)), None, o),
            r"path.*\[T, 2\]",
        ),
        (
            "start outside",
            lambda o: plots.fig4_uncertainty_heatmap(u, walls, (9, 1), goal, path, None, o),
            r"start.*outside",
        ),
        (
            "u_total length",
            lambda o: plots.fig5_trajectory_uncertainty(walls, path, np.ones(t - 3), o),
            r"path.*\[T, 2\].*T = len\(u_total\) = 7",
        ),
        (
            "2-D u_total",
            lambda o: plots.fig5_trajectory_uncertainty(walls, path, np.ones((1, t)), o),
            r"u_total.*\[T\]",
        ),
        (
            "component length",
            lambda o: plots.fig5_trajectory_uncertainty(
                walls, path, np.ones(t), o, components={"u_map": np.ones(2)}
            ),
            r"components\['u_map'\].*\[10\]",
        ),
        ("2-D features", lambda o: plots.fig6_map_features(u, u, o), r"features.*\[H, W, F\]"),
        (
            "u_map vs features",
            lambda o: plots.fig6_map_features(np.ones((MAP, MAP, 4)), np.ones((3, 3)), o),
            r"u_map.*\[17, 17\]",
        ),
        ("recon shape", lambda o: plots.fig7_reconstructions(obs, obs[:, :-1], o), r"recon.*\[4, 8, 8, 4\]"),
        ("3-D obs", lambda o: plots.fig7_reconstructions(obs[0], obs[0], o), r"obs.*\[K, N, N, C\]"),
        (
            "channel names",
            lambda o: plots.fig7_reconstructions(obs, obs, o, channel_names=("agent",)),
            r"channel_names.*C = 4",
        ),
        ("sq_err length", lambda o: plots.fig8_reliability(np.ones(5), np.ones(4), o), r"sq_err.*\[5\]"),
        (
            "2-D pred_var",
            lambda o: plots.fig8_reliability(np.ones((5, 2)), np.ones(10), o),
            r"pred_var.*\[n\]",
        ),
        ("negative var", lambda o: plots.fig8_reliability(-np.ones(5), np.ones(5), o), r">= 0"),
        ("num_bins", lambda o: plots.fig8_reliability(np.ones(5), np.ones(5), o, num_bins=0), r"num_bins"),
        (
            "hist key",
            lambda o: plots.fig9_u_total_histogram({"u_total_hist_0": np.ones((2, 3))}, o),
            r"lacks.*u_total_hist_clip",
        ),
        (
            "fig10 steps",
            lambda o: plots.fig10_success_vs_env_steps({"a": np.ones((2, 3))}, {"b": (0, 1)}, o),
            r"steps has no \(offset, per_update\) for \['a'\]",
        ),
        (
            "fig10 per_update",
            lambda o: plots.fig10_success_vs_env_steps({"a": np.ones((2, 3))}, {"a": (0, 0)}, o),
            r"per_update >= 1",
        ),
        (
            "hist shapes",
            lambda o: plots.fig9_u_total_histogram({**_u_total_hist(), "u_total_hist_3": np.ones((S, 2))}, o),
            r"share one shape",
        ),
    ]


@pytest.mark.parametrize("case", _bad_cases(), ids=lambda c: c[0])
def test_bad_inputs_raise_value_error_naming_argument_and_shape(case, tmp_path):
    _, fn, pattern = case
    out = tmp_path / "bad.png"
    with pytest.raises(ValueError, match=pattern):
        fn(out)
    assert not out.exists()  # validated before anything is drawn
