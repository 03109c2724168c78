"""``benchmarks/accelerator.py --tiny`` on this CPU: one table, and JSON with every row finite and > 0;
``--budget-s`` skips the rows that would start after it."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "accelerator.py"


def run_bench(*args, timeout=600):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert proc.returncode == 0, (
        f"accelerator.py {args} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
    )
    return proc


def positive(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) and x > 0


def test_tiny_run_writes_every_row_finite_and_positive(tmp_path):
    out = tmp_path / "acc.json"
    proc = run_bench("--tiny", "--repeats", "2", "--out", str(out))
    res = json.loads(out.read_text())
    assert set(res) >= {
        "device",
        "commit",
        "tiny",
        "repeats",
        "budget_s",
        "env",
        "phase3",
        "paper",
        "elapsed_s",
    }
    dev = res["device"]
    assert dev["platform"] == "cpu" and dev["device_kind"] and dev["device_count"] >= 1
    assert res["tiny"] is True and res["repeats"] == 2
    assert [r["num_envs"] for r in res["env"]] == [256, 512, 1024]
    assert [r["num_envs"] for r in res["phase3"]] == [4, 16, 64]
    assert all(r["preset"] == "smoke" and r["env"] == "GridNav-Rooms-13x13" for r in res["phase3"])
    rates = [r["steps_per_s"] for r in res["env"] + res["phase3"]]
    assert all(positive(x) for x in rates), rates
    p = res["paper"]
    assert p["preset"] == "smoke" and p["num_seeds"] == 2 and positive(p["wall_s"])
    assert set(p["timing"]) >= {"compile_s", "collect_s", "pretrain_s", "policy_s", "eval_s"}
    assert all(positive(v) for k, v in p["timing"].items() if k != "compile_s")
    assert p["wall_s"] >= sum(p["timing"].values()) * 0.99  # the phases are inside the wall time
    table = proc.stdout
    assert table.count("| random-policy env steps/s") == 3 and table.count("| phase-3 env steps/s") == 3
    assert "| Algorithm 1 wall time, preset smoke | 2 seeds |" in table and "skipped" not in table


def test_rows_past_the_budget_are_skipped_not_measured(tmp_path):
    out = tmp_path / "acc.json"
    proc = run_bench("--tiny", "--budget-s", "1e-9", "--out", str(out), timeout=120)
    res = json.loads(out.read_text())
    assert [r["steps_per_s"] for r in res["env"] + res["phase3"]] == [None] * 6
    assert res["paper"]["wall_s"] is None and proc.stdout.count("skipped (budget)") == 7
