"""Train a plan: ``execute`` runs one ``runner.SeedRunner`` per static group of sweep points, then
writes the saved agents, the reference rows and the run directory.

The command line (``shwm_jax.run.cli``) checks the arguments, then calls ``plan.make_plan`` (every
config validated, the run directory chosen; writes nothing, starts no JAX backend),
``cli.setup_jax`` (devices, multi-host) and ``execute``.  A run's plan goes down the layers:
cli -> driver -> plan (``plan.group_plans``: each group's configs, seeds and checkpoints) ->
runner (phases, checkpoints, the memory preflight) -> sharding (``sharding.RowLayout``) -> core.
Beside it, each in its own module: ``progress`` (bars and log lines), ``signals`` (Ctrl-C /
SIGTERM), ``references`` (the ``random`` and ``oracle`` rows), ``rundir`` (the run directory of
docs/design.md §5: ``config.json``, ``metrics.json``, ``history.csv``, ``agent/``, ``tb/``; a sweep
adds ``points/``, ``sweep.json``, ``summary.md``) and ``evaluate`` (``shwm-evaluate``).
Exit statuses (``errors.fail``): 2 bad value or unusable checkpoint or agent, 3 a non-finite
loss, 1 a failed write; 130 / 143 after Ctrl-C / SIGTERM (``signals.Interrupt``).
"""

from __future__ import annotations

import sys
import time
from typing import Any, NamedTuple

import jax

from shwm_jax.run import checkpoint, rundir, sharding
from shwm_jax.run.checkpoint import CheckpointError
from shwm_jax.run.errors import Interrupted, NonFiniteError, fail
from shwm_jax.run.hooks import NO_HOOKS, TestHooks
from shwm_jax.run.phase_checkpoints import Restored
from shwm_jax.run.plan import GroupPlan, Plan, group_plans, run_fingerprint
from shwm_jax.run.programs import TIMING_KEYS
from shwm_jax.run.progress import Progress, chunk_rate
from shwm_jax.run.references import attach_references
from shwm_jax.run.runner import SeedRunner
from shwm_jax.run.sharding import SeedMesh
from shwm_jax.run.signals import Interrupt


class Group(NamedTuple):
    """One group ready to train: its plan, runner, checkpointer (None: checkpoints off) and the
    checkpoint it resumes from (None: from the beginning)."""

    plan: GroupPlan
    runner: SeedRunner
    checkpointer: Any
    restored: Restored | None


def execute(plan: Plan, hooks: TestHooks = NO_HOOKS) -> dict:
    """Train every group of ``plan`` (after ``cli.setup_jax``) and write the run directory; returns the
    metrics (plain run) or the sweep summary.  ``hooks``: the tests' fault injection (``TestHooks``)."""
    t_start = time.perf_counter()
    try:
        mesh = SeedMesh(plan.args.devices)
    except ValueError as e:
        fail(str(e))
    # Build every runner and, on --resume, read every checkpoint before anything is written.
    checkpoint.quiet_closed_loop_noise()
    groups = [prepare_group(plan, gp, mesh, hooks) for gp in group_plans(plan)]
    if not plan.args.resume:
        rundir.create_run_dir(plan, mesh.size)
    local_rows, timing, group_info = train_groups(plan, groups)
    attach_references(local_rows, plan.configs)  # per (env, eval episodes) of this process's rows
    timing["devices"] = mesh.size
    shard = {"process": jax.process_index(), "rows": local_rows, "timing": timing, "groups": group_info}
    shards = rundir.merge_shards(plan, shard)
    if shards is None:  # not process 0: its rows are in its shard file
        return {}
    all_rows = [r for s in shards for r in s["rows"]]
    timing["total_s"] = time.perf_counter() - t_start
    return rundir.write_results(plan, all_rows, timing, shards)


def prepare_group(plan: Plan, gp: GroupPlan, mesh: SeedMesh, hooks: TestHooks) -> Group:
    """The group's runner, its checkpointer (``--checkpoints`` or ``--resume``), the checkpoint it
    resumes from and its memory preflight (``SeedRunner.preflight``); exit 2 on a bad value, an
    unusable checkpoint or too little memory, before anything is written."""
    args = plan.args
    try:
        runner = SeedRunner(gp.configs, gp.seeds, mesh=mesh, hooks=hooks)
    except ValueError as e:
        fail(str(e))
    ck = None
    if args.checkpoints or args.resume:
        fp = run_fingerprint(plan, gp.points, hooks.code_version)
        ck = sharding.checkpointer(gp.checkpoint_dir, fingerprint=fp)
    rs = None
    if args.resume:
        try:
            if ck.latest_step() is None and gp.index == 0:
                raise CheckpointError(
                    f"no checkpoint found in {ck.directory}; nothing to resume "
                    "(start the run again without --resume)"
                )
            rs = runner.restore(ck) if ck.latest_step() is not None else None
        except CheckpointError as e:
            fail(f"cannot resume: {e}")
    try:  # the memory preflight, before anything is written (run then has nothing left to check)
        runner.preflight(None if rs is None else rs.phase)
    except ValueError as e:
        fail(str(e))
    return Group(gp, runner, ck if args.checkpoints else None, rs)


def train_groups(plan: Plan, groups: list[Group]) -> tuple[list[dict], dict, list[dict]]:
    """Train the groups in turn, saving each one's agents; returns this process's rows
    (``rundir.row_results``), the timing summed over groups and each group's compiles and timing.
    Exit 3 on a non-finite loss, 1 when checkpointing fails, 130 / 143 after Ctrl-C / SIGTERM."""
    interrupt = Interrupt()
    local_rows: list[dict] = []
    group_info = []
    timing = dict.fromkeys(TIMING_KEYS, 0.0)
    try:
        for group in groups:
            runner, points = group.runner, group.plan.points
            tout = train_group(plan, group, interrupt)
            if jax.process_index() == 0:
                rundir.save_agents(plan, points, runner)
            for k in timing:
                timing[k] += runner.timing[k]
            group_info.append(
                {"points": points, "compiles": dict(runner.compiles), "timing": dict(runner.timing)}
            )
            local_rows += rundir.row_results(plan, points, runner, tout)
    except NonFiniteError as e:
        fail(str(e), 3)
    except Interrupted as e:
        where = (
            f"checkpoint step {e.step} is saved in {plan.out / 'checkpoints'}"
            if e.step is not None
            else "no checkpoint was saved (checkpoints are off)"
        )
        print(
            f"{interrupt.describe()} after {e.phase}: {where}; "
            f"continue with: python train.py --resume {plan.out}",
            file=sys.stderr,
        )
        raise SystemExit(interrupt.status) from None
    except CheckpointError as e:
        fail(f"checkpointing failed: {e}", 1)
    finally:
        interrupt.restore()
    return local_rows, timing, group_info


def train_group(plan: Plan, group: Group, should_stop: Interrupt):
    """``SeedRunner.run`` of one group with its progress bars and TensorBoard log; the run's output."""
    runner, rs = group.runner, group.restored
    prog = Progress(plan.args.quiet, runner.config, group.plan.label)
    if rs is not None:
        done = (
            f"pretrain, {rs.epochs_done} of {runner.config.wm_epochs} epochs done"
            if rs.phase == "pretrain_epochs"
            else f"{rs.phase}, {rs.updates_done} updates done"
        )
        prog.log(f"resuming from checkpoint step {rs.step} ({done})")
    tb = rundir.tb_log(plan, group.plan.points, runner, rs)

    def on_phase_end(name, info):
        prog.phase_end(name, info)
        tb.phase_end(name, info)

    def on_chunk(d, m, s, h):
        prog.chunk(runner, d, m)
        tb.chunk(d, m, chunk_rate(runner, m))

    try:
        tout = runner.run(
            on_phase=prog.phase,
            on_phase_end=on_phase_end,
            on_chunk=on_chunk,
            checkpointer=group.checkpointer,
            restored=rs,
            should_stop=should_stop,
        )
        tb.finish(tout.wm_history)
    finally:
        tb.close()
        prog.close()
        if group.checkpointer is not None:
            group.checkpointer.close()
    return tout
