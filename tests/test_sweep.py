"""Sweeps: numeric keys are traced leaves (one compilation for every point), the product x seeds gives
one metrics.json per point, and sweep/override parsing rejects bad keys and values."""

import pytest
from train_runs import SMOKE, SWEEP_LR_RUN, load, shared_run

from shwm_jax.core.config import get_preset
from shwm_jax.run import results, sweep


@pytest.fixture(scope="module")
def sweep_run(tmp_path_factory):
    # JAX_LOG_COMPILES: JAX itself logs "Compiling jit(<fn>)" for every compilation (cache hits included).
    return shared_run(tmp_path_factory, *SWEEP_LR_RUN, env={"JAX_LOG_COMPILES": "1"})


def test_sweep_of_two_values_and_two_seeds_compiles_once_and_gives_four_results(sweep_run):
    s = load(sweep_run / "sweep.json")
    assert [p["assign"] for p in s["points"]] == [{"policy_lr": 1e-4}, {"policy_lr": 3e-4}]
    assert len(s["groups"]) == 1
    compiles = s["groups"][0]["compiles"]
    # phase 2 is pretrain_init, one chunk of the smoke preset's 2 epochs, and the test metrics
    phase2 = {"pretrain_init", "pretrain2", "pretrain_metrics"}
    assert set(compiles) == {"collect", *phase2, "init_policy", "chunk2", "eval"}
    assert all(n == 1 for n in compiles.values()), compiles
    # JAX's own count: every phase program was compiled exactly once for the 2 points x 2 seeds
    log = (sweep_run / "stderr.txt").read_text()
    fns = ("collect_row", "pretrain_init_row", "_pretrain_epochs_fn", "pretrain_metrics_row", "init_row")
    for fn in (*fns, "_chunk_fn", "eval_row"):
        assert log.count(f"Compiling jit({fn})") == 1, fn
    per_point = [load(sweep_run / p["dir"] / "metrics.json") for p in s["points"]]
    for m, lr in zip(per_point, (1e-4, 3e-4), strict=True):
        results.validate_metrics(m)
        assert m["seeds"] == [0, 1] and m["config"]["policy_lr"] == lr
    assert sum(len(m["per_seed"]) for m in per_point) == 4
    assert (sweep_run / "summary.md").read_text().count("| ppo.lr=") == 0  # labels use field names
    assert "| policy_lr=1e-4 |" in (sweep_run / "summary.md").read_text()
    # the learning rate is really per row: the two points' PPO histories differ
    h = [(sweep_run / p["dir"] / "history.csv").read_text() for p in s["points"]]
    assert h[0] != h[1]


def test_every_sweep_point_saves_its_agent(sweep_run):
    """points/<p>/agent/ per point (a point directory loads like a run); the sweep root has none."""
    import jax
    import numpy as np

    from shwm_jax import load_run
    from shwm_jax.run.saved_agent import AgentLoadError

    points = load(sweep_run / "sweep.json")["points"]
    runs = [load_run(sweep_run / p["dir"]) for p in points]
    for run, p in zip(runs, points, strict=True):
        assert run.seeds == [0, 1] and run.config.policy_lr == p["assign"]["policy_lr"]
    same = jax.tree.map(np.array_equal, runs[0].agent_params, runs[1].agent_params)
    assert not all(jax.tree.leaves(same["policy"]))  # trained with their own learning rates
    assert not (sweep_run / "agent").exists()
    with pytest.raises(AgentLoadError, match="is a sweep of 2 points"):
        load_run(sweep_run)


def test_a_sweep_point_equals_the_plain_run_of_its_config(sweep_run, tmp_path_factory):
    """Point 0 (the default lr) for seeds 0, 1 sits in rows 0, 1 of the same 4-row program as the plain
    4-seed run: bitwise equal."""
    plain = load(
        shared_run(tmp_path_factory, "d1-s4", *SMOKE, "--num-seeds", "4", "--devices", "1") / "metrics.json"
    )
    point0 = load(sweep_run / load(sweep_run / "sweep.json")["points"][0]["dir"] / "metrics.json")
    assert point0["per_seed"] == plain["per_seed"][:2]


def test_parsing_keys_aliases_and_values():
    axes = sweep.parse_sweep(["ppo.lr=1e-4,3e-4 eta=0,0.01"])
    assert [(a.name, a.values) for a in axes] == [("policy_lr", [1e-4, 3e-4]), ("eta", [0.0, 0.01])]
    assert sweep.parse_sweep(["ensemble=1,2", "map-size=17"])[1].name == "map_size"
    pts = sweep.points(axes)
    assert len(pts) == 4 and pts[1].assign == {"policy_lr": 1e-4, "eta": 0.01}
    assert sweep.parse_set(["wm_lr=1e-3", "variant=no-map"]) == {"wm_lr": 1e-3, "variant": "no-map"}
    for bad, needle in (
        (["foo=1,2"], "unknown"),
        (["eta="], "comma-separated"),
        (["eta=a,b"], "a number"),
        (["ensemble_size=1.5"], "an integer"),
        (["preset=smoke"], "--preset"),
        (["eta"], "KEY=V1,V2"),
        (["eta=0,0"], "distinct"),
    ):
        with pytest.raises(sweep.SweepError, match=needle):
            sweep.parse_sweep(bad)


def test_numeric_points_share_a_group_shape_changing_points_do_not():
    base = get_preset("smoke")
    cfgs = [
        base.replace(policy_lr=1e-4),
        base.replace(policy_lr=3e-4, eta=0.0),
        base.replace(ensemble_size=2),
        base.replace(ensemble_size=2, eta=0.5),
        base.replace(map_size=19),
    ]
    assert sweep.groups(cfgs) == [[0, 1], [2, 3], [4]]
