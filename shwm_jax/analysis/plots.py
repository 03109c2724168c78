"""Figures of the paper's §4 (Figs. 2–7) plus a calibration reliability diagram.

Every function takes plain NumPy arrays / Python sequences (no JAX), writes one PNG and returns
the path it wrote (``str``).  Shared conventions:

* no display: ``matplotlib.figure.Figure`` on a ``FigureCanvasAgg`` canvas, ``pyplot`` never imported;
* known pixel size: each figure is ``FIGSIZES`` (inches) at ``DPI`` (100), no tight bbox, so the PNG
  is exactly ``round(h * DPI) x round(w * DPI)`` pixels (``pixel_size``); "constrained" layout;
* greyscale-safe: ``viridis`` (uncertainties) / ``magma`` (feature norms), every curve its own line
  style and marker, walls hatched;
* confidence bands: mean over seeds ± a 95 % Student-t interval per step,
  ``t_{0.975, n-1} · s / sqrt(n)`` (``ddof=1``, the ``n`` finite seeds; none for ``n < 2``);
* bad shapes raise ``ValueError`` naming the argument and the expected shape.

Cells are ``(row, col)`` (docs/design.md §2), row 0 at the top.  Reasons: docs/design-choices.md.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping, Sequence

import matplotlib
import matplotlib.patheffects as pe
import numpy as np
import scipy.stats
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Patch, Rectangle
from matplotlib.ticker import MaxNLocator

__all__ = [
    "DPI",
    "FIGSIZES",
    "pixel_size",
    "fig2_uncertainty",
    "fig3_learning_curves",
    "fig4_uncertainty_heatmap",
    "fig5_trajectory_uncertainty",
    "fig6_map_features",
    "fig7_reconstructions",
    "fig8_reliability",
    "fig9_u_total_histogram",
    "fig10_success_vs_env_steps",
]

DPI = 100
FIGSIZES: dict[str, tuple[float, float]] = {
    "fig2": (12.0, 6.5),
    "fig3": (8.0, 6.5),
    "fig4": (6.4, 5.6),
    "fig5": (11.0, 4.8),
    "fig6": (10.0, 4.5),
    "fig7": (12.0, 5.0),
    "fig8": (6.0, 6.0),
    "fig9": (8.0, 4.5),
    "fig10": (8.0, 5.0),
}

_LINESTYLES = ("-", "--", "-.", ":", (0, (5, 1, 1, 1, 1, 1)), (0, (1, 3)))
_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")
_WALL_FACE = "0.15"
_WALL_HATCH = "//"
_UNC_CMAP = "viridis"
_FEAT_CMAP = "magma"


def pixel_size(name: str) -> tuple[int, int]:
    """``(height, width)`` in pixels of the PNG written for figure ``name`` (e.g. ``"fig2"``)."""
    w, h = FIGSIZES[name]
    return round(h * DPI), round(w * DPI)


# ----------------------------------------------------------------------------- helpers


def _new_figure(name: str) -> Figure:
    fig = Figure(figsize=FIGSIZES[name], dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path) -> str:
    path = os.fspath(path)
    parent = os.path.dirname(path)
    if parent:
        os.makedirs(parent, exist_ok=True)
    with warnings.catch_warnings():
        # constrained layout may warn that a crowded figure cannot be fitted; the PNG is fine.
        warnings.simplefilter("ignore", UserWarning)
        fig.savefig(path, dpi=DPI, format="png")
    return path


def _array(x, name: str, ndim: int, expected: str, dtype=np.float64) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=dtype)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name} must be a numeric array of shape {expected}: {e}") from None
    if a.ndim != ndim:
        raise ValueError(f"{name} must have shape {expected} ({ndim}-D), got shape {a.shape}")
    return a


def _cells(x, name: str, allow_empty: bool = True) -> np.ndarray:
    """``[T, 2]`` int array of (row, col) cells."""
    a = np.asarray(x, dtype=np.float64)
    if a.size == 0 and allow_empty:
        return np.zeros((0, 2), np.int64)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"{name} must be a sequence of (row, col) cells, shape [T, 2], got shape {a.shape}")
    if not np.all(np.isfinite(a)) or not np.all(a == np.round(a)):
        raise ValueError(f"{name} must hold integer (row, col) cells")
    return a.astype(np.int64)


def _cell(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.shape != (2,) or not np.all(a == np.round(a)):
        raise ValueError(f"{name} must be one integer (row, col) cell, shape [2], got {np.asarray(x)!r}")
    return a.astype(np.int64)


def _check_in_grid(cells: np.ndarray, shape: tuple[int, int], name: str) -> None:
    if cells.size and (
        np.any(cells < 0) or np.any(cells[:, 0] >= shape[0]) or np.any(cells[:, 1] >= shape[1])
    ):
        raise ValueError(f"{name} has cells outside the {shape[0]}x{shape[1]} grid of walls")


def _t_band(values: np.ndarray, confidence: float = 0.95) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-column mean and Student-t ``confidence`` interval of ``values`` [seeds, T] (NaN-aware)."""
    finite = np.isfinite(values)
    n = finite.sum(axis=0)
    with warnings.catch_warnings(), np.errstate(invalid="ignore", divide="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nanmean(values, axis=0)
        sd = np.nanstd(values, axis=0, ddof=1)
        tq = scipy.stats.t.ppf(0.5 + confidence / 2, np.maximum(n - 1, 1))
        half = np.where(n >= 2, tq * sd / np.sqrt(np.maximum(n, 1)), 0.0)
    half = np.nan_to_num(half, nan=0.0)
    return mean, mean - half, mean + half


def _style(i: int) -> dict:
    return {"linestyle": _LINESTYLES[i % len(_LINESTYLES)], "marker": _MARKERS[i % len(_MARKERS)]}


def _colors(n: int, cmap: str = _UNC_CMAP) -> list:
    """``n`` colours from ``cmap`` spread over dark→light so they also differ in grey."""
    cm = matplotlib.colormaps[cmap]
    return [cm(v) for v in (np.linspace(0.0, 0.85, n) if n > 1 else [0.0])]


def _markevery(t: int, i: int = 0, n: int = 1) -> tuple[int, int]:
    step = max(1, t // 10)
    return (min(t - 1, (i * step) // max(n, 1)) if t else 0, step)


def _band_plot(ax, x, values, color, style: dict, label: str | None, band_label: str | None = None):
    mean, lo, hi = _t_band(values)
    ax.fill_between(x, lo, hi, color=color, alpha=0.2, linewidth=0, label=band_label)
    ax.plot(x, mean, color=color, label=label, markersize=4, **style)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    return mean


def _change_text(mean: np.ndarray) -> str:
    m = mean[np.isfinite(mean)]
    if m.size < 2:
        return ""
    pct = f" ({100 * (m[-1] - m[0]) / abs(m[0]):+.1f} %)" if m[0] != 0 else ""
    return f"{m[0]:.3g} → {m[-1]:.3g}{pct}"


def _draw_walls(ax, walls: np.ndarray) -> None:
    for r, c in zip(*np.nonzero(walls), strict=True):
        ax.add_patch(
            Rectangle(
                (c - 0.5, r - 0.5),
                1,
                1,
                facecolor=_WALL_FACE,
                edgecolor="0.75",
                hatch=_WALL_HATCH,
                linewidth=0,
                zorder=2,
            )
        )


def _grid_axes(ax, shape: tuple[int, int]) -> None:
    h, w = shape
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_aspect("equal")
    step = max(1, max(h, w) // 8)
    ax.set_xticks(np.arange(0, w, step))
    ax.set_yticks(np.arange(0, h, step))
    ax.set_xticks(np.arange(-0.5, w, 1), minor=True)
    ax.set_yticks(np.arange(-0.5, h, 1), minor=True)
    ax.grid(which="minor", color="0.6", linewidth=0.4)
    ax.tick_params(which="minor", length=0)
    ax.set_xlabel("column (grid cell)")
    ax.set_ylabel("row (grid cell)")


_OUTLINE = [pe.Stroke(linewidth=3.5, foreground="black"), pe.Normal()]


def _draw_path_start_goal(ax, path: np.ndarray, start, goal, hollow: bool = False) -> list:
    """Path (white line, black outline), start (circle) and goal (star); ``hollow`` leaves
    the markers unfilled (and larger) so that what lies beneath stays visible."""
    handles = []
    face = "none" if hollow else "white"
    if len(path):
        (line,) = ax.plot(
            path[:, 1],
            path[:, 0],
            color="white",
            linewidth=2,
            marker="o",
            markersize=4,
            markeredgecolor="black",
            path_effects=_OUTLINE,
            zorder=4,
            label="path",
        )
        handles.append(line)
    if start is not None:
        handles.append(
            ax.scatter(
                [start[1]],
                [start[0]],
                s=300 if hollow else 160,
                marker="o",
                facecolor=face,
                edgecolor="black",
                linewidth=2,
                zorder=6,
                label="start",
            )
        )
    if goal is not None:
        handles.append(
            ax.scatter(
                [goal[1]],
                [goal[0]],
                s=420 if hollow else 320,
                marker="*",
                facecolor=face,
                edgecolor="black",
                linewidth=1.5,
                zorder=6,
                label="goal",
            )
        )
    return handles


# ----------------------------------------------------------------------------- Fig. 2

_PRETRAIN_KEYS = (
    ("wm_u_enc", r"$U_\mathrm{enc}$ (mean $\sigma^2$, latent units$^2$)", "aleatoric (encoder)"),
    ("wm_u_dyn", r"$U_\mathrm{dyn}$ (ensemble variance, latent units$^2$)", "epistemic (dynamics)"),
)
_PPO_KEYS = (
    ("u_enc", r"$U_\mathrm{enc}$ (latent units$^2$)", "aleatoric (encoder)"),
    ("u_dyn", r"$U_\mathrm{dyn}$ (latent units$^2$)", "epistemic (dynamics)"),
    ("u_map", r"$U_\mathrm{map}$ (unitless, [0, 1])", "map"),
    ("u_total", r"$U_\mathrm{total}$ (unitless, [0, 1])", "total"),
)


def _history_group(history: Mapping, keys) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    shape = None
    for key, _, _ in keys:
        if key not in history or history[key] is None:
            continue
        a = _array(history[key], f"history[{key!r}]", 2, "[seeds, steps]")
        if a.shape[0] < 1 or a.shape[1] < 1:
            raise ValueError(f"history[{key!r}] must have shape [seeds, steps] with both >= 1, got {a.shape}")
        if shape is not None and a.shape != shape:
            raise ValueError(
                f"history[{key!r}] must have the same shape [seeds, steps] = {list(shape)} as the other "
                f"keys of its group, got {list(a.shape)}"
            )
        shape = a.shape
        out[key] = a
    return out


def fig2_uncertainty(history: Mapping, path) -> str:
    """Fig. 2: the uncertainty components over world-model pre-training and over PPO.

    ``history`` maps keys to arrays (anything ``np.asarray`` turns into float; other keys are
    ignored), in two optional groups, at least one key present, all arrays of a group one shape:

    * pre-training, x = epoch 1..E: ``"wm_u_enc"``, ``"wm_u_dyn"``, each ``[seeds, E]``;
    * PPO, x = update 1..U: ``"u_enc"``, ``"u_dyn"``, ``"u_map"``, ``"u_total"``, each ``[seeds, U]``.

    NaNs are skipped per step.  Top row: U_enc and U_dyn of pre-training (two wide panels); bottom
    row: the four PPO components; each panel its own y scale (as in the paper), the mean over seeds
    and its 95 % Student-t band (module docstring), and a title with the first → last mean and the
    relative change.  A missing key leaves its panel with a "not recorded" note.  Size
    ``FIGSIZES["fig2"]`` = 12 x 6.5 in → 1200 x 650 px.  Returns ``path``.
    """
    if not isinstance(history, Mapping):
        raise ValueError(f"history must be a dict of arrays, got {type(history).__name__}")
    pre = _history_group(history, _PRETRAIN_KEYS)
    ppo = _history_group(history, _PPO_KEYS)
    if not pre and not ppo:
        names = [k for k, _, _ in _PRETRAIN_KEYS + _PPO_KEYS]
        raise ValueError(f"history must hold at least one of {names}, each of shape [seeds, steps]")

    fig = _new_figure("fig2")
    gs = fig.add_gridspec(2, 4)
    rows = [
        (pre, _PRETRAIN_KEYS, [gs[0, 0:2], gs[0, 2:4]], "pre-training epoch", "world-model pre-training"),
        (ppo, _PPO_KEYS, [gs[1, i] for i in range(4)], "PPO update", "PPO"),
    ]
    colors = _colors(4)
    for group, keys, specs, xlabel, phase in rows:
        first = True
        for i, ((key, ylabel, desc), spec) in enumerate(zip(keys, specs, strict=True)):
            ax = fig.add_subplot(spec)
            ax.set_xlabel(xlabel)
            ax.set_ylabel(ylabel, fontsize=9)
            if key not in group:
                ax.set_title(f"{phase}: {desc}", fontsize=9)
                ax.text(0.5, 0.5, f"{key!r} not recorded", ha="center", va="center", transform=ax.transAxes)
                continue
            a = group[key]
            x = np.arange(1, a.shape[1] + 1)
            ci = "95% t-CI" if a.shape[0] >= 2 else None
            style = dict(_style(i), markevery=_markevery(a.shape[1]))
            mean = _band_plot(ax, x, a, colors[i], style, f"mean of {a.shape[0]} seeds", ci)
            ax.set_title(f"{phase}: {desc}\n{_change_text(mean)}", fontsize=9)
            ax.grid(alpha=0.3)
            if first:
                ax.legend(fontsize=8, loc="best")
                first = False
    fig.suptitle("Evolution of uncertainty components during training (y scales differ per panel)")
    return _save(fig, path)


# ----------------------------------------------------------------------------- Fig. 3


def fig3_learning_curves(
    curves: Mapping[str, np.ndarray], eps: np.ndarray | None, path, metric_label: str = "episode return"
) -> str:
    """Fig. 3: learning curves per variant (top) and the exploration rate ε (bottom).

    * ``curves``: ``{variant name: [seeds, updates] array}``, one entry per variant (at
      least one), e.g. the mean training episode return per PPO update.  Variants may
      have different numbers of seeds and of updates; x = PPO update 1..updates.
    * ``eps``: the ε_t schedule (Eq. 25, probability in [0, 1]) per PPO update,
      ``[seeds, updates]`` (mean and band drawn) or ``[updates]``, with ``updates`` equal
      to the longest curve's; ``None`` draws the top panel only.
    * ``metric_label``: y-axis label of the top panel; include the unit if it has one.

    Each variant: mean over seeds and 95 % Student-t band, its own colour, line style and
    marker.  Size ``FIGSIZES["fig3"]`` = 8 x 6.5 in → 800 x 650 px.  Returns ``path``.
    """
    if not isinstance(curves, Mapping) or len(curves) == 0:
        raise ValueError("curves must be a non-empty dict {variant name: [seeds, updates] array}")
    arrays = {}
    for name, v in curves.items():
        a = _array(v, f"curves[{name!r}]", 2, "[seeds, updates]")
        if a.shape[0] < 1 or a.shape[1] < 1:
            raise ValueError(
                f"curves[{name!r}] must have shape [seeds, updates] with both >= 1, got {a.shape}"
            )
        arrays[str(name)] = a
    t_max = max(a.shape[1] for a in arrays.values())
    e = None
    if eps is not None:
        e = np.asarray(eps, dtype=np.float64)
        if e.ndim == 1:
            e = e[None, :]
        if e.ndim != 2 or e.shape[1] != t_max:
            raise ValueError(
                f"eps must have shape [seeds, {t_max}] or [{t_max}] (updates of the longest curve), "
                f"got shape {np.shape(eps)}"
            )

    fig = _new_figure("fig3")
    if e is None:
        ax = fig.add_subplot(1, 1, 1)
        ax_eps = None
    else:
        gs = fig.add_gridspec(2, 1, height_ratios=[3, 1.3])
        ax = fig.add_subplot(gs[0])
        ax_eps = fig.add_subplot(gs[1], sharex=ax)
    colors = _colors(len(arrays))
    n = len(arrays)
    for i, (name, a) in enumerate(arrays.items()):
        x = np.arange(1, a.shape[1] + 1)
        style = dict(_style(i), markevery=_markevery(a.shape[1], i, n))
        _band_plot(ax, x, a, colors[i], style, f"{name} (n={a.shape[0]})")
    ax.set_ylabel(metric_label)
    ax.set_title("Learning dynamics: mean over seeds, shaded 95% t-CI")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    if ax_eps is None:
        ax.set_xlabel("PPO update")
    else:
        x = np.arange(1, t_max + 1)
        style = dict(_style(0), markevery=_markevery(t_max))
        _band_plot(ax_eps, x, e, "black", style, f"ε (n={e.shape[0]})" if e.shape[0] > 1 else "ε")
        ax_eps.set_ylabel("ε (exploration\nprobability, [0, 1])")
        ax_eps.set_xlabel("PPO update")
        ax_eps.set_title("Exploration rate decay", fontsize=9)
        ax_eps.grid(alpha=0.3)
        ax.tick_params(labelbottom=False)
    return _save(fig, path)


def fig10_success_vs_env_steps(
    curves: Mapping[str, np.ndarray], steps: Mapping[str, tuple[int, int]], path
) -> str:
    """Training success against env steps per seed (not in the paper): the sample efficiency of the
    variants and the PPO baselines on one axis.

    * ``curves``: ``{name: [seeds, updates]}`` training success rate per PPO update (as Fig. 3).
    * ``steps``: ``{name: (offset, per_update)}``: the env steps a seed has used before its first
      update (phase 1's random episodes for a world-model variant, 0 for a baseline) and per update
      (num_envs x rollout_steps); x of update u = offset + u x per_update, in millions.

    Mean over seeds with a 95 % Student-t band per curve.  ``FIGSIZES["fig10"]`` = 8 x 5 in.
    """
    if not isinstance(curves, Mapping) or len(curves) == 0:
        raise ValueError("curves must be a non-empty dict {name: [seeds, updates] array}")
    missing = [k for k in curves if k not in steps]
    if missing:
        raise ValueError(f"steps has no (offset, per_update) for {missing}; allowed: one entry per curve")
    fig = _new_figure("fig10")
    ax = fig.add_subplot(1, 1, 1)
    colors = _colors(len(curves))
    for i, (name, v) in enumerate(curves.items()):
        a = _array(v, f"curves[{name!r}]", 2, "[seeds, updates]")
        offset, per = (int(x) for x in steps[name])
        if per < 1 or offset < 0:
            raise ValueError(f"steps[{name!r}] = {steps[name]}; allowed: offset >= 0, per_update >= 1")
        x = (offset + per * np.arange(1, a.shape[1] + 1)) / 1e6
        style = dict(_style(i), markevery=_markevery(a.shape[1], i, len(curves)))
        _band_plot(ax, x, a, colors[i], style, f"{name} (n={a.shape[0]})")
    ax.set_xlabel("env steps per seed (millions; world-model rows include phase 1's random episodes)")
    ax.set_ylabel("training success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title("Sample efficiency: mean over seeds, shaded 95% t-CI")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    return _save(fig, path)


# ----------------------------------------------------------------------------- Fig. 4


def _crop_to_grid(u: np.ndarray, grid_shape: tuple[int, int], offset) -> np.ndarray:
    """``crop[r, c] = u[r + dr, c + dc]`` for every grid cell, NaN where that is outside ``u``."""
    rows = np.arange(grid_shape[0])[:, None] + int(offset[0])
    cols = np.arange(grid_shape[1])[None, :] + int(offset[1])
    rr, cc = np.broadcast_arrays(rows, cols)
    inside = (rr >= 0) & (rr < u.shape[0]) & (cc >= 0) & (cc < u.shape[1])
    crop = np.full(grid_shape, np.nan)
    crop[inside] = u[rr[inside], cc[inside]]
    return crop


def fig4_uncertainty_heatmap(u_map, walls, start, goal, path, map_offset, out_path) -> str:
    """Fig. 4: the neural map's uncertainty after an episode, drawn on the grid.

    * ``u_map``: ``[H, W]`` float, the map's U (unitless, in [0, 1]) in the map frame.
    * ``walls``: ``[N, M]`` bool (usually N = M); ``start``, ``goal``: ``(row, col)`` grid cells.
    * ``path``: ``[T, 2]`` / list of ``(row, col)`` grid cells visited in order (may be empty).
    * ``map_offset``: ``(dr, dc)`` with ``map cell = grid cell + (dr, dc)``; in the start-relative
      frame (docs/design.md §3) ``map_size // 2 - start``, which ``None`` computes from ``start`` and
      ``u_map``'s shape.  ``out_path``: the PNG to write.

    The map is cropped to the grid through the offset (grid cells outside the map stay white);
    walls dark with a light hatch, start a white circle, goal a white star, the path a white line
    with markers and black outline.  Fixed ``viridis`` scale on [0, 1].  Size ``FIGSIZES["fig4"]`` =
    6.4 x 5.6 in → 640 x 560 px.  Returns ``out_path``.
    """
    u = _array(u_map, "u_map", 2, "[H, W] (map frame)")
    w = _array(walls, "walls", 2, "[N, N] bool", dtype=bool)
    s, g = _cell(start, "start"), _cell(goal, "goal")
    p = _cells(path, "path")
    for name, cells in (("start", s[None]), ("goal", g[None]), ("path", p)):
        _check_in_grid(cells, w.shape, name)
    if map_offset is None:
        off = np.array([u.shape[0] // 2, u.shape[1] // 2]) - s
    else:
        off = _cell(map_offset, "map_offset")

    crop = _crop_to_grid(u, w.shape, off)

    fig = _new_figure("fig4")
    ax = fig.add_subplot(1, 1, 1)
    cmap = matplotlib.colormaps[_UNC_CMAP].with_extremes(bad="white")
    im = ax.imshow(np.ma.masked_invalid(crop), cmap=cmap, vmin=0.0, vmax=1.0, interpolation="nearest")
    _draw_walls(ax, w)
    _grid_axes(ax, w.shape)
    handles = _draw_path_start_goal(ax, p, s, g)
    handles.append(Patch(facecolor=_WALL_FACE, edgecolor="0.75", hatch=_WALL_HATCH, label="wall"))
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=len(handles), fontsize=8)
    cb = fig.colorbar(im, ax=ax, shrink=0.85)
    cb.set_label("U_map (unitless, [0, 1])")
    ax.set_title(
        f"Spatial distribution of map uncertainty after the episode\n(map offset (dr, dc) = "
        f"({off[0]}, {off[1]}), {len(p)} path cells)",
        fontsize=10,
    )
    return _save(fig, out_path)


# ----------------------------------------------------------------------------- Fig. 5

_COMPONENT_STYLE = {
    "u_enc": (r"$U_\mathrm{enc}/10$", 0.1),
    "u_dyn": (r"$U_\mathrm{dyn}/10$", 0.1),
    "u_map": (r"$U_\mathrm{map}$", 1.0),
}


def fig5_trajectory_uncertainty(
    walls, path, u_total, out_path, start=None, goal=None, components=None
) -> str:
    """Fig. 5: an episode's trajectory (left) and its uncertainty along the steps (right).

    * ``walls``: ``[N, M]`` bool grid walls.
    * ``path``: ``[T, 2]`` or ``[T + 1, 2]`` (row, col) cells, ``path[t]`` the agent's cell when
      ``u_total[t]`` was computed; an extra last row (the cell after the final step) is drawn uncoloured.
    * ``u_total``: ``[T]`` float, U_total per step (unitless, [0, 1]); T >= 1.
    * ``start``: (row, col), default ``path[0]``; ``goal``: (row, col) or ``None`` (not drawn).
    * ``components``: optional ``{name: [T]}`` drawn with U_total; ``"u_enc"`` and ``"u_dyn"`` are
      given raw and shown / 10 (their weight in U_total = clip(U_enc/10 + U_dyn/10 + U_map, 0, 1)),
      ``"u_map"`` and any other key as given.

    Left: hatched walls, the path as a grey line with markers coloured by U_total (``viridis`` on
    the data's range, colour bar), start a hollow ring, goal a hollow star (markers stay visible).
    Right: U_total (solid black, circles) and the components, each its own line style and marker.
    Size ``FIGSIZES["fig5"]`` = 11 x 4.8 in → 1100 x 480 px.  Returns ``out_path``.
    """
    w = _array(walls, "walls", 2, "[N, N] bool", dtype=bool)
    u = _array(u_total, "u_total", 1, "[T]")
    t = u.shape[0]
    if t < 1:
        raise ValueError("u_total must have shape [T] with T >= 1, got shape (0,)")
    p = _cells(path, "path", allow_empty=False)
    if p.shape[0] not in (t, t + 1):
        raise ValueError(
            f"path must have shape [T, 2] or [T + 1, 2] with T = len(u_total) = {t}, got shape {p.shape}"
        )
    _check_in_grid(p, w.shape, "path")
    s = p[0] if start is None else _cell(start, "start")
    g = None if goal is None else _cell(goal, "goal")
    for name, c in (("start", s), ("goal", g)):
        if c is not None:
            _check_in_grid(c[None], w.shape, name)
    comps: dict[str, np.ndarray] = {}
    if components is not None:
        if not isinstance(components, Mapping):
            raise ValueError("components must be a dict {name: [T] array} or None")
        for k, v in components.items():
            a = _array(v, f"components[{k!r}]", 1, f"[T] = [{t}]")
            if a.shape[0] != t:
                raise ValueError(f"components[{k!r}] must have shape [T] = [{t}] like u_total, got {a.shape}")
            comps[str(k)] = a

    fig = _new_figure("fig5")
    ax_g, ax_u = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1, 1.35]})
    ax_g.imshow(np.zeros(w.shape), cmap="Greys", vmin=0, vmax=1, interpolation="nearest")
    _draw_walls(ax_g, w)
    _grid_axes(ax_g, w.shape)
    ax_g.plot(p[:, 1], p[:, 0], color="0.35", linewidth=1.5, zorder=3)
    finite = np.isfinite(u)
    lo, hi = (float(np.min(u[finite])), float(np.max(u[finite]))) if finite.any() else (0.0, 1.0)
    if hi <= lo:
        lo, hi = lo - 0.5e-3, hi + 0.5e-3
    sc = ax_g.scatter(
        p[:t, 1],
        p[:t, 0],
        c=u,
        cmap=_UNC_CMAP,
        vmin=lo,
        vmax=hi,
        s=45,
        marker="o",
        edgecolor="black",
        linewidth=0.6,
        zorder=4,
    )
    if p.shape[0] == t + 1:
        ax_g.scatter(
            [p[t, 1]],
            [p[t, 0]],
            s=45,
            marker="o",
            facecolor="white",
            edgecolor="black",
            linewidth=0.6,
            zorder=4,
            label="final cell",
        )
    handles = _draw_path_start_goal(ax_g, np.zeros((0, 2)), s, g, hollow=True)
    ax_g.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=3, fontsize=8)
    cb = fig.colorbar(sc, ax=ax_g, shrink=0.85)
    cb.set_label(r"$U_\mathrm{total}$ at the step (unitless)")
    ax_g.set_title(f"Agent trajectory ({t} steps)", fontsize=10)

    x = np.arange(t)
    ax_u.plot(
        x,
        u,
        color="black",
        linestyle="-",
        marker="o",
        markersize=4,
        markevery=_markevery(t),
        label=r"$U_\mathrm{total}$",
        linewidth=2,
    )
    colors = _colors(max(len(comps), 1), "viridis")
    for i, (k, a) in enumerate(comps.items()):
        label, scale = _COMPONENT_STYLE.get(k, (k, 1.0))
        style = _style(i + 1)
        ax_u.plot(
            x,
            a * scale,
            color=colors[i],
            markersize=4,
            markevery=_markevery(t, i + 1, len(comps) + 1),
            label=label,
            **style,
        )
    ax_u.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax_u.set_xlabel("step t (environment steps)")
    ax_u.set_ylabel("uncertainty (unitless)")
    ax_u.set_title("Uncertainty evolution along the trajectory", fontsize=10)
    ax_u.grid(alpha=0.3)
    ax_u.legend(fontsize=8, loc="best")
    return _save(fig, out_path)


# ----------------------------------------------------------------------------- Fig. 6


def fig6_map_features(features, u_map, out_path) -> str:
    """Fig. 6: the neural map's per-cell feature norm (left) and uncertainty (right).

    * ``features``: ``[H, W, F]`` float map features M (map frame).
    * ``u_map``: ``[H, W]`` float map uncertainty U (unitless, [0, 1]), same H, W.

    Left: ``||M_ij||_2`` over the F features (``magma``, colour bar in feature units,
    data range); right: U (``viridis`` on [0, 1]).  The map centre (the episode's start
    cell in the start-relative frame) is marked with a white plus on both.  Size
    ``FIGSIZES["fig6"]`` = 10 x 4.5 in → 1000 x 450 px.  Returns ``out_path``.
    """
    f = _array(features, "features", 3, "[H, W, F]")
    u = _array(u_map, "u_map", 2, f"[H, W] = {list(f.shape[:2])} (as features)")
    if u.shape != f.shape[:2]:
        raise ValueError(
            f"u_map must have shape [H, W] = {list(f.shape[:2])} like features, got {list(u.shape)}"
        )
    norm = np.linalg.norm(f, axis=-1)

    fig = _new_figure("fig6")
    axes = fig.subplots(1, 2)
    panels = [
        (
            norm,
            _FEAT_CMAP,
            None,
            None,
            r"$\|M_{ij}\|_2$ (L2 over F features, feature units)",
            f"Feature norm (F = {f.shape[2]})",
        ),
        (u, _UNC_CMAP, 0.0, 1.0, "U_map (unitless, [0, 1])", "Map uncertainty"),
    ]
    centre = (u.shape[0] // 2, u.shape[1] // 2)
    for ax, (img, cmap, vmin, vmax, cblabel, title) in zip(axes, panels, strict=True):
        im = ax.imshow(img, cmap=cmap, vmin=vmin, vmax=vmax, interpolation="nearest")
        ax.scatter(
            [centre[1]],
            [centre[0]],
            marker="P",
            s=90,
            facecolor="white",
            edgecolor="black",
            linewidth=1,
            zorder=3,
            label="map centre (start cell)",
        )
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlabel("map column (cell)")
        ax.set_ylabel("map row (cell)")
        ax.set_title(f"{title}, {u.shape[0]}x{u.shape[1]} map", fontsize=10)
        cb = fig.colorbar(im, ax=ax, shrink=0.9)
        cb.set_label(cblabel)
    axes[0].legend(loc="upper center", bbox_to_anchor=(0.5, -0.15), fontsize=8)
    fig.suptitle("Neural map representation and uncertainty distribution")
    return _save(fig, out_path)


# ----------------------------------------------------------------------------- Fig. 7

_RGB_OF = {
    "agent": (1.0, 0.0, 0.0),
    "goal": (0.0, 1.0, 0.0),
    "noise": (0.0, 0.0, 10.0),
    "walls": (0.5, 0.5, 0.5),
}

_RGB_NAME = {"agent": "red", "goal": "green", "noise": "blue x10", "walls": "grey"}


def _composite(x: np.ndarray, names: Sequence[str]) -> np.ndarray:
    img = np.zeros(x.shape[:2] + (3,))
    for c, name in enumerate(names):
        if name in _RGB_OF:
            img += x[..., c, None] * np.asarray(_RGB_OF[name])
    return np.clip(img, 0.0, 1.0)


def fig7_reconstructions(
    obs, recon, out_path, channel_names=("agent", "goal", "noise", "walls"), max_examples: int = 8
) -> str:
    """Fig. 7: observations (top row) and their reconstructions (bottom row).

    * ``obs``, ``recon``: ``[K, N, N, C]`` float (channels last, docs/design.md §2), same shape.
    * ``channel_names``: at least C names (the first C are used).  Recognised names make an RGB
      composite: ``"agent"`` → red, ``"goal"`` → green, ``"noise"`` → blue **scaled x10** (the noise
      is U(0, 0.1), so x10 fills [0, 1]), ``"walls"`` → grey 0.5; others are not drawn; sums are
      clipped to [0, 1].
    * ``max_examples``: at most this many of the K examples are drawn (the first ones).

    Since red and green are close in grey, each panel also writes "A" / "G" on the argmax cell of
    its agent / goal channel when that channel's maximum is >= 0.25.  The title gives the MSE over
    **all** K examples, pixels and channels, each reconstruction panel its own example's MSE.  Size
    ``FIGSIZES["fig7"]`` = 12 x 5 in → 1200 x 500 px.  Returns ``out_path``.
    """
    o = _array(obs, "obs", 4, "[K, N, N, C]")
    r = _array(recon, "recon", 4, f"[K, N, N, C] = {list(o.shape)} (as obs)")
    if r.shape != o.shape:
        raise ValueError(
            f"recon must have shape [K, N, N, C] = {list(o.shape)} like obs, got {list(r.shape)}"
        )
    k, _, _, c = o.shape
    if k < 1:
        raise ValueError("obs must have shape [K, N, N, C] with K >= 1, got K = 0")
    names = [str(n) for n in channel_names]
    if len(names) < c:
        raise ValueError(f"channel_names must name all C = {c} channels of obs, got {len(names)}: {names}")
    names = names[:c]
    if max_examples < 1:
        raise ValueError(f"max_examples must be >= 1, got {max_examples}")
    mse = float(np.mean((o - r) ** 2))
    show = min(k, max_examples)

    fig = _new_figure("fig7")
    axes = fig.subplots(2, show, squeeze=False)
    for j in range(show):
        for row, (x, label) in enumerate(((o[j], "observation"), (r[j], "reconstruction"))):
            ax = axes[row, j]
            ax.imshow(_composite(x, names), interpolation="nearest")
            for ch, letter in (("agent", "A"), ("goal", "G")):
                if ch in names:
                    plane = x[..., names.index(ch)]
                    if plane.max() >= 0.25:
                        i0, j0 = np.unravel_index(np.argmax(plane), plane.shape)
                        ax.text(
                            j0,
                            i0,
                            letter,
                            ha="center",
                            va="center",
                            fontsize=9,
                            fontweight="bold",
                            color="white",
                            path_effects=[pe.withStroke(linewidth=2, foreground="black")],
                        )
            ax.set_xticks([])
            ax.set_yticks([])
            if j == 0:
                ax.set_ylabel(label)
            if row == 0:
                ax.set_title(f"example {j}", fontsize=9)
            else:
                ax.set_title(f"MSE {np.mean((o[j] - r[j]) ** 2):.4f}", fontsize=9)
    legend = ", ".join(f"{n}→{_RGB_NAME[n]}" for n in names if n in _RGB_OF)
    fig.suptitle(
        f"Observation reconstruction quality: MSE = {mse:.4f} (all {k} examples, pixels, channels)\n"
        f"RGB composite: {legend}; A/G = agent/goal argmax",
        fontsize=10,
    )
    return _save(fig, out_path)


# ----------------------------------------------------------------------------- Fig. 8


def _reliability_bins(var: np.ndarray, err: np.ndarray, num_bins: int):
    order = np.argsort(var, kind="stable")
    bins = [b for b in np.array_split(order, num_bins) if len(b)]
    mv = np.array([var[b].mean() for b in bins])
    me = np.array([err[b].mean() for b in bins])
    se = np.array([err[b].std(ddof=1) / np.sqrt(len(b)) if len(b) > 1 else 0.0 for b in bins])
    nb = np.array([len(b) for b in bins])
    ece = float(np.sum(nb / var.size * np.abs(mv - me)))
    return mv, me, se, nb, ece


def fig8_reliability(pred_var, sq_err, out_path, num_bins: int = 10) -> str:
    """Calibration reliability diagram of a regression uncertainty.

    * ``pred_var``: ``[n]`` float >= 0, the predicted variance of each prediction (e.g. the
      ensemble's per-dimension variance, ``shwm_jax.core.calibration``).
    * ``sq_err``: ``[n]`` float >= 0, the observed squared error of the same predictions.
    * ``num_bins``: number of **equal-count** bins after sorting by ``pred_var`` (stable
      sort, ``np.array_split``: as ``calibration._ece``); fewer if n < num_bins.

    Points: per bin, mean predicted variance (x) vs mean squared error (y), with ±1
    standard-error bars on y; dashed diagonal y = x is perfect calibration.  Both axes
    are logarithmic when all bin means are > 0 and they span more than two decades
    (max / min > 100 over both axes together), otherwise linear.  The title gives
    ``ECE = sum_b n_b / n |mean var_b - mean err_b|``.  Size ``FIGSIZES["fig8"]`` =
    6 x 6 in → 600 x 600 px.  Returns ``out_path``.
    """
    v = _array(pred_var, "pred_var", 1, "[n]")
    e = _array(sq_err, "sq_err", 1, f"[n] = [{v.shape[0]}] (as pred_var)")
    if e.shape != v.shape:
        raise ValueError(f"sq_err must have shape [n] = [{v.shape[0]}] like pred_var, got {list(e.shape)}")
    if v.size == 0:
        raise ValueError("pred_var must have shape [n] with n >= 1, got n = 0")
    if not (np.all(np.isfinite(v)) and np.all(np.isfinite(e))):
        raise ValueError("pred_var and sq_err must be finite")
    if np.any(v < 0) or np.any(e < 0):
        raise ValueError("pred_var and sq_err must be >= 0 (variances and squared errors)")
    if int(num_bins) != num_bins or num_bins < 1:
        raise ValueError(f"num_bins must be a positive integer, got {num_bins!r}")
    mv, me, se, nb, ece = _reliability_bins(v, e, int(num_bins))

    fig = _new_figure("fig8")
    ax = fig.add_subplot(1, 1, 1)
    both = np.concatenate([mv, me])
    log = bool(np.all(both > 0) and both.max() / both.min() > 100)
    lo, hi = float(both.min()), float(both.max())
    if log:
        ax.set_xscale("log")
        ax.set_yscale("log")
        lo, hi = lo / 1.5, hi * 1.5
    else:
        pad = 0.05 * (hi - lo) if hi > lo else max(abs(hi), 1.0) * 0.05
        lo, hi = min(0.0, lo - pad), hi + pad
    ax.plot(
        [lo, hi], [lo, hi], color="0.4", linestyle="--", linewidth=1.5, label="perfect calibration (y = x)"
    )
    yerr = np.minimum(se, me * 0.999) if log else se
    ax.errorbar(
        mv,
        me,
        yerr=[yerr, se],
        color=matplotlib.colormaps[_UNC_CMAP](0.0),
        marker="o",
        markersize=6,
        linestyle="-",
        linewidth=1.5,
        capsize=3,
        label=f"bin means ({len(nb)} equal-count bins, ±1 s.e.)",
    )
    ax.set_xlim(lo, hi)
    ax.set_ylim(lo, hi)
    ax.set_aspect("equal" if not log else "auto")
    ax.set_xlabel("mean predicted variance per bin (target units$^2$)")
    ax.set_ylabel("mean observed squared error per bin (target units$^2$)")
    ax.set_title(
        f"Reliability diagram: ECE = {ece:.4g}\n(n = {v.size}, ~{v.size // len(nb)} per bin, "
        f"{'log-log' if log else 'linear'} axes)",
        fontsize=10,
    )
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="upper left")
    return _save(fig, out_path)


# ----------------------------------------------------------------------------- Fig. 9 (not in the paper)


def fig9_u_total_histogram(history: Mapping, path, last: int = 10) -> str:
    """Histogram of U_total over the PPO steps that are not an episode's first (``ppo.u_total_health``).

    ``history`` holds ``"u_total_hist_0"`` .. ``"u_total_hist_9"`` (the fraction of steps with the
    unclipped Eq. 15 sum in [k/10, (k+1)/10)) and ``"u_total_hist_clip"`` (the fraction above 1,
    clipped), each ``[seeds, updates]``.  Bars: the mean over seeds of the mean over the last ``last``
    updates, with the seeds' std as error bars; the clipped bin is hatched and its fraction is in
    the title.  Size ``FIGSIZES["fig9"]`` = 8 x 4.5 in → 800 x 450 px.  Returns ``path``.
    """
    if not isinstance(history, Mapping):
        raise ValueError(f"history must be a dict of arrays, got {type(history).__name__}")
    keys = [f"u_total_hist_{i}" for i in range(10)] + ["u_total_hist_clip"]
    missing = [k for k in keys if history.get(k) is None]
    if missing:
        raise ValueError(f"history lacks {missing}; expected all of {keys}, each of shape [seeds, updates]")
    arrs = [_array(history[k], f"history[{k!r}]", 2, "[seeds, updates]") for k in keys]
    if len({a.shape for a in arrs}) != 1 or arrs[0].shape[1] < 1:
        shapes = sorted({a.shape for a in arrs})
        raise ValueError(f"the u_total_hist_* arrays must share one shape [seeds, updates >= 1]: {shapes}")
    if not isinstance(last, int) or last < 1:
        raise ValueError(f"last={last!r} is invalid; allowed: an integer >= 1")
    per_seed = np.stack([np.nanmean(a[:, -last:], axis=1) for a in arrs], axis=1)  # [seeds, 11]
    mean = per_seed.mean(axis=0)
    std = per_seed.std(axis=0, ddof=1) if per_seed.shape[0] > 1 else np.zeros_like(mean)
    fig = _new_figure("fig9")
    ax = fig.add_subplot(1, 1, 1)
    x = np.arange(11)
    colors = _colors(11)
    bars = ax.bar(x, mean, yerr=std, color=colors, edgecolor="0.2", capsize=3)
    bars[-1].set_hatch(_WALL_HATCH)
    ax.set_xticks(x, [f"{i / 10:.1f}" for i in range(10)] + ["> 1\n(clipped)"], fontsize=8)
    ax.set_xlabel("U_total before the clip (bin start)")
    ax.set_ylabel("fraction of PPO steps (episode first steps excluded)")
    n_up = arrs[0].shape[1]
    ax.set_title(
        f"U_total over the last {min(last, n_up)} of {n_up} PPO updates, mean of {per_seed.shape[0]} seeds: "
        f"clipped on {mean[-1]:.1%} of steps",
        fontsize=9,
    )
    ax.grid(alpha=0.3, axis="y")
    return _save(fig, path)
