"""TensorBoard scalars (``shwm_jax.run.tblog``): train.py writes history.csv's values per seed to
``<run>/tb/seed_<s>/`` (a sweep: per point), ``--no-tensorboard`` writes none, and a failing writer
warns once without stopping anything."""

from __future__ import annotations

import numpy as np
import pytest
from tb_events import assert_tb_matches_history, read_scalars
from train_runs import SMOKE, SWEEP_LR_RUN, load, run_train, shared_run

from shwm_jax.run import tblog

pytest.importorskip("tensorboard")


def test_train_writes_history_csv_values_per_seed(tmp_path_factory):
    run = shared_run(tmp_path_factory, "d1-s4", *SMOKE, "--num-seeds", "4", "--devices", "1")
    events = assert_tb_matches_history(run, [0, 1, 2, 3])
    cfg = load(run / "config.json")["config"]
    for ev in events.values():  # per PPO update and per pre-training epoch, with the U_* terms
        assert sorted(ev["policy/u_total"]) == list(range(1, cfg["num_updates"] + 1))
        assert sorted(ev["pretrain/val_loss"]) == list(range(1, cfg["wm_epochs"] + 1))
        assert {"policy/u_enc", "policy/u_dyn", "policy/u_map", "policy/entropy"} <= set(ev)
    # the seeds are different TensorBoard runs with different numbers
    assert events[0]["policy/episode_return"] != events[1]["policy/episode_return"]


def test_sweep_writes_one_tensorboard_dir_per_point(tmp_path_factory):
    run = shared_run(tmp_path_factory, *SWEEP_LR_RUN, env={"JAX_LOG_COMPILES": "1"})
    points = sorted((run / "points").iterdir())
    assert len(points) == 2 and not (run / tblog.TB_DIR).exists()
    for p in points:
        assert_tb_matches_history(p, [0, 1])


def test_no_tensorboard_writes_no_tb_dir(tmp_path):
    out = tmp_path / "run"
    run_train(
        *SMOKE,
        "--num-seeds",
        "4",
        "--devices",
        "1",
        "--no-checkpoints",
        "--no-tensorboard",
        "--out",
        str(out),
    )
    assert (out / "metrics.json").exists() and (out / "history.csv").exists()
    assert not (out / tblog.TB_DIR).exists()
    assert load(out / "config.json")["args"]["tensorboard"] is False


def _chunk(values):  # {key: [rows=2, updates]} as the runner's on_chunk gets them
    return {"episode_return": np.asarray(values, np.float32), "hist": np.zeros((2, len(values[0]), 3))}


def test_writes_chunks_skips_non_finite_and_resumed_updates(tmp_path):
    log = tblog.TBLog([tmp_path / "tb" / "seed_0", tmp_path / "tb" / "seed_5"], resumed_updates=1)
    log.chunk(2, _chunk([[1.0, 2.0], [np.nan, 4.0]]), env_steps_per_s=100.0)
    log.chunk(3, _chunk([[3.0], [np.inf]]), env_steps_per_s=None)
    log.finish({"val_loss": np.asarray([[0.5, 0.25], [0.75, np.nan]])})
    a, b = read_scalars(tmp_path / "tb" / "seed_0"), read_scalars(tmp_path / "tb" / "seed_5")
    assert a["policy/episode_return"] == {2: 2.0, 3: 3.0}  # update 1 was logged before the resume
    assert b["policy/episode_return"] == {2: 4.0}  # NaN and inf left out
    assert a["policy/hist_2"] == {2: 0.0, 3: 0.0}  # [rows, updates, k] -> hist_0 .. hist_{k-1}
    assert a["perf/env_steps_per_s"] == {2: 100.0}
    assert a["pretrain/val_loss"] == {1: 0.5, 2: 0.25} and b["pretrain/val_loss"] == {1: 0.75}


def test_pretrain_written_at_phase_end_is_not_written_again(tmp_path):
    log = tblog.TBLog([tmp_path / "s"])
    log.phase_end("collect", {"seconds": 1.0})
    log.phase_end("pretrain", {"seconds": 1.0, "history": {"val_loss": np.asarray([[1.0, 2.0]])}})
    log.finish({"val_loss": np.asarray([[9.0, 9.0]])})
    assert read_scalars(tmp_path / "s")["pretrain/val_loss"] == {1: 1.0, 2: 2.0}


def test_a_failing_writer_warns_once_and_the_run_goes_on(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    warnings = []
    log = tblog.TBLog([blocker / "tb" / "seed_0"], warn=warnings.append)
    for done in (1, 2):
        log.chunk(done, {"x": np.ones((1, 1))}, 10.0)
    log.finish({"val_loss": np.ones((1, 2))})
    assert len(warnings) == 1 and "TensorBoard logging is off" in warnings[0]
    assert not log.enabled and blocker.read_text() == "not a directory"


def test_disabled_log_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    log = tblog.TBLog(None)
    log.chunk(1, {"x": np.ones((1, 1))}, 1.0)
    log.finish({"val_loss": np.ones((1, 1))})
    assert not log.enabled and list(tmp_path.iterdir()) == []
