"""Run directories and their files (docs/design.md §5): ``config.json``, ``metrics.json``, ``history.csv``,
and the results table printed by ``train.py``.

Files are written atomically one by one (a temporary name, then ``os.replace``), so an interrupted
write never leaves a half-written JSON.  Evaluation blocks of ``metrics.json`` (docs/design.md §5):

* ``per_seed[].eval``: greedy evaluation (argmax of pi, latent of ``policy_latent``, no epsilon)
  plus the world-model and calibration metrics (``EVAL_KEYS``);
* ``per_seed[].eval_sampled``: the navigation and uncertainty metrics with actions drawn from pi
  (no epsilon) on as many fresh episodes (``SAMPLED_EVAL_KEYS``);
* ``summary`` / ``summary_sampled`` (same layout) summarise them across seeds.

``timeout_rate``: the fraction of episodes truncated at the step limit without reaching the goal
(on GridNav ``success_rate + timeout_rate == 1``).  Older files without ``eval_sampled``,
``summary_sampled`` and ``timeout_rate``: docs/design-choices.md, "shwm_jax.run.results".
"""

from __future__ import annotations

import csv
import io
import json
import os
import platform
from collections.abc import Sequence
from typing import Any

import numpy as np

from shwm_jax.analysis import stats
from shwm_jax.analysis.report import atomic_write_text
from shwm_jax.core.config import Config

TABLE_KEYS = (  # the navigation metrics of an evaluation (agent or reference policy)
    "avg_reward",
    "success_rate",
    "trajectory_length",
    "optimal_length",
    "path_efficiency",
    "timeout_rate",
)
# The navigation and uncertainty keys of ``eval_sampled`` (no world-model or calibration metrics:
# those do not depend on how the actions are chosen and stay in ``eval``).
SAMPLED_EVAL_KEYS = TABLE_KEYS + ("u_enc", "u_dyn", "u_map", "u_total")
EVAL_KEYS = TABLE_KEYS + (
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
FRACTION_KEYS = ("success_rate", "timeout_rate", "path_efficiency")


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


def per_seed_sampled_eval(seed_index: int, eval_sampled_batched: dict) -> dict:
    """The ``eval_sampled`` block of one seed (``SAMPLED_EVAL_KEYS``)."""
    out = {}
    for k in SAMPLED_EVAL_KEYS:
        v = eval_sampled_batched.get(k)
        out[k] = None if v is None else float(np.asarray(v)[seed_index])
    return out


def summarize_seeds(per_seed: Sequence[dict], keys: Sequence[str] = EVAL_KEYS, block: str = "eval") -> dict:
    """mean, std, ci95, iqm across seeds of ``per_seed[].<block>[key]`` for every key present."""
    summary = {}
    for k in keys:
        vals = [p[block][k] for p in per_seed if (p.get(block) or {}).get(k) is not None]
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
        **config.observation_record(),
        "variant": config.variant,
        "seeds": list(seeds),
        "per_seed": per_seed,
        "summary": summarize_seeds(per_seed),
        "timing": {k: timing.get(k, 0) for k in TIMING_KEYS},
    }
    if any("eval_sampled" in p for p in per_seed):
        metrics["summary_sampled"] = summarize_seeds(per_seed, SAMPLED_EVAL_KEYS, "eval_sampled")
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
    """Check a ``metrics.json`` dict against docs/design.md §5's schema; raise ``ValueError`` naming
    the problem."""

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

    def check_block(ev, where: str, keys: Sequence[str]):
        need(isinstance(ev, dict), f"{where} must be a dict")
        missing = [k for k in keys if k not in ev]
        need(not missing, f"{where} lacks {missing}")
        for k in keys:
            need(ev[k] is None or isinstance(ev[k], int | float), f"{where}.{k} must be a number or null")
        for k in FRACTION_KEYS:
            v = ev[k]
            need(v is not None and 0.0 <= v <= 1.0, f"{where}.{k} {v} not in [0, 1]")
        need(
            ev["success_rate"] + ev["timeout_rate"] <= 1.0 + 1e-6,
            f"{where}: success_rate {ev['success_rate']} + timeout_rate {ev['timeout_rate']} > 1",
        )
        if ev["trajectory_length"] is not None and ev["optimal_length"] is not None:
            need(
                ev["trajectory_length"] >= ev["optimal_length"] * ev["success_rate"] - 1e-6,
                f"{where}: trajectory_length shorter than optimal",
            )

    for i, (entry, seed) in enumerate(zip(metrics["per_seed"], metrics["seeds"], strict=True)):
        need(entry.get("seed") == seed, f"per_seed seed {entry.get('seed')} != {seed}")
        check_block(entry.get("eval"), f"per_seed[{i}].eval", EVAL_KEYS)
        need(
            "eval_sampled" in entry,
            f"per_seed[{i}] lacks eval_sampled (the sampled evaluation; a file written before it existed?)",
        )
        check_block(entry["eval_sampled"], f"per_seed[{i}].eval_sampled", SAMPLED_EVAL_KEYS)
    need(isinstance(metrics.get("summary_sampled"), dict), "'summary_sampled' must be a dict")
    for block in ("summary", "summary_sampled"):
        for k, s in metrics[block].items():
            need(set(s) >= {"mean", "std", "ci95", "iqm"}, f"{block}.{k} needs mean, std, ci95, iqm")
            need(len(s["ci95"]) == 2, f"{block}.{k}.ci95 must be [lo, hi]")
    missing = [k for k in TIMING_KEYS if k not in metrics["timing"]]
    need(not missing, f"timing lacks {missing}")
