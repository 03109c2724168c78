"""Tables 3-5 of the paper, measured, and the results report of an experiment directory.

    shwm-report results/gridnav-paper-8x8-5k     # (re)write table{3,4,5}.md/.csv and report.md

Input: an experiment directory of ``shwm_jax.run.experiments`` (experiment.json,
runs/<row>/metrics.json, runs/references.json, figures/).  Output: ``table3.md/.csv`` (+ an
oracle row), ``table4.md/.csv`` (ablations), ``table5.md/.csv`` (+ ``table5_variants.csv``),
``headline.md`` and ``report.md``.  Measured columns are the greedy evaluation except "Sampled
success %" and "U_total clipped %" (from history.csv).  Statistics across seeds (one value per
seed, ``analysis.stats``): mean ± std, 95% bootstrap CI, IQM; against ``shwm-nm`` a Welch and a
permutation test on success and return, uncorrected and Holm-corrected across the trained
ablations of the table (``holm_family``).
The paper's values stand beside the measured ones (``PAPER_*``).  No JAX: it works on the JSON and CSV
files alone.  Details: docs/design-choices.md, "shwm_jax.analysis.report".
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

import envs
from shwm_jax.analysis import stats
from shwm_jax.analysis.rows import overrides_text, variant_of
from shwm_jax.core.config import BASELINES

__all__ = [
    "TABLE3_ROWS",
    "TABLE4_ROWS",
    "TABLE5_ROWS",
    "FIGURES",
    "load_run",
    "table3",
    "table4",
    "table5",
    "write_tables",
    "build_report",
    "write_report",
]

REFERENCES = ("random", "oracle")
BASELINE = "shwm-nm"

# ----------------------------------------------------------------------------- paper values
# (row key, label, paper values). Rewards are (mean, std); success rates fractions.
TABLE3_ROWS: tuple[tuple[str, str, dict], ...] = (
    ("random", "Random policy",
     {"avg_reward": (-0.50, 0.15), "success_rate": 0.00, "trajectory_length": 50.0}),
    ("deterministic-latent", "Deterministic world model (`deterministic-latent`)",
     {"avg_reward": (1.55, 0.82), "success_rate": 0.15, "trajectory_length": 42.5, "latent_mse": 0.152,
      "recon_mse": 0.015}),
    ("no-ensemble", "Neural map only (`no-ensemble`)",
     {"avg_reward": (2.10, 1.02), "success_rate": 0.21, "trajectory_length": 39.8}),
    ("no-map", "Ensemble world model (`no-map`)",
     {"avg_reward": (2.85, 1.21), "success_rate": 0.28, "trajectory_length": 36.2, "latent_mse": 0.135,
      "recon_mse": 0.012}),
    ("shwm-nm", "SHWM-NM (`shwm-nm`)",
     {"avg_reward": (4.61, 1.45), "success_rate": 0.46, "trajectory_length": 30.7, "latent_mse": 0.122,
      "recon_mse": 0.010}),
    # docs/design.md §6: plain PPO on the observation, with and without memory, at the same env steps
    ("ppo-mlp", "PPO, memoryless MLP on the observation (`ppo-mlp`; not in the paper)", {}),
    ("ppo-gru", "PPO with a GRU on the observation (`ppo-gru`; not in the paper)", {}),
    ("oracle", "Oracle, BFS shortest path (not in the paper)", {}),
)  # fmt: skip
BASELINE_ROWS = ("ppo-mlp", "ppo-gru", "ppo-gru-rnd")
# Not in the paper (config.RND_VARIANTS; docs/design.md §6): the rows of Tables 3 and 4 after the PPO
# baselines' for the variants that ran (or failed) only (``ran_rows``).
RND_ROWS: tuple[tuple[str, str, dict], ...] = (
    ("ppo-gru-rnd", "PPO with a GRU and RND exploration (`ppo-gru-rnd`; not in the paper)", {}),
)

TABLE4_ROWS: tuple[tuple[str, str, dict], ...] = (
    ("shwm-nm", "Full SHWM-NM", {"avg_reward": (4.61, 1.45), "success_rate": 0.46, "u_total": 0.121}),
    ("no-map", "w/o Neural Map", {"avg_reward": (2.85, 1.21), "success_rate": 0.28, "u_total": 0.123}),
    ("no-uncertainty-propagation", "w/o Uncertainty Propagation",
     {"avg_reward": (3.12, 1.32), "success_rate": 0.31, "u_total": 0.125}),
    ("no-ensemble", "w/o Ensemble", {"avg_reward": (2.10, 1.02), "success_rate": 0.21, "u_total": 0.128}),
    ("no-bonus", "w/o Uncertainty Bonus",
     {"avg_reward": (3.45, 1.28), "success_rate": 0.34, "u_total": 0.122}),
    ("deterministic-latent", "Deterministic Latent",
     {"avg_reward": (1.55, 0.82), "success_rate": 0.15, "u_total": 0.130}),
    ("ppo-mlp", "PPO, memoryless MLP (`ppo-mlp`; not in the paper)", {}),
    ("ppo-gru", "PPO with a GRU (`ppo-gru`; not in the paper)", {}),
)  # fmt: skip
# Not in the paper (config.REPAIRED_VARIANTS; docs/design-choices.md, "The repaired agent"): Table 4's
# rows after TABLE4_ROWS for the variants that ran (or failed) only (``table4_rows``).
REPAIRED_ROWS: tuple[tuple[str, str, dict], ...] = (
    ("shwm-obs", "Repaired agent: obs embedding + potential bonus (`shwm-obs`; not in the paper)", {}),
    ("shwm-obs-no-bonus", "Repaired agent w/o bonus (`shwm-obs-no-bonus`; not in the paper)", {}),
    ("shwm-obs-no-map", "Repaired agent w/o Neural Map (`shwm-obs-no-map`; not in the paper)", {}),
    ("shwm-obs-gain", "Repaired agent, episodic map-gain bonus (`shwm-obs-gain`; not in the paper)", {}),
    ("shwm-obs-disagree", "Repaired agent, online disagreement (`shwm-obs-disagree`; not in the paper)", {}),
)  # fmt: skip

# (metric key or None, label, paper value as the paper prints it, definition)
TABLE5_ROWS: tuple[tuple[str | None, str, Any, str], ...] = (
    ("ece", "Expected calibration error (ECE)", "2.649",
     "10 equal-count bins of the per-dimension ensemble variance (sorted), "
     "sum_b n_b/n |mean var_b - mean sq. err_b| of the ensemble mean, test split"),
    ("ece_scaled", "ECE after variance scaling", None,
     "the same after multiplying every variance by one scale s fitted on the validation split"),
    ("variance_scale", "Fitted variance scale s", None,
     "s = mean(err / var) on the validation split (the Gaussian-NLL minimiser)"),
    ("nll", "Gaussian NLL per dimension", None,
     "mean 0.5 (log 2 pi var + err / var), var floored at 1e-6, test split"),
    ("nll_scaled", "Gaussian NLL after variance scaling", None, "the same with s var"),
    ("unc_err_pearson", "Uncertainty-error correlation, Pearson", "0.0126",
     "per transition: U_dyn (sum of per-dimension variances) vs ||zbar - z*||^2, test split "
     "(the paper does not say which correlation it reports)"),
    ("unc_err_spearman", "Uncertainty-error correlation, Spearman", None, "the same, rank correlation"),
    ("u_total", "Mean total uncertainty U_total", ("0.1255", "0.0171"),
     "mean over the greedy evaluation episodes' steps (the paper's ± is of unknown origin; ours is "
     "across seeds)"),
    ("u_enc", "Mean aleatoric uncertainty U_enc", "0.2411", "mean sigma^2 of the encoder, evaluation steps"),
    ("u_dyn", "Mean epistemic uncertainty U_dyn", "0.0017",
     "ensemble disagreement (Eq. 14), evaluation steps"),
    ("u_map", "Mean map uncertainty U_map", "0.3523",
     "attention-weighted map uncertainty (Eq. 22), evaluation steps"),
    (None, "Accuracy proxy", "0.8910", "not reproduced: the paper does not define it"),
)  # fmt: skip

CALIBRATION_KEYS = (
    "ece",
    "ece_scaled",
    "nll",
    "nll_scaled",
    "unc_err_pearson",
    "unc_err_spearman",
    "variance_scale",
)

# Fig. 3's second axis, drawn when the figures' variant has an ε schedule (not a PPO baseline)
EPS_CLAUSE = ", and the exploration rate ε of `{agent}` (Eq. 25)"
# (file name, paper figure, caption; "{agent}" is the variant the figure draws, ``figure_variant``)
FIGURES: tuple[tuple[str, str, str], ...] = (
    ("fig2_uncertainty.png", "Fig. 2",
     "Uncertainty components of `{agent}` over world-model pre-training epochs (validation split; top) and "
     "PPO updates (training rollouts; bottom): mean over seeds with a 95% Student-t band."),
    ("fig3_learning_curves.png", "Fig. 3",
     "Training episode return per PPO update for every trained variant (mean over seeds, 95% t-band)"
     + EPS_CLAUSE + "."),
    ("fig3_success.png", "Fig. 3 (success)",
     "The same learning curves for the training success rate: the fraction of the episodes that end "
     "in an update's rollout segment that reach the goal; episodes span segments (the runner state "
     "carries over), so each is counted once, where it ends (`ppo.episode_stats`). Runs made before "
     "the carried runner state started every segment with fresh episodes."),
    ("fig10_success_vs_env_steps.png", "Sample efficiency (not in the paper)",
     "Training success rate against env steps per seed for `shwm-nm`, `no-map` and the PPO baselines "
     "`ppo-gru` and `ppo-mlp` (those trained): mean over seeds, 95% t-band; the world-model rows start "
     "after phase 1's random episodes (counted at their step limit)."),
    ("fig9_u_total_histogram.png", "U_total histogram (not in the paper)",
     "U_total of `{agent}` before its clip over the PPO steps that are not an episode's first, over the "
     "last 10 updates (mean of seeds, std as error bars); the hatched bar is the clipped fraction."),
    ("fig4_uncertainty_heatmap.png", "Fig. 4",
     "Map uncertainty U_map after one greedy episode of seed 0's trained `{agent}` agent, cropped to the "
     "grid "
     "(walls hatched, start ●, goal ★, path)."),
    ("fig5_trajectory_uncertainty.png", "Fig. 5", "The same episode's trajectory and U_total (with its "
     "components) along it."),
    ("fig6_map_features.png", "Fig. 6",
     "The neural map after the episode: feature norms ||M_ij|| and U_map."),
    ("fig7_reconstructions.png", "Fig. 7", "Observations of the episode (top) and the world model's "
     "reconstructions from the latent mean (bottom)."),
    ("fig8_reliability.png", "Fig. 8 (new)", "Reliability diagram of the ensemble's regression uncertainty "
     "(seed 0, test split): per equal-count bin, mean predicted variance vs mean squared error of the "
     "ensemble mean."),
    ("fig8_reliability_scaled.png", "Fig. 8 (scaled)",
     "The same after the validation-fitted variance scale."),
)  # fmt: skip


# ----------------------------------------------------------------------------- loading
def _read_json(path: Path) -> dict:
    return json.loads(Path(path).read_text())


def clip_fractions(history_csv) -> dict[int, float]:
    """Per seed, the mean over its PPO updates (history.csv rows of ``phase`` "policy") of
    ``u_total_clip_frac``: the fraction of an update's PPO steps, after an episode's first, whose
    Eq. 15 sum exceeded 1 and was clipped."""
    out: dict[int, list[float]] = {}
    with open(history_csv, newline="") as fh:
        for row in csv.DictReader(fh):
            v = row.get("u_total_clip_frac")
            if row.get("phase") == "policy" and v not in (None, ""):
                out.setdefault(int(row["seed"]), []).append(float(v))
    return {seed: float(np.mean(v)) for seed, v in out.items()}


def load_run(run_dir) -> dict:
    """``{"dir", "experiment", "metrics": {row: metrics.json}, "references": {name: {...}},
    "clip": {row: {seed: U_total clip fraction}}}`` (``clip``: rows with a history.csv); a row is
    named by its ``runs/`` directory (``analysis.rows``)."""
    run_dir = Path(run_dir)
    exp_path = run_dir / "experiment.json"
    experiment = _read_json(exp_path) if exp_path.exists() else {}
    metrics, clip = {}, {}
    runs = run_dir / "runs"
    if runs.is_dir():
        for d in sorted(runs.iterdir()):
            if (d / "metrics.json").exists():
                m = _read_json(d / "metrics.json")
                metrics[d.name] = m
                if (d / "history.csv").exists():
                    clip[d.name] = clip_fractions(d / "history.csv")
    refs_path = runs / "references.json"
    if refs_path.exists():
        references = _read_json(refs_path)
    else:
        references = next((m["references"] for m in metrics.values() if m.get("references")), {})
    return {
        "dir": run_dir,
        "experiment": experiment,
        "metrics": metrics,
        "references": references,
        "clip": clip,
    }


def clip_values(run: dict, row: str) -> np.ndarray | None:
    """The row's per-seed U_total clip fractions, in its metrics' seed order; None if absent."""
    by_seed, per_seed = run.get("clip", {}).get(row), _per_seed(run, row)
    if not by_seed or not per_seed or row in REFERENCES:
        return None
    vals = [by_seed.get(p["seed"]) for p in per_seed]
    return None if any(v is None for v in vals) else np.asarray(vals, float)


def _per_seed(run: dict, row: str) -> list[dict] | None:
    if row in REFERENCES:
        ref = run["references"].get(row)
        return None if ref is None else ref["per_seed"]
    m = run["metrics"].get(row)
    return None if m is None else m["per_seed"]


def values(run: dict, row: str, key: str, block: str = "eval") -> np.ndarray | None:
    """Per-seed values of ``key`` for a row (a trained variant or a reference policy); None if absent.

    ``block``: ``"eval"`` (greedy, docs/design.md §5) or ``"eval_sampled"`` (actions drawn from pi; absent
    in runs written before it existed and for the reference policies).
    """
    per_seed = _per_seed(run, row)
    if not per_seed:
        return None
    vals = [(p.get(block) or {}).get(key) for p in per_seed]
    vals = [v for v in vals if v is not None and not (isinstance(v, float) and math.isnan(v))]
    return np.asarray(vals, float) if vals else None


def _summary(run, row, key, block: str = "eval"):
    v = values(run, row, key, block)
    return None if v is None else stats.summarize(v)


# ----------------------------------------------------------------------------- formatting
def _scaled(s: dict, k: float) -> dict:
    return {
        **s,
        "mean": s["mean"] * k,
        "std": s["std"] * k,
        "iqm": s["iqm"] * k,
        "ci95": [s["ci95"][0] * k, s["ci95"][1] * k],
    }


def _fmt(s: dict | None, scale: float = 1.0, digits: int = 3) -> str:
    return "–" if s is None else stats.format_mean_ci(_scaled(s, scale), digits=digits)


def _num(v, digits: int = 3, scale: float = 1.0) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    return f"{float(v) * scale:.{digits}f}"


METRIC_DIGITS = {
    "avg_reward": 2,
    "success_rate": 1,
    "trajectory_length": 1,
    "latent_mse": 4,
    "recon_mse": 4,
    "u_total": 4,
}
PAPER_DIGITS = {"avg_reward": 2, "trajectory_length": 1, "latent_mse": 3, "recon_mse": 3, "u_total": 3}


def _paper(v, metric: str = "") -> str:
    """The paper's value as the paper prints it (success in %, its number of decimals)."""
    if v is None:
        return "–"
    if isinstance(v, str):
        return v
    if isinstance(v, tuple):
        return " ± ".join(x if isinstance(x, str) else f"{x:.2f}" for x in v)
    if metric == "success_rate":
        return f"{100 * v:.0f}%"
    if metric in PAPER_DIGITS:
        return f"{v:.{PAPER_DIGITS[metric]}f}"
    return f"{v:g}"


def _p(v) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    return f"{v:.3f}" if v >= 0.001 else f"{v:.1e}"


def _float(v):
    return None if v is None else float(v)


def _paper_mean(v):
    return _float(v[0] if isinstance(v, tuple) else v)


def _paper_std(v):
    return _float(v[1]) if isinstance(v, tuple) else None


def _tests(run, row, key) -> tuple[float | None, float | None]:
    """(Welch, permutation) p-values of ``row`` vs ``shwm-nm`` on ``key``; None for shwm-nm itself."""
    if row == BASELINE:
        return None, None
    a, b = values(run, row, key), values(run, BASELINE, key)
    if a is None or b is None:
        return None, None
    return stats.welch_t_test(a, b), stats.permutation_test(a, b)


TESTED_METRICS = ("success_rate", "avg_reward")


def holm_family(run, rows: Sequence[str], key: str) -> dict[str, tuple[float, float]]:
    """Holm-adjusted (Welch, permutation) p-values of the trained rows among ``rows`` (the ablations
    and the PPO baselines) against ``shwm-nm`` on ``key``: one family per table, metric and test
    (``stats.holm``).  ``shwm-nm`` and the reference policies (``random``, ``oracle``) are not in the
    family."""
    family = [r for r in rows if r != BASELINE and r not in REFERENCES]
    tests = {r: _tests(run, r, key) for r in family}
    family = [r for r in family if tests[r][0] is not None]
    if not family:
        return {}
    hw = stats.holm([np.nan if tests[r][0] is None else tests[r][0] for r in family])
    hp = stats.holm([np.nan if tests[r][1] is None else tests[r][1] for r in family])
    return {r: (float(a), float(b)) for r, a, b in zip(family, hw, hp, strict=True)}


def _status(run, row) -> str | None:
    failed = run["experiment"].get("failed", {})
    if row in failed:
        return f"failed: {failed[row]}"
    if _per_seed(run, row) is None:
        return "not run"
    return None


def _csv_metric_cells(prefix: str, s: dict | None, paper=None) -> dict:
    out = {
        f"{prefix}_mean": None,
        f"{prefix}_std": None,
        f"{prefix}_ci_lo": None,
        f"{prefix}_ci_hi": None,
        f"{prefix}_iqm": None,
    }
    if s is not None:
        out.update(
            {
                f"{prefix}_mean": s["mean"],
                f"{prefix}_std": s["std"],
                f"{prefix}_ci_lo": s["ci95"][0],
                f"{prefix}_ci_hi": s["ci95"][1],
                f"{prefix}_iqm": s["iqm"],
            }
        )
    out[f"{prefix}_paper"] = _paper_mean(paper)
    if isinstance(paper, tuple):
        out[f"{prefix}_paper_std"] = _paper_std(paper)
    return out


def _n_seeds(run, row) -> int:
    ps = _per_seed(run, row)
    return 0 if not ps else len(ps)


# ----------------------------------------------------------------------------- Table 3
SAMPLED = "eval_sampled"
SAMPLED_COL = "sampled_success_rate"  # the markdown/csv column of the sampled evaluation's success
SAMPLED_MISSING = (
    "“–” there: a run written before the sampled evaluation existed, or a reference policy (random "
    "and oracle have one action rule each; their numbers are in the other columns)."
)
STEPS_COL, WALL_COL = "env_steps_per_seed", "wall_s_per_seed"
CLIP_COL = "u_total_clip_frac"  # per seed: the mean over its PPO updates (history.csv)
CLIP_HEADER = "U_total clipped %"
T3_METRICS = ("avg_reward", "success_rate", "trajectory_length", "latent_mse", "recon_mse")
T4_METRICS = ("avg_reward", "success_rate", "u_total")


def budget_per_seed(run: dict, row: str) -> tuple[int | None, float | None]:
    """(env steps, wall seconds) per seed of a trained row, from its metrics.json: the PPO env steps
    plus, for a world-model row, phase 1's random episodes counted at their step limit (an upper
    bound); the row's whole wall time (compile included, its seeds vmapped together) over its seeds.
    (None, None) for a reference policy or a row not run."""
    m = run["metrics"].get(row)
    if row in REFERENCES or m is None or not m.get("per_seed"):
        return None, None
    n, timing, cfg = len(m["per_seed"]), m.get("timing") or {}, m.get("config") or {}
    steps = timing.get("env_steps")
    if steps is not None:
        steps = int(steps) // n
        if variant_of(row) not in BASELINE_ROWS and cfg.get("env_id") in envs.PRESETS:
            steps += int(cfg.get("collect_episodes", 0)) * int(envs.PRESETS[cfg["env_id"]].max_steps)
    wall = timing.get("total_s")
    return steps, None if wall is None else float(wall) / n


def _nav_table(run: dict, spec, metrics: Sequence[str], title_rows: Sequence[tuple[str, str]]):
    """Common part of Tables 3 and 4: (markdown rows, csv rows, csv columns)."""
    md_rows, csv_rows = [], []
    for key, label, paper in spec:
        status = _status(run, key)
        row_md = {"Method": label, "seeds": str(_n_seeds(run, key))}
        row_csv = {"row": key, "label": label, "n_seeds": _n_seeds(run, key), "status": status or "ok"}
        for m in metrics:
            s = _summary(run, key, m)
            pct = m == "success_rate"
            digits = METRIC_DIGITS[m]
            if status is not None:
                row_md[m] = status
            elif s is None:
                row_md[m] = "–"
            else:
                iqm = _num(s["iqm"], digits, 100.0 if pct else 1.0)
                row_md[m] = f"{_fmt(s, 100.0 if pct else 1.0, digits)}; IQM {iqm}"
            row_md[m + "_paper"] = _paper(paper.get(m), m)
            row_csv.update(_csv_metric_cells(m, s, paper.get(m)))
            if m == "success_rate":  # the sampled evaluation's success beside the greedy one
                ss = _summary(run, key, m, SAMPLED)
                if status is not None:
                    row_md[SAMPLED_COL] = status
                elif ss is None:
                    row_md[SAMPLED_COL] = "–"
                else:
                    row_md[SAMPLED_COL] = f"{_fmt(ss, 100.0, digits)}; IQM {_num(ss['iqm'], digits, 100.0)}"
                cells = _csv_metric_cells(SAMPLED_COL, ss)
                row_csv.update({c: v for c, v in cells.items() if c != f"{SAMPLED_COL}_paper"})
        steps, wall = budget_per_seed(run, key)
        row_md[STEPS_COL] = "–" if steps is None else f"{steps / 1e6:.2f} M"
        row_md[WALL_COL] = "–" if wall is None else f"{wall:,.0f}"
        row_csv[STEPS_COL], row_csv[WALL_COL] = steps, wall
        clip = clip_values(run, key)
        cs = None if clip is None else stats.summarize(clip)
        row_md[CLIP_COL] = status if status is not None else ("–" if cs is None else _fmt(cs, 100.0, 1))
        row_csv.update({c: v for c, v in _csv_metric_cells(CLIP_COL, cs).items() if c != f"{CLIP_COL}_paper"})
        for m in TESTED_METRICS:
            pw, pp = _tests(run, key, m)
            row_csv[f"p_welch_{m}"] = pw
            row_csv[f"p_perm_{m}"] = pp
        md_rows.append(row_md)
        csv_rows.append(row_csv)
    keys = [key for key, _, _ in spec]
    for m in TESTED_METRICS:
        adj = holm_family(run, keys, m)
        for key, row_md, row_csv in zip(keys, md_rows, csv_rows, strict=True):
            pw, pp = row_csv[f"p_welch_{m}"], row_csv[f"p_perm_{m}"]
            hw, hp = adj.get(key, (None, None))
            row_csv[f"p_welch_holm_{m}"], row_csv[f"p_perm_holm_{m}"] = hw, hp
            if key == BASELINE or pw is None:
                row_md[f"p_{m}"] = "–"
            elif hw is None:
                row_md[f"p_{m}"] = f"{_p(pw)} / {_p(pp)}"
            else:
                row_md[f"p_{m}"] = f"{_p(pw)} / {_p(pp)} (Holm {_p(hw)} / {_p(hp)})"
    md_cols, headers = ["Method", "seeds"], ["Method", "seeds"]
    for m, name in title_rows:
        md_cols += [m, m + "_paper"]
        headers += [name, f"{name}: paper"]
        if m == "success_rate":
            md_cols.append(SAMPLED_COL)
            headers.append("Sampled success %")
    md_cols += [STEPS_COL, WALL_COL, CLIP_COL]
    headers += ["Env steps / seed", "Wall s / seed", CLIP_HEADER]
    md_cols += ["p_success_rate", "p_avg_reward"]
    headers += ["p success vs SHWM-NM (Welch / perm.)", "p reward vs SHWM-NM (Welch / perm.)"]
    renamed = [{h: r.get(c) for c, h in zip(md_cols, headers, strict=True)} for r in md_rows]
    csv_cols: list[str] = []  # union of the rows' keys, in first-seen order
    for r in csv_rows:
        for c in r:
            if c not in csv_cols:
                csv_cols.append(c)
    return stats.markdown_table(renamed, headers), csv_rows, csv_cols


def _legend_nav() -> str:
    return (
        "Cells: mean ± std [95% bootstrap CI]; IQM, across seeds (one value per seed: the mean over its "
        "evaluation episodes; IQM = interquartile mean); success in %; paper = the value "
        "the paper reports; p = two-sided Welch t-test / permutation test of the per-seed values against "
        "`shwm-nm`, uncorrected, then in brackets Holm-corrected across the table's trained rows "
        "(ablations and PPO baselines; one family per metric and test; the reference policies are not "
        "in it). **Env steps / seed**: PPO's env steps plus, for the world-model rows, phase 1's random "
        "episodes at their step limit (an upper bound); **Wall s / seed**: the row's wall time (compile "
        "included; its seeds vmapped together on the run's devices) over its seeds; a row that reused "
        "another row's or a stored pre-training does not include phases 1-2, and rows run while other "
        "jobs shared the machine are slower (the report's timing section has each row's load average). "
        "Every column is the **greedy** evaluation (argmax of π, no ε; "
        "metrics.json `eval`) except **Sampled success %**: the same agent on as many fresh episodes "
        "with actions drawn from π (no ε; `eval_sampled`), and **U_total clipped %**: per seed, the mean "
        "over its PPO updates of the fraction of PPO steps (after an episode's first) whose Eq. 15 sum "
        "exceeded 1 and was clipped (history.csv `u_total_clip_frac`; “–” for the reference policies "
        "and for runs without a history.csv). " + SAMPLED_MISSING
    )


def with_own_overrides(run: dict, spec) -> tuple[tuple[str, str, dict], ...]:
    """``spec`` with, after each variant's row, the rows of that variant run with overrides of their
    own (``analysis.rows``; trained or failed), labelled with them and without the paper's values."""
    failed = run["experiment"].get("failed") or {}
    extra = sorted(r for r in set(run["metrics"]) | set(failed) if r != variant_of(r))
    out = []
    for key, label, paper in spec:
        out.append((key, label, paper))
        out += [(r, f"{label}, with {overrides_text(r)}", {}) for r in extra if variant_of(r) == key]
    return tuple(out)


def ran_rows(run: dict, rows) -> tuple[tuple[str, str, dict], ...]:
    """The rows of ``rows`` whose variant ran (or failed) in ``run``."""
    failed = run["experiment"].get("failed") or {}
    ran = {variant_of(r) for r in set(run["metrics"]) | set(failed)}
    return tuple(r for r in rows if r[0] in ran)


def table3_rows(run: dict) -> tuple[tuple[str, str, dict], ...]:
    """``TABLE3_ROWS`` with the ``RND_ROWS`` that ran before the oracle's row."""
    return TABLE3_ROWS[:-1] + ran_rows(run, RND_ROWS) + TABLE3_ROWS[-1:]


def table3(run: dict) -> tuple[str, list[dict], list[str]]:
    """Table 3 (+ oracle, + rows with overrides of their own): markdown, csv rows, csv columns."""
    md, rows, cols = _nav_table(
        run,
        with_own_overrides(run, table3_rows(run)),
        T3_METRICS,
        [
            ("avg_reward", "Avg reward"),
            ("success_rate", "Success %"),
            ("trajectory_length", "Trajectory length"),
            ("latent_mse", "Latent MSE"),
            ("recon_mse", "Recon MSE"),
        ],
    )
    return md, rows, cols


def table4_rows(run: dict) -> tuple[tuple[str, str, dict], ...]:
    """``TABLE4_ROWS``, then the ``RND_ROWS`` and ``REPAIRED_ROWS`` of the variants that ran (or failed)
    in ``run``, each followed by its rows with overrides of their own (``with_own_overrides``)."""
    return with_own_overrides(run, TABLE4_ROWS + ran_rows(run, RND_ROWS + REPAIRED_ROWS))


def table4(run: dict) -> tuple[str, list[dict], list[str]]:
    """Table 4 (ablations, and the repaired agent's rows that ran): markdown, csv rows, csv columns."""
    return _nav_table(
        run,
        table4_rows(run),
        T4_METRICS,
        [("avg_reward", "Avg reward"), ("success_rate", "Success %"), ("u_total", "Final U_total")],
    )


# ----------------------------------------------------------------------------- Table 5
def table5(run: dict, variant: str = BASELINE) -> tuple[str, list[dict], list[str]]:
    """Table 5 (calibration and mean uncertainties of ``variant``): markdown, csv rows, csv columns."""
    md_rows, csv_rows = [], []
    status = _status(run, variant)
    for key, label, paper, definition in TABLE5_ROWS:
        s = None if key is None else _summary(run, variant, key)
        digits = 4
        if key is None:
            cell = "not computed"
        elif status is not None:
            cell = status
        else:
            cell = _fmt(s, 1.0, digits)
        md_rows.append(
            {
                "Metric": label,
                "measured": cell,
                "IQM": "–" if s is None else _num(s["iqm"], digits),
                "paper": _paper(paper),
                "definition": definition,
            }
        )
        row = {"metric": label, "key": key or "", "definition": definition}
        row.update({k.replace("value_", ""): v for k, v in _csv_metric_cells("value", s, paper).items()})
        csv_rows.append(row)
    cols = ["metric", "key", "mean", "std", "ci_lo", "ci_hi", "iqm", "paper", "paper_std", "definition"]
    md = stats.markdown_table(md_rows, ["Metric", "measured", "IQM", "paper", "definition"])
    return md, csv_rows, cols


def table5_variants(run: dict) -> tuple[str, list[dict], list[str]]:
    """Calibration of every trained variant's world model (mean ± std [CI] across seeds); the PPO
    baselines (``BASELINE_ROWS``) have no world model and no row."""
    md_rows, csv_rows = [], []
    names = {k: lbl for k, lbl, _ in TABLE4_ROWS + REPAIRED_ROWS}
    order = [k for k, _, _ in with_own_overrides(run, TABLE4_ROWS + REPAIRED_ROWS)] + sorted(run["metrics"])
    for variant in dict.fromkeys(
        v for v in order if v in run["metrics"] and variant_of(v) not in BASELINE_ROWS
    ):
        label = names.get(variant_of(variant), variant_of(variant))
        if f"`{variant_of(variant)}`" not in label:
            label = f"{label} (`{variant_of(variant)}`)"
        if variant != variant_of(variant):
            label += f", with {overrides_text(variant)}"
        md = {"Variant": label}
        row = {"variant": variant}
        for k in CALIBRATION_KEYS:
            s = _summary(run, variant, k)
            md[k] = _fmt(s, 1.0, 4)
            for c, v in _csv_metric_cells(k, s).items():
                if c != f"{k}_paper":
                    row[c] = v
        md_rows.append(md)
        csv_rows.append(row)
    cols = ["variant"] + [
        f"{k}_{c}" for k in CALIBRATION_KEYS for c in ("mean", "std", "ci_lo", "ci_hi", "iqm")
    ]
    md = stats.markdown_table(md_rows, ["Variant", *CALIBRATION_KEYS])
    return md, csv_rows, cols


# ----------------------------------------------------------------------------- writing
def _tables_of(run: dict) -> list[int]:
    t = run["experiment"].get("tables")
    return [int(x) for x in t] if t else [3, 4, 5]


def _table_text(n: int, run: dict) -> tuple[str, list[dict], list[str]]:
    return {3: table3, 4: table4, 5: table5}[n](run)


TABLE_TITLES = {
    3: "Table 3. Performance comparison",
    4: "Table 4. Ablation study: component contributions",
    5: "Table 5. Uncertainty calibration of SHWM-NM's world model",
}


def _context(run: dict) -> str:
    e = run["experiment"]
    env = e.get("env", "?")
    preset = e.get("preset", "?")
    seeds = e.get("seeds") or []
    ep = e.get("eval_episodes", "?")
    text = f"{env}, preset `{preset}`, {len(seeds)} seeds, {ep} greedy evaluation episodes per seed"
    if _has_sampled(run):
        text += " (and as many with actions sampled from π)"
    if str(env).startswith("MiniGrid-") and e.get("observation"):  # what its agents saw
        shape = "×".join(str(x) for x in e.get("obs_shape") or [])
        view = {"egocentric": "MiniGrid's egocentric view", "grid": "the grid frame"}.get(
            e["observation"], "xminigrid's transparent egocentric view"
        )
        text = f"{text}; observation `{e['observation']}` ({view}, {shape})"
    return text


def _has_sampled(run: dict) -> bool:
    """Whether any trained variant's metrics.json has the sampled evaluation (newer runs)."""
    return any(SAMPLED in p for m in run["metrics"].values() for p in m.get("per_seed") or [])


def write_tables(run_dir, tables: Sequence[int] | None = None) -> dict[int, str]:
    """Write ``table<N>.md``/``.csv`` (and ``table5_variants.csv``, ``headline.md``); returns the markdown."""
    run = load_run(run_dir)
    out_dir = Path(run_dir)
    texts = {}
    for n in tables or _tables_of(run):
        md, rows, cols = _table_text(n, run)
        if n == 5:
            _, vrows, vcols = table5_variants(run)
            stats.write_csv(out_dir / "table5_variants.csv", vrows, vcols)
        body = _table_section(n, run) + "\n"
        _atomic_write(out_dir / f"table{n}.md", body)
        stats.write_csv(out_dir / f"table{n}.csv", rows, cols)
        texts[n] = body
    _atomic_write(out_dir / "headline.md", headline(run) + "\n")
    return texts


def _table_section(n: int, run: dict) -> str:
    """``## Table N`` with its context line, the table and its legend (the text of ``tableN.md``)."""
    md, _, _ = _table_text(n, run)
    extra = "\n\n" + _legend_nav() if n in (3, 4) else ""
    if n == 5:
        vmd, _, _ = table5_variants(run)
        extra = (
            "\n\nMeasured: mean ± std [95% bootstrap CI] across seeds of `shwm-nm`; U components are means "
            "over the greedy evaluation episodes' steps, calibration on the world model's test split. The "
            "paper names temperature scaling as future work; the scaled rows are that, for a regression "
            "variance.\n\nCalibration of every trained variant's world model (same definitions):\n\n"
            + vmd
            + "\n\nPhases 1–2 (data and world model) do not depend on the map, bonus or propagation "
            "switches, so with the same seeds those variants share `shwm-nm`'s world model and its "
            "calibration."
        )
        if "no-ensemble" in run["metrics"]:
            extra += (
                " `no-ensemble` has M = 1, so its predicted variance is 0: its ECE is the mean squared "
                "error, its NLL that of the 1e-6 variance floor, and its correlations are undefined."
            )
    return f"## {TABLE_TITLES[n]}\n\n{_context(run)}\n\n{md}{extra}"


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and ``os.replace`` (never half a file)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def _atomic_write(path: Path, text: str) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, text)


def headline(run: dict) -> str:
    """The short table of a directory (headline.md): success, return and length of the Table 3 rows."""
    rows = []
    for key, label, paper in table3_rows(run):
        status = _status(run, key)
        if status == "not run":
            continue
        s_succ, s_rew, s_len = (
            _summary(run, key, k) for k in ("success_rate", "avg_reward", "trajectory_length")
        )
        s_samp = _summary(run, key, "success_rate", SAMPLED)
        rows.append(
            {
                "Method": label,
                "Success %": status or _fmt(s_succ, 100.0, 1),
                "Sampled success %": status or _fmt(s_samp, 100.0, 1),
                "paper success": _paper(paper.get("success_rate"), "success_rate"),
                "Avg reward": status or _fmt(s_rew, 1.0, 2),
                "paper reward": _paper(paper.get("avg_reward"), "avg_reward"),
                "Trajectory length": status or _fmt(s_len, 1.0, 1),
            }
        )
    cols = [
        "Method",
        "Success %",
        "Sampled success %",
        "paper success",
        "Avg reward",
        "paper reward",
        "Trajectory length",
    ]
    return (
        f"{_context(run)}; mean ± std [95% bootstrap CI] across seeds. Greedy evaluation (argmax of π, "
        "no ε) except Sampled success % (actions drawn from π, no ε; “–”: not recorded, or a reference "
        "policy)\n\n" + stats.markdown_table(rows, cols)
    )


# ----------------------------------------------------------------------------- findings
def _mean(run, row, key, block: str = "eval"):
    v = values(run, row, key, block)
    return None if v is None else float(np.mean(v))


def findings(run: dict) -> list[str]:
    """Plain statements computed from the measured numbers (no judgement baked in beforehand)."""
    out = []
    env = run["experiment"].get("env", "")
    r = _mean(run, "random", "success_rate")
    if r is not None:
        r_ret = _mean(run, "random", "avg_reward")
        txt = (
            "**The random policy is not the paper's.** A uniform random policy reaches "
            f"{100 * r:.1f}% success "
            f"(return {r_ret:.2f}) within the step limit on {env}; the paper's Table 3 reports 0% and "
            f"−0.50 ± 0.15 for it."
        )
        if env == "GridNav-Paper-8x8":
            txt += (
                " On the paper's 8×8 grid (6×6 free cells, 50 steps) a random walk reaches the goal in about "
                "half of the episodes, so the paper's random row cannot come from this environment as its "
                "text describes it. We report the measured value and do not adjust it."
            )
        out.append(txt)
    b = _mean(run, BASELINE, "success_rate")
    if b is not None and r is not None:
        pw, pp = _tests(run, "random", "success_rate")
        rel = "above" if b > r else "below" if b < r else "equal to"
        out.append(
            f"`shwm-nm` reaches {100 * b:.1f}% success, {rel} the random policy's {100 * r:.1f}% "
            f"(Welch p = {_p(pw)}, permutation p = {_p(pp)}); the paper reports 46%."
        )
    o = _mean(run, "oracle", "success_rate")
    if o is not None:
        o_len = _mean(run, "oracle", "trajectory_length")
        out.append(
            f"The oracle (BFS shortest path, privileged state) reaches {100 * o:.1f}% success in "
            f"{o_len:.1f} steps on average: the ceiling of this environment."
        )
    trained = [k for k, _, _ in TABLE4_ROWS if values(run, k, "success_rate") is not None]
    if len(trained) > 1:
        with_paper = [r for r in TABLE4_ROWS if "success_rate" in r[2]]  # the baselines are not in it
        paper_order = [
            k for k, _, _ in sorted(with_paper, key=lambda x: -x[2]["success_rate"]) if k in trained
        ]
        mean = {k: _mean(run, k, "success_rate") for k in trained}
        ours = sorted(trained, key=lambda k: -mean[k])
        text = f"`{ours[0]}` ({100 * mean[ours[0]]:.1f}%)"
        for a, b in zip(ours, ours[1:], strict=False):
            text += (
                " = " if math.isclose(mean[a], mean[b], abs_tol=1e-12) else " > "
            ) + f"`{b}` ({100 * mean[b]:.1f}%)"
        rank = {k: i for i, k in enumerate(paper_order)}
        reversed_pairs = [
            (a, b) for a in paper_order for b in paper_order if rank[a] < rank[b] and mean[a] < mean[b]
        ]
        ties = any(
            math.isclose(mean[a], mean[b], abs_tol=1e-12) for a in paper_order for b in paper_order if a < b
        )
        if len(paper_order) < 2:  # e.g. baselines only: the paper ranks none of them against another
            paper = " (the paper's Table 4 ranks fewer than two of them)."
        elif not reversed_pairs:
            paper = " (no pairwise ordering of the paper is reversed" + ("; some tie)." if ties else ").")
        else:
            paper = (
                f" (a different order: {len(reversed_pairs)} of the paper's pairwise orderings are reversed)."
            )
        if len(paper_order) >= 2:
            paper = "; paper: " + " > ".join(f"`{k}`" for k in paper_order) + paper
        out.append("Order of the trained variants by mean success rate — measured: " + text + paper)
        sig = []
        adj = holm_family(run, list(trained), "success_rate")
        for k in trained:
            if k not in adj:
                continue
            hw, hp = adj[k]
            if hw < 0.05 and hp < 0.05:
                d = _mean(run, BASELINE, "success_rate") - _mean(run, k, "success_rate")
                sig.append(f"`{k}` ({'+' if d > 0 else '−'}{100 * abs(d):.1f} points for `shwm-nm`)")
        n = len(run["experiment"].get("seeds") or []) or _n_seeds(run, BASELINE)
        if BASELINE not in trained:
            out.append(f"No `{BASELINE}` row here, so no variant is tested against it.")
        elif sig:
            out.append(
                "Differences in success rate against `shwm-nm` with both Holm-corrected p < 0.05 "
                f"({len(adj)} comparisons, {n} seeds): " + ", ".join(sig) + "."
            )
        else:
            out.append(
                f"No trained variant differs from `shwm-nm` in success rate with both Holm-corrected "
                f"p < 0.05 ({len(adj)} comparisons, {n} seeds)."
            )
        out += baseline_findings(run, adj)
    g, smp = _mean(run, BASELINE, "success_rate"), _mean(run, BASELINE, "success_rate", SAMPLED)
    if g is not None and smp is not None:
        g_to, s_to = _mean(run, BASELINE, "timeout_rate"), _mean(run, BASELINE, "timeout_rate", SAMPLED)
        txt = (
            f"**Greedy vs sampled.** `{BASELINE}` reaches {100 * g:.1f}% success greedily (argmax of π) "
            f"and {100 * smp:.1f}% with its actions drawn from π (no ε in either)"
        )
        if g_to is not None and s_to is not None:
            txt += f"; {100 * g_to:.1f}% and {100 * s_to:.1f}% of the episodes run to the step limit"
        out.append(txt + ".")
    ece = _mean(run, BASELINE, "ece")
    if ece is not None:
        txt = f"ECE of the ensemble's variance is {ece:.4g} (paper: 2.649, binning not stated)"
        ece_s = _mean(run, BASELINE, "ece_scaled")
        if ece_s is not None:
            txt += f"; after one validation-fitted variance scale it is {ece_s:.4g}"
        rho = _mean(run, BASELINE, "unc_err_spearman")
        pr = _mean(run, BASELINE, "unc_err_pearson")
        if pr is not None:
            txt += f". Uncertainty–error correlation: Pearson {pr:.3f}"
            if rho is not None:
                txt += f", Spearman {rho:.3f}"
            txt += " (paper: 0.0126)"
        out.append(txt + ".")
    return out


def baseline_findings(run: dict, adj: dict) -> list[str]:
    """Per PPO baseline: `shwm-nm` against it in greedy and sampled success at equal env steps, the
    Holm-corrected two-sided p (``adj``, Table 4's family) and the one-sided Welch p of "`shwm-nm` is
    not below it", and the wall time per seed of each."""
    out = []
    for k in BASELINE_ROWS:
        b, a = values(run, BASELINE, "success_rate"), values(run, k, "success_rate")
        if a is None or b is None:
            continue
        steps_b, wall_b = budget_per_seed(run, BASELINE)
        steps_k, wall_k = budget_per_seed(run, k)
        txt = (
            f"**`shwm-nm` against `{k}`** (not in the paper): greedy success {100 * b.mean():.1f}% vs "
            f"{100 * a.mean():.1f}%"
        )
        hw = adj.get(k, (None, None))[0]
        if hw is not None:
            one_sided = stats.welch_t_test(b, a, "less")
            txt += f" (Welch Holm p = {_p(hw)}; one-sided Welch p that `shwm-nm` is below it {_p(one_sided)})"
        sb, sa = values(run, BASELINE, "success_rate", SAMPLED), values(run, k, "success_rate", SAMPLED)
        if sb is not None and sa is not None:
            txt += (
                f"; sampled {100 * sb.mean():.1f}% vs {100 * sa.mean():.1f}% "
                f"(Welch p = {_p(stats.welch_t_test(sb, sa))}, uncorrected)"
            )
        if steps_b and steps_k and wall_b and wall_k:
            txt += (
                f"; {steps_b / 1e6:.2f} M vs {steps_k / 1e6:.2f} M env steps and {wall_b:,.0f} s vs "
                f"{wall_k:,.0f} s of wall time per seed"
            )
        out.append(txt + ".")
    return out


# ----------------------------------------------------------------------------- report
def _timing_section(run: dict) -> str:
    e = run["experiment"]
    t = e.get("timing") or {}
    per = t.get("variants") or {}
    lines = []
    total = t.get("total_s")
    if total is not None:
        lines.append(
            f"Total wall-clock of the command{'s (first run and appends)' if e.get('appended') else ''}: "
            f"**{total:.1f} s ({total / 60:.1f} min)** on {_device_text(e)}."
        )
    la0, la1 = t.get("loadavg_start"), t.get("loadavg_end")
    if la0 or la1:
        cores = (e.get("environment") or {}).get("cpu_count", "?")
        lines.append(
            f"1/5/15-minute load average at the start {_load(la0)} and at the end {_load(la1)} "
            f"({cores} CPU cores, possibly shared with other work: wall-clock grows with the load)."
        )
    sweep = sum(v.get("wall_s", 0.0) for v in per.values())
    if per:
        rows = []
        for v, d in per.items():
            rows.append(
                {
                    "variant": f"`{v}`",
                    **{
                        k: d.get(k)
                        for k in ("wall_s", "compile_s", "collect_s", "pretrain_s", "policy_s", "eval_s")
                    },
                }
            )
        lines.append("")
        lines.append(
            stats.markdown_table(
                rows,
                ["variant", "wall_s", "compile_s", "collect_s", "pretrain_s", "policy_s", "eval_s"],
                float_format="{:.1f}",
            )
        )
        lines.append("")
        lines.append(
            f"Variants run one after another (each is its own compiled program; the seeds are vmapped "
            f"inside it): {sweep:.1f} s ({sweep / 60:.1f} min) for the {len(per)} trained variants; "
            f"reference policies {t.get('references_s', 0.0):.1f} s; figures {t.get('figures_s', 0.0):.1f} s."
        )
    preset = e.get("preset")
    seeds = len(e.get("seeds") or [])
    tables = set(_tables_of(run))
    if preset == "paper" and seeds == 10 and {3, 4} <= tables and total is not None:
        goal = "Target (Tables 3 + 4 at the `paper` preset, 10 seeds per row, ≤ 30 min on this CPU): "
        planned = e.get("variants") or []
        if e.get("finished") and all(v in per or v in (e.get("failed") or {}) for v in planned):
            met = "met" if sweep <= 1800 else "not met"
            lines.append(f"\n{goal}measured {sweep / 60:.1f} min for the trained variants — **{met}**.")
        else:
            lines.append(
                f"\n{goal}not measured, the sweep did not finish; its {len(per)} finished variant(s) "
                f"took {sweep / 60:.1f} min ({sweep / max(len(per), 1) / 60:.1f} min each), against "
                f"{30 / max(len(planned), 1):.1f} min per variant that the target allows."
            )
    return "\n".join(lines) if lines else "No timing recorded."


def _load(la) -> str:
    return "?" if not la else "/".join(f"{x:.1f}" for x in la)


def _device_text(e: dict) -> str:
    env = e.get("environment") or {}
    devs = env.get("devices") or []
    cpu = env.get("cpu_count")
    return f"{env.get('backend', '?')} ({len(devs)} device(s){f', {cpu} CPU cores' if cpu else ''})"


def _config_section(run: dict) -> str:
    m = run["metrics"].get(BASELINE) or next(iter(run["metrics"].values()), None)
    if m is None:
        return "No configuration recorded."
    cfg = m["config"]
    keys = (
        "env_id",
        "preset",
        "collect_episodes",
        "wm_epochs",
        "wm_batch_size",
        "ensemble_size",
        "num_envs",
        "rollout_steps",
        "num_updates",
        "ppo_epochs",
        "num_minibatches",
        "policy_lr",
        "wm_lr",
        "eta",
        "map_write_uncertainty",
        "eval_episodes",
    )
    rows = [{"field": k, "value": str(cfg.get(k))} for k in keys if k in cfg]
    text = stats.markdown_table(rows, ["field", "value"])
    text += (
        "\n\nVariants differ from this only by their switch (`Config.for_variant`: `no-ensemble` M = 1, "
        "`no-bonus` η = 0, `no-uncertainty-propagation` γ = 0 and U_total unused but for the bonus, "
        "`no-map` c = 0 and U_map = 0, `deterministic-latent` s = μ and no KL).\n\n"
        "<details><summary>Full config of <code>"
        + m.get("variant", "")
        + "</code></summary>\n\n```json\n"
        + json.dumps(cfg, indent=1, sort_keys=True)
        + "\n```\n</details>"
    )
    return text


def _versions_section(run: dict) -> str:
    e = run["experiment"]
    rows = [{"package": k, "version": str(v)} for k, v in (e.get("versions") or {}).items()]
    env = e.get("environment") or {}
    for k in ("python", "platform", "backend"):
        if k in env:
            rows.append({"package": k, "version": str(env[k])})
    for k in ("code_version", "git_commit"):
        if e.get(k):
            rows.append({"package": k, "version": str(e[k])})
    return stats.markdown_table(rows, ["package", "version"]) if rows else "No versions recorded."


def figure_variant(variants: Sequence[str]) -> str:
    """The variant that the single-agent figures (Figs. 2, 4-9) draw: ``shwm-nm``, else the first
    with a world model (a PPO baseline has no map or uncertainty to draw), else the first."""
    if BASELINE in variants:
        return BASELINE
    return next((v for v in variants if variant_of(v) not in BASELINES), variants[0])


def _figures_section(run: dict) -> str:
    fig_dir = Path(run["dir"]) / "figures"
    traj = run["experiment"].get("trajectory") or {}
    listed = run["experiment"].get("variants") or [BASELINE]
    # the variants that have a run (an append stopped before its variant finished lists one without)
    agent = figure_variant([v for v in listed if v in run["metrics"]] or listed)
    parts = []
    if traj:
        parts.append(
            f"Figs. 4–7 show one greedy episode of seed {traj.get('seed', 0)}'s trained `{agent}` agent: "
            f"episode {traj.get('index', 0)} of {traj.get('candidates', '?')} played "
            f"(the first successful one, else the first; {traj.get('candidate_successes', '?')} of them "
            "succeeded), "
            f"{'a success' if traj.get('success') else 'a failure'} in {traj.get('length', '?')} steps "
            f"(shortest path {traj.get('optimal_length', '?')}), "
            f"return {traj.get('return', float('nan')):.2f}."
        )
    for name, fig, caption in FIGURES:
        if (fig_dir / name).exists():
            if variant_of(agent) in BASELINES:
                caption = caption.replace(EPS_CLAUSE, "")
            caption = caption.replace("{agent}", agent)
            parts.append(f"**{fig}.** {caption}\n\n![{fig}](figures/{name})")
        else:
            parts.append(f"**{fig}.** not generated (`figures/{name}` is missing).")
    return "\n\n".join(parts)


def build_report(run_dir) -> str:
    """The text of ``report.md`` (tables are recomputed from the JSON files)."""
    run = load_run(run_dir)
    e = run["experiment"]
    sections = [f"# SHWM-NM reproduction: {e.get('env', '?')}, preset `{e.get('preset', '?')}`"]
    sections.append(
        "Produced by\n\n```bash\n" + e.get("command", "python -m shwm_jax.experiments") + "\n```\n\n"
        f"{_context(run)} (seeds {_seed_text(e.get('seeds') or [])}); started {e.get('started', '?')}, "
        f"finished {e.get('finished') or 'never (see below)'}. Rebuild this report from the JSON files with "
        f"`shwm-report {run_dir}` (or `python -m shwm_jax report {run_dir}`)."
    )
    appended = e.get("appended") or []
    if appended:
        sections.append(
            "Extended with `--append` (same env, preset, seeds and configuration; the variants already "
            "present were kept):\n\n"
            + "\n".join(_append_line(a, appended[i + 1 :]) for i, a in enumerate(appended))
        )
    failed = e.get("failed") or {}
    if failed:
        sections.append("**Failed variants:** " + "; ".join(f"`{k}`: {v}" for k, v in failed.items()))
    if e.get("note"):
        sections.append(f"**Note.** {e['note']}")
    if e and not e.get("finished"):
        planned = e.get("variants") or []
        done = [v for v in planned if v in run["metrics"]]
        sections.append(
            f"**Partial sweep.** The command did not finish: {len(done)} of {len(planned)} trained variants "
            f'have results ({", ".join(f"`{v}`" for v in done) or "none"}); the other rows read "not run".'
        )
    f = findings(run)
    if f:
        sections.append("## Findings\n\n" + "\n".join(f"* {x}" for x in f))
    sections.append("## Headline\n\n" + headline(run))
    for n in _tables_of(run):
        sections.append(_table_section(n, run))
    sections.append(
        "## Statistics\n\n"
        "One value per seed (the mean over its greedy evaluation episodes, or over its sampled ones for the "
        "sampled success; world-model metrics on the test split). Across seeds: mean ± sample std "
        "(ddof = 1); 95% percentile bootstrap CI of the mean "
        "(`scipy.stats.bootstrap`, 10,000 resamples, seeded); IQM = `scipy.stats.trim_mean(x, 0.25)`. "
        "Against `shwm-nm`: two-sided Welch t-test (`scipy.stats.ttest_ind(equal_var=False)`) and two-sided "
        "permutation test of the difference of means (`scipy.stats.permutation_test`, exact when there are "
        "at most 10,000 relabellings); each uncorrected, and Holm-corrected (`stats.holm`) across the "
        "trained ablations of a table, one family per metric and test. The reference policies are "
        "evaluated with the same seeds and episode counts as the agents (`evaluate.evaluate_reference`). "
        "The paper ran no significance tests and reports mean ± std over an unstated number of runs."
    )
    sections.append("## Figures\n\n" + _figures_section(run))
    sections.append("## Timing\n\n" + _timing_section(run))
    sections.append("## Configuration\n\n" + _config_section(run))
    sections.append("## Versions\n\n" + _versions_section(run))
    return "\n\n".join(sections) + "\n"


def _append_line(a: dict, later: Sequence[dict] = ()) -> str:
    """One ``--append`` record; one that never finished says so, and whether a later append redid it."""
    names = a.get("variants") or []
    trained = ", ".join(f"`{v}`" for v in names) or "nothing"
    code = f"code {a.get('code_version') or '?'} (git {(a.get('git_commit') or '?')[:12]})"
    if a.get("finished"):
        return (
            f"* `{a.get('command', '?')}`: trained {trained}; started {a.get('started', '?')}, "
            f"finished {a['finished']}; {code}"
        )
    redone = [v for v in names if any(v in (b.get("variants") or []) and b.get("finished") for b in later)]
    after = f" (redone by a later append: {', '.join(f'`{v}`' for v in redone)})" if redone else ""
    return (
        f"* `{a.get('command', '?')}`: was to train {trained}; started {a.get('started', '?')}, "
        f"stopped before it finished{after}; {code}"
    )


def _seed_text(seeds: Sequence[int]) -> str:
    if not seeds:
        return "?"
    if list(seeds) == list(range(seeds[0], seeds[0] + len(seeds))):
        return f"{seeds[0]}..{seeds[-1]}"
    return ", ".join(str(s) for s in seeds)


def write_report(run_dir) -> Path:
    """Write the tables and ``report.md`` into ``run_dir``; returns the report's path."""
    write_tables(run_dir)
    path = Path(run_dir) / "report.md"
    _atomic_write(path, build_report(run_dir))
    return path
