"""Seeds sharded over devices: ``--devices 2`` equals ``--devices 1`` per seed; padding of 3 seeds on 2.

Tolerance: XLA CPU does not give bit-identical results for a vmap over 4 rows (one device) and over
2 rows (each of two devices): reductions and matmuls are tiled by the batch shape, so float32 values
differ in the last bits (observed: world-model and calibration metrics up to ~3e-6 relative, the
rank correlation ``unc_err_spearman`` up to ~3e-4 absolute (near-ties swap ranks); the navigation
metrics of the greedy evaluation identical).  Compared with rtol 1e-4 (correlations: atol 2e-3).
Runs with the same rows per device (3 padded seeds vs 4 seeds on 2 devices) run the same program
and agree bitwise.
"""

import math

import numpy as np
import pytest
from train_runs import SMOKE, kill, load, shared_run, start_paused

from shwm_jax.run import results

NAV_KEYS = ("avg_reward", "success_rate", "trajectory_length", "optimal_length", "path_efficiency")


@pytest.fixture(scope="module")
def one_device(tmp_path_factory):
    return load(
        shared_run(tmp_path_factory, "d1-s4", *SMOKE, "--num-seeds", "4", "--devices", "1") / "metrics.json"
    )


@pytest.fixture(scope="module")
def two_devices(tmp_path_factory):
    return load(
        shared_run(tmp_path_factory, "d2-s4", *SMOKE, "--num-seeds", "4", "--devices", "2") / "metrics.json"
    )


CORRELATIONS = ("unc_err_pearson", "unc_err_spearman")


def close(key, a, b):
    if a is None or b is None:
        return a is b
    return math.isclose(a, b, rel_tol=1e-4, abs_tol=2e-3 if key in CORRELATIONS else 1e-6)


def test_two_devices_give_the_per_seed_results_of_one_device(one_device, two_devices):
    results.validate_metrics(two_devices)
    assert one_device["timing"]["devices"] == 1 and two_devices["timing"]["devices"] == 2
    assert one_device["seeds"] == two_devices["seeds"] == [0, 1, 2, 3]
    for a, b in zip(one_device["per_seed"], two_devices["per_seed"], strict=True):
        assert a["seed"] == b["seed"]
        bad = {k: (a["eval"][k], b["eval"][k]) for k in a["eval"] if not close(k, a["eval"][k], b["eval"][k])}
        assert not bad, f"seed {a['seed']}: {bad}"
        assert [a["eval"][k] for k in NAV_KEYS] == [b["eval"][k] for k in NAV_KEYS]
    assert one_device["references"] == two_devices["references"]


def test_three_seeds_on_two_devices_are_padded_and_the_padding_dropped(
    tmp_path_factory, two_devices, one_device
):
    run = shared_run(tmp_path_factory, "d2-s3", *SMOKE, "--num-seeds", "3", "--devices", "2")
    m = load(run / "metrics.json")
    results.validate_metrics(m)
    assert m["seeds"] == [0, 1, 2] and [e["seed"] for e in m["per_seed"]] == [0, 1, 2]
    # Same rows per device as 4 seeds on 2 devices (row 3 is a copy of row 2): the same program, bitwise.
    assert m["per_seed"] == two_devices["per_seed"][:3]
    summary = results.summarize_seeds(m["per_seed"])
    assert summary == m["summary"]
    with open(run / "history.csv") as f:
        seeds = {line.split(",")[1] for line in list(f)[1:]}
    assert seeds == {"0", "1", "2"}
    np.testing.assert_allclose(
        [e["eval"]["success_rate"] for e in m["per_seed"]],
        [e["eval"]["success_rate"] for e in one_device["per_seed"][:3]],
    )
    # the saved agent holds the 3 real rows, the padding row dropped; they equal the 4-seed run's first 3
    import jax

    from shwm_jax import load_run

    agent3 = load_run(run).agent_params
    agent4 = load_run(run.parent / "d2-s4").agent_params
    assert all(x.shape[0] == 3 for x in jax.tree.leaves(agent3))
    assert all(jax.tree.leaves(jax.tree.map(lambda a, b: np.array_equal(a, b[:3]), agent3, agent4)))


def test_padding_layout_helpers():
    from shwm_jax.run import sharding

    mesh = sharding.SeedMesh(1)
    assert mesh.padded(3) == 3 and mesh.local_row_ids(3) == [0, 1, 2]
    x = {"a": np.arange(3)}
    assert sharding.pad_rows(x, 4)["a"].tolist() == [0, 1, 2, 2]
    arr = mesh.put(np.arange(6).reshape(3, 2))
    assert mesh.local_rows(arr).tolist() == [[0, 1], [2, 3], [4, 5]]


@pytest.mark.parametrize("rows", [1, 5])
def test_default_cpu_devices_is_one_per_core_at_most_rows(rows):
    """``auto_cpu_devices`` (train.py's and experiments' default): min(usable cores, rows) devices,
    unless JAX_NUM_CPU_DEVICES is already set."""
    import os
    import subprocess
    import sys

    from shwm_jax.run import sharding

    code = (
        "import sys; from shwm_jax.run import sharding; n = sharding.auto_cpu_devices(int(sys.argv[1])); "
        "import jax; print(n, jax.local_device_count())"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_NUM_CPU_DEVICES", "XLA_FLAGS")}
    env["JAX_PLATFORMS"] = "cpu"
    out = subprocess.run([sys.executable, "-c", code, str(rows)], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    want = min(sharding.usable_cores(), rows)
    assert out.stdout.split() == [str(want), str(want)]
    env["JAX_NUM_CPU_DEVICES"] = "3"  # an explicit choice wins
    out = subprocess.run([sys.executable, "-c", code, str(rows)], env=env, capture_output=True, text=True)
    assert out.stdout.split() == ["3", "3"], out.stderr


def test_cap_devices_at_the_rows(capsys):
    from shwm_jax.run import sharding

    assert sharding.cap_devices(None, 2) is None and sharding.cap_devices(2, 2) == 2
    assert sharding.cap_devices(1, 5) == 1 and capsys.readouterr().err == ""
    assert sharding.cap_devices(99, 2) == 2
    assert capsys.readouterr().err == "--devices 99 capped at 2 (the number of rows)\n"
    assert sharding.cap_devices(8, 5, processes=2) == 3  # per process: ceil(5 / 2)
    assert "capped at 3 (the number of rows per process: 5 over 2)" in capsys.readouterr().err


def test_the_rows_of_a_plan_are_sweep_points_x_seeds_of_the_largest_group(tmp_path):
    from shwm_jax.run import cli
    from shwm_jax.run.plan import make_plan, plan_rows

    def rows(*argv):
        return plan_rows(make_plan(cli.parse_train_args(["--preset", "smoke", *argv])))

    assert rows("--num-seeds", "3", "--out", str(tmp_path / "a")) == 3
    assert rows("--num-seeds", "3", "--sweep", "eta=0,0.1", "--out", str(tmp_path / "b")) == 6
    # ensemble sizes are static: two groups of 2 points each
    sweep = ["--sweep", "ensemble=2,3 eta=0,0.1"]
    assert rows("--num-seeds", "2", *sweep, "--out", str(tmp_path / "c")) == 4


def test_devices_beyond_the_rows_are_capped_with_a_notice(tmp_path):
    """``--devices 99 --num-seeds 2`` runs on 2 devices (not 99, padding 2 rows to 99) and says so."""
    run = tmp_path / "run"
    proc, lines = start_paused(*SMOKE, "--num-seeds", "2", "--devices", "99", "--out", str(run), pause_at=0)
    kill(proc)
    assert "--devices 99 capped at 2 (the number of rows)\n" in lines, "".join(lines)
    cfg = load(run / "config.json")
    assert cfg["devices"] == 2 and cfg["args"]["devices"] == 2
