"""Checkpoint/resume and failures: SIGKILL, Ctrl-C and SIGTERM (also in the middle of
pre-training) then --resume reproduce the uninterrupted metrics.json (and TensorBoard events with
every step once); corrupt or mismatching
checkpoints are refused with the run directory untouched; a NaN injected into a loss stops the run
naming the phase, update and loss terms."""

import importlib.util
import shutil
import signal

import pytest
from tb_events import assert_tb_matches_history
from train_runs import (
    SMOKE,
    TEST_CODE_VERSION,
    kill,
    load,
    run_train,
    shared_run,
    start_paused,
    tree_state,
    without_timing,
)

from shwm_jax.run import cli
from shwm_jax.run.hooks import TestHooks

ARGS = (*SMOKE, "--num-seeds", "4", "--devices", "1")


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted run (shared with test_sharding)."""
    return shared_run(tmp_path_factory, "d1-s4", *ARGS)


def test_killed_and_interrupted_run_resumes_to_the_same_metrics(tmp_path, reference):
    run = tmp_path / "run"
    # 1. SIGKILL right after the first checkpoint (phase 1 done).
    proc, _ = start_paused(*ARGS, "--out", str(run), pause_at=0)
    rc, _, _ = kill(proc, signal.SIGKILL)
    assert rc == -signal.SIGKILL
    assert (run / "checkpoints" / "0").is_dir() and not (run / "metrics.json").exists()
    # 2. Resume; Ctrl-C after the first phase-3 chunk's checkpoint (step 2): clean exit 130.
    proc, _ = start_paused("--resume", str(run), pause_at=2)
    rc, _, err = kill(proc, signal.SIGINT)
    assert rc == 130, err
    assert "--resume" in err and "Traceback" not in err
    assert not (run / "metrics.json").exists()
    # 3. Resume to the end.
    p = run_train("--resume", str(run))
    assert "resuming from checkpoint step 2 (policy, 2 updates done)" in p.stderr
    got, want = load(run / "metrics.json"), load(reference / "metrics.json")
    assert without_timing(got) == without_timing(want)
    assert (run / "history.csv").read_bytes() == (reference / "history.csv").read_bytes()
    # ... the TensorBoard events of all three processes hold every update and epoch once
    if importlib.util.find_spec("tensorboard"):
        assert_tb_matches_history(run, [0, 1, 2, 3])
    # ... and the same saved agent (bit for bit)
    import jax
    import numpy as np

    from shwm_jax import load_run

    a, b = load_run(run), load_run(reference)
    for x, y in ((a.agent_params, b.agent_params), (a.wm_params, b.wm_params)):
        assert all(jax.tree.leaves(jax.tree.map(np.array_equal, x, y)))


def test_sigterm_in_pretraining_exits_143_and_resumes_to_the_same_metrics(tmp_path, reference):
    """A cluster scheduler's preemption: SIGTERM after the first of two one-epoch pre-training chunks
    (pretrain_checkpoint_every=1; checkpoint step 1 holds the partial pre-training), exit 143, then
    --resume gives the metrics of the uninterrupted run, whose pre-training was one chunk."""
    run = tmp_path / "run"
    proc, _ = start_paused(*ARGS, "--set", "pretrain_checkpoint_every=1", "--out", str(run), pause_at=1)
    rc, _, err = kill(proc, signal.SIGTERM)
    assert rc == 143, err
    assert "SIGTERM: finishing the current step and saving a checkpoint" in err and "Traceback" not in err
    assert "after pretrain epoch 1 of 2: checkpoint step 1 is saved" in err
    assert err.strip().splitlines()[-1].endswith(f"continue with: python train.py --resume {run}")
    assert (run / "checkpoints" / "1").is_dir() and not (run / "checkpoints" / "2").exists()
    assert not (run / "metrics.json").exists()
    p = run_train("--resume", str(run))
    assert "resuming from checkpoint step 1 (pretrain, 1 of 2 epochs done)" in p.stderr
    got, want = load(run / "metrics.json"), load(reference / "metrics.json")
    assert got["config"].pop("pretrain_checkpoint_every") == 1
    want["config"].pop("pretrain_checkpoint_every")
    assert without_timing(got) == without_timing(want)
    assert (run / "history.csv").read_bytes() == (reference / "history.csv").read_bytes()


@pytest.fixture()
def copy_of_reference(tmp_path, reference):
    dst = tmp_path / "copy"
    shutil.copytree(reference, dst)
    return dst


def test_truncated_checkpoint_is_refused_and_nothing_is_touched(copy_of_reference):
    run = copy_of_reference
    latest = max(int(p.name) for p in (run / "checkpoints").iterdir() if p.name.isdigit())
    files = sorted(
        (p for p in (run / "checkpoints" / str(latest) / "state").rglob("*") if p.is_file()),
        key=lambda p: p.stat().st_size,
    )
    big = files[-1]
    big.write_bytes(big.read_bytes()[: big.stat().st_size // 2])
    before = tree_state(run)
    p = run_train("--resume", str(run), check=False)
    assert p.returncode == 2, p.stderr
    assert "cannot resume" in p.stderr and "corrupt" in p.stderr and "Traceback" not in p.stderr
    assert tree_state(run) == before


def test_checkpoint_of_another_config_is_refused(copy_of_reference, monkeypatch, capsys):
    run = copy_of_reference
    before = tree_state(run)
    monkeypatch.delenv("JAX_NUM_CPU_DEVICES", raising=False)  # cli.run_train sets it; restored afterwards
    args = cli.parse_train_args(["--resume", str(run), "--set", "eta=0.5"])
    with pytest.raises(SystemExit) as e:
        cli.run_train(args, hooks=TestHooks(code_version=TEST_CODE_VERSION))
    err = capsys.readouterr().err
    assert e.value.code == 2
    assert "another config or code version" in err and len(err.strip().splitlines()) == 1
    assert tree_state(run) == before


def test_checkpoint_of_another_code_version_is_refused(copy_of_reference, monkeypatch, capsys):
    from shwm_jax.run import checkpoint

    run = copy_of_reference
    before = tree_state(run)
    monkeypatch.delenv("JAX_NUM_CPU_DEVICES", raising=False)  # cli.run_train sets it; restored afterwards
    monkeypatch.setattr(checkpoint, "code_version", lambda: "0.0.0+src.other")
    with pytest.raises(SystemExit) as e:  # no hooks: the real code version, not the tests' pinned one
        cli.run_train(cli.parse_train_args(["--resume", str(run)]))
    assert e.value.code == 2
    assert "another config or code version" in capsys.readouterr().err
    assert tree_state(run) == before


def test_nan_in_a_loss_stops_the_run_naming_phase_update_and_term(tmp_path, monkeypatch, capsys):
    run = tmp_path / "nan"
    monkeypatch.delenv("JAX_NUM_CPU_DEVICES", raising=False)  # cli.run_train sets it; restored afterwards
    args = cli.parse_train_args([*ARGS, "--out", str(run)])
    with pytest.raises(SystemExit) as e:
        cli.run_train(args, hooks=TestHooks(nan_at_policy_update=3, code_version=TEST_CODE_VERSION))
    assert e.value.code == 3
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("error: non-finite")
    assert "phase 3 (policy)" in err and "update 3 of 4" in err and "value_loss" in err
    assert "last good checkpoint is step 2" in err
    steps = sorted(int(x.name) for x in (run / "checkpoints").iterdir() if x.name.isdigit())
    assert steps[-1] == 2 and not (run / "metrics.json").exists()
