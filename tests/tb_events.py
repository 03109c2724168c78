"""Read a run's TensorBoard events back (``tensorboard``'s event accumulator) and compare them with its
``history.csv`` (``shwm_jax.run.tblog``)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

from shwm_jax.run import tblog


def read_scalars(run_dir: Path) -> dict[str, dict[int, float]]:
    """``{tag: {step: value}}`` of every event file in ``run_dir`` (one TensorBoard run)."""
    from tensorboard.backend.event_processing import event_accumulator as ea

    acc = ea.EventAccumulator(str(run_dir), size_guidance={ea.SCALARS: 0})
    acc.Reload()
    out: dict[str, dict[int, float]] = {}
    for tag in acc.Tags()["scalars"]:
        steps = out.setdefault(tag, {})
        for e in acc.Scalars(tag):
            assert e.step not in steps, f"{run_dir}: {tag} step {e.step} written twice"
            steps[e.step] = e.value
    return out


def history_as_tags(history_csv: Path) -> dict[int, dict[str, dict[int, float]]]:
    """``{seed: {tag: {step: value}}}`` of ``history.csv``: ``pretrain/<key>`` for its ``wm_<key>``
    columns of the pre-training rows, ``policy/<column>`` for the PPO rows; empty and non-finite cells
    left out."""
    out: dict[int, dict[str, dict[int, float]]] = {}
    with open(history_csv) as f:
        for row in csv.DictReader(f):
            seed, step, pre = int(row["seed"]), int(row["step"]), row["phase"] == "pretrain"
            tags = out.setdefault(seed, {})
            for col, cell in row.items():
                if col in ("phase", "seed", "step") or cell in ("", None):
                    continue
                x = float(cell)
                if not math.isfinite(x):
                    continue
                tag = f"pretrain/{col.removeprefix('wm_')}" if pre else f"policy/{col}"
                tags.setdefault(tag, {})[step] = x
    return out


def assert_tb_matches_history(base: Path, seeds) -> dict[int, dict[str, dict[int, float]]]:
    """Every value of ``base/history.csv`` is in ``base/tb/seed_<s>/`` under its tag and step (as float32),
    for every seed of ``seeds`` and no other; every seed has PPO and env-steps/s scalars.  Returns the
    events read, per seed."""
    hist = history_as_tags(Path(base) / "history.csv")
    assert sorted(hist) == sorted(seeds)
    tb_root = Path(base) / tblog.TB_DIR
    assert sorted(p.name for p in tb_root.iterdir()) == sorted(f"seed_{s}" for s in seeds)
    events = {}
    for s in seeds:
        ev = read_scalars(tblog.seed_dir(base, s))
        want = hist[s]
        assert any(t.startswith("policy/") for t in want)
        for tag, steps in want.items():
            assert tag in ev, f"seed {s}: {tag} missing from the TensorBoard events"
            assert sorted(ev[tag]) == sorted(steps), (s, tag)
            for step, x in steps.items():
                # TensorBoard stores float32; history.csv the float32 value printed as a float64
                assert math.isclose(ev[tag][step], x, rel_tol=1e-6, abs_tol=1e-30), (s, tag, step)
        rate = ev["perf/env_steps_per_s"]
        assert rate and all(v > 0 for v in rate.values())
        assert max(rate) == max(want["policy/episode_return"])  # the last update of the last chunk
        events[s] = ev
    return events
