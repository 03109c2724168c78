"""The results index (``shwm_jax.analysis.index``, ``python -m shwm_jax report --index DIR``): the
committed results/README.md is what the code builds from the committed results, and a synthetic
results directory gives the rows, commits, dates and machine its files record."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from shwm_jax.analysis import index
from shwm_jax.run import cli

ROOT = Path(__file__).resolve().parents[1]


def test_committed_index_equals_the_rebuilt_one(tmp_path):
    results = ROOT / "results"
    if not (results / index.INDEX_NAME).is_file():
        pytest.skip("results/README.md is not in this checkout")
    out = index.write_index(results, tmp_path / "README.md")
    assert out.read_text() == (results / index.INDEX_NAME).read_text(), (
        "results/README.md is stale: rebuild it with `python -m shwm_jax report --index results`"
    )


def _write(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))


def _metrics(variant: str, env_steps: int, seeds=(0, 1)) -> dict:
    return {
        "variant": variant,
        "env": "GridNav-PO-8x8",
        "seeds": list(seeds),
        "timing": {"env_steps": env_steps},
    }


ENV = {"backend": "cpu", "devices": ["cpu:0", "cpu:1"], "cpu_count": 2}


def synthetic_results(root: Path) -> Path:
    """Two experiment directories (one with appends, a stopped one among them, and a row that never
    finished), a train.py run directory and two directories the index skips."""
    res = root / "results"
    exp = res / "b-experiment"
    _write(
        exp / "experiment.json",
        {
            "env": "GridNav-PO-8x8", "preset": "full", "overrides": ["eta=0"], "seeds": [0, 1],
            "variants": ["shwm-nm", "no-map", "no-bonus", "ppo-gru"], "git_commit": "a" * 40,
            "started": "2026-01-02 03:04:05 UTC", "finished": "2026-01-03 00:00:00 UTC",
            "environment": ENV, "failed": {},
            "timing": {"loadavg_start": [0.5, 0.4, 0.3], "loadavg_end": [1.0, 1.0, 1.0],
                       "variants": {"no-map": {"loadavg_end": [3.25, 2.0, 1.0]}}},
            "appended": [
                {"variants": ["no-map", "ppo-gru"], "git_commit": "b" * 40, "finished": None,
                 "loadavg_start": [0.25, 0.2, 0.1]},
                {"variants": ["no-map"], "git_commit": "c" * 40, "finished": "2026-01-03 00:00:00 UTC"},
                {"variants": ["no-bonus"], "git_commit": "d" * 40, "finished": None},
            ],
        },
    )  # fmt: skip
    for v in ("shwm-nm", "no-map"):
        _write(exp / "runs" / v / "metrics.json", _metrics(v, 960_000))
    _write(
        res / "a-paper" / "experiment.json",
        {"env": "GridNav-Paper-8x8", "preset": "paper", "seeds": [3, 5], "variants": ["shwm-nm"],
         "git_commit": "e" * 40, "started": "2026-02-01 00:00:00 UTC", "finished": None, "environment": {}},
    )  # fmt: skip
    _write(res / "a-paper" / "runs" / "shwm-nm" / "metrics.json", _metrics("shwm-nm", 10_000, (3, 5)))
    run = res / "c-train-run"
    _write(
        run / "config.json",
        {"args": {"preset": "rooms", "overrides": ["num_updates=10"]}, "environment": ENV},
    )
    _write(run / "metrics.json", _metrics("ppo-mlp", 2 * 128_000))
    (res / "d-notes").mkdir()
    (res / "d-notes" / "text.md").write_text("not a results directory\n")
    (res / "e-broken").mkdir()
    (res / "e-broken" / "experiment.json").write_text("{ not json")
    (res / "README.md").write_text("old index\n")
    return res


def _rows(text: str) -> dict[str, list[str]]:
    body = [line for line in text.splitlines() if line.startswith("| [")]
    return {line.split("]")[0][3:]: [c.strip() for c in line.strip("|").split(" | ")] for line in body}


def test_synthetic_results_index(tmp_path):
    res = synthetic_results(tmp_path)
    text = index.build_index(res)
    rows = _rows(text)
    assert list(rows) == ["a-paper", "b-experiment", "c-train-run"]  # sorted; the others skipped
    cols = {c: i for i, c in enumerate(index.COLUMNS)}
    exp = rows["b-experiment"]
    assert exp[cols["directory"]] == "[b-experiment](b-experiment/)"
    assert exp[cols["preset (overrides)"]] == "`full` (`eta=0`)"
    assert exp[cols["PPO env steps / seed"]] == "0.48 M"
    assert exp[cols["seeds"]] == "2 (0–1)"
    assert exp[cols["rows, by the commit that made them"]] == (
        "aaaaaaa: `shwm-nm`; bbbbbbb: stopped, no row; ccccccc: `no-map`; ddddddd: stopped, no row; "
        "listed without a row: `no-bonus`, `ppo-gru`"
    )
    assert exp[cols["UTC, first start – last finish"]] == "2026-01-02 03:04 – 2026-01-03 00:00"
    assert exp[cols["machine (1-minute load)"]] == "cpu, 2 cores, 2 devices; load 0.25–3.25"
    paper = rows["a-paper"]
    assert paper[cols["seeds"]] == "2 (3, 5)" and paper[cols["PPO env steps / seed"]] == "5,000"
    assert paper[cols["UTC, first start – last finish"]] == "2026-02-01 00:00 – not recorded"
    assert paper[cols["machine (1-minute load)"]] == "not recorded"
    run = rows["c-train-run"]
    assert run[cols["preset (overrides)"]] == "`rooms` (`num_updates=10`)"
    assert (
        run[cols["rows, by the commit that made them"]]
        == "`ppo-mlp`: one `train.py` run, commit not recorded"
    )
    assert run[cols["machine (1-minute load)"]] == "cpu, 2 cores, 2 devices; load not recorded"
    # an experiment.json of kind "train.py run" beside the run supplies its commit and dates
    prov = {"kind": index.TRAIN_RUN, "command": "python train.py", "git_commit": "f" * 40,
            "started": "2026-03-01 10:00", "finished": "2026-03-01 11:00"}  # fmt: skip
    _write(res / "c-train-run" / "experiment.json", prov)
    run = _rows(index.build_index(res))["c-train-run"]
    assert run[cols["rows, by the commit that made them"]] == "`ppo-mlp`: one `train.py` run, commit fffffff"
    assert run[cols["UTC, first start – last finish"]] == "2026-03-01 10:00 – 2026-03-01 11:00"


def test_report_index_command_writes_readme_deterministically(tmp_path, capsys):
    res = synthetic_results(tmp_path)
    assert cli.main(["report", "--index", str(res)]) == 0
    first = (res / "README.md").read_text()
    assert capsys.readouterr().out.strip() == str(res / "README.md")
    assert first.startswith("# Results") and "old index" not in first
    assert cli.report_main([str(res), "--index"]) == 0
    assert (res / "README.md").read_text() == first


def test_report_index_refuses_a_directory_without_results(tmp_path, capsys):
    (tmp_path / "empty" / "sub").mkdir(parents=True)
    for target, match in (
        (tmp_path / "missing", "no such directory"),
        (tmp_path / "empty", "no results directory"),
    ):
        with pytest.raises(SystemExit) as e:
            cli.report_main(["--index", str(target)])
        assert e.value.code == 2
        err = capsys.readouterr().err
        assert err.startswith("error: --index") and match in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "empty" / "README.md").exists()


def test_every_committed_directory_is_named_by_the_scheme():
    """One directory per (env, budget): each committed results directory is ``<env>-<budget>``, so
    no two hold rows of the same table and none holds two budgets."""
    results = ROOT / "results"
    dirs = [d for d in sorted(results.iterdir()) if d.is_dir()] if results.is_dir() else []
    if not dirs:
        pytest.skip("results/ is not in this checkout")
    assert {d.name: index.scheme_name(d) for d in dirs} == {d.name: d.name for d in dirs}


@pytest.mark.parametrize(
    "steps, name", [(5_000, "5k"), (480_000, "480k"), (1_280_000, "1.28m"), (3_840_000, "3.84m"), (2e6, "2m")]
)
def test_budget_name(steps, name):
    assert index.budget_name(steps) == name


def test_a_directory_of_two_budgets_has_no_scheme_name(tmp_path):
    d = tmp_path / "mixed"
    _write(d / "experiment.json", {"env": "GridNav-PO-8x8", "preset": "full", "seeds": [0, 1]})
    _write(d / "runs" / "shwm-nm" / "metrics.json", _metrics("shwm-nm", 960_000))
    assert index.scheme_name(d) == "gridnav-po-8x8-480k"
    _write(d / "runs" / "ppo-gru" / "metrics.json", _metrics("ppo-gru", 2 * 960_000))
    assert index.scheme_name(d) is None
