"""End to end: ``train.py --preset smoke`` writes a schema-valid run directory, deterministically."""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from shwm_jax import results

ROOT = Path(__file__).resolve().parents[1]


def run_train(*args, check=True):
    env = dict(os.environ)
    proc = subprocess.run(
        [sys.executable, str(ROOT / "train.py"), *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"train.py failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return proc


def numbers(metrics):
    return [e["eval"] for e in metrics["per_seed"]], metrics["summary"]


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("runs")
    args = ["--preset", "smoke", "--num-seeds", "2", "--eval-episodes", "16", "--quiet"]
    p1 = run_train(*args, "--out", str(base / "a"))
    p2 = run_train(*args, "--out", str(base / "b"))
    return base, p1, p2


def test_smoke_run_writes_schema_valid_metrics(two_runs):
    base, p1, _ = two_runs
    run = base / "a"
    metrics = json.loads((run / "metrics.json").read_text())
    results.validate_metrics(metrics)
    assert metrics["env"] == "GridNav-Paper-8x8" and metrics["variant"] == "shwm-nm"
    assert metrics["seeds"] == [0, 1]
    assert set(metrics["references"]) == {"random", "oracle"}
    assert metrics["references"]["oracle"]["summary"]["success_rate"]["mean"] == 1.0
    cfg = json.loads((run / "config.json").read_text())["config"]
    assert cfg["preset"] == "smoke" and cfg["eval_episodes"] == 16
    with open(run / "history.csv") as f:
        rows = list(csv.DictReader(f))
    phases = [r["phase"] for r in rows]
    assert phases.count("pretrain") == 2 * cfg["wm_epochs"]
    assert phases.count("policy") == 2 * cfg["num_updates"]
    assert {"u_total", "u_map", "eps", "wm_u_enc", "wm_u_dyn"} <= set(rows[0])
    assert "| shwm-nm |" in p1.stdout and "| random |" in p1.stdout and "| oracle |" in p1.stdout


def test_same_command_twice_gives_identical_numbers(two_runs):
    base, _, _ = two_runs
    a = json.loads((base / "a" / "metrics.json").read_text())
    b = json.loads((base / "b" / "metrics.json").read_text())
    assert numbers(a) == numbers(b)


def test_existing_run_directory_is_not_overwritten(two_runs):
    base, _, _ = two_runs
    before = (base / "a" / "metrics.json").read_bytes()
    p = run_train("--preset", "smoke", "--num-seeds", "1", "--out", str(base / "a"), check=False)
    assert p.returncode == 2 and "exists" in p.stderr and "Traceback" not in p.stderr
    assert (base / "a" / "metrics.json").read_bytes() == before


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--variant", "nope"], "variant"),
        (["--env", "GridNav-Nope"], "env_id"),
        (["--num-seeds", "0"], "num-seeds"),
        (["--eval-episodes", "0"], "eval_episodes"),
    ],
)
def test_bad_cli_values_exit_2_with_a_message(tmp_path, args, needle):
    p = run_train(*args, "--out", str(tmp_path / "x"), check=False)
    assert p.returncode == 2, p.stderr
    assert needle in p.stderr and "Traceback" not in p.stderr
    assert not (tmp_path / "x").exists()
