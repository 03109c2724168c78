"""The command line: the four front ends on tyro, and ``python -m shwm_jax COMMAND``.

    python train.py ...                 = shwm-train ...        = python -m shwm_jax train ...
    python -m shwm_jax.experiments ...  = shwm-experiments ...  = python -m shwm_jax experiments ...
    shwm-evaluate RUN_DIR ...           = python -m shwm_jax evaluate RUN_DIR ...
    shwm-report DIR                     = python -m shwm_jax report DIR   (--index DIR: the results index)

Each front end is an arguments dataclass (``TrainArgs``, ``ExperimentsArgs``, ``EvaluateArgs``,
``ReportArgs``) parsed by ``parse`` (``precheck``, then ``tyro.cli``), a check of the arguments
alone and an entry function (``train_main``, ...: argv in, exit status out).  Every bad value
ends in ``errors.fail``: one line ``error: ...`` on stderr, exit 2, before anything is written.
No JAX is imported before the arguments are checked, so ``--help`` and errors are fast.
``hooks_from_env`` is the one place that reads the tests' environment hooks (docs/testing.md).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shlex
import sys
import typing
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Annotated

import tyro

from shwm_jax.run.errors import fail

# --------------------------------------------------------------------------- parsing, generic
_POSITIONAL = typing.get_args(tyro.conf.Positional[str])[1:]


def _fields(cls) -> tuple[dict[str, type], list[str]]:
    """``--flag`` -> the type its value(s) must parse as (bool flags: ``bool``, no value; tuples:
    ``(tuple, element type)``), and the metavars of the positional fields, in order."""
    hints = typing.get_type_hints(cls, include_extras=True)
    flags: dict[str, typing.Any] = {}
    positional = []
    for f in dataclasses.fields(cls):
        typ, name, meta = hints[f.name], f.name, ()
        if typing.get_origin(typ) is Annotated:
            typ, *meta = typing.get_args(typ)
        if any(m in _POSITIONAL for m in meta):
            positional.append(next((m.metavar for m in meta if getattr(m, "metavar", None)), f.name.upper()))
            continue
        for m in meta:
            name = getattr(m, "name", None) or name
        args = [a for a in typing.get_args(typ) if a is not type(None)]
        if typing.get_origin(typ) is not tuple and len(args) == 1:  # X | None
            typ = args[0]
        flag = "--" + name.replace("_", "-")
        if typing.get_origin(typ) is tuple:
            flags[flag] = (tuple, typing.get_args(typ)[0])
        else:
            flags[flag] = typ
            if typ is bool:
                flags["--no-" + flag[2:]] = bool
    return flags, positional


def _allowed(typ) -> str:
    return "an integer" if typ is int else "a number"


def precheck(argv: Sequence[str], cls) -> None:
    """One-line errors (exit 2) for an unknown option, a missing value, a value of the wrong type or a
    missing or extra positional argument of the arguments dataclass ``cls``, before tyro (whose own
    messages are multi-line boxes)."""
    argv = list(argv)
    if "-h" in argv or "--help" in argv:
        return
    flags, positional = _fields(cls)
    given = []
    i = 0
    while i < len(argv):
        tok = argv[i]
        i += 1
        if tok == "--":
            given += argv[i:]
            break
        if not tok.startswith("--"):
            given.append(tok)
            continue
        key, eq, inline = tok.partition("=")
        key = "--" + key[2:].replace("_", "-")  # tyro accepts --num_seeds too
        if key not in flags:
            fail(f"unknown option {key!r}; allowed: {', '.join(sorted(flags))} (see --help)")
        typ = flags[key]
        if typ is bool:
            continue
        if isinstance(typ, tuple):  # KEY V1 V2 ...: every word up to the next option
            values = [inline] if eq else []
            while not eq and i < len(argv) and not argv[i].startswith("--"):
                values.append(argv[i])
                i += 1
            if not values:
                fail(f"{key} needs a value; allowed: one or more values")
            elem = typ[1]
        else:
            nxt = argv[i] if i < len(argv) else None
            if eq:
                values = [inline]
            elif nxt is None or nxt.startswith("--"):
                allowed = _allowed(typ) if typ in (int, float) else "a value"
                fail(f"{key} needs a value; allowed: {allowed}")
            else:
                values = [nxt]
                i += 1
            elem = typ
        if elem in (int, float):
            for value in values:
                try:
                    elem(value)
                except ValueError:
                    fail(f"{key} {value!r} is invalid; allowed: {_allowed(elem)}")
    if len(given) < len(positional):
        fail(f"{positional[len(given)]} is missing; allowed: see --help")
    if len(given) > len(positional):
        fail(f"unexpected argument {given[len(positional)]!r}; allowed: options (see --help)")


def parse(cls, argv: Sequence[str] | None = None, **tyro_kwargs):
    """``precheck`` then ``tyro.cli(cls, args=argv, **tyro_kwargs)`` (``argv``: default ``sys.argv[1:]``)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    precheck(argv, cls)
    if tyro_kwargs.get("prog") is None:
        tyro_kwargs["prog"] = Path(sys.argv[0]).name
    return tyro.cli(cls, args=argv, **tyro_kwargs)


def hooks_from_env(environ: typing.Mapping[str, str] | None = None):
    """The tests' hooks (``hooks.TestHooks``) from the environment: the one place they are read.

    ``SHWM_DEBUG_NAN=policy:<u>`` (PPO update u uses a NaN reward bonus) or ``=pretrain`` (phase 2
    with a NaN KL weight), ``SHWM_TEST_PAUSE_AT_STEP=<k>`` (pause after checkpoint step k),
    ``SHWM_CODE_VERSION`` (the code version in the checkpoint fingerprint).  docs/testing.md."""
    from shwm_jax.run.hooks import TestHooks

    env = os.environ if environ is None else environ
    nan = env.get("SHWM_DEBUG_NAN", "")
    pause = env.get("SHWM_TEST_PAUSE_AT_STEP", "")
    try:
        nan_at = int(nan.split(":", 1)[1]) if nan.startswith("policy:") else None
        pause_at = int(pause) if pause else None
    except ValueError:
        fail(
            f"SHWM_DEBUG_NAN={nan!r} / SHWM_TEST_PAUSE_AT_STEP={pause!r} is invalid; allowed: "
            "policy:<update> or pretrain / an integer"
        )
    return TestHooks(
        nan_at_policy_update=nan_at,
        nan_in_pretrain=nan == "pretrain",
        pause_at_step=pause_at,
        code_version=env.get("SHWM_CODE_VERSION") or None,
    )


# --------------------------------------------------------------------------- train
TRAIN_DESCRIPTION = """Train SHWM-NM: the whole of Algorithm 1 for several seeds (and sweep points), sharded.

    python train.py                                  # full preset, shwm-nm, 5 seeds, paper env (~4-5 min)
    python train.py --preset paper                   # Algorithm 1 at the paper's own budget
    python train.py --preset smoke --num-seeds 2 --out runs/smoke
    python train.py --preset full --variant no-map --env GridNav-PO-8x8 --num-seeds 10
    python train.py --preset smoke --num-seeds 4 --devices 2           # seeds sharded over 2 devices
    python train.py --preset smoke --sweep "ppo.lr=1e-4,3e-4 eta=0,0.01" --num-seeds 2
    python train.py --preset smoke --set wm_epochs=5 ensemble_size=3   # single overrides
    python train.py --resume runs/smoke              # continue a killed or interrupted run

(``shwm-train`` and ``python -m shwm_jax train`` are the same command.)  Prints a progress bar per
phase (``--quiet``: one log line per phase/chunk instead), then a results table (mean ± std [95%
CI] across seeds, with the ``random`` and ``oracle`` reference policies beside it), and writes the
run directory of docs/design.md §5: ``config.json`` (written first; it holds the command's arguments,
which ``--resume`` reuses), ``metrics.json``, ``history.csv``, ``checkpoints/`` (orbax; the last 2
kept) and ``agent/``: the final trained parameters of every seed (agent networks and world model,
``shwm_jax.run.saved_agent``), which ``shwm_jax.load_run`` / ``shwm_jax.load_policy`` load and
``shwm-evaluate RUN_DIR`` re-evaluates and replays (the run ends by printing those commands).  A
sweep writes ``points/<NNN-key=value...>/`` with one ``metrics.json``/``history.csv``/
``config.json``/``agent/`` per point, plus ``sweep.json`` and ``summary.md`` (the summary table).

Presets: ``full`` (the default) trains an agent that solves the paper's env (0.999 greedy success
over 10 seeds, results/gridnav-paper-8x8-480k); ``paper`` is Algorithm 1 at the paper's own budget (100 PPO
updates of one env, one episode each), whose greedy policy is still near uniform and scores below
the random policy (docs/experiments/results.md, "Algorithm 1 at the paper's own budget");
``smoke`` is for tests.

An existing run directory is never overwritten unless ``--overwrite`` is given (without ``--out``
a fresh ``runs/<preset>-<variant>-<env>[-k]`` name is chosen).

Exit status: 0 done; 2 bad command-line/config value or unusable checkpoint (one line on stderr,
nothing written); 3 non-finite loss or parameters (the message names phase, update and loss
terms; the last good checkpoint is kept); 130 interrupted by Ctrl-C, 143 by SIGTERM (a cluster
scheduler's preemption): the current phase or chunk (phase 2 runs in chunks of
``pretrain_checkpoint_every`` epochs) is finished and its checkpoint saved first; continue with
``--resume``.

Multi-host: start one process per host with the same arguments plus ``--coordinator HOST:PORT
--num-processes N --process-id I`` (``jax.distributed.initialize``); the seed mesh spans every
process's devices, each process writes the results of the seeds on its own devices to
``shards/process-I.json`` and process 0 merges them into ``metrics.json``; checkpoints hold all
rows and are written by process 0.  The run directory must be on a filesystem shared by all
processes.
"""


@dataclasses.dataclass
class TrainArgs:
    preset: str = "full"
    """Budget preset: full (an agent that works) | paper (Algorithm 1's own budget) | rooms (phase 3
    tuned for GridNav-Rooms-13x13) | rooms-obs (rooms + the heads' observation embedding, not in the paper)
    | smoke (tests)."""
    variant: str = "shwm-nm"
    """shwm-nm | no-map | no-uncertainty-propagation | no-ensemble | no-bonus | deterministic-latent, or a
    baseline not in the paper: ppo-mlp (PPO on the observation) | ppo-gru (the same with a GRU) |
    ppo-gru-rnd (ppo-gru with RND exploration), or the repaired agent, not in the paper: shwm-obs (obs
    embedding + potential bonus) | shwm-obs-no-bonus | shwm-obs-no-map | shwm-obs-gain |
    shwm-obs-disagree."""
    env: str = "GridNav-Paper-8x8"
    """GridNav-Paper-8x8 | GridNav-PO-8x8 | GridNav-Rooms-13x13, or a MiniGrid task of xminigrid:
    MiniGrid-FourRooms | MiniGrid-DoorKey-8x8 | MiniGrid-Memory-S8 |
    MiniGrid-Memory-S13 | MiniGrid-UnlockPickUp | MiniGrid-BlockedUnlockPickUp (envs.PRESETS)."""
    num_seeds: int = 5
    """Number of seeds, run vmapped (and sharded over --devices)."""
    seed: int = 0
    """First seed; seeds are seed, seed+1, ..."""
    out: str | None = None
    """Run directory (default: a fresh runs/<preset>-<variant>-<env>)."""
    overwrite: bool = False
    """Allow writing into an existing run directory (its old checkpoints are deleted)."""
    eval_episodes: int | None = None
    """Override the number of evaluation episodes per seed."""
    quiet: bool = False
    """No progress bars: one plain log line per phase and chunk (for log files)."""
    overrides: Annotated[tuple[str, ...], tyro.conf.arg(name="set")] = ()
    """Config overrides KEY=VALUE ... (keys: Config field names or sweep aliases, e.g. policy_lr=3e-4)."""
    sweep: tuple[str, ...] = ()
    """Sweep axes KEY=V1,V2 ... (one quoted string or several words); runs the Cartesian product x seeds."""
    devices: int | None = None
    """Devices per process for the seed mesh, capped at the rows (seeds x sweep points); on CPU sets
    JAX_NUM_CPU_DEVICES (default: one CPU device per core, at most --num-seeds, unless
    JAX_NUM_CPU_DEVICES is set; on accelerators all devices)."""
    resume: str | None = None
    """Continue the run in this directory from its latest checkpoint (its saved arguments)."""
    checkpoints: bool = True
    """Save a checkpoint after phase 1, every pre-training chunk and every phase-3 chunk."""
    tensorboard: bool = True
    """Write history.csv's scalars as TensorBoard events to OUT/tb/seed_<s>/ (--no-tensorboard: don't)."""
    coordinator: str | None = None
    """Multi-host: HOST:PORT of process 0 (jax.distributed.initialize)."""
    num_processes: int = 1
    """Multi-host: number of processes."""
    process_id: int = 0
    """Multi-host: this process's index, 0..num_processes-1."""


def parse_train_args(argv: Sequence[str] | None = None, prog: str | None = None) -> TrainArgs:
    """Parse and check (``check_train_args``); with ``--resume DIR`` the saved arguments of DIR are
    the defaults."""
    argv = list(sys.argv[1:] if argv is None else argv)
    kw = {"prog": prog or Path(sys.argv[0]).name, "description": TRAIN_DESCRIPTION}
    args = parse(TrainArgs, argv, **kw)
    if args.resume is not None:
        run = Path(args.resume)
        if not run.is_dir():
            fail(f"--resume {args.resume!r}: no such run directory; allowed: a directory written by train.py")
        try:
            saved = json.loads((run / "config.json").read_text())["args"]
            defaults = TrainArgs(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in saved.items()})
        except (OSError, ValueError, KeyError, TypeError) as e:
            fail(
                f"--resume {args.resume!r}: cannot read its config.json ({type(e).__name__}: {e}); "
                "allowed: a run directory written by train.py"
            )
        args = tyro.cli(TrainArgs, args=argv, default=defaults, **kw)
        args.out = str(run)
    check_train_args(args)
    return args


def check_common_args(args) -> None:
    """The checks train and experiments share: ``--preset``, ``--num-seeds``, ``--seed``, ``--devices``."""
    from shwm_jax.core.config import PRESETS

    if args.preset not in PRESETS:
        fail(f"--preset {args.preset!r} is not a preset; allowed: {', '.join(PRESETS)}")
    if args.num_seeds < 1:
        fail(f"--num-seeds {args.num_seeds} is invalid; allowed: an integer >= 1")
    if args.seed < 0:
        fail(f"--seed {args.seed} is invalid; allowed: an integer >= 0")
    if args.devices is not None and args.devices < 1:
        fail(f"--devices {args.devices} is invalid; allowed: an integer >= 1")


def check_train_args(args: TrainArgs) -> None:
    """Checks of the arguments alone (no config is built, no JAX backend is started)."""
    check_common_args(args)
    if args.num_processes < 1:
        fail(f"--num-processes {args.num_processes} is invalid; allowed: an integer >= 1")
    if not 0 <= args.process_id < args.num_processes:
        fail(f"--process-id {args.process_id} is invalid; allowed: 0..{args.num_processes - 1}")
    if args.num_processes > 1 and not args.coordinator:
        fail("--coordinator is missing; allowed: HOST:PORT of process 0 (required with --num-processes > 1)")
    if args.num_processes > 1 and not (args.out or args.resume):
        fail(
            "--out is missing; allowed: a run directory on a filesystem shared by all processes "
            "(required with --num-processes > 1)"
        )
    if args.coordinator and args.coordinator.rpartition(":")[2].isdigit() is False:
        fail(f"--coordinator {args.coordinator!r} is invalid; allowed: HOST:PORT")
    if args.eval_episodes is not None and args.eval_episodes < 1:
        fail(f"Config.eval_episodes={args.eval_episodes} is invalid; allowed: an integer >= 1")


def setup_jax(args: TrainArgs, rows: int | None = None) -> None:
    """Device count and multi-host setup; must run before the first JAX operation.

    ``--devices`` above ``rows`` (``plan.plan_rows``) is capped at it, with a notice
    (``sharding.cap_devices``): more devices would only run padding rows.
    """
    from shwm_jax.run import sharding

    if rows is not None:
        args.devices = sharding.cap_devices(args.devices, rows, args.num_processes)
    if args.devices is not None or args.num_processes <= 1:  # multi-process default: all devices
        try:
            sharding.configure_cpu_devices(args.devices, args.num_seeds)
        except RuntimeError as e:
            fail(str(e))
    if args.num_processes > 1:
        sharding.initialize_distributed(args.coordinator, args.num_processes, args.process_id)


def run_train(args: TrainArgs, hooks=None) -> dict:
    """Train checked ``args``: ``plan.make_plan``, ``setup_jax``, ``driver.execute``; returns the
    metrics (or the sweep summary).  ``hooks``: ``hooks.TestHooks`` (default none)."""
    from shwm_jax.run import driver
    from shwm_jax.run.hooks import NO_HOOKS
    from shwm_jax.run.plan import make_plan, plan_rows

    plan = make_plan(args)
    setup_jax(args, plan_rows(plan))
    return driver.execute(plan, NO_HOOKS if hooks is None else hooks)


def train_main(argv: Sequence[str] | None = None, prog: str | None = None) -> int:
    """``train.py`` / ``shwm-train`` / ``python -m shwm_jax train``."""
    args = parse_train_args(argv, prog)
    run_train(args, hooks_from_env())
    return 0


# --------------------------------------------------------------------------- experiments
EXPERIMENTS_DESCRIPTION = (
    "The paper's evaluation (§4), measured: Tables 3-5, Figures 2-8 and a results report, from one "
    "command (see shwm_jax.run.experiments and docs/cli.md)."
)


@dataclasses.dataclass
class ExperimentsArgs:
    tables: tuple[int, ...] = (3, 4, 5)
    """Which of the paper's tables to reproduce (3 4 5)."""
    preset: str = "paper"
    """Budget preset: paper | full | rooms | rooms-obs | smoke."""
    env: str = "GridNav-Paper-8x8"
    """GridNav-Paper-8x8 | GridNav-PO-8x8 | GridNav-Rooms-13x13, or a MiniGrid task of xminigrid:
    MiniGrid-FourRooms | MiniGrid-DoorKey-8x8 | MiniGrid-Memory-S8 |
    MiniGrid-Memory-S13 | MiniGrid-UnlockPickUp | MiniGrid-BlockedUnlockPickUp (envs.PRESETS)."""
    num_seeds: int = 10
    """Seeds per row, vmapped."""
    seed: int = 0
    """First seed; seeds are seed, seed+1, ..."""
    eval_episodes: int | None = None
    """Override the evaluation episodes per seed."""
    variants: tuple[str, ...] | None = None
    """Train only these variants (default: every variant the tables need)."""
    overrides: Annotated[tuple[str, ...], tyro.conf.arg(name="set")] = ()
    """Config overrides KEY=VALUE ... applied to the preset before each variant's switch; with --append,
    the entries beyond the directory's own make a row of their own (<variant>@KEY=VALUE), applied
    after its variant's switch."""
    out: str | None = None
    """Output directory (default: results/<env>-<budget>, the results index's naming scheme: the env in
    lower case and the PPO env steps per seed after --set, e.g. results/gridnav-po-8x8-480k)."""
    overwrite: bool = False
    """Allow writing into an existing directory."""
    append: bool = False
    """Add the variants missing from an existing --out of the same env, preset, seeds and config (the
    variants it already has are kept, not rerun); figures and report are rebuilt."""
    figures: bool = True
    """Draw the figures (--no-figures: skip them)."""
    keep_world_models: bool = True
    """Keep each pre-training's world models in OUT/pretrained/ (~2.6 MB per seed), so a later --append
    of the same code reuses them instead of pre-training again (--no-keep-world-models: don't)."""
    trajectory_candidates: int = 4
    """Greedy episodes played for Figs. 4-7; the first success is drawn."""
    quiet: bool = False
    """One log line per variant and phase only."""
    devices: int | None = None
    """Devices for the seed mesh, capped at --num-seeds; on CPU sets JAX_NUM_CPU_DEVICES (default: one
    CPU device per core, at most --num-seeds, unless JAX_NUM_CPU_DEVICES is set; on accelerators all
    devices)."""
    tensorboard: bool = True
    """Write each row's history.csv scalars as TensorBoard events to OUT/runs/<row>/tb/seed_<s>/
    (--no-tensorboard: don't)."""

    def canonical_command(self) -> str:
        """The command with every option explicit (so it reproduces the run even if defaults change)."""
        parts = ["python", "-m", "shwm_jax.experiments", "--tables", *map(str, self.tables)]
        parts += ["--preset", self.preset, "--env", self.env, "--num-seeds", str(self.num_seeds)]
        parts += ["--seed", str(self.seed)]
        if self.eval_episodes is not None:
            parts += ["--eval-episodes", str(self.eval_episodes)]
        if self.variants:
            parts += ["--variants", *self.variants]
        if self.overrides:
            parts += ["--set", *self.overrides]
        parts += ["--out", self.out]
        if self.overwrite:
            parts.append("--overwrite")
        if self.append:
            parts.append("--append")
        if not self.figures:
            parts.append("--no-figures")
        if not self.keep_world_models:
            parts.append("--no-keep-world-models")
        if self.trajectory_candidates != 4:
            parts += ["--trajectory-candidates", str(self.trajectory_candidates)]
        if self.quiet:
            parts.append("--quiet")
        if self.devices is not None:
            parts += ["--devices", str(self.devices)]
        if not self.tensorboard:
            parts.append("--no-tensorboard")
        return " ".join(shlex.quote(p) for p in parts)


def parse_experiments_args(argv: Sequence[str] | None = None, prog: str | None = None) -> ExperimentsArgs:
    """Parse and check; ``tables`` becomes a sorted list and ``out`` gets its default."""
    args = parse(ExperimentsArgs, argv, prog=prog, description=EXPERIMENTS_DESCRIPTION)
    import envs
    from shwm_jax.core.config import VARIANTS

    for t in args.tables:
        if t not in (3, 4, 5):
            fail(f"--tables {t} is invalid; allowed: 3, 4, 5")
    check_common_args(args)
    if args.env not in envs.PRESETS:
        fail(f"--env {args.env!r} is not an environment; allowed: {', '.join(envs.PRESETS)}")
    if args.eval_episodes is not None and args.eval_episodes < 1:
        fail(f"--eval-episodes {args.eval_episodes} is invalid; allowed: an integer >= 1")
    if args.trajectory_candidates < 1:
        fail(f"--trajectory-candidates {args.trajectory_candidates} is invalid; allowed: an integer >= 1")
    if args.append and args.overwrite:
        fail("--append and --overwrite exclude each other; allowed: one of them")
    for v in args.variants or []:
        if v not in VARIANTS:
            fail(
                f"--variants {v!r} is not a variant; allowed: {', '.join(VARIANTS)} "
                "(the reference policies random and oracle are always evaluated)"
            )
    args.tables = sorted(set(args.tables))
    if args.out is None:
        args.out = str(Path("results") / default_out_name(args))
    return args


def default_out_name(args: ExperimentsArgs) -> str:
    """``<env>-<budget>`` (``-grid-frame`` after it for a MiniGrid table of the grid-frame
    observation): the directory name the results index's scheme gives these rows
    (``shwm_jax.analysis.index.scheme_name``), from the preset, env and ``--set`` overrides."""
    from shwm_jax.analysis.index import budget_name, observation_suffix
    from shwm_jax.core.algorithm import ppo_env_steps
    from shwm_jax.run import sweep
    from shwm_jax.run.plan import build_config

    try:
        base = sweep.parse_set(args.overrides)
        # the baselines' own fields change neither the budget nor the observation (and shwm-nm refuses them)
        base = {k: v for k, v in base.items() if not k.startswith(("baseline_", "rnd_"))}
        cfg = build_config(args.preset, "shwm-nm", args.env, base=base)
    except ValueError as e:
        fail(str(e))
    suffix = observation_suffix(args.env, cfg.observation_kind)
    return f"{args.env.lower()}-{budget_name(ppo_env_steps(cfg))}{suffix}"


def experiments_main(argv: Sequence[str] | None = None, prog: str | None = None) -> int:
    """``shwm-experiments`` / ``python -m shwm_jax experiments`` / ``python -m shwm_jax.experiments``."""
    args = parse_experiments_args(argv, prog)
    from shwm_jax.run import experiments, sharding

    args.devices = sharding.cap_devices(args.devices, args.num_seeds)  # each variant: num_seeds rows
    try:
        sharding.configure_cpu_devices(args.devices, args.num_seeds)
    except RuntimeError as e:
        fail(str(e))
    path = experiments.run(args, hooks_from_env())
    print(Path(path).read_text().split("## Headline", 1)[-1].split("\n## ", 1)[0].strip())
    print(f"\nreport: {path}")
    return 0


# --------------------------------------------------------------------------- evaluate
EVALUATE_DESCRIPTION = """Re-evaluate or replay the saved agent of a run: ``shwm-evaluate RUN_DIR ...``.

    shwm-evaluate runs/full-shwm-nm-GridNav-Paper-8x8                    # as in training
    shwm-evaluate RUN --episodes 5000 --sampled --seeds 0 1 --out eval.json
    shwm-evaluate RUN --env GridNav-PO-8x8                                # transfer
    shwm-evaluate RUN --replay replay.gif --episodes 2                    # watch

(``python -m shwm_jax evaluate`` is the same command.)  Evaluation: every selected seed's saved
agent (``shwm_jax.load_run``) plays ``--episodes`` episodes (default: the run's ``eval_episodes``)
on ``--env`` (default: the training env), greedy (argmax of pi) or, with ``--sampled``, with
actions drawn from pi; no epsilon in either.  The episodes use the training run's evaluation keys
(``algorithm.phase_keys(PRNGKey(seed)).eval``, ``fold_in(., 1)`` for ``--sampled``), so with the
defaults the numbers are those of the run's ``metrics.json`` (``eval``, or ``eval_sampled`` with
``--sampled``).  Prints the table (mean ± std [95% bootstrap CI] across seeds) with the ``random``
and ``oracle`` reference policies beside it, evaluated on the same env, episodes and seeds, and
writes JSON to ``--out`` (default ``RUN_DIR/evaluations/<env>-<greedy|sampled>-<episodes>.json``).
Another env is allowed when its observations have the trained shape (GridNav-Paper-8x8 and
GridNav-PO-8x8 are both 8x8x3).

Replay (``--replay OUT.gif``, or ``.mp4`` where ffmpeg exists): ``--episodes`` (default 1) episodes
of the first selected seed's agent, recorded step by step and drawn by ``shwm_jax.analysis.replay``.

Exit status: 0 done; 2 a bad argument or an agent that cannot be loaded (one line on stderr,
nothing written).
"""


@dataclasses.dataclass
class EvaluateArgs:
    run_dir: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="RUN_DIR")]
    """A run directory of train.py (or a sweep point)."""
    episodes: int | None = None
    """Episodes per seed (default: the run's eval_episodes); --replay: episodes shown (default 1)."""
    env: str | None = None
    """Env preset to evaluate on (default: the training env)."""
    sampled: bool = False
    """Actions drawn from pi instead of its argmax."""
    seeds: tuple[int, ...] | None = None
    """Seeds of the run (default: all)."""
    out: str | None = None
    """JSON file (default: RUN_DIR/evaluations/ENV-MODE-N.json)."""
    replay: str | None = None
    """Write a replay instead (OUT.gif, or .mp4 where ffmpeg exists)."""


def evaluate_main(argv: Sequence[str] | None = None, prog: str | None = None) -> int:
    """``shwm-evaluate`` / ``python -m shwm_jax evaluate``."""
    args = parse(EvaluateArgs, argv, prog=prog, description=EVALUATE_DESCRIPTION)
    if args.episodes is not None and args.episodes < 1:
        fail(f"--episodes {args.episodes} is invalid; allowed: an integer >= 1")
    if args.replay is not None and Path(args.replay).suffix.lower() not in (".gif", ".mp4"):
        fail(f"--replay {args.replay!r} is invalid; allowed: a path ending in .gif (.mp4 with ffmpeg)")
    if args.replay is not None and args.out is not None:
        fail("--out and --replay exclude each other; allowed: one of them")
    from shwm_jax.run import evaluate

    return evaluate.evaluate_run(
        args.run_dir,
        env=args.env,
        episodes=args.episodes,
        sampled=args.sampled,
        seeds=None if args.seeds is None else list(args.seeds),
        out=args.out,
        replay_path=args.replay,
    )


# --------------------------------------------------------------------------- report
REPORT_DESCRIPTION = (
    "Tables 3-5 of the paper, measured, and the results report of an experiment directory: rewrites "
    "table{3,4,5}.md/.csv, headline.md and report.md from its JSON files alone (shwm_jax.analysis.report).  "
    "With --index, DIR holds results directories (e.g. results): writes DIR/README.md, one table row per "
    "directory with its env, budget, seeds, rows, commits, dates and machine (shwm_jax.analysis.index)."
)


@dataclasses.dataclass
class ReportArgs:
    run_dir: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="DIR")]
    """An experiment directory written by shwm-experiments (with --index: a directory of results
    directories, e.g. results)."""
    index: bool = False
    """Write DIR/README.md, the index of the results directories in DIR, instead of a report."""


def report_main(argv: Sequence[str] | None = None, prog: str | None = None) -> int:
    """``shwm-report DIR`` / ``python -m shwm_jax report DIR``; ``--index DIR``: ``DIR/README.md``."""
    args = parse(ReportArgs, argv, prog=prog, description=REPORT_DESCRIPTION)
    if args.index:
        from shwm_jax.analysis import index

        if not Path(args.run_dir).is_dir():
            fail(f"--index {args.run_dir!r}: no such directory; allowed: a directory of results directories")
        try:
            print(index.write_index(args.run_dir))
        except ValueError as e:
            fail(f"--index {e}; allowed: a directory of results directories")
        return 0
    if not (Path(args.run_dir) / "runs").is_dir():
        fail(f"{args.run_dir}: no runs/ directory; allowed: a directory written by shwm-experiments")
    from shwm_jax.analysis import report

    print(report.write_report(args.run_dir))
    return 0


# --------------------------------------------------------------------------- python -m shwm_jax
COMMANDS: dict[str, Callable[..., int]] = {
    "train": train_main,
    "experiments": experiments_main,
    "evaluate": evaluate_main,
    "report": report_main,
}
USAGE = """usage: python -m shwm_jax {train,experiments,evaluate,report} [ARGS ...]

  train        Algorithm 1 for several seeds and sweep points (= train.py, shwm-train)
  experiments  the paper's Tables 3-5, figures and report (= shwm-experiments)
  evaluate     re-evaluate, transfer or replay a run's saved agents (= shwm-evaluate)
  report       rebuild the tables and report of an experiment directory, or with --index the
               results index DIR/README.md (= shwm-report)

python -m shwm_jax COMMAND --help prints the command's flags."""


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m shwm_jax COMMAND ...``: dispatch to ``COMMANDS[COMMAND]``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0 if argv else 2
    cmd, rest = argv[0], argv[1:]
    if cmd not in COMMANDS:
        fail(f"unknown command {cmd!r}; allowed: {', '.join(COMMANDS)} (see python -m shwm_jax --help)")
    return COMMANDS[cmd](rest, prog=f"python -m shwm_jax {cmd}")
