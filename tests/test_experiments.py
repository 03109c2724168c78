"""``python -m shwm_jax experiments`` (``shwm-experiments``) end to end at the smoke budget (two variants +
references), and its argument handling.

One sweep per session (``smoke`` preset, 4 seeds, 16 evaluation episodes: the shapes the train.py tests use,
so the persistent XLA cache of ``conftest.py`` serves both), restricted to ``shwm-nm`` and ``no-map``; the
other table rows must then read "not run".
"""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from tb_events import assert_tb_matches_history

from shwm_jax.analysis import report
from shwm_jax.run import cli, experiments, results, world_model_store

ROOT = Path(__file__).resolve().parents[1]
ARGS = (
    "--preset",
    "smoke",
    "--num-seeds",
    "4",
    "--eval-episodes",
    "16",
    "--variants",
    "shwm-nm",
    "no-map",
    "--trajectory-candidates",
    "2",
    "--quiet",
)
FIGURES = [name for name, _, _ in report.FIGURES]


def _run_experiments(*argv, timeout=1200):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run(
        [sys.executable, "-m", "shwm_jax", "experiments", *argv],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("experiments") / "smoke"
    proc = _run_experiments(*ARGS, "--out", str(out))
    assert proc.returncode == 0, f"experiments failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
    return out, proc


def load(path: Path) -> dict:
    return json.loads(Path(path).read_text())


def test_writes_the_whole_directory(sweep):
    out, proc = sweep
    for rel in (
        "experiment.json",
        "report.md",
        "headline.md",
        "runs/references.json",
        "table5_variants.csv",
        *(f"table{n}.{ext}" for n in (3, 4, 5) for ext in ("md", "csv")),
        *(
            f"runs/{v}/{f}"
            for v in ("shwm-nm", "no-map")
            for f in ("metrics.json", "history.csv", "config.json")
        ),
    ):
        assert (out / rel).is_file() and (out / rel).stat().st_size > 0, rel
    assert not (out / "runs" / "no-bonus").exists()
    # one pre-training (no-map shares shwm-nm's), kept for --append: its world models and record
    assert [p.suffix for p in sorted((out / "pretrained").iterdir())] == [".json", ".npz"]
    for name in FIGURES:
        data = (out / "figures" / name).read_bytes()
        assert data.startswith(b"\x89PNG\r\n\x1a\n") and len(data) > 5000, name
    assert "report:" in proc.stdout and "SHWM-NM" in proc.stdout  # the headline is printed


def test_metrics_follow_the_schema(sweep):
    out, _ = sweep
    for v in ("shwm-nm", "no-map"):
        m = load(out / "runs" / v / "metrics.json")
        results.validate_metrics(m)
        assert m["variant"] == v and m["seeds"] == [0, 1, 2, 3] and m["config"]["eval_episodes"] == 16
        for p in m["per_seed"]:
            assert {"ece_scaled", "nll_scaled", "variance_scale"} <= set(p["eval"])
            assert set(p["eval_sampled"]) == set(results.SAMPLED_EVAL_KEYS)
            for block in (p["eval"], p["eval_sampled"]):  # GridNav: every failure is a timeout
                assert block["success_rate"] + block["timeout_rate"] == pytest.approx(1.0, abs=1e-6)
        assert set(m["summary_sampled"]) == set(results.SAMPLED_EVAL_KEYS)
        assert set(m["references"]) == {"random", "oracle"}
        assert m["timing"]["total_s"] > 0 and m["timing"]["env_steps"] == 4 * 4 * 16 * 4
    refs = load(out / "runs" / "references.json")
    assert refs["oracle"]["summary"]["success_rate"]["mean"] == 1.0


def test_experiment_json_records_provenance_and_timing(sweep):
    out, _ = sweep
    e = load(out / "experiment.json")
    cmd = e["command"]
    assert cmd.startswith("python -m shwm_jax.experiments --tables 3 4 5 --preset smoke")
    assert "--env GridNav-Paper-8x8" in cmd
    assert "--num-seeds 4 --seed 0 --eval-episodes 16 --variants shwm-nm no-map" in cmd
    assert e["variants"] == ["shwm-nm", "no-map"] and e["failed"] == {} and e["figure_errors"] == {}
    assert set(e["timing"]["variants"]) == {"shwm-nm", "no-map"}
    assert all(t["wall_s"] > 0 for t in e["timing"]["variants"].values())
    assert e["timing"]["total_s"] >= sum(t["wall_s"] for t in e["timing"]["variants"].values())
    assert e["versions"]["jax"] and e["finished"]
    assert e["trajectory"]["candidates"] == 2 and e["trajectory"]["seed"] == 0


def test_no_map_reuses_the_shwm_nm_world_model(sweep):
    out, _ = sweep
    t = load(out / "experiment.json")["timing"]["variants"]
    assert t["shwm-nm"]["pretrain_shared_with"] is None and t["shwm-nm"]["pretrain_s"] > 0
    assert t["no-map"]["pretrain_shared_with"] == "shwm-nm" and t["no-map"]["pretrain_s"] == 0
    a, b = (load(out / "runs" / v / "metrics.json")["per_seed"] for v in ("shwm-nm", "no-map"))
    for ra, rb in zip(a, b, strict=True):
        for k in ("recon_mse", "latent_mse", "reward_mse"):
            assert ra["eval"][k] == rb["eval"][k]
        assert ra["eval"]["u_map"] != rb["eval"]["u_map"]  # phase 3 is the variant's own (no-map: 0)


def test_each_variant_writes_its_history_as_tensorboard_scalars_per_seed(sweep):
    """runs/<variant>/tb/seed_<s>/ holds history.csv's values; no-map, whose phases 1-2 are shwm-nm's,
    gets the shared pre-training's per-epoch scalars too."""
    pytest.importorskip("tensorboard")
    out, _ = sweep
    events = {v: assert_tb_matches_history(out / "runs" / v, [0, 1, 2, 3]) for v in ("shwm-nm", "no-map")}
    for s in range(4):
        a, b = events["shwm-nm"][s], events["no-map"][s]
        assert a["pretrain/val_loss"] and a["pretrain/val_loss"] == b["pretrain/val_loss"]
        assert a["policy/u_map"] != b["policy/u_map"]


@pytest.mark.parametrize("variant", ["no-map", "no-uncertainty-propagation", "no-bonus"])
def test_pretrain_signature_shares_exactly_what_phases_1_2_compute(variant):
    """Variants with the shwm-nm signature pre-train bit-identically; the others have their own."""
    import jax

    from shwm_jax.core import algorithm
    from shwm_jax.core.config import get_preset

    base = get_preset("smoke", collect_episodes=8, wm_epochs=1)
    cfg = base.for_variant(variant)
    assert algorithm.pretrain_signature(cfg) == algorithm.pretrain_signature(base)
    for other in ("no-ensemble", "deterministic-latent"):
        assert algorithm.pretrain_signature(base.for_variant(other)) != algorithm.pretrain_signature(base)

    def phases12(c):
        ks = algorithm.phase_keys(jax.random.PRNGKey(3))
        return algorithm.phase2(ks.pretrain, algorithm.phase1(ks.collect, c), c)

    got, want = jax.jit(phases12, static_argnums=())(cfg), jax.jit(phases12)(base)
    leaves = jax.tree.leaves(jax.tree.map(lambda x, y: bool(np.array_equal(x, y)), got, want))
    assert leaves and all(leaves)


def test_tables_mark_rows_not_run_and_match_the_metrics(sweep):
    out, _ = sweep
    md3 = (out / "table3.md").read_text()
    assert md3.count("not run") >= 2 * len(report.T3_METRICS)  # deterministic-latent and no-ensemble
    m = load(out / "runs" / "shwm-nm" / "metrics.json")
    rows = {r["row"]: r for r in report.table3(report.load_run(out))[1]}
    assert rows["shwm-nm"]["success_rate_mean"] == pytest.approx(m["summary"]["success_rate"]["mean"])
    sampled = m["summary_sampled"]["success_rate"]["mean"]
    assert rows["shwm-nm"]["sampled_success_rate_mean"] == pytest.approx(sampled)
    assert rows["random"]["sampled_success_rate_mean"] is None  # a reference policy: one evaluation
    assert "Sampled success %" in md3 and "`eval_sampled`" in md3
    assert rows["random"]["status"] == "ok" and rows["no-ensemble"]["status"] == "not run"
    text = (out / "report.md").read_text()
    assert e_cmd(out) in text and "Total wall-clock" in text and "## Table 5" in text
    for name in FIGURES:
        assert f"(figures/{name})" in text


def e_cmd(out):
    return load(out / "experiment.json")["command"]


def test_report_rebuilds_identically_from_the_json(sweep, tmp_path):
    out, _ = sweep
    before = {n: (out / f"table{n}.csv").read_text() for n in (3, 4, 5)}
    assert cli.report_main([str(out)]) == 0
    assert {n: (out / f"table{n}.csv").read_text() for n in (3, 4, 5)} == before


def test_recorded_episode_is_consistent(sweep):
    out, _ = sweep
    ep = dict(np.load(out / "artifacts" / "episode.npz"))
    pos, t = ep["pos"], len(ep["u_total"])
    assert pos.shape == (t + 1, 2) and ep["map_uncertainty"].shape[0] == t
    assert np.all(np.abs(np.diff(pos, axis=0)).sum(axis=1) <= 1)  # one move (or none) per step
    assert not ep["walls"][pos[:, 0], pos[:, 1]].any()
    info = load(out / "experiment.json")["trajectory"]
    if info["success"]:
        assert tuple(pos[-1]) == tuple(ep["goal"])
    # the map's uncertainty fell below its initial 1 exactly at the visited cells (start-relative frame)
    ms = ep["map_uncertainty"].shape[-1]
    visited = np.zeros((ms, ms), bool)
    cells = pos[:t] + (ms // 2 - ep["start"])
    visited[cells[:, 0], cells[:, 1]] = True
    u = ep["map_uncertainty"][-1]
    assert np.all(u[visited] < 1.0) and np.all(u[~visited] == 1.0)
    # the empty map reads U_map = 1 on the first step; afterwards the (pooled) read is live
    assert ep["u_total"][0] == pytest.approx(1.0)
    if t > 2:
        assert ep["u_total"][1:].min() < 0.95
    assert ep["obs"].shape == ep["recon"].shape and ep["obs"].shape[0] == min(8, t)


# ----------------------------------------------------------------------------- arguments (no training)
def test_variants_for_tables():
    assert experiments.variants_for([3]) == [
        "shwm-nm", "no-map", "no-ensemble", "deterministic-latent", "ppo-mlp", "ppo-gru",
    ]  # fmt: skip
    assert experiments.variants_for([5]) == ["shwm-nm"]
    assert len(experiments.variants_for([3, 4, 5])) == 8  # six of the paper's rows + two baselines
    assert experiments.variants_for([3, 4, 5], ["no-map", "shwm-nm"]) == ["shwm-nm", "no-map"]


def test_canonical_command_round_trips():
    args = cli.parse_experiments_args(
        [
            "--preset",
            "smoke",
            "--tables",
            "4",
            "3",
            "--variants",
            "no-map",
            "--set",
            "eta=0.02",
            "--out",
            "/tmp/x y",
            "--no-keep-world-models",
            "--no-tensorboard",
        ]
    )
    cmd = args.canonical_command()
    assert shlex.split(cmd)[:3] == ["python", "-m", "shwm_jax.experiments"]
    again = cli.parse_experiments_args(shlex.split(cmd)[3:])
    assert vars(again) == vars(args) and args.tables == [3, 4] and not again.keep_world_models
    assert not again.tensorboard and cli.parse_experiments_args([]).tensorboard
    assert cli.parse_experiments_args([]).keep_world_models
    assert cli.parse_experiments_args([]).out == "results/gridnav-paper-8x8-5k"
    po = ["--preset", "full", "--env", "GridNav-PO-8x8"]
    assert cli.parse_experiments_args(po).out == "results/gridnav-po-8x8-480k"
    mem = ["--preset", "rooms", "--env", "MiniGrid-Memory-S8", "--set", "num_updates=100"]
    assert cli.parse_experiments_args(mem).out == "results/minigrid-memory-s8-1.28m"
    grid = [*mem, "observation=grid"]  # a MiniGrid table of the grid frame says so in its name
    assert cli.parse_experiments_args(grid).out == "results/minigrid-memory-s8-1.28m-grid-frame"


@pytest.mark.parametrize(
    "argv, msg",
    [
        (["--variants", "random"], "is not a variant"),
        (["--num-seeds", "0"], "--num-seeds 0"),
        (["--env", "Nope"], "is not an environment"),
        (["--eval-episodes", "0"], "--eval-episodes 0"),
    ],
)
def test_bad_arguments_exit_2(argv, msg, capsys):
    with pytest.raises(SystemExit) as e:
        cli.parse_experiments_args(argv)
    assert e.value.code == 2 and msg in capsys.readouterr().err


def test_existing_output_directory_needs_overwrite(tmp_path, capsys):
    (tmp_path / "keep.txt").write_text("x")
    args = cli.parse_experiments_args(["--out", str(tmp_path)])
    with pytest.raises(SystemExit) as e:
        experiments.prepare_out(args)
    assert e.value.code == 2 and "--overwrite" in capsys.readouterr().err
    args.overwrite = True
    assert experiments.prepare_out(args) == tmp_path and (tmp_path / "keep.txt").exists()


def _with_variants(*variants):
    i = ARGS.index("--variants")
    return (*ARGS[:i], "--variants", *variants, *ARGS[i + 3 :])


def test_append_adds_a_variant_and_keeps_the_others(sweep, tmp_path):
    src, _ = sweep
    out = tmp_path / "appended"
    shutil.copytree(src, out)
    before = (out / "runs" / "shwm-nm" / "metrics.json").read_bytes()
    proc = _run_experiments(*_with_variants("shwm-nm", "no-bonus"), "--out", str(out), "--append")
    assert proc.returncode == 0, proc.stderr
    assert "shwm-nm: already in" in proc.stderr
    assert "no-bonus (1/1): phases 1-2 from pretrained/" in proc.stderr  # the kept world models
    assert "no-bonus (1/1): collect" not in proc.stderr
    # the kept variant is untouched; the new one has a full run directory
    assert (out / "runs" / "shwm-nm" / "metrics.json").read_bytes() == before
    new = load(out / "runs" / "no-bonus" / "metrics.json")
    results.validate_metrics(new)
    if importlib.util.find_spec("tensorboard"):  # the stored world model's pre-training is logged too
        assert "pretrain/val_loss" in assert_tb_matches_history(out / "runs" / "no-bonus", [0, 1, 2, 3])[0]
    # no-bonus shares shwm-nm's phases 1-2 (same pretrain signature), read back from pretrained/:
    # the world-model metrics are the same numbers, so rows of the first run and of the append compare
    old = load(out / "runs" / "shwm-nm" / "metrics.json")
    for a, b in zip(old["per_seed"], new["per_seed"], strict=True):
        assert a["eval"]["recon_mse"] == b["eval"]["recon_mse"]
        assert a["eval"]["latent_mse"] == b["eval"]["latent_mse"]
    exp = load(out / "experiment.json")
    assert exp["timing"]["variants"]["no-bonus"]["pretrain_shared_with"].startswith("pretrained/")
    assert exp["variants"] == ["shwm-nm", "no-map", "no-bonus"]
    assert [a["variants"] for a in exp["appended"]] == [["no-bonus"]]
    assert exp["appended"][0]["finished"] and exp["finished"]
    assert set(exp["timing"]["variants"]) == {"shwm-nm", "no-map", "no-bonus"}
    table4 = (out / "table4.md").read_text()
    row = next(line for line in table4.splitlines() if line.startswith("| w/o Uncertainty Bonus |"))
    assert "not run" not in row and row.split("|")[2].strip() == "4"
    rep = (out / "report.md").read_text()
    assert "--append" in rep and "trained `no-bonus`" in rep


def test_append_a_baseline_to_a_table_of_an_older_config(sweep, tmp_path):
    """A PPO baseline appended to a directory whose configs predate the ``baseline_hidden`` field
    (removed from the stored config.json: a field added since, at its default, is accepted): no
    phases 1-2, its Table 3-4 rows with env steps and wall time per seed, the baseline findings and
    the sample-efficiency figure."""
    src, _ = sweep
    out = tmp_path / "appended"
    shutil.copytree(src, out)
    for v in ("shwm-nm", "no-map"):
        path = out / "runs" / v / "config.json"
        stored = load(path)
        del stored["config"]["baseline_hidden"]
        path.write_text(json.dumps(stored))
    proc = _run_experiments(*_with_variants("ppo-mlp"), "--out", str(out), "--append")
    assert proc.returncode == 0, proc.stderr
    assert "ppo-mlp (1/1): collect" not in proc.stderr and "ppo-mlp (1/1): pretrain" not in proc.stderr
    m = load(out / "runs" / "ppo-mlp" / "metrics.json")
    results.validate_metrics(m)
    assert m["per_seed"][0]["eval"]["recon_mse"] is None and m["timing"]["pretrain_s"] == 0
    assert not (out / "pretrained" / "ppo-mlp").exists()
    by = {r["row"]: r for r in csv.DictReader(open(out / "table4.csv"))}
    assert by["ppo-mlp"]["status"] == "ok" and by["ppo-gru"]["status"] == "not run"
    assert int(by["ppo-mlp"]["env_steps_per_seed"]) == 4 * 16 * 4  # smoke: updates x rollout x envs
    assert int(by["shwm-nm"]["env_steps_per_seed"]) == 4 * 16 * 4 + 20 * 50  # + phase 1's episodes
    assert float(by["ppo-mlp"]["wall_s_per_seed"]) > 0
    assert "**`shwm-nm` against `ppo-mlp`** (not in the paper)" in (out / "report.md").read_text()
    assert (out / "figures" / "fig10_success_vs_env_steps.png").is_file()
    assert "fig10_success_vs_env_steps.png" not in load(out / "experiment.json").get("figure_errors", {})


def test_append_pretrains_again_when_the_kept_world_models_are_corrupt(sweep, tmp_path):
    src, _ = sweep
    out = tmp_path / "appended"
    shutil.copytree(src, out)
    npz = next((out / "pretrained").glob("*.npz"))
    npz.write_bytes(npz.read_bytes()[:-64])
    proc = _run_experiments(*_with_variants("no-bonus"), "--out", str(out), "--append", "--no-tensorboard")
    assert proc.returncode == 0, proc.stderr
    assert not (out / "runs" / "no-bonus" / "tb").exists() and (out / "runs" / "shwm-nm" / "tb").is_dir()
    assert "corrupt or truncated" in proc.stderr and "pre-training again" in proc.stderr
    assert "no-bonus (1/1): collect" in proc.stderr
    old = load(out / "runs" / "shwm-nm" / "metrics.json")
    new = load(out / "runs" / "no-bonus" / "metrics.json")
    for a, b in zip(old["per_seed"], new["per_seed"], strict=True):  # re-derived in another process
        assert a["eval"]["recon_mse"] == pytest.approx(b["eval"]["recon_mse"], rel=1e-6)
    assert world_model_store.load(npz)[0] is not None  # the fresh pre-training replaced the entry


@pytest.mark.parametrize(
    "change, msg",
    [
        (("--num-seeds", "3"), "--append: seeds"),
        (("--env", "GridNav-PO-8x8"), "--append: env"),
    ],
)
def test_append_refuses_a_different_run_and_writes_nothing(sweep, tmp_path, change, msg):
    src, _ = sweep
    out = tmp_path / "appended"
    shutil.copytree(src, out)
    snapshot = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    argv = list(_with_variants("no-bonus"))
    if change[0] in argv:
        argv[argv.index(change[0]) + 1] = change[1]
    else:
        argv += list(change)
    proc = _run_experiments(*argv, "--out", str(out), "--append", timeout=300)
    assert proc.returncode == 2 and msg in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == snapshot


def test_own_overrides_apply_after_the_variant_s_switch_the_directory_s_before():
    """An ``--append`` row's own ``--set`` entries are applied after the variant's switch, so
    ``shwm-obs@eta=0.03`` is trained at η = 0.03 (not the variant's 0.1) with the rest of the
    switch kept; the directory's own are applied before it, so ``no-bonus`` stays at η = 0 and
    ``shwm-obs`` at 0.1 in a directory made with ``--set eta=0.05``."""
    args = cli.parse_experiments_args([*_with_variants("shwm-obs"), "--set", "eta=0.05", "wm_epochs=2"])
    variants = ["shwm-nm", "no-bonus", "shwm-obs"]
    plain = experiments.build_configs(args, variants)  # a new directory: every --set is its own
    assert {v: c.eta for v, c in plain.items()} == {"shwm-nm": 0.05, "no-bonus": 0.0, "shwm-obs": 0.1}
    experiment = {"overrides": ["eta=0.05", "wm_epochs=2"]}
    assert {v: c.eta for v, c in experiments.append_configs(args, variants, experiment, {}).items()} == {
        "shwm-nm": 0.05,
        "no-bonus": 0.0,
        "shwm-obs": 0.1,
    }
    rows = experiments.append_configs(args, variants, experiment, {"eta": "0.03"})
    assert {v: c.eta for v, c in rows.items()} == {"shwm-nm": 0.03, "no-bonus": 0.03, "shwm-obs": 0.03}
    obs = rows["shwm-obs"]
    assert (obs.variant, obs.bonus, obs.obs_embed_dim, obs.wm_epochs) == ("shwm-obs", "potential", 64, 2)


def test_an_own_override_the_variant_cannot_take_exits_2(capsys):
    """``Config.validate`` still judges the row's config: a baseline has no bonus to weigh."""
    args = cli.parse_experiments_args(_with_variants("ppo-mlp"))
    with pytest.raises(SystemExit) as e:
        experiments.append_configs(args, ["ppo-mlp"], {"overrides": []}, {"eta": "0.03"})
    err = capsys.readouterr().err
    assert e.value.code == 2 and "do not apply to the baseline 'ppo-mlp'" in err, err
    assert "(variant ppo-mlp, row ppo-mlp@eta=0.03)" in err, err


@pytest.mark.parametrize("field,value", [("env_id", "GridNav-PO-8x8"), ("observation", "grid")])
def test_an_own_override_of_the_env_or_observation_exits_2(field, value, capsys):
    """A row of a directory is on the directory's env and sees its observation."""
    with pytest.raises(SystemExit) as e:
        experiments.check_own_overrides({field: value})
    err = capsys.readouterr().err
    assert e.value.code == 2 and f"--set {field}={value}:" in err, err
    experiments.check_own_overrides({"eta": "0.03"})  # any other field is a row of its own


def test_append_refuses_a_row_that_sees_another_observation(capsys):
    """A MiniGrid directory from before the egocentric view (no ``observation`` recorded) holds
    grid-frame rows: an egocentric row is refused, a grid one accepted; a recorded one is compared."""
    from shwm_jax.core.config import get_preset

    ego = get_preset("smoke", env_id="MiniGrid-FourRooms")
    grid = ego.replace(observation="grid")
    old = {"env": "MiniGrid-FourRooms"}
    experiments.check_observation(old, {"ppo-mlp": grid}, Path("x"))
    with pytest.raises(SystemExit) as e:
        experiments.check_observation(old, {"ppo-mlp": ego}, Path("x"))
    err = capsys.readouterr().err
    assert e.value.code == 2 and "'egocentric'" in err and "--set observation=grid" in err, err
    experiments.check_observation({**old, "observation": "egocentric"}, {"ppo-mlp": ego}, Path("x"))
    with pytest.raises(SystemExit):
        experiments.check_observation({**old, "observation": "egocentric"}, {"ppo-mlp": grid}, Path("x"))
    experiments.check_observation({"env": "GridNav-PO-8x8"}, {"ppo-mlp": get_preset("smoke")}, Path("x"))


def test_append_refuses_an_own_override_of_the_variant_and_writes_nothing(sweep, tmp_path, capsys):
    src, _ = sweep
    out = tmp_path / "appended"
    shutil.copytree(src, out)
    snapshot = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    argv = [*_with_variants("shwm-nm"), "--set", "variant=no-map", "--out", str(out), "--append"]
    with pytest.raises(SystemExit) as e:
        experiments.run(cli.parse_experiments_args(argv))
    err = capsys.readouterr().err
    assert e.value.code == 2 and "--set variant=no-map: a row's variant is" in err, err
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == snapshot


def test_append_trains_an_own_override_of_a_field_the_variant_sets(sweep, tmp_path):
    """``--variants shwm-obs --set eta=0.03 --append``: the row ``shwm-obs@eta=0.03`` is trained, and
    recorded, at η = 0.03 (``shwm-obs`` itself sets η = 0.1), sharing the kept pre-training."""
    src, _ = sweep
    out = tmp_path / "appended"
    shutil.copytree(src, out)
    argv = (*_with_variants("shwm-obs"), "--set", "eta=0.03", "--out", str(out), "--append")
    proc = _run_experiments(*argv, "--no-tensorboard", "--no-figures")
    assert proc.returncode == 0, proc.stderr
    assert "shwm-obs@eta=0.03 (1/1): phases 1-2 from pretrained/" in proc.stderr
    row = out / "runs" / "shwm-obs@eta=0.03"
    cfg = load(row / "config.json")["config"]
    assert (cfg["variant"], cfg["eta"], cfg["bonus"]) == ("shwm-obs", 0.03, "potential")
    assert cfg["obs_embed_dim"] == 64
    m = load(row / "metrics.json")
    results.validate_metrics(m)
    assert m["variant"] == "shwm-obs" and m["config"]["eta"] == 0.03
    exp = load(out / "experiment.json")
    assert exp["overrides"] == [] and exp["appended"][-1]["variants"] == ["shwm-obs@eta=0.03"]
    assert "--set eta=0.03" in exp["appended"][-1]["command"]
    assert "shwm-obs@eta=0.03" in exp["variants"]
    by = {r["row"]: r for r in csv.DictReader(open(out / "table4.csv"))}
    assert by["shwm-obs@eta=0.03"]["status"] == "ok"
    label = next(x for x in (out / "table4.md").read_text().splitlines() if ", with `eta=0.03` |" in x)
    assert label.split("|")[2].strip() == "4", label  # its seeds


def test_append_with_overrides_of_its_own_makes_a_row_named_by_them(sweep, tmp_path):
    """``--set`` beyond the directory's own overrides: a row ``shwm-nm@eta=0`` beside ``shwm-nm``
    (its own run directory, listed once it has run, labelled in the tables), sharing the kept
    pre-training; the rows already there are untouched."""
    src, _ = sweep
    out = tmp_path / "appended"
    shutil.copytree(src, out)
    before = {p: p.read_bytes() for p in (out / "runs" / "shwm-nm").rglob("*") if p.is_file()}
    argv = (*_with_variants("shwm-nm"), "--set", "eta=0", "--out", str(out), "--append", "--no-tensorboard")
    proc = _run_experiments(*argv)
    assert proc.returncode == 0, proc.stderr
    assert "shwm-nm@eta=0 (1/1): phases 1-2 from pretrained/" in proc.stderr
    assert {p: p.read_bytes() for p in (out / "runs" / "shwm-nm").rglob("*") if p.is_file()} == before
    row = out / "runs" / "shwm-nm@eta=0"
    m = load(row / "metrics.json")
    results.validate_metrics(m)
    assert m["variant"] == "shwm-nm" and load(row / "config.json")["config"]["eta"] == 0
    exp = load(out / "experiment.json")
    assert exp["overrides"] == [] and exp["variants"] == ["shwm-nm", "shwm-nm@eta=0", "no-map"]
    assert exp["appended"][-1]["variants"] == ["shwm-nm@eta=0"]
    for table, label in (
        ("table3.md", "SHWM-NM (`shwm-nm`), with `eta=0`"),
        ("table4.md", "Full SHWM-NM, with `eta=0`"),
    ):
        line = next(x for x in (out / table).read_text().splitlines() if x.startswith(f"| {label} |"))
        assert line.split("|")[2].strip() == "4", line  # its seeds
    by = {r["row"]: r for r in csv.DictReader(open(out / "table4.csv"))}
    assert by["shwm-nm@eta=0"]["status"] == "ok" and by["shwm-nm"]["status"] == "ok"
    # the same command again finds the row and trains nothing
    again = _run_experiments(*argv)
    assert again.returncode == 0 and "shwm-nm@eta=0: already in" in again.stderr, again.stderr


def test_append_needs_the_directory_s_own_overrides(sweep, tmp_path):
    src, _ = sweep
    out = tmp_path / "appended"
    shutil.copytree(src, out)
    exp = load(out / "experiment.json")
    exp["overrides"] = ["wm_epochs=2"]
    (out / "experiment.json").write_text(json.dumps(exp))
    snapshot = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    proc = _run_experiments(*_with_variants("no-bonus"), "--out", str(out), "--append", timeout=300)
    assert proc.returncode == 2 and "--set lacks wm_epochs" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == snapshot


def test_a_stopped_append_lists_only_the_rows_that_ran(sweep, tmp_path, monkeypatch):
    """experiment.json's ``variants``: the rows with a run; the stopped command's own record says
    what it was asked for."""
    src, _ = sweep
    out = tmp_path / "appended"
    shutil.copytree(src, out)

    def stop(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(experiments, "_train_variants", stop)
    args = cli.parse_experiments_args([*_with_variants("no-bonus"), "--out", str(out), "--append"])
    with pytest.raises(KeyboardInterrupt):
        experiments.run(args)
    exp = load(out / "experiment.json")
    assert exp["variants"] == ["shwm-nm", "no-map"]
    assert exp["appended"][-1]["variants"] == ["no-bonus"] and exp["appended"][-1]["finished"] is None


def test_append_refuses_a_changed_config(sweep, tmp_path, capsys):
    src, _ = sweep
    out = tmp_path / "appended"
    shutil.copytree(src, out)
    path = out / "runs" / "no-map" / "config.json"
    stored = load(path)
    stored["config"]["policy_lr"] = 123.0
    path.write_text(json.dumps(stored))
    args = cli.parse_experiments_args([*_with_variants("no-bonus"), "--out", str(out), "--append"])
    with pytest.raises(SystemExit) as e:
        experiments.run(args)
    err = capsys.readouterr().err
    assert e.value.code == 2 and "no-map's config field policy_lr is 123.0" in err
    assert not (out / "runs" / "no-bonus").exists()


def test_append_and_overwrite_exclude_each_other(capsys):
    with pytest.raises(SystemExit) as e:
        cli.parse_experiments_args(["--append", "--overwrite"])
    assert e.value.code == 2 and "exclude each other" in capsys.readouterr().err


def test_a_sweep_of_baselines_only_writes_its_tables(tmp_path):
    """``--variants ppo-mlp`` alone (a baseline table at another config, e.g. a tuned width): the
    baseline becomes the sweep's main variant, whose history has no world-model uncertainty or ε.
    The run finishes with its tables, report and learning curves, and skips only the figures of
    the world model (Figs. 2 and 9), recording no figure error."""
    out = tmp_path / "baseline-only"
    proc = _run_experiments(*_with_variants("ppo-mlp"), "--out", str(out))
    assert proc.returncode == 0, f"{proc.stdout}\n{proc.stderr}"
    exp = load(out / "experiment.json")
    assert exp["variants"] == ["ppo-mlp"] and exp["failed"] == {}
    assert exp.get("figure_errors", {}) == {}
    figs = {p.name for p in (out / "figures").iterdir()}
    assert {"fig3_success.png", "fig3_learning_curves.png", "fig10_success_vs_env_steps.png"} <= figs
    assert "fig2_uncertainty.png" not in figs
    by = {r["row"]: r for r in csv.DictReader(open(out / "table4.csv"))}
    assert by["ppo-mlp"]["status"] == "ok" and by["shwm-nm"]["status"] == "not run"
    results.validate_metrics(load(out / "runs" / "ppo-mlp" / "metrics.json"))
    assert (out / "report.md").is_file()


def test_datasets_too_big_for_memory_touch_no_directory(sweep, tmp_path, monkeypatch, capsys):
    """The dataset memory check runs before ``--out`` is created or an ``--append`` is recorded."""
    from shwm_jax.run import preflight

    monkeypatch.setattr(preflight, "available_memory", lambda: 10**6)  # 1 MB: less than the smoke datasets
    fresh = tmp_path / "fresh"
    with pytest.raises(SystemExit) as e:
        experiments.run(cli.parse_experiments_args([*ARGS, "--out", str(fresh)]))
    err = capsys.readouterr().err
    assert e.value.code == 2 and "collect_episodes=20 needs at least" in err, err
    assert "(variant shwm-nm)" in err
    assert not fresh.exists()
    src, _ = sweep
    out = tmp_path / "appended"
    shutil.copytree(src, out)
    before = (out / "experiment.json").read_bytes()
    with pytest.raises(SystemExit) as e:
        args = cli.parse_experiments_args([*_with_variants("no-bonus"), "--out", str(out), "--append"])
        experiments.run(args)
    assert e.value.code == 2 and "(variant no-bonus)" in capsys.readouterr().err
    assert (out / "experiment.json").read_bytes() == before and not (out / "runs" / "no-bonus").exists()


def test_a_variant_whose_policy_cannot_fit_is_recorded_as_failed(tmp_path, monkeypatch):
    """The policy-memory check (``SeedRunner.preflight``) fails that variant before its phase 1, as a
    non-finite loss does: the sweep goes on and the report says why."""
    from shwm_jax.run import preflight

    monkeypatch.setattr(preflight, "available_memory", lambda: 10**6)  # 1 MB: less than the runtime
    out = tmp_path / "no-room"
    experiments.run(cli.parse_experiments_args([*_with_variants("ppo-mlp"), "--out", str(out)]))
    exp = load(out / "experiment.json")
    assert set(exp["failed"]) == {"ppo-mlp"} and "'chunk2' needs about" in exp["failed"]["ppo-mlp"], exp
    assert not (out / "runs" / "ppo-mlp" / "metrics.json").exists()
    by = {r["row"]: r for r in csv.DictReader(open(out / "table4.csv"))}
    assert by["ppo-mlp"]["status"].startswith("failed"), by["ppo-mlp"]


def test_a_baseline_beside_a_world_model_variant_gets_no_world_model(tmp_path):
    """A baseline's pre-training signature can equal a world-model variant's; in one command it must
    still run without that variant's world model (it has none to take) and write its row."""
    out = tmp_path / "mixed"
    argv = ("--preset", "smoke", "--num-seeds", "1", "--eval-episodes", "4", "--tables", "4", "--no-figures")
    proc = _run_experiments(*argv, "--variants", "no-bonus", "ppo-mlp", "--quiet", "--out", str(out))
    assert proc.returncode == 0, f"experiments failed ({proc.returncode}):\n{proc.stderr[-3000:]}"
    assert load(out / "experiment.json")["failed"] == {}
    for v in ("no-bonus", "ppo-mlp"):
        assert load(out / "runs" / v / "metrics.json")["variant"] == v
