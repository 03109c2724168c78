"""Episode replays of a trained agent: an animated GIF (or MP4) and single frames.

    eps = record_replay(jax.random.PRNGKey(0), agent_params, wm_params, config, num_episodes=2)
    write_replay(eps, "replay.gif")            # matplotlib's Pillow writer; "replay.mp4" needs ffmpeg
    replay_frame(eps[0], t=3, out_path="frame.png")

``record_replay``: ``trajectory.record_episodes`` (``agent.act_fn``'s step, greedy or
``sampled=True``), each episode cut to its length (``trajectory.select_episode``); ``python -m
shwm_jax.evaluate RUN_DIR --replay out.gif`` does it for a saved run.  Frames are ``REPLAY_FIGSIZE``
at ``plots.DPI`` (960 x 540 px), ``REPLAY_FPS`` per second; frame t (after step t's map write)
shows left the grid (walls, start, goal, path, agent), middle the map's U per cell (``viridis``
on [0, 1], cropped to the grid: map cell = grid cell + map_size // 2 - start), right strips of
U_enc, U_dyn, U_map, U_total up to t (y range fixed per replay, x range the longest episode).
A final frame is held ``HOLD_FRAMES`` frames.  Fixed layout (nothing moves), Agg canvas, no
pyplot.  Drawing details: docs/design-choices.md, "shwm_jax.analysis.replay".
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib import animation
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from envs.grid_nav import ACTION_NAMES  # GridNav's; an episode's "action_names" replace them
from shwm_jax.analysis import plots

__all__ = [
    "HOLD_FRAMES",
    "REPLAY_FIGSIZE",
    "REPLAY_FPS",
    "frame_count",
    "frame_pixel_size",
    "record_replay",
    "replay_frame",
    "write_replay",
]

REPLAY_FIGSIZE = (9.6, 5.4)  # inches; at plots.DPI = 100: 960 x 540 px
REPLAY_FPS = 4
HOLD_FRAMES = 4  # the final frame of every episode is shown for HOLD_FRAMES / REPLAY_FPS s
STRIPS = (  # key, label, line style, marker
    ("u_enc", r"$U_\mathrm{enc}$", "-.", "^"),
    ("u_dyn", r"$U_\mathrm{dyn}$", ":", "s"),
    ("u_map", r"$U_\mathrm{map}$", "--", "D"),
    ("u_total", r"$U_\mathrm{total}$", "-", "o"),
)
_EPISODE_KEYS = ("pos", "walls", "start", "goal", "map_uncertainty", "action", "length", "success")


def frame_pixel_size() -> tuple[int, int]:
    """``(height, width)`` in pixels of every replay frame."""
    w, h = REPLAY_FIGSIZE
    return round(h * plots.DPI), round(w * plots.DPI)


def record_replay(
    key, agent_params, wm_params, config, num_episodes: int = 1, sampled: bool = False
) -> list[dict]:
    """Play ``num_episodes`` episodes of one seed's agent on ``config.env_id``; each cut to its length,
    with the env's ``action_names`` (the frames' titles name the actions)."""
    from shwm_jax.analysis import trajectory

    rec = trajectory.record_episodes(key, agent_params, wm_params, config, num_episodes, sampled=sampled)
    names = tuple(config.env_params.action_names)
    return [{**trajectory.select_episode(rec, i), "action_names": names} for i in range(num_episodes)]


def _check(episodes) -> list[dict]:
    eps = [episodes] if isinstance(episodes, dict) else list(episodes)
    if not eps:
        raise ValueError("episodes is empty; allowed: one or more episodes of record_replay")
    for i, ep in enumerate(eps):
        missing = [k for k in (*_EPISODE_KEYS, *(s[0] for s in STRIPS)) if k not in ep]
        if missing:
            raise ValueError(
                f"episode {i} lacks {', '.join(missing)}; allowed: episodes of record_replay "
                "(trajectory.select_episode)"
            )
        t = int(ep["length"])
        if t < 1 or np.shape(ep["pos"])[0] != t + 1 or np.shape(ep["map_uncertainty"])[0] != t:
            raise ValueError(
                f"episode {i}: length {t} does not match pos {np.shape(ep['pos'])} and map_uncertainty "
                f"{np.shape(ep['map_uncertainty'])}; allowed: an episode cut by trajectory.select_episode"
            )
    return eps


def frame_count(episodes) -> int:
    """Frames of ``write_replay(episodes)``: T + HOLD_FRAMES per episode."""
    return sum(int(ep["length"]) + HOLD_FRAMES for ep in _check(episodes))


class _Frame:
    """One replay figure, rendered frame after frame by blitting: the static part of an episode
    (axes, walls, start, goal, colour bar) is drawn once, then every frame restores it and draws the
    animated artists (the map's U, walls and markers above it, path, agent, strips, texts) on top."""

    def __init__(self, episodes: list[dict]):
        self.episodes = episodes
        self.t_max = max(int(ep["length"]) for ep in episodes)
        self.y_max = {k: max(1e-6, max(float(np.max(ep[k])) for ep in episodes)) * 1.08 for k, *_ in STRIPS}
        self.y_max["u_map"] = self.y_max["u_total"] = 1.05
        self.fig = Figure(figsize=REPLAY_FIGSIZE, dpi=plots.DPI)
        self.canvas = FigureCanvasAgg(self.fig)
        # Fixed rectangles [left, bottom, width, height] in figure fractions: nothing moves.
        self.ax_grid = self.fig.add_axes([0.045, 0.2, 0.27, 0.64])
        self.ax_map = self.fig.add_axes([0.345, 0.2, 0.27, 0.64])
        self.ax_cb = self.fig.add_axes([0.622, 0.2, 0.011, 0.64])
        strip_h, gap, top = 0.13, 0.04, 0.82
        self.ax_strips = []
        for i in range(len(STRIPS)):
            bottom = top - (i + 1) * strip_h - i * gap
            self.ax_strips.append(self.fig.add_axes([0.715, bottom, 0.27, strip_h]))
        self.fig.text(0.85, 0.885, "uncertainty up to step t", ha="center", va="center", fontsize=10)
        self.title = self.fig.text(0.5, 0.945, "", ha="center", va="center", fontsize=12)
        self.status = self.fig.text(0.5, 0.035, "", ha="center", va="center", fontsize=10)
        self.episode_index = -1

    # ------------------------------------------------------------------ per episode
    def start_episode(self, k: int) -> None:
        ep = self.episodes[k]
        self.episode_index, self.ep = k, ep
        self.walls = np.asarray(ep["walls"], bool)
        self.pos = np.asarray(ep["pos"], np.int64)
        self.start, self.goal = np.asarray(ep["start"], np.int64), np.asarray(ep["goal"], np.int64)
        ms = np.shape(ep["map_uncertainty"])[-1]
        self.offset = np.array([ms // 2, ms // 2]) - self.start
        for ax in (self.ax_grid, self.ax_map, self.ax_cb, *self.ax_strips):
            ax.clear()
        dynamic = []  # drawn every frame, in this order
        # the map's U (middle); everything above the image is redrawn with it
        ax = self.ax_map
        cmap = matplotlib.colormaps[plots._UNC_CMAP].with_extremes(bad="white")
        self.map_im = ax.imshow(
            np.ma.masked_invalid(np.full(self.walls.shape, np.nan)), cmap=cmap, vmin=0.0, vmax=1.0,
            interpolation="nearest",
        )  # fmt: skip
        dynamic += [self.map_im, *self._cells(ax, light=True)]
        self.map_path = ax.plot(
            [], [], color="white", linewidth=2, marker="o", markersize=4, markeredgecolor="black",
            path_effects=plots._OUTLINE, zorder=4,
        )[0]  # fmt: skip
        self.map_agent = self._agent(ax)
        ax.set_ylabel("")
        ax.set_title("map uncertainty U per cell", fontsize=10)
        cb = self.fig.colorbar(self.map_im, cax=self.ax_cb)
        cb.set_label("U per cell (unitless)", fontsize=8, labelpad=2)
        cb.ax.tick_params(labelsize=7)
        # the grid (left)
        ax = self.ax_grid
        ax.imshow(np.zeros(self.walls.shape), cmap="Greys", vmin=0, vmax=1.2, interpolation="nearest")
        self._cells(ax, light=False)
        self.grid_path = ax.plot([], [], color="0.1", linewidth=2, marker="o", markersize=4, zorder=4)[0]
        self.grid_agent = self._agent(ax)
        ax.set_title("grid: path so far", fontsize=10)
        dynamic += [self.map_path, self.map_agent, self.grid_path, self.grid_agent]
        # the strips (right)
        self.strip_lines, self.strip_dots, self.strip_text = [], [], []
        for i, (key, label, style, marker) in enumerate(STRIPS):
            ax = self.ax_strips[i]
            ax.set_xlim(-0.5, self.t_max - 0.5)
            ax.set_ylim(0.0, self.y_max[key])
            ax.grid(alpha=0.3)
            ax.tick_params(labelsize=7)
            ax.set_title(label, loc="left", fontsize=9, pad=2)
            ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True, nbins=6))
            ax.yaxis.set_major_locator(matplotlib.ticker.MaxNLocator(nbins=2))
            if i < len(STRIPS) - 1:
                ax.tick_params(labelbottom=False)
            else:
                ax.set_xlabel("step t", fontsize=8, labelpad=1)
            every = max(1, self.t_max // 10)
            (line,) = ax.plot([], [], color="black", linestyle=style, marker=marker, markersize=3,
                              markevery=every, linewidth=1.5)  # fmt: skip
            (dot,) = ax.plot([], [], color="black", marker=marker, markersize=6, linestyle="none")
            txt = ax.set_title("", loc="right", fontsize=8, pad=2)
            self.strip_lines.append(line)
            self.strip_dots.append(dot)
            self.strip_text.append(txt)
        dynamic += [*self.strip_lines, *self.strip_dots, *self.strip_text, self.title, self.status]
        for a in dynamic:
            a.set_animated(True)
        self._dynamic = dynamic
        self.canvas.draw()  # the static background of this episode
        self._background = self.canvas.copy_from_bbox(self.fig.bbox)

    def _cells(self, ax, light: bool) -> list:
        """Walls, start and goal of ``ax``; returns the artists that lie above the axes' image."""
        n_before = len(ax.patches)
        plots._draw_walls(ax, self.walls)
        plots._grid_axes(ax, self.walls.shape)
        ax.tick_params(labelsize=7)
        ax.xaxis.label.set_fontsize(8)
        ax.yaxis.label.set_fontsize(8)
        start = ax.scatter([self.start[1]], [self.start[0]], s=200, marker="o", facecolor="none",
                           edgecolor="white" if light else "black", linewidth=2, zorder=6)  # fmt: skip
        goal = ax.scatter([self.goal[1]], [self.goal[0]], s=320, marker="*", facecolor="white",
                          edgecolor="black", linewidth=1.5, zorder=6)  # fmt: skip
        return [*ax.patches[n_before:], start, goal]

    @staticmethod
    def _agent(ax):
        empty = np.zeros(0)
        return ax.scatter(empty, empty, s=140, marker="s", facecolor="white", edgecolor="black", zorder=7)

    # ------------------------------------------------------------------ per frame
    def show(self, t: int) -> None:
        """Frame ``t`` of the current episode: 0..T-1 after step t's write; T the final frame."""
        ep, T = self.ep, int(self.ep["length"])
        t = int(np.clip(t, 0, T))
        final = t == T
        path = self.pos[: t + 1]
        u = np.asarray(ep["map_uncertainty"][min(t, T - 1)], np.float64)
        crop = plots._crop_to_grid(u, self.walls.shape, self.offset)
        crop = np.where(self.walls, np.nan, crop)
        self.map_im.set_data(np.ma.masked_invalid(crop))
        for line, agent in ((self.grid_path, self.grid_agent), (self.map_path, self.map_agent)):
            line.set_data(path[:, 1], path[:, 0])
            agent.set_offsets([[path[-1, 1], path[-1, 0]]])
        n = min(t + 1, T)
        x = np.arange(n)
        for i, (key, *_) in enumerate(STRIPS):
            vals = np.asarray(ep[key], np.float64)[:n]
            self.strip_lines[i].set_data(x, vals)
            self.strip_dots[i].set_data(x[-1:], vals[-1:])
            self.strip_text[i].set_text(f"{vals[-1]:.3f}")
        k, K = self.episode_index + 1, len(self.episodes)
        head = f"episode {k}/{K}"
        if final:
            what = "reached the goal" if bool(ep["success"]) else "timed out"
            self.title.set_text(f"{head}: {what} after {T} steps (shortest path {int(ep['optimal_length'])})")
            self.status.set_text("final cell; U strips: the whole episode")
        else:
            a = int(ep["action"][t])
            names = ep.get("action_names", ACTION_NAMES)
            name = names[a] if 0 <= a < len(names) else a
            self.title.set_text(f"{head} · step {t + 1}/{T} · action {name}")
            self.status.set_text(
                f"agent at (row {path[-1, 0]}, col {path[-1, 1]}); map after the write of step {t + 1}; "
                f"U_total {float(ep['u_total'][t]):.3f}"
            )

    def render(self) -> np.ndarray:
        """The current frame as uint8 RGB ``frame_pixel_size() + (3,)``."""
        self.canvas.restore_region(self._background)
        for a in self._dynamic:
            self.fig.draw_artist(a)
        return np.array(self.canvas.buffer_rgba())[..., :3]

    def frames(self):
        """Yield every frame of every episode (uint8 RGB arrays)."""
        for k, ep in enumerate(self.episodes):
            self.start_episode(k)
            T = int(ep["length"])
            for t in range(T):
                self.show(t)
                yield self.render()
            self.show(T)
            last = self.render()
            for _ in range(HOLD_FRAMES):
                yield last


def replay_frame(episode: dict, t: int, out_path=None):
    """Frame ``t`` (0..T-1 after step t; T the final frame) of one episode, as a uint8 RGB array of
    ``frame_pixel_size()``, or written as a PNG to ``out_path`` (then the path is returned)."""
    from PIL import Image

    fr = _Frame(_check(episode))
    fr.start_episode(0)
    fr.show(t)
    rgb = fr.render()
    if out_path is None:
        return rgb
    path = os.fspath(out_path)
    if os.path.dirname(path):
        os.makedirs(os.path.dirname(path), exist_ok=True)
    Image.fromarray(rgb).save(path, format="PNG")
    return path


class _PillowFrames(animation.PillowWriter):
    """matplotlib's Pillow writer fed with frames rendered by ``_Frame`` (blitting, not ``savefig``)."""

    def add(self, rgb: np.ndarray) -> None:
        from PIL import Image

        self._frames.append(Image.fromarray(rgb))


class _FFMpegFrames(animation.FFMpegWriter):
    """matplotlib's ffmpeg writer fed with frames rendered by ``_Frame``."""

    frame_format = "rgb24"

    def add(self, rgb: np.ndarray) -> None:
        self._proc.stdin.write(np.ascontiguousarray(rgb).tobytes())


def _writer(path: Path, fps: int):
    suffix = path.suffix.lower()
    if suffix == ".gif":
        return _PillowFrames(fps=fps)
    if suffix == ".mp4":
        if not animation.writers.is_available("ffmpeg"):
            raise ValueError(f"{path}: MP4 needs ffmpeg, which is not installed here; allowed: a .gif path")
        return _FFMpegFrames(fps=fps, codec="libx264", extra_args=["-pix_fmt", "yuv420p"])
    raise ValueError(f"replay path {str(path)!r} has suffix {suffix!r}; allowed: .gif (or .mp4 with ffmpeg)")


def write_replay(episodes: dict | Sequence[dict], out_path, fps: int = REPLAY_FPS) -> str:
    """Write the replay of one episode or a list of them (``record_replay``) to ``out_path``
    (``.gif``: Pillow; ``.mp4``: ffmpeg); returns the path.  ``frame_count(episodes)`` frames of
    ``frame_pixel_size()`` at ``fps`` frames per second."""
    eps = _check(episodes)
    path = Path(out_path)
    writer = _writer(path, int(fps))  # refuse a bad suffix before drawing anything
    path.parent.mkdir(parents=True, exist_ok=True)
    fr = _Frame(eps)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")
    try:
        with writer.saving(fr.fig, str(tmp), dpi=plots.DPI):
            for rgb in fr.frames():
                writer.add(rgb)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return str(path)
