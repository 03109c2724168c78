"""End to end: ``train.py --preset smoke`` writes a schema-valid run directory, deterministically."""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from shwm_jax.run import cli, results, rundir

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
    return (
        [(e["eval"], e["eval_sampled"]) for e in metrics["per_seed"]],
        metrics["summary"],
        metrics["summary_sampled"],
    )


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
    assert "| random |" in p1.stdout and "| oracle |" in p1.stdout
    assert "| shwm-nm (greedy) |" in p1.stdout and "| shwm-nm (sampled) |" in p1.stdout
    assert "(sampled) = actions drawn from π" in p1.stdout and "(greedy) = argmax of π" in p1.stdout
    # the trained agent is saved, and the run ends with the next commands, run directory filled in
    assert (run / "agent" / "0").is_dir()
    assert f"shwm-evaluate {run}" in p1.stdout and f"--replay {run / 'replay.gif'}" in p1.stdout
    assert "--env GridNav-PO-8x8" in p1.stdout and "preset paper reproduces" not in p1.stdout


def test_default_is_the_full_preset_and_paper_is_one_flag_away():
    assert cli.TrainArgs().preset == "full" and cli.TrainArgs().num_seeds == 5
    assert cli.TrainArgs().env == "GridNav-Paper-8x8" and cli.TrainArgs().variant == "shwm-nm"
    assert cli.parse_train_args(["--preset", "paper"]).preset == "paper"
    note = rundir.PAPER_PRESET_NOTE
    assert "paper's own budget" in note and "below the random policy" in note


def test_smoke_run_records_greedy_and_sampled_evaluations(two_runs):
    base, _, _ = two_runs
    metrics = json.loads((base / "a" / "metrics.json").read_text())
    eps = 16
    for entry in metrics["per_seed"]:
        ev, ev_s = entry["eval"], entry["eval_sampled"]
        assert set(ev_s) == set(results.SAMPLED_EVAL_KEYS)
        assert set(results.EVAL_KEYS) <= set(ev)
        for block in (ev, ev_s):
            # GridNav episodes end at the goal or at the step limit: every failure is a timeout
            assert block["success_rate"] + block["timeout_rate"] == pytest.approx(1.0, abs=1e-6)
            # fractions of 16 episodes
            assert block["success_rate"] * eps == pytest.approx(round(block["success_rate"] * eps), abs=1e-4)
            assert 0.0 < block["u_enc"] and 0.0 <= block["u_map"] <= 1.0
        assert ev_s != {k: ev[k] for k in ev_s}  # an evaluation of its own
    assert set(metrics["summary_sampled"]) == set(results.SAMPLED_EVAL_KEYS)
    assert "timeout_rate" in metrics["summary"]
    for name in ("random", "oracle"):
        ref = metrics["references"][name]
        assert "timeout_rate" in ref["summary"]
        for e in ref["per_seed"]:
            assert e["eval"]["success_rate"] + e["eval"]["timeout_rate"] == pytest.approx(1.0)
    assert metrics["references"]["oracle"]["summary"]["timeout_rate"]["mean"] == 0.0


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
