"""Run directories and their files (DESIGN §5): ``config.json``, ``metrics.json``,
``history.csv``, and the results table printed by ``train.py``.

A run directory is written atomically file by file (write to a temporary name, then
``os.replace``), so an interrupted write never leaves a half-written JSON behind.
"""

from __future__ import annotations

import csv
import io
import json
import os
import platform
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from shwm_jax import stats
from shwm_jax.config import Config

EVAL_KEYS = (
    "avg_reward",
    "success_rate",
    "trajectory_length",
    "optimal_length",
    "path_efficiency",
    "latent_mse",
    "recon_mse",
    "reward_mse",
    "u_enc",
    "u_dyn",
    "u_map",
    "u_total",
    "ece",
    "unc_err_pearson",
    "unc_err_spearman",
    "nll",
)
TIMING_KEYS = (
    "devices",
    "compile_s",
    "collect_s",
    "pretrain_s",
    "policy_s",
    "eval_s",
    "total_s",
    "env_steps",
)
TABLE_KEYS = ("avg_reward", "success_rate", "trajectory_length", "optimal_length", "path_efficiency")


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def to_jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [to_jsonable(v) for v in x]
    if hasattr(x, "tolist"):
        return to_jsonable(np.asarray(x).tolist())
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def per_seed_eval(seed_index: int, eval_batched: dict, wm_metrics: dict, calibration: dict) -> dict:
    """The ``eval`` block of one seed: navigation, world-model and calibration metrics."""
    out = {}
    src = {**{k: v for k, v in wm_metrics.items()}, **eval_batched, **calibration}
    for k in EVAL_KEYS:
        v = src.get(k)
        out[k] = None if v is None else float(np.asarray(v)[seed_index])
    return out


def summarize_seeds(per_seed: Sequence[dict], keys: Sequence[str] = EVAL_KEYS) -> dict:
    summary = {}
    for k in keys:
        vals = [p["eval"][k] for p in per_seed if p["eval"].get(k) is not None]
        if vals:
            s = stats.summarize(np.asarray(vals, float))
            summary[k] = {"mean": s["mean"], "std": s["std"], "ci95": list(s["ci95"]), "iqm": s["iqm"]}
    return summary


def build_metrics(
    config: Config, seeds: Sequence[int], per_seed: list[dict], timing: dict, references: dict | None = None
) -> dict:
    metrics = {
        "config": config.to_dict(),
        "env": config.env_id,
        "variant": config.variant,
        "seeds": list(seeds),
        "per_seed": per_seed,
        "summary": summarize_seeds(per_seed),
        "timing": {k: timing.get(k, 0) for k in TIMING_KEYS},
    }
    if references:
        metrics["references"] = references
    return to_jsonable(metrics)


def history_rows(seeds: Sequence[int], wm_history: dict, ppo_history: dict) -> tuple[list[dict], list[str]]:
    """One row per (seed, pre-training epoch) and per (seed, PPO update)."""
    rows: list[dict] = []
    wm_keys = sorted(wm_history)
    ppo_keys = sorted(ppo_history)
    for si, seed in enumerate(seeds):
        n_ep = len(np.asarray(wm_history[wm_keys[0]])[si]) if wm_keys else 0
        for e in range(n_ep):
            row = {"phase": "pretrain", "seed": seed, "step": e + 1}
            row.update({f"wm_{k}": float(np.asarray(wm_history[k])[si, e]) for k in wm_keys})
            rows.append(row)
        n_up = len(np.asarray(ppo_history[ppo_keys[0]])[si]) if ppo_keys else 0
        for u in range(n_up):
            row = {"phase": "policy", "seed": seed, "step": u + 1}
            row.update({k: float(np.asarray(ppo_history[k])[si, u]) for k in ppo_keys})
            rows.append(row)
    columns = ["phase", "seed", "step"] + [f"wm_{k}" for k in wm_keys] + ppo_keys
    return rows, columns


def write_history(path, rows: list[dict], columns: list[str]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns, restval="")
    w.writeheader()
    w.writerows(rows)
    atomic_write_text(path, buf.getvalue())


def write_json(path, obj) -> None:
    atomic_write_text(path, json.dumps(to_jsonable(obj), indent=2, sort_keys=False) + "\n")


def results_table(rows: dict[str, dict], keys: Sequence[str] = TABLE_KEYS) -> str:
    """Markdown table: one row per method, ``mean ± std [95% CI]`` across seeds."""
    header = "| method | " + " | ".join(keys) + " |"
    sep = "|" + "---|" * (len(keys) + 1)
    lines = [header, sep]
    for name, summary in rows.items():
        cells = []
        for k in keys:
            s = summary.get(k)
            cells.append("–" if s is None else stats.format_mean_ci(s, digits=3))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def environment_info() -> dict:
    import jax

    return {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "cpu_count": os.cpu_count(),
    }


def validate_metrics(metrics: dict) -> None:
    """Check a ``metrics.json`` dict against DESIGN §5's schema; raise ``ValueError`` naming the problem."""

    def need(cond, msg):
        if not cond:
            raise ValueError(f"metrics.json: {msg}")

    for key, typ in (
        ("config", dict),
        ("env", str),
        ("variant", str),
        ("seeds", list),
        ("per_seed", list),
        ("summary", dict),
        ("timing", dict),
    ):
        need(isinstance(metrics.get(key), typ), f"'{key}' must be a {typ.__name__}")
    need(len(metrics["per_seed"]) == len(metrics["seeds"]), "one per_seed entry per seed")
    for entry, seed in zip(metrics["per_seed"], metrics["seeds"], strict=True):
        need(entry.get("seed") == seed, f"per_seed seed {entry.get('seed')} != {seed}")
        ev = entry.get("eval")
        need(isinstance(ev, dict), "per_seed[].eval must be a dict")
        missing = [k for k in EVAL_KEYS if k not in ev]
        need(not missing, f"per_seed[].eval lacks {missing}")
        for k in EVAL_KEYS:
            need(ev[k] is None or isinstance(ev[k], int | float), f"eval.{k} must be a number or null")
        need(0.0 <= ev["success_rate"] <= 1.0, f"success_rate {ev['success_rate']} not in [0, 1]")
        need(
            ev["trajectory_length"] >= ev["optimal_length"] * ev["success_rate"] - 1e-6,
            "trajectory_length shorter than optimal",
        )
    for k, s in metrics["summary"].items():
        need(set(s) >= {"mean", "std", "ci95", "iqm"}, f"summary.{k} needs mean, std, ci95, iqm")
        need(len(s["ci95"]) == 2, f"summary.{k}.ci95 must be [lo, hi]")
    missing = [k for k in TIMING_KEYS if k not in metrics["timing"]]
    need(not missing, f"timing lacks {missing}")
