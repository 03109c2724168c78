"""Every bad command-line or config value exits with status 2 and one line naming the field, the value
and what is allowed, before anything is written (no traceback)."""

import pytest
from train_runs import run_train

from shwm_jax.run import cli, driver
from shwm_jax.run.plan import make_plan

CASES = [
    (["--preset", "nope"], ["--preset", "'nope'", "allowed: paper, full, rooms, rooms-obs, smoke"]),
    (["--variant", "nope"], ["variant", "'nope'", "allowed"]),
    (["--variant", "oracle"], ["variant", "reference policy"]),
    (["--env", "GridNav-Nope"], ["env_id", "GridNav-Nope", "allowed"]),
    (["--num-seeds", "0"], ["--num-seeds", "0", "allowed: an integer >= 1"]),
    (["--seed", "-1"], ["--seed", "-1", "allowed"]),
    (["--eval-episodes", "0"], ["eval_episodes", "0", "allowed"]),
    (["--devices", "0"], ["--devices", "0", "allowed"]),
    (["--set", "num_updates=0"], ["num_updates", "0", "allowed: an integer >= 1"]),
    (["--set", "collect_episodes=-5"], ["collect_episodes", "-5", "allowed"]),
    (["--set", "wm_epochs=0"], ["wm_epochs", "0", "allowed"]),
    (["--set", "policy_lr=0"], ["policy_lr", "0.0", "allowed: a finite number > 0"]),
    (["--set", "wm_lr=-1e-3"], ["wm_lr", "-0.001", "allowed: a finite number > 0"]),
    (["--set", "ensemble_size=0"], ["ensemble_size", "0", "allowed: an integer >= 1"]),
    (["--set", "pretrain_checkpoint_every=0"], ["pretrain_checkpoint_every", "0", "an integer >= 1"]),
    (["--set", "map_size=9"], ["map_size", "9", ">= 15 for a 8x8 grid"]),
    (["--set", "eps_min=0.5"], ["eps_min", "0.5", "eps_max", "allowed: eps_min <= eps_max"]),
    (["--set", "wm_batch_size=100000"], ["wm_batch_size", "100000", "training split"]),
    (["--set", "bogus=1"], ["--set", "'bogus'", "unknown", "allowed: Config field names"]),
    (["--set", "ensemble_size=two"], ["ensemble_size", "'two'", "allowed: an integer"]),
    (["--sweep", "bogus=1,2"], ["--sweep", "'bogus'", "unknown", "allowed: Config field names"]),
    (["--sweep", "preset=smoke,paper"], ["--sweep", "'preset'", "--preset"]),
    (["--sweep", "eta=0,-1"], ["eta", "-1.0", "allowed", "sweep point eta=-1"]),
    (["--sweep", "ppo.lr=1e-4,0"], ["policy_lr", "0.0", "allowed", "sweep point policy_lr=0"]),
    (["--num-processes", "2"], ["--coordinator", "allowed"]),
    (["--process-id", "3"], ["--process-id", "3", "allowed: 0..0"]),
    (["--resume", "/nonexistent/run"], ["--resume", "/nonexistent/run", "allowed"]),
    (["--num-seeds", "abc"], ["--num-seeds", "'abc'", "allowed: an integer"]),
    (["--devices=two"], ["--devices", "'two'", "allowed: an integer"]),
    (["--seed"], ["--seed", "needs a value"]),
    (["--num-seed", "3"], ["unknown option", "'--num-seed'", "--num-seeds"]),
]


@pytest.mark.parametrize("argv, needles", CASES, ids=[" ".join(c[0]) for c in CASES])
def test_bad_value_exits_2_with_one_line_and_writes_nothing(tmp_path, monkeypatch, capsys, argv, needles):
    monkeypatch.chdir(tmp_path)  # the default run directory would be tmp_path/runs/...
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as e:
        make_plan(cli.parse_train_args(["--preset", "smoke", *argv, "--out", str(out)]))
    err = capsys.readouterr().err
    assert e.value.code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    assert not out.exists() and not (tmp_path / "runs").exists()


@pytest.mark.parametrize(
    "argv, needle", [(["--set", "policy_lr=-1"], "policy_lr"), (["--sweep", "nope=1,2"], "nope")]
)
def test_bad_value_from_the_command_line(tmp_path, argv, needle):
    p = run_train("--preset", "smoke", *argv, "--out", str(tmp_path / "x"), check=False)
    assert p.returncode == 2 and needle in p.stderr and "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()


def test_the_test_hooks_are_read_from_the_environment_in_one_place():
    """The subprocess tests steer the runner through environment variables; ``cli.hooks_from_env`` turns
    them into the ``hooks.TestHooks`` that in-process tests pass directly."""
    from shwm_jax.run.hooks import TestHooks

    assert cli.hooks_from_env({}) == TestHooks()
    env = {"SHWM_DEBUG_NAN": "policy:3", "SHWM_TEST_PAUSE_AT_STEP": "2", "SHWM_CODE_VERSION": "tests"}
    assert cli.hooks_from_env(env) == TestHooks(nan_at_policy_update=3, pause_at_step=2, code_version="tests")
    assert cli.hooks_from_env({"SHWM_DEBUG_NAN": "pretrain", "SHWM_CODE_VERSION": ""}) == TestHooks(
        nan_in_pretrain=True
    )
    with pytest.raises(SystemExit) as e:
        cli.hooks_from_env({"SHWM_TEST_PAUSE_AT_STEP": "x"})
    assert e.value.code == 2


@pytest.mark.parametrize(
    "main, argv, needle",
    [
        (cli.evaluate_main, [], "RUN_DIR is missing"),
        (cli.evaluate_main, ["run", "--episodes", "x"], "--episodes 'x' is invalid; allowed: an integer"),
        (cli.evaluate_main, ["run", "--seeds", "1", "y"], "--seeds 'y' is invalid; allowed: an integer"),
        (cli.report_main, ["a", "b"], "unexpected argument 'b'"),
        (cli.experiments_main, ["--tables", "6"], "--tables 6 is invalid; allowed: 3, 4, 5"),
        (cli.experiments_main, ["--preset", "nope"], "--preset 'nope' is not a preset"),
        (cli.experiments_main, ["--bogus"], "unknown option '--bogus'"),
        (cli.main, ["nope"], "unknown command 'nope'; allowed: train, experiments, evaluate, report"),
    ],
)
def test_every_front_end_gives_one_line_errors(capsys, main, argv, needle):
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and "\n" not in err and err.startswith("error: ") and needle in err, err


def test_a_policy_too_big_for_memory_exits_2_before_writing(tmp_path, monkeypatch, capsys):
    """Phase 3's PPO chunk that cannot fit in memory is refused before the run directory exists."""
    from shwm_jax.run import preflight

    monkeypatch.setattr(preflight, "available_memory", lambda: 10**6)  # 1 MB: less than the runtime
    out = tmp_path / "out"
    plan = make_plan(cli.parse_train_args(["--preset", "smoke", "--variant", "ppo-mlp", "--out", str(out)]))
    with pytest.raises(SystemExit) as e:
        driver.execute(plan)
    lines = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(lines) == 1 and lines[0].startswith("error: ppo-mlp on GridNav"), lines
    assert "'chunk2' needs about" in lines[0] and "allowed: fewer rows" in lines[0], lines
    assert not out.exists()


def test_datasets_too_big_for_memory_exit_2_before_writing(tmp_path, monkeypatch, capsys):
    """Datasets that cannot fit in memory are refused before the run starts, not killed mid-run."""
    from shwm_jax.run import preflight

    monkeypatch.setattr(preflight, "available_memory", lambda: 10**6)  # 1 MB: less than one smoke dataset
    out = tmp_path / "out"
    plan = make_plan(cli.parse_train_args(["--preset", "smoke", "--out", str(out)]))
    with pytest.raises(SystemExit) as e:
        driver.execute(plan)
    lines = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(lines) == 1 and lines[0].startswith("error: collect_episodes=20 "), lines
    assert "more than the 1.0 MiB available; allowed: collect_episodes <= 1 at 5 rows" in lines[0]
    assert not out.exists()
