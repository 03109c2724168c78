"""``SeedRunner.compiled_memory``: every phase's program compiled from shapes, its bytes, and a run
after it that compiles nothing again and computes what a fresh runner computes."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from shwm_jax import get_preset
from shwm_jax.core import data
from shwm_jax.run import preflight
from shwm_jax.run.runner import SeedRunner

CFG = get_preset("smoke")
WM_PROGRAMS = ["collect", "pretrain_init", "pretrain2", "pretrain_metrics", "init_policy", "chunk2", "eval"]


def _check_stats(programs):
    for name, m in programs.items():
        assert set(m) == {"argument", "output", "temp", "alias", "peak"}, name
        assert m["peak"] == m["argument"] + m["output"] + m["temp"] - m["alias"] > 0, (name, m)


def test_compiled_memory_counts_each_program_and_the_run_reuses_them():
    runner = SeedRunner(CFG, [0, 1], devices=1)
    programs = runner.compiled_memory()
    assert list(programs) == WM_PROGRAMS
    _check_stats(programs)
    # phase 1's output is the datasets (and a few scalars per row)
    assert 0 <= programs["collect"]["output"] - 2 * data.dataset_nbytes(CFG) <= 2 * 1024
    # pre-training holds the datasets (an argument) and more
    assert programs["pretrain2"]["argument"] >= 2 * data.dataset_nbytes(CFG)
    assert all(runner.compiles[name] == 1 for name in WM_PROGRAMS)
    compile_s = runner.timing["compile_s"]
    assert compile_s > 0

    out = runner.run()
    assert all(runner.compiles[name] == 1 for name in WM_PROGRAMS), runner.compiles  # nothing compiled again
    assert runner.timing["compile_s"] == compile_s
    fresh = SeedRunner(CFG, [0, 1], devices=1).run()
    got, want = jax.tree.leaves((out.eval, out.ppo_history)), jax.tree.leaves((fresh.eval, fresh.ppo_history))
    assert len(got) == len(want) > 0
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("variant", ["ppo-mlp", "ppo-gru"])
def test_a_baselines_programs_are_phases_3_4_and_grow_with_the_envs(variant):
    small = SeedRunner(CFG.for_variant(variant), [0, 1], devices=1).compiled_memory()
    assert list(small) == ["init_policy", "chunk2", "eval"]
    _check_stats(small)
    big = SeedRunner(CFG.for_variant(variant).replace(num_envs=16), [0, 1], devices=1).compiled_memory()
    assert big["chunk2"]["peak"] > small["chunk2"]["peak"]  # 4x the rollout


def _script():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "phase_memory.py"
    spec = importlib.util.spec_from_file_location("phase_memory", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_phase_memory_script_writes_each_programs_bytes(tmp_path, capsys):
    import json

    mod = _script()
    out = tmp_path / "pm.json"
    argv = ["--preset", "smoke", "--env", "GridNav-Paper-8x8", "--variant", "ppo-mlp", "--num-seeds", "2"]
    assert mod.main([*argv, "--devices", "1", "--set", "num_envs=8", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "phase 3 chunk2" in printed and "phase 4 eval" in printed, printed
    record = json.loads(out.read_text())
    assert record["overrides"] == {"num_envs": 8} and record["num_seeds"] == 2
    (v,) = record["variants"]
    assert v["variant"] == "ppo-mlp" and v["rows"] == 2 and v["dataset_check"] is None
    assert set(v["programs"]) == {"init_policy", "chunk2", "eval"}
    assert v["peak_by_phase"] == {
        "3": max(v["programs"]["init_policy"]["peak"], v["programs"]["chunk2"]["peak"]),
        "4": v["programs"]["eval"]["peak"],
    }
    assert mod.phase_of("pretrain5") == 2 and mod.phase_of("chunk10") == 3
    with pytest.raises(ValueError, match="unknown program"):
        mod.phase_of("bogus")


@pytest.mark.parametrize(
    "args, message",
    [
        (["--set", "bogus_field=1"], "bogus_field"),
        (["--num-seeds", "0"], "--num-seeds 0"),
        (["--devices", "0"], "--devices 0"),
    ],
)
def test_the_phase_memory_script_refuses_bad_input(args, message, capsys):
    with pytest.raises(SystemExit):
        _script().main(["--preset", "smoke", "--variant", "ppo-mlp", *args])
    assert message in capsys.readouterr().err


def test_the_policy_memory_check_refuses_the_first_program_that_cannot_fit():
    """``check_policy_memory``: phase 3's chunk and phase 4's evaluation against the memory there is,
    with the runtime added on CPU; the error names the program and what to lower."""
    runner = SeedRunner(CFG.for_variant("ppo-mlp"), [0, 1], devices=1)
    programs = runner.compiled_memory()
    chunk, ev = (
        programs["chunk2"]["peak"] + preflight.RUNTIME_BYTES,
        programs["eval"]["peak"] + preflight.RUNTIME_BYTES,
    )
    runner.check_policy_memory(available=max(chunk, ev))  # both fit exactly: no error
    for available in (min(chunk, ev) - 1, max(chunk, ev) - 1):
        first = "chunk2" if chunk > available else "eval"
        with pytest.raises(preflight.InsufficientMemoryError) as e:
            runner.check_policy_memory(available=available)
        msg = str(e.value)
        assert msg.startswith("ppo-mlp on GridNav") and f"the program {first!r} needs about" in msg, msg
        allowed = "num_envs (now 4) or rollout_steps" if first == "chunk2" else "eval_episodes (now 32)"
        assert "fewer rows (now 2: seeds x sweep points)" in msg and allowed in msg, msg
    assert all(runner.compiles[name] == 1 for name in ("chunk2", "eval")), runner.compiles


@pytest.mark.parametrize("variant", ["ppo-mlp", "shwm-nm"])
def test_run_refuses_a_policy_that_cannot_fit_before_phase_1(variant, monkeypatch):
    runner = SeedRunner(CFG.for_variant(variant), [0], devices=1)
    # 100 MiB: more than the datasets of one smoke row (they are checked first), less than the runtime
    monkeypatch.setattr(preflight, "available_memory", lambda: 100 * 2**20)
    phases = []
    with pytest.raises(preflight.InsufficientMemoryError, match="'chunk2' needs about"):
        runner.run(on_phase=phases.append)
    assert phases == [] and "collect" not in runner.compiles  # nothing ran
    monkeypatch.setattr(preflight, "available_memory", lambda: None)  # nothing to check against
    assert runner.run(on_phase=phases.append).eval and phases[-1] == "eval"
