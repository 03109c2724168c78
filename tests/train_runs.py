"""Helpers for the tests that run ``train.py`` in subprocesses (sharding, resume, sweeps).

Every run uses the smoke preset with 16 evaluation episodes and 4 rows (seeds x sweep points) on
one device or on two (CPU) devices, so the whole set compiles only two program sets (one per
mesh size); the persistent XLA cache of ``conftest.py`` is shared with the subprocesses.
``shared_run`` caches a finished run directory for the whole test session (across modules).
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ("--preset", "smoke", "--eval-episodes", "16", "--quiet")
# The shared 2-point learning-rate sweep (test_sweep, test_tensorboard): name, then train.py arguments.
SWEEP_LR_RUN = ("sweep-lr", *SMOKE, "--num-seeds", "2", "--devices", "1", "--sweep", "ppo.lr=1e-4,3e-4")


def train_cmd(*args) -> list[str]:
    return [sys.executable, str(ROOT / "train.py"), *args]


# Pin the code version recorded in checkpoints, so that edits of the source tree made while the tests
# run (by other people working in the same checkout) do not invalidate the tests' own checkpoints:
# the environment of the train.py subprocesses, and the hooks of in-process runs.
CODE_VERSION = {"SHWM_CODE_VERSION": "tests"}
TEST_CODE_VERSION = CODE_VERSION["SHWM_CODE_VERSION"]


def run_train(*args, env: dict | None = None, check: bool = True, timeout: float = 900):
    full_env = {**os.environ, **CODE_VERSION, **(env or {})}
    proc = subprocess.run(
        train_cmd(*args), cwd=ROOT, env=full_env, capture_output=True, text=True, timeout=timeout
    )
    if check and proc.returncode != 0:
        raise AssertionError(
            f"train.py {' '.join(args)} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
        )
    return proc


def shared_run(tmp_path_factory, name: str, *args, env: dict | None = None) -> Path:
    """``train.py *args --out <session dir>/<name>``, run once per test session (stderr in ``stderr.txt``).

    Under pytest-xdist every worker has its own base temp directory inside the session's; the runs
    live in the session's, and a lock file per run makes the first worker that needs it run it
    while the others wait and reuse it."""
    base = tmp_path_factory.getbasetemp()
    root = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "shared-runs"
    root.mkdir(parents=True, exist_ok=True)
    out = root / name
    with open(root / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (out / "metrics.json").exists() and not (out / "sweep.json").exists():
            proc = run_train(*args, "--out", str(out), env=env)
            (out / "stderr.txt").write_text(proc.stderr)
    return out


def load(path: Path) -> dict:
    return json.loads(Path(path).read_text())


def without_timing(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if k != "timing"}


def start_paused(*args, pause_at: int, env: dict | None = None, timeout: float = 900):
    """Start train.py with the pause hook; return the process once it has saved step ``pause_at``."""
    full_env = {**os.environ, **CODE_VERSION, **(env or {}), "SHWM_TEST_PAUSE_AT_STEP": str(pause_at)}
    proc = subprocess.Popen(
        train_cmd(*args), cwd=ROOT, env=full_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    want = f"paused after checkpoint step {pause_at}"
    lines = []
    deadline = time.monotonic() + timeout
    for line in proc.stderr:
        lines.append(line)
        if want in line:
            return proc, lines
        if time.monotonic() > deadline:
            break
    proc.kill()
    out, err = proc.communicate()
    raise AssertionError(
        f"train.py never paused at step {pause_at} (rc {proc.returncode}):\n{''.join(lines)}{err}"
    )


def kill(proc, sig=signal.SIGKILL) -> tuple[int, str, str]:
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=300)
    return proc.returncode, out, err


def tree_state(root: Path) -> dict[str, str]:
    """Relative path -> sha256 of every file under ``root`` (directories as 'dir')."""
    state = {}
    for p in sorted(Path(root).rglob("*")):
        rel = str(p.relative_to(root))
        state[rel] = "dir" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
    return state
