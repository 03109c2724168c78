"""Tests for shwm_jax.analysis.report on a synthetic experiment directory (fake metrics, no training)."""

from __future__ import annotations

import copy
import csv
import importlib.util
import json
import math
import shutil
import zlib
from pathlib import Path

import numpy as np
import pytest

from shwm_jax.analysis import report, stats
from shwm_jax.core.config import PAPER_VARIANTS as VARIANTS  # the paper's rows (and the baselines)
from shwm_jax.core.config import REPAIRED_VARIANTS
from shwm_jax.run import cli, results

SEEDS = [0, 1, 2, 3]
# success rate per seed of every row (the numbers the tables must reproduce)
SUCCESS = {
    "shwm-nm": [0.60, 0.70, 0.65, 0.75],
    "no-map": [0.50, 0.55, 0.45, 0.60],
    "no-uncertainty-propagation": [0.60, 0.62, 0.58, 0.64],
    "no-ensemble": [0.55, 0.65, 0.60, 0.50],
    "no-bonus": [0.70, 0.60, 0.65, 0.68],
    "deterministic-latent": [0.40, 0.45, 0.42, 0.47],
    "ppo-mlp": [0.45, 0.50, 0.40, 0.55],
    "ppo-gru": [0.90, 0.95, 0.85, 0.92],
    "shwm-obs": [0.80, 0.85, 0.75, 0.90],
    "shwm-obs-no-bonus": [0.78, 0.80, 0.76, 0.82],
    "shwm-obs-no-map": [0.50, 0.52, 0.54, 0.56],
    "random": [0.47, 0.50, 0.49, 0.48],
    "oracle": [1.0, 1.0, 1.0, 1.0],
}
# success rate per seed of the sampled evaluation (actions drawn from pi) of the trained rows
SAMPLED_SUCCESS = {
    "shwm-nm": [0.80, 0.85, 0.90, 0.75],
    "no-map": [0.60, 0.65, 0.70, 0.55],
    "no-uncertainty-propagation": [0.70, 0.72, 0.68, 0.74],
    "no-ensemble": [0.66, 0.62, 0.64, 0.60],
    "no-bonus": [0.78, 0.70, 0.74, 0.72],
    "deterministic-latent": [0.50, 0.52, 0.48, 0.54],
    "ppo-mlp": [0.70, 0.75, 0.72, 0.68],
    "ppo-gru": [0.92, 0.96, 0.90, 0.94],
    "shwm-obs": [0.85, 0.88, 0.80, 0.92],
    "shwm-obs-no-bonus": [0.80, 0.84, 0.78, 0.86],
    "shwm-obs-no-map": [0.55, 0.58, 0.60, 0.62],
}
BASELINES = ("ppo-mlp", "ppo-gru")


def _nav(succ: float) -> dict:
    length = 50 - 35 * succ
    return {
        "avg_reward": 10 * succ - 0.01 * length, "success_rate": succ, "trajectory_length": length,
        "optimal_length": 5.0, "path_efficiency": 0.5 * succ, "timeout_rate": 1.0 - succ,
    }  # fmt: skip


def fake_sampled_eval(row: str, i: int) -> dict:
    rng = np.random.default_rng(zlib.crc32(f"{row}/{i}/sampled".encode()))
    ev = _nav(SAMPLED_SUCCESS[row][i])
    ev.update({k: float(rng.uniform(0.01, 0.2)) for k in results.SAMPLED_EVAL_KEYS if k not in ev})
    return ev


def fake_eval(row: str, i: int) -> dict:
    rng = np.random.default_rng(zlib.crc32(f"{row}/{i}".encode()))
    ev = _nav(SUCCESS[row][i])
    if row in report.REFERENCES:
        return ev
    if row in BASELINES:  # no world model, no uncertainty: null, as the pipeline writes them
        return {**ev, **{k: None for k in results.EVAL_KEYS if k not in ev}}
    ev.update({k: float(rng.uniform(0.01, 0.2)) for k in results.EVAL_KEYS if k not in ev})
    ev.update(
        {
            "ece_scaled": float(rng.uniform(0, 0.1)),
            "nll_scaled": float(rng.uniform(-2, 0)),
            "variance_scale": float(rng.uniform(1, 5)),
        }
    )
    return ev


def _without_timeout(ev: dict) -> dict:
    return {k: v for k, v in ev.items() if k != "timeout_rate"}


def fake_metrics(variant: str, legacy: bool = False) -> dict:
    """A metrics.json of ``variant``; ``legacy``: as written before the sampled evaluation existed
    (no ``eval_sampled``, ``summary_sampled`` or ``timeout_rate``)."""
    per_seed = [
        {"seed": s, "eval": fake_eval(variant, i), "eval_sampled": fake_sampled_eval(variant, i)}
        for i, s in enumerate(SEEDS)
    ]
    if legacy:
        per_seed = [{"seed": p["seed"], "eval": _without_timeout(p["eval"])} for p in per_seed]
    summary = results.summarize_seeds(per_seed)
    timing = {k: 1.0 for k in results.TIMING_KEYS}
    timing.update(env_steps=len(SEEDS) * 1_000_000, total_s=len(SEEDS) * 100.0)  # 1 M steps, 100 s a seed
    extra = (
        {}
        if legacy
        else {"summary_sampled": results.summarize_seeds(per_seed, results.SAMPLED_EVAL_KEYS, "eval_sampled")}
    )
    return {
        "config": {
            "env_id": "GridNav-Paper-8x8",
            "preset": "smoke",
            "variant": variant,
            "num_updates": 4,
            "collect_episodes": 500,
        },  # fmt: skip
        "env": "GridNav-Paper-8x8",
        "variant": variant,
        "seeds": SEEDS,
        "per_seed": per_seed,
        "summary": summary,
        "timing": timing,
        **extra,
    }


def write_fixture(root, variants=VARIANTS, failed=None, figures=(), legacy=()):
    """An experiment directory; the variants in ``legacy`` have old-style metrics.json files."""
    (root / "runs").mkdir(parents=True)
    for v in variants:
        m = fake_metrics(v, legacy=v in legacy)
        if v not in legacy:
            results.validate_metrics(m)  # the fixture itself follows docs/design.md §5
        (root / "runs" / v).mkdir()
        results.write_json(root / "runs" / v / "metrics.json", m)
    refs = {}
    for name in report.REFERENCES:
        per_seed = [{"seed": s, "eval": fake_eval(name, i)} for i, s in enumerate(SEEDS)]
        if legacy:  # old reference blocks had no timeout_rate either
            per_seed = [{"seed": p["seed"], "eval": _without_timeout(p["eval"])} for p in per_seed]
        refs[name] = {"per_seed": per_seed, "summary": results.summarize_seeds(per_seed, results.TABLE_KEYS)}
    results.write_json(root / "runs" / "references.json", refs)
    exp = {
        "command": "python -m shwm_jax.experiments --tables 3 4 5 --preset smoke --num-seeds 4 --out X",
        "preset": "smoke", "env": "GridNav-Paper-8x8", "seeds": SEEDS, "tables": [3, 4, 5],
        "variants": list(variants), "eval_episodes": 16, "versions": {"jax": "0.0-test"},
        "environment": {"python": "3.11", "backend": "cpu", "devices": ["cpu:0"], "cpu_count": 2},
        "git_commit": "abc123", "started": "then", "finished": "now",
        "timing": {"variants": {v: {"wall_s": 10.0, "compile_s": 8.0} for v in variants},
                   "references_s": 1.0, "figures_s": 2.0, "total_s": 75.0},
        "failed": failed or {},
        "trajectory": {"seed": 0, "index": 1, "candidates": 2, "candidate_successes": 1, "success": True,
                       "length": 9, "optimal_length": 7, "return": 9.92},
    }  # fmt: skip
    results.write_json(root / "experiment.json", exp)
    (root / "figures").mkdir()
    for name in figures:
        (root / "figures" / name).write_bytes(b"\x89PNG\r\n\x1a\n")
    return root


@pytest.fixture()
def run_dir(tmp_path):
    return write_fixture(tmp_path / "exp", figures=("fig2_uncertainty.png",))


def read_csv(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_write_report_writes_every_file(run_dir):
    path = report.write_report(run_dir)
    assert path == run_dir / "report.md"
    for n in (3, 4, 5):
        assert (run_dir / f"table{n}.md").stat().st_size > 0
        assert (run_dir / f"table{n}.csv").stat().st_size > 0
    assert (run_dir / "table5_variants.csv").exists() and (run_dir / "headline.md").exists()


def test_table3_rows_cells_and_paper_values(run_dir):
    report.write_tables(run_dir)
    rows = read_csv(run_dir / "table3.csv")
    assert [r["row"] for r in rows] == [
        "random",
        "deterministic-latent",
        "no-ensemble",
        "no-map",
        "shwm-nm",
        "ppo-mlp",
        "ppo-gru",
        "oracle",
    ]
    by = {r["row"]: r for r in rows}
    # measured statistics = shwm_jax.analysis.stats of the per-seed values
    s = stats.summarize(SUCCESS["no-map"])
    assert float(by["no-map"]["success_rate_mean"]) == pytest.approx(s["mean"])
    assert float(by["no-map"]["success_rate_std"]) == pytest.approx(s["std"])
    assert float(by["no-map"]["success_rate_ci_lo"]) == pytest.approx(s["ci95"][0])
    assert float(by["no-map"]["success_rate_iqm"]) == pytest.approx(s["iqm"])
    # paper values beside the measured ones
    assert float(by["shwm-nm"]["success_rate_paper"]) == pytest.approx(0.46)
    assert float(by["shwm-nm"]["avg_reward_paper"]) == pytest.approx(4.61)
    assert float(by["shwm-nm"]["avg_reward_paper_std"]) == pytest.approx(1.45)
    assert float(by["random"]["trajectory_length_paper"]) == pytest.approx(50.0)
    assert by["random"]["latent_mse_mean"] == "" and by["oracle"]["success_rate_paper"] == ""
    # significance against shwm-nm
    assert float(by["no-map"]["p_welch_success_rate"]) == pytest.approx(
        stats.welch_t_test(SUCCESS["no-map"], SUCCESS["shwm-nm"])
    )
    assert float(by["random"]["p_perm_success_rate"]) == pytest.approx(
        stats.permutation_test(SUCCESS["random"], SUCCESS["shwm-nm"])
    )
    assert by["shwm-nm"]["p_welch_success_rate"] == ""
    md = (run_dir / "table3.md").read_text()
    pct = {k: 100 * v for k, v in s.items() if k in ("mean", "std", "iqm")}
    pct["ci95"] = [100 * c for c in s["ci95"]]
    assert stats.format_mean_ci(pct, digits=1) in md
    for paper in ("4.61 ± 1.45", "46%", "-0.50 ± 0.15", "0%", "0.152", "30.7"):
        assert paper in md
    assert "Oracle" in md and md.count("\n| ") == 9  # header + 8 rows
    assert "(`ppo-gru`; not in the paper)" in md and "(`ppo-mlp`; not in the paper)" in md


def test_table4_and_table5(run_dir):
    report.write_tables(run_dir)
    rows = read_csv(run_dir / "table4.csv")
    assert [r["row"] for r in rows] == list(VARIANTS)
    by = {r["row"]: r for r in rows}
    assert float(by["no-bonus"]["u_total_paper"]) == pytest.approx(0.122)
    u = [fake_eval("no-bonus", i)["u_total"] for i in range(len(SEEDS))]
    assert float(by["no-bonus"]["u_total_mean"]) == pytest.approx(np.mean(u))
    t5 = {r["key"]: r for r in read_csv(run_dir / "table5.csv")}
    ece = [fake_eval("shwm-nm", i)["ece"] for i in range(len(SEEDS))]
    assert float(t5["ece"]["mean"]) == pytest.approx(np.mean(ece))
    assert float(t5["ece"]["paper"]) == pytest.approx(2.649)
    assert (
        float(t5["u_total"]["paper"]) == pytest.approx(0.1255) and float(t5["u_total"]["paper_std"]) == 0.0171
    )
    assert t5["ece_scaled"]["mean"] != "" and t5[""]["metric"] == "Accuracy proxy"
    md5 = (run_dir / "table5.md").read_text()
    assert "not computed" in md5 and "equal-count" in md5 and "| 2.649 |" in md5 and "| 0.8910 |" in md5
    assert "| 0.1255 ± 0.0171 |" in md5
    # one row per variant with a world model: the PPO baselines have none
    calib = [r["variant"] for r in read_csv(run_dir / "table5_variants.csv")]
    assert calib == [v for v in VARIANTS if v not in report.BASELINE_ROWS]
    assert "ppo-gru" not in (run_dir / "table5.md").read_text().split("Calibration of every")[1]


def test_report_text(run_dir):
    text = report.build_report(run_dir)
    assert "python -m shwm_jax.experiments --tables 3 4 5" in text
    assert "## Table 3" in text and "## Table 4" in text and "## Table 5" in text
    # the random policy's measured success is stated plainly next to the paper's 0%
    r = 100 * np.mean(SUCCESS["random"])
    assert f"reaches {r:.1f}% success" in text and "reports 0%" in text
    assert "75.0 s" in text  # total wall-clock
    assert "![Fig. 2](figures/fig2_uncertainty.png)" in text
    assert "`figures/fig4_uncertainty_heatmap.png` is missing" in text
    assert "episode 1 of 2" in text and "a success in 9 steps" in text
    assert "abc123" in text and "0.0-test" in text


def test_failed_and_missing_variants(tmp_path):
    variants = [v for v in VARIANTS if v != "no-ensemble"]
    root = write_fixture(tmp_path / "exp", variants=variants, failed={"no-bonus": "non-finite pg_loss"})
    # a failed variant has no metrics.json
    for p in (root / "runs" / "no-bonus").iterdir():
        p.unlink()
    report.write_report(root)
    md4 = (root / "table4.md").read_text()
    assert "failed: non-finite pg_loss" in md4 and "not run" in md4
    by = {r["row"]: r for r in read_csv(root / "table4.csv")}
    assert by["no-ensemble"]["status"] == "not run" and by["no-bonus"]["status"].startswith("failed")
    assert "Failed variants" in (root / "report.md").read_text()


def test_partial_sweep_is_flagged(tmp_path):
    root = write_fixture(tmp_path / "exp", variants=("shwm-nm",))
    exp = json.loads((root / "experiment.json").read_text())
    exp["finished"], exp["variants"] = None, list(VARIANTS)
    results.write_json(root / "experiment.json", exp)
    text = report.build_report(root)
    assert "**Partial sweep.**" in text and "1 of 8 trained variants" in text
    assert "Partial sweep" not in report.build_report(write_fixture(tmp_path / "full"))


def test_interrupted_append_is_reported_as_stopped(tmp_path):
    root = write_fixture(tmp_path / "exp")
    exp = json.loads((root / "experiment.json").read_text())
    rec = {
        "command": "python -m shwm_jax.experiments --append",
        "code_version": "0.1.0+src.x",
        "git_commit": "ee395ab3",
    }
    stopped = {**rec, "variants": ["no-bonus"], "started": "t1", "finished": None}
    exp["appended"] = [stopped, {**rec, "variants": ["no-map"], "started": "t2", "finished": "t3"}]
    results.write_json(root / "experiment.json", exp)
    text = report.build_report(root)
    assert "was to train `no-bonus`; started t1, stopped before it finished; code" in text
    assert "trained `no-map`; started t2, finished t3; code 0.1.0+src.x (git ee395ab3)" in text
    assert "finished never" not in text
    # a later append that trains the same variant to the end is named
    exp["appended"].append(
        {**rec, "variants": ["no-bonus", "no-ensemble"], "started": "t4", "finished": "t5"}
    )
    results.write_json(root / "experiment.json", exp)
    text = report.build_report(root)
    assert "stopped before it finished (redone by a later append: `no-bonus`)" in text


def test_findings_are_computed_from_the_numbers(run_dir):
    run = report.load_run(run_dir)
    text = "\n".join(report.findings(run))
    assert "`shwm-nm` reaches 67.5% success, above the random policy's 48.5%" in text
    assert "Oracle" in text or "oracle" in text
    ours = sorted(VARIANTS, key=lambda v: -np.mean(SUCCESS[v]))
    assert "measured: " + " > ".join(f"`{v}` ({100 * np.mean(SUCCESS[v]):.1f}%)" for v in ours) in text
    # paper: shwm-nm > no-bonus > no-uncertainty-propagation > no-map > no-ensemble > deterministic-latent
    # measured no-ensemble > no-map reverses the paper's no-map > no-ensemble: one reversed pair
    assert "(a different order: 1 of the paper's pairwise orderings are reversed)" in text


def test_findings_of_a_directory_without_shwm_nm_say_what_they_cannot_test(tmp_path):
    """Baselines only: no paper ordering among them to check, and no `shwm-nm` row to test against."""
    root = write_fixture(tmp_path / "baselines", variants=BASELINES)
    text = "\n".join(report.findings(report.load_run(root)))
    ours = sorted(BASELINES, key=lambda v: -np.mean(SUCCESS[v]))
    measured = " > ".join(f"`{v}` ({100 * np.mean(SUCCESS[v]):.1f}%)" for v in ours)
    assert f"measured: {measured} (the paper's Table 4 ranks fewer than two of them)." in text
    assert "paper: " not in text and "No `shwm-nm` row here, so no variant is tested against it." in text
    assert "differs from `shwm-nm`" not in text and "against `shwm-nm`" not in text


def test_cli(run_dir, capsys):
    assert cli.report_main([str(run_dir)]) == 0
    assert "report.md" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        cli.report_main([str(run_dir / "nope")])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("error: ") and "no runs/ directory" in err


def test_values_skip_missing_and_nan(run_dir):
    m = json.loads((run_dir / "runs" / "no-map" / "metrics.json").read_text())
    m["per_seed"][0]["eval"]["ece"] = None
    results.write_json(run_dir / "runs" / "no-map" / "metrics.json", m)
    v = report.values(report.load_run(run_dir), "no-map", "ece")
    assert v.shape == (len(SEEDS) - 1,) and not any(math.isnan(x) for x in v)
    assert report.values(report.load_run(run_dir), "oracle", "latent_mse") is None


# ----------------------------------------------------------------------------- sampled evaluation
def _md_row(md: str, label: str) -> list[str]:
    line = next(x for x in md.splitlines() if x.startswith(f"| {label} |"))
    return [c.strip() for c in line.strip("|").split("|")]


def _md_col(md: str, header: str) -> int:
    head = next(x for x in md.splitlines() if x.startswith("| Method |"))
    return [c.strip() for c in head.strip("|").split("|")].index(header)


def test_tables_3_and_4_show_the_sampled_success_beside_the_greedy_one(run_dir):
    report.write_report(run_dir)
    for n in (3, 4):
        by = {r["row"]: r for r in read_csv(run_dir / f"table{n}.csv")}
        for v in ("shwm-nm", "no-map"):
            s = stats.summarize(SAMPLED_SUCCESS[v])
            assert float(by[v]["sampled_success_rate_mean"]) == pytest.approx(s["mean"])
            assert float(by[v]["sampled_success_rate_ci_hi"]) == pytest.approx(s["ci95"][1])
            assert float(by[v]["success_rate_mean"]) == pytest.approx(np.mean(SUCCESS[v]))  # greedy unchanged
        md = (run_dir / f"table{n}.md").read_text()
        col = _md_col(md, "Sampled success %")
        assert _md_col(md, "Success %") < col  # beside the greedy success
        s = stats.summarize(SAMPLED_SUCCESS["shwm-nm"])
        pct = {"mean": 100 * s["mean"], "std": 100 * s["std"], "iqm": 100 * s["iqm"]}
        pct["ci95"] = [100 * c for c in s["ci95"]]
        label = "SHWM-NM (`shwm-nm`)" if n == 3 else "Full SHWM-NM"
        assert _md_row(md, label)[col].startswith(stats.format_mean_ci(pct, digits=1))
        assert "**greedy**" in md and "`eval_sampled`" in md and "Sampled success %" in md
        if n == 3:  # the reference policies have no sampled evaluation
            assert (
                by["random"]["sampled_success_rate_mean"] == ""
                and by["oracle"]["sampled_success_rate_mean"] == ""
            )
            assert _md_row(md, "Random policy")[col] == "–"
    head = (run_dir / "headline.md").read_text()
    assert "Sampled success %" in head and "sampled from π" in head
    text = (run_dir / "report.md").read_text()
    assert "**Greedy vs sampled.** `shwm-nm` reaches 67.5% success greedily" in text
    assert "82.5% with its actions drawn from π" in text


def test_runs_without_the_sampled_evaluation_still_render(tmp_path):
    old = write_fixture(tmp_path / "old", legacy=VARIANTS)
    report.write_report(old)
    for n in (3, 4):
        rows = read_csv(old / f"table{n}.csv")
        assert all(r["sampled_success_rate_mean"] == "" for r in rows)
        assert all(r["success_rate_mean"] != "" for r in rows)
        md = (old / f"table{n}.md").read_text()
        col = _md_col(md, "Sampled success %")
        lines = md.splitlines()
        start = next(i for i, x in enumerate(lines) if x.startswith("| Method |")) + 2
        body = [x for x in lines[start:] if x.startswith("| ")]
        assert len(body) == (8 if n == 3 else len(VARIANTS))
        for line in body:
            assert line.strip("|").split("|")[col].strip() == "–", line
    text = (old / "report.md").read_text()
    assert "Greedy vs sampled" not in text and "as many with actions sampled" not in text
    # mixed: an old-style row beside new ones (e.g. an --append to an old directory)
    mixed = write_fixture(tmp_path / "mixed", legacy=("no-map",))
    report.write_tables(mixed)
    by = {r["row"]: r for r in read_csv(mixed / "table4.csv")}
    assert (
        by["no-map"]["sampled_success_rate_mean"] == "" and by["shwm-nm"]["sampled_success_rate_mean"] != ""
    )


@pytest.mark.parametrize(
    "name",
    [
        "gridnav-paper-8x8-480k",
        "gridnav-po-8x8-480k",
        "gridnav-paper-8x8-5k",
        "gridnav-rooms-13x13-3.84m",
        "minigrid-memory-s8-1.28m-grid-frame",
        "minigrid-memory-s8-1.28m",
    ],
)
def test_committed_results_render_with_their_numbers(tmp_path, name):
    """Every committed table re-renders with the current report, its greedy numbers unchanged and
    its sampled-evaluation column filled (tables without one, "–", are covered by
    test_runs_without_the_sampled_evaluation_still_render)."""
    src = Path(__file__).resolve().parents[1] / "results" / name
    if not (src / "runs").is_dir():
        pytest.skip(f"results/{name} is not in this checkout")
    dst = tmp_path / name
    shutil.copytree(src, dst)  # never rewrite the committed directory
    assert cli.report_main([str(dst)]) == 0
    md = (dst / "table3.md").read_text()
    col = _md_col(md, "Sampled success %")
    cell = _md_row(md, "SHWM-NM (`shwm-nm`)")[col]
    assert cell != "–", cell
    old_csv = read_csv(src / "table3.csv")
    new_csv = {r["row"]: r for r in read_csv(dst / "table3.csv")}
    for r in old_csv:  # the greedy numbers are those of the committed tables
        assert new_csv[r["row"]]["success_rate_mean"] == r["success_rate_mean"]


def test_validate_metrics_checks_the_sampled_block():
    good = fake_metrics("shwm-nm")
    results.validate_metrics(good)

    def bad(edit, match):
        m = copy.deepcopy(good)
        edit(m)
        with pytest.raises(ValueError, match=match):
            results.validate_metrics(m)

    def set_sampled(k, v, seed=1):
        return lambda m: m["per_seed"][seed]["eval_sampled"].__setitem__(k, v)

    bad(set_sampled("success_rate", 1.5), r"per_seed\[1\]\.eval_sampled\.success_rate 1\.5 not in \[0, 1\]")
    bad(set_sampled("timeout_rate", -0.1), r"eval_sampled\.timeout_rate -0\.1 not in \[0, 1\]")
    bad(
        set_sampled("timeout_rate", 0.9, 0),
        r"per_seed\[0\]\.eval_sampled: success_rate 0\.8 \+ timeout_rate 0\.9 > 1",
    )
    bad(set_sampled("avg_reward", "high"), r"eval_sampled\.avg_reward must be a number")
    bad(
        lambda m: m["per_seed"][2]["eval_sampled"].pop("timeout_rate"),
        r"eval_sampled lacks \['timeout_rate'\]",
    )
    bad(lambda m: m["per_seed"][0].pop("eval_sampled"), "per_seed\\[0\\] lacks eval_sampled")
    bad(lambda m: m.pop("summary_sampled"), "summary_sampled")
    bad(lambda m: m["summary_sampled"]["success_rate"].pop("ci95"), "summary_sampled.success_rate needs")
    bad(
        lambda m: m["per_seed"][0]["eval"].__setitem__("timeout_rate", 1.2),
        r"per_seed\[0\]\.eval\.timeout_rate",
    )
    bad(lambda m: m["per_seed"][0]["eval"].pop("timeout_rate"), r"eval lacks \['timeout_rate'\]")
    # an old-style file (no sampled evaluation) is not docs/design.md §5's schema any more
    with pytest.raises(ValueError, match="lacks"):
        results.validate_metrics(fake_metrics("shwm-nm", legacy=True))


def test_ablation_p_values_are_holm_corrected_per_table_metric_and_test(run_dir):
    report.write_tables(run_dir)
    by = {r["row"]: r for r in read_csv(run_dir / "table4.csv")}
    family = [v for v in VARIANTS if v != "shwm-nm"]
    for test, fn in (("welch", stats.welch_t_test), ("perm", stats.permutation_test)):
        raw = [fn(SUCCESS[v], SUCCESS["shwm-nm"]) for v in family]
        want = stats.holm(raw)
        got = [float(by[v][f"p_{test}_holm_success_rate"]) for v in family]
        np.testing.assert_allclose(got, want, rtol=1e-12)
        # step-down by hand: the smallest raw p is multiplied by the family size (7: the five
        # ablations and the two PPO baselines)
        i = int(np.argmin(raw))
        assert len(family) == 7 and got[i] == pytest.approx(min(1.0, 7 * raw[i]))
        assert all(g >= r - 1e-15 for g, r in zip(got, raw, strict=True))
    assert by["shwm-nm"]["p_welch_holm_success_rate"] == ""
    # Table 3: the family is its three trained ablations and the two baselines; random and oracle
    # stay uncorrected only
    t3 = {r["row"]: r for r in read_csv(run_dir / "table3.csv")}
    fam3 = ["deterministic-latent", "no-ensemble", "no-map", "ppo-mlp", "ppo-gru"]
    raw3 = [stats.welch_t_test(SUCCESS[v], SUCCESS["shwm-nm"]) for v in fam3]
    np.testing.assert_allclose([float(t3[v]["p_welch_holm_success_rate"]) for v in fam3], stats.holm(raw3))
    assert t3["random"]["p_welch_holm_success_rate"] == "" and t3["random"]["p_welch_success_rate"] != ""
    md = (run_dir / "table4.md").read_text()
    assert "(Holm " in md and "Holm-corrected" in md


def test_env_steps_and_wall_time_per_seed_columns(run_dir):
    """Env steps / seed: PPO's (1 M a seed in the fixture) + phase 1's 500 episodes x 50 steps for the
    world-model rows, PPO's only for the baselines; wall s / seed: total_s over the seeds."""
    report.write_tables(run_dir)
    for n in (3, 4):
        by = {r["row"]: r for r in read_csv(run_dir / f"table{n}.csv")}
        assert int(by["shwm-nm"]["env_steps_per_seed"]) == 1_000_000 + 500 * 50
        assert int(by["ppo-gru"]["env_steps_per_seed"]) == 1_000_000
        assert float(by["ppo-mlp"]["wall_s_per_seed"]) == pytest.approx(100.0)
        if n == 3:  # a reference policy has no training budget
            assert by["random"]["env_steps_per_seed"] == "" and by["random"]["wall_s_per_seed"] == ""
        md = (run_dir / f"table{n}.md").read_text()
        assert "Env steps / seed" in md and "| 1.02 M | 100 |" in md and "| 1.00 M | 100 |" in md


def test_findings_compare_shwm_nm_with_each_baseline(run_dir):
    run = report.load_run(run_dir)
    text = "\n".join(report.findings(run))
    adj = report.holm_family(run, [k for k, _, _ in report.TABLE4_ROWS], "success_rate")
    for k in BASELINES:
        b, a = np.mean(SUCCESS["shwm-nm"]), np.mean(SUCCESS[k])
        line = next(x for x in text.splitlines() if x.startswith(f"**`shwm-nm` against `{k}`**"))
        assert f"greedy success {100 * b:.1f}% vs {100 * a:.1f}%" in line
        assert f"Welch Holm p = {report._p(adj[k][0])}" in line
        one = stats.welch_t_test(SUCCESS["shwm-nm"], SUCCESS[k], "less")
        assert f"one-sided Welch p that `shwm-nm` is below it {report._p(one)}" in line
        assert "1.02 M vs 1.00 M env steps and 100 s vs 100 s of wall time per seed" in line
    # ppo-gru is above shwm-nm in the fixture: the one-sided p is small; ppo-mlp below: it is large
    assert stats.welch_t_test(SUCCESS["shwm-nm"], SUCCESS["ppo-gru"], "less") < 0.01
    assert stats.welch_t_test(SUCCESS["shwm-nm"], SUCCESS["ppo-mlp"], "less") > 0.9


def _write_history(path, clip_by_seed: dict[int, list[float]]) -> None:
    """A history.csv with a pretrain row (no clip value) and one policy row per listed clip fraction."""
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["phase", "seed", "step", "wm_recon", "u_total_clip_frac"])
        for seed, fracs in clip_by_seed.items():
            w.writerow(["pretrain", seed, 1, 0.01, ""])
            for i, f in enumerate(fracs):
                w.writerow(["policy", seed, i + 1, "", f])


def test_tables_3_and_4_show_the_u_total_clip_fraction_of_each_trained_row(run_dir):
    clip = {0: [0.0, 0.1], 1: [0.2, 0.2], 2: [0.05, 0.15], 3: [0.3, 0.5]}  # per-seed means .05 .2 .1 .4
    _write_history(run_dir / "runs" / "shwm-nm" / "history.csv", clip)
    _write_history(run_dir / "runs" / "no-map" / "history.csv", {s: [0.0] for s in SEEDS})
    want = stats.summarize([0.05, 0.2, 0.1, 0.4])
    report.write_report(run_dir)
    for n, label in ((3, "SHWM-NM (`shwm-nm`)"), (4, "Full SHWM-NM")):
        by = {r["row"]: r for r in read_csv(run_dir / f"table{n}.csv")}
        assert float(by["shwm-nm"]["u_total_clip_frac_mean"]) == pytest.approx(0.1875)
        assert float(by["shwm-nm"]["u_total_clip_frac_std"]) == pytest.approx(want["std"])
        assert float(by["no-map"]["u_total_clip_frac_mean"]) == 0.0
        assert by["no-ensemble"]["u_total_clip_frac_mean"] == ""  # no history.csv
        md = (run_dir / f"table{n}.md").read_text()
        col = _md_col(md, "U_total clipped %")
        pct = {"mean": 100 * want["mean"], "std": 100 * want["std"], "ci95": [100 * c for c in want["ci95"]]}
        assert _md_row(md, label)[col].startswith(stats.format_mean_ci(pct, digits=1))
        assert "**U_total clipped %**" in md
        if n == 3:
            assert by["random"]["u_total_clip_frac_mean"] == "" and _md_row(md, "Random policy")[col] == "–"


def test_clip_fractions_use_only_the_policy_rows(tmp_path):
    path = tmp_path / "history.csv"
    _write_history(path, {3: [0.25, 0.75], 7: [1.0]})
    assert report.clip_fractions(path) == {3: 0.5, 7: 1.0}


@pytest.mark.parametrize(
    ("variants", "agent"),
    [
        (VARIANTS, "shwm-nm"),
        (("no-map",), "no-map"),
        (("ppo-mlp", "no-bonus"), "no-bonus"),
        (("ppo-gru",), "ppo-gru"),
    ],
)
def test_figure_captions_name_the_variant_the_figures_draw(tmp_path, variants, agent):
    """A directory without `shwm-nm` (e.g. a `no-map` row of its own) draws its single-agent figures
    from another variant (``figure_variant``, which ``experiments`` uses too); the captions say which."""
    assert report.figure_variant(variants) == agent
    figs = ("fig2_uncertainty.png", "fig3_learning_curves.png", "fig4_uncertainty_heatmap.png")
    d = write_fixture(tmp_path / "exp", variants=variants, figures=figs)
    text = report.build_report(d)
    section = text[text.index("Figs. 4–7 show") :]
    assert f"seed 0's trained `{agent}` agent:" in section
    assert f"Uncertainty components of `{agent}` over" in section
    assert (f"exploration rate ε of `{agent}`" in section) == (agent not in BASELINES)
    assert f"trained `{agent}` agent, cropped" in section
    if agent != "shwm-nm":
        assert "`shwm-nm` agent" not in section and "{agent}" not in section


def test_figure_captions_skip_a_listed_variant_that_has_no_run(tmp_path):
    """An append stopped before its variant finished lists it in experiment.json with no run: the
    captions name a variant that was trained (here a baseline: no ε clause), not the missing one."""
    figs = ("fig2_uncertainty.png", "fig3_learning_curves.png", "fig4_uncertainty_heatmap.png")
    d = write_fixture(tmp_path / "exp", variants=BASELINES, figures=figs)
    exp = json.loads((d / "experiment.json").read_text())
    exp["variants"] = ["no-map", *BASELINES]
    results.write_json(d / "experiment.json", exp)
    text = report.build_report(d)
    start = text.index("Figs. 4–7 show")
    section = text[start : text.index("\n## ", start)]  # the figures, up to the next section
    assert "seed 0's trained `ppo-mlp` agent:" in section and "`no-map`" not in section
    assert "exploration rate ε" not in section


def test_compare_rows_tests_rows_of_two_directories_against_a_reference(tmp_path):
    """benchmarks/compare_rows.py: per-seed Welch / permutation against a reference row of another
    directory, Holm over the compared rows; a different env or seeds is refused."""
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "compare_rows.py"
    spec = importlib.util.spec_from_file_location("compare_rows", path)
    compare_rows = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(compare_rows)

    a = write_fixture(tmp_path / "a", variants=("ppo-mlp", "ppo-gru", "no-map"))
    b = write_fixture(tmp_path / "b", variants=("shwm-nm",))
    out = tmp_path / "cmp.json"
    rows = [f"{a}:ppo-gru", f"{a}:no-map", f"{b}:shwm-nm"]
    assert compare_rows.main(["--against", f"{a}:ppo-mlp", "--rows", *rows, "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    greedy = res["blocks"]["eval"]
    ref = np.asarray(SUCCESS["ppo-mlp"])
    assert greedy["reference"]["mean"] == pytest.approx(ref.mean())
    welch = [stats.welch_t_test(np.asarray(SUCCESS[r.split(":")[-1]]), ref) for r in rows]
    for r, w, h in zip(greedy["rows"], welch, stats.holm(welch), strict=True):
        assert r["welch_p"] == pytest.approx(w) and r["welch_holm"] == pytest.approx(h)
    assert greedy["rows"][0]["diff"] == pytest.approx(np.mean(SUCCESS["ppo-gru"]) - ref.mean())
    sampled = res["blocks"]["eval_sampled"]["rows"][2]
    assert sampled["mean"] == pytest.approx(np.mean(SAMPLED_SUCCESS["shwm-nm"]))

    exp = json.loads((b / "experiment.json").read_text())
    results.write_json(b / "experiment.json", {**exp, "env": "GridNav-PO-8x8"})
    with pytest.raises(SystemExit, match="GridNav-PO-8x8"):
        compare_rows.main(["--against", f"{a}:ppo-mlp", "--rows", f"{b}:shwm-nm"])
    with pytest.raises(SystemExit, match="no row 'ppo-gru'"):
        compare_rows.main(["--against", f"{a}:ppo-mlp", "--rows", f"{b}:ppo-gru"])


def test_repaired_agent_rows_appear_in_table4_only_for_the_variants_that_ran(tmp_path):
    """The repaired agent's rows (``report.REPAIRED_ROWS``, not in the paper) follow the paper's rows
    of Table 4 for the variants that ran (or failed) only; without them Table 4 is the paper's."""
    assert [k for k, _, _ in report.REPAIRED_ROWS] == list(REPAIRED_VARIANTS)
    plain = write_fixture(tmp_path / "plain")
    report.write_tables(plain)
    assert [r["row"] for r in read_csv(plain / "table4.csv")] == list(VARIANTS)
    ran = write_fixture(tmp_path / "ran", variants=(*VARIANTS, "shwm-obs"), failed={"shwm-obs-no-map": "oom"})
    report.write_tables(ran)
    rows = {r["row"]: r for r in read_csv(ran / "table4.csv")}
    assert list(rows) == [*VARIANTS, "shwm-obs", "shwm-obs-no-map"]  # not shwm-obs-no-bonus: not run
    assert float(rows["shwm-obs"]["success_rate_mean"]) == pytest.approx(np.mean(SUCCESS["shwm-obs"]))
    assert rows["shwm-obs-no-map"]["status"].startswith("failed")
    md = (ran / "table4.md").read_text()
    assert "`shwm-obs`; not in the paper" in md and "shwm-obs-no-bonus" not in md
    calib_md, calib_rows, _ = report.table5_variants(report.load_run(ran))
    assert calib_rows[-1]["variant"] == "shwm-obs"  # its world model's calibration, after the paper's rows
    assert calib_md.count("`shwm-obs`") == 1  # the label names the variant once
    assert "w/o Neural Map (`no-map`)" in calib_md  # a paper row's label gets its variant added
