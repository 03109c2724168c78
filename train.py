"""Train SHWM-NM: the whole of Algorithm 1 for several seeds (and sweep points), sharded over devices.

    python train.py                                  # full preset, shwm-nm, 5 seeds, paper env (~4-5 min)
    python train.py --preset paper                   # Algorithm 1 at the paper's own budget
    python train.py --preset smoke --num-seeds 2 --out runs/smoke
    python train.py --preset full --variant no-map --env GridNav-PO-8x8 --num-seeds 10
    python train.py --preset smoke --num-seeds 4 --devices 2           # seeds sharded over 2 devices
    python train.py --preset smoke --sweep "ppo.lr=1e-4,3e-4 eta=0,0.01" --num-seeds 2
    python train.py --preset smoke --set wm_epochs=5 ensemble_size=3   # single overrides
    python train.py --resume runs/smoke              # continue a killed or interrupted run

Prints a progress bar per phase (``--quiet``: one log line per phase/chunk instead), then a
results table (mean ± std [95% CI] across seeds, with the ``random`` and ``oracle`` reference
policies beside it), and writes the run directory of DESIGN §5: ``config.json`` (written first;
it holds the command's arguments, which ``--resume`` reuses), ``metrics.json``, ``history.csv``
``checkpoints/`` (orbax; the last 2 kept) and ``agent/``: the final trained parameters of every
seed (agent networks and world model, ``shwm_jax.run.saved_agent``), which ``shwm_jax.load_run`` /
``shwm_jax.load_policy`` load and ``python -m shwm_jax.evaluate RUN_DIR`` re-evaluates and replays
(the run ends by printing those commands).  A sweep writes ``points/<NNN-key=value...>/`` with one
``metrics.json``/``history.csv``/``config.json``/``agent/`` per point, plus ``sweep.json`` and
``summary.md`` (the summary table).

Presets: ``full`` (the default) trains an agent that solves the paper's env (0.999 greedy success
over 10 seeds, README); ``paper`` is Algorithm 1 at the paper's own budget (100 PPO updates of
one env, one episode each), whose greedy policy is still near uniform and scores below the random
policy (README, "Algorithm 1 at the paper's own budget"); ``smoke`` is for tests.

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

from __future__ import annotations

import dataclasses
import json
import shutil
import signal
import sys
import time
import typing
from pathlib import Path
from typing import Annotated, NamedTuple

import numpy as np
import tyro


@dataclasses.dataclass
class Args:
    preset: str = "full"
    """Budget preset: full (an agent that works) | paper (Algorithm 1's own budget) | smoke (tests)."""
    variant: str = "shwm-nm"
    """shwm-nm | no-map | no-uncertainty-propagation | no-ensemble | no-bonus | deterministic-latent."""
    env: str = "GridNav-Paper-8x8"
    """GridNav-Paper-8x8 | GridNav-PO-8x8 | GridNav-Rooms-13x13."""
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
    coordinator: str | None = None
    """Multi-host: HOST:PORT of process 0 (jax.distributed.initialize)."""
    num_processes: int = 1
    """Multi-host: number of processes."""
    process_id: int = 0
    """Multi-host: this process's index, 0..num_processes-1."""


def fail(msg: str, code: int = 2):
    print(f"error: {msg}", file=sys.stderr)
    raise SystemExit(code)


# --------------------------------------------------------------------------- parsing
def _flags() -> dict[str, type]:
    """``--flag`` -> the type its value must parse as (bool flags: ``bool``, no value)."""
    hints = typing.get_type_hints(Args)
    out = {}
    for f in dataclasses.fields(Args):
        flag = "--" + ("set" if f.name == "overrides" else f.name).replace("_", "-")
        typ = hints[f.name]
        args = [a for a in typing.get_args(typ) if a is not type(None)]
        base = typ if not args or typing.get_origin(typ) is tuple else args[0]
        out[flag] = tuple if typing.get_origin(typ) is tuple else base
        if base is bool:
            out["--no-" + flag[2:]] = bool
    return out


def precheck_argv(argv: list[str]) -> None:
    """One-line errors (exit 2) for an unknown option or a value of the wrong type, before tyro
    (whose own messages are multi-line boxes)."""
    flags = _flags()
    for i, tok in enumerate(argv):
        if tok in ("-h", "--help"):
            return
        if not tok.startswith("--"):
            continue
        key, eq, inline = tok.partition("=")
        key = "--" + key[2:].replace("_", "-")  # tyro accepts --num_seeds too
        if key not in flags:
            fail(f"unknown option {key!r}; allowed: {', '.join(sorted(flags))} (see --help)")
        typ = flags[key]
        if typ in (int, float):
            nxt = argv[i + 1] if i + 1 < len(argv) else None
            value = inline if eq else (None if nxt is None or nxt.startswith("--") else nxt)
            if value is None:
                fail(f"{key} needs a value; allowed: {'an integer' if typ is int else 'a number'}")
            try:
                typ(value)
            except ValueError:
                fail(f"{key} {value!r} is invalid; allowed: {'an integer' if typ is int else 'a number'}")


def parse_args(argv: list[str] | None = None) -> Args:
    """tyro parse; with ``--resume DIR`` the saved arguments of DIR are the defaults."""
    precheck_argv(list(sys.argv[1:] if argv is None else argv))
    args = tyro.cli(Args, args=argv, description=__doc__)
    if args.resume is None:
        return args
    run = Path(args.resume)
    if not run.is_dir():
        fail(f"--resume {args.resume!r}: no such run directory; allowed: a directory written by train.py")
    try:
        saved = json.loads((run / "config.json").read_text())["args"]
        defaults = Args(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in saved.items()})
    except (OSError, ValueError, KeyError, TypeError) as e:
        fail(
            f"--resume {args.resume!r}: cannot read its config.json ({type(e).__name__}: {e}); "
            "allowed: a run directory written by train.py"
        )
    args = tyro.cli(Args, args=argv, default=defaults, description=__doc__)
    args.out = str(run)
    return args


def check_args(args: Args) -> None:
    """Checks of the arguments alone (no config is built, no JAX backend is started)."""
    from shwm_jax.core.config import PRESETS

    if args.preset not in PRESETS:
        fail(f"--preset {args.preset!r} is not a preset; allowed: {', '.join(PRESETS)}")
    if args.num_seeds < 1:
        fail(f"--num-seeds {args.num_seeds} is invalid; allowed: an integer >= 1")
    if args.seed < 0:
        fail(f"--seed {args.seed} is invalid; allowed: an integer >= 0")
    if args.devices is not None and args.devices < 1:
        fail(f"--devices {args.devices} is invalid; allowed: an integer >= 1")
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


def setup_jax(args: Args, rows: int | None = None) -> None:
    """Device count and multi-host setup; must run before the first JAX operation.

    ``--devices`` above ``rows`` (``plan_rows``) is capped at it, with a notice (``sharding.cap_devices``):
    more devices would only run padding rows.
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


class Plan(NamedTuple):
    args: Args
    seeds: list[int]
    points: list  # sweep.Point
    configs: list  # Config per point
    groups: list[list[int]]  # point indices per static group
    out: Path
    is_sweep: bool


def build_config(args: Args, overrides: dict | None = None, assign: dict | None = None):
    """The config of one point: preset (+ env, eval episodes) -> variant -> --set -> sweep assignment.

    Raises ``ValueError`` with a one-line message naming the field, the value and what is allowed.
    """
    from shwm_jax.core.config import REFERENCE_POLICIES, VARIANTS, get_preset

    merged = {**(overrides or {}), **(assign or {})}
    variant = merged.pop("variant", args.variant)
    if variant in REFERENCE_POLICIES:
        raise ValueError(
            f"--variant {variant!r} is a reference policy; it is always reported beside the agent. "
            f"Allowed variants: {', '.join(VARIANTS)}"
        )
    if variant not in VARIANTS:
        raise ValueError(f"--variant {variant!r} is not a variant; allowed: {', '.join(VARIANTS)}")
    base = {"env_id": merged.pop("env_id", args.env)}
    if args.eval_episodes is not None:
        base["eval_episodes"] = args.eval_episodes
    cfg = get_preset(args.preset, **base).for_variant(variant)
    if merged:
        cfg = cfg.replace(**merged)
    return cfg.validate()


def plan_rows(plan: Plan) -> int:
    """The most rows (sweep points x seeds) one ``SeedRunner`` of the plan shards over the devices."""
    return max(len(g) for g in plan.groups) * len(plan.seeds)


def make_plan(args: Args) -> Plan:
    """Validate everything and choose the run directory; writes nothing and starts no JAX backend."""
    from shwm_jax.run import sweep

    check_args(args)
    try:
        overrides = sweep.parse_set(args.overrides)
        axes = sweep.parse_sweep(args.sweep)
    except sweep.SweepError as e:
        fail(str(e))
    pts = sweep.points(axes)
    configs = []
    for p in pts:
        try:
            configs.append(build_config(args, overrides, p.assign))
        except ValueError as e:
            fail(f"{e}" + (f" (in sweep point {p.label})" if p.label else ""))
    seeds = list(range(args.seed, args.seed + args.num_seeds))
    out = Path(args.resume) if args.resume else choose_run_dir(args)
    return Plan(args, seeds, pts, configs, sweep.groups(configs), out, bool(axes))


def choose_run_dir(args: Args) -> Path:
    if args.process_id > 0:  # process 0 checks (and creates) the directory; the others follow it
        return Path(args.out)
    if args.out is not None:
        out = Path(args.out)
        if out.exists() and not out.is_dir():
            fail(f"--out {out} exists and is not a directory; allowed: a new or empty directory")
        if out.exists() and any(out.iterdir()) and not args.overwrite:
            fail(f"run directory {out} exists; pass --overwrite to write into it, or choose another --out")
        return out
    base = Path("runs") / f"{args.preset}-{args.variant}-{args.env}"
    out, k = base, 1
    while out.exists():
        out = base.with_name(f"{base.name}-{k}")
        k += 1
    return out


# --------------------------------------------------------------------------- progress
class Progress:
    """A tqdm bar per phase (env steps/s, latest mean return), or log lines with ``quiet``."""

    def __init__(self, quiet: bool, cfg, label: str = ""):
        self.quiet, self.cfg, self.label = quiet, cfg, (f"{label} " if label else "")
        self.bar = None
        self.t0 = time.perf_counter()
        self.n_rows = 1

    def log(self, msg: str) -> None:
        print(f"[{time.strftime('%H:%M:%S')}] {self.label}{msg}", file=sys.stderr, flush=True)

    def phase(self, name: str) -> None:
        self.close()
        self.t0 = time.perf_counter()
        if self.quiet:
            self.log(f"{name}: started")
            return
        from tqdm.auto import tqdm

        total = self.cfg.num_updates if name == "policy" else 1
        self.bar = tqdm(
            total=total,
            desc=f"{self.label}{name:>8}",
            unit="upd" if name == "policy" else "phase",
            leave=True,
            dynamic_ncols=True,
            file=sys.stderr,
        )

    def phase_end(self, name: str, info: dict) -> None:
        sec = info.get("seconds") or (time.perf_counter() - self.t0)
        post = {}
        if "env_steps" in info and sec > 0:
            post["env_steps/s"] = f"{info['env_steps'] / sec:,.0f}"
        if "episodes" in info and sec > 0:
            post["episodes/s"] = f"{info['episodes'] / sec:,.0f}"
        if "val_loss" in info:
            post["val_loss"] = f"{info['val_loss']:.4f}"
        if self.quiet:
            extra = ", ".join(f"{k} {v}" for k, v in post.items())
            self.log(f"{name}: done in {sec:.1f}s" + (f" ({extra})" if extra else ""))
        elif self.bar is not None:
            self.bar.update(self.bar.total - self.bar.n)
            if post:
                self.bar.set_postfix(post)

    def chunk(self, runner, done, metrics) -> None:
        c = self.cfg
        steps = runner.env_steps(updates=next(iter(metrics.values())).shape[1])
        rate = f"{steps / runner.last_chunk_s:,.0f}" if runner.last_chunk_s > 0 else "-"
        ret = float(np.mean(metrics["episode_return"][:, -1]))
        succ = float(np.mean(metrics["success_rate"][:, -1]))
        if self.quiet:
            self.log(
                f"policy: update {done}/{c.num_updates}, mean return {ret:.3f}, success {succ:.2f}, "
                f"{rate} env steps/s"
            )
        elif self.bar is not None:
            self.bar.update(done - self.bar.n)
            self.bar.set_postfix({"env_steps/s": rate, "ret": f"{ret:.2f}", "succ": f"{succ:.2f}"})

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


# --------------------------------------------------------------------------- running
def run_fingerprint(plan: Plan, group: list[int]) -> str:
    """Checkpoint fingerprint of one group: its configs (less ``config.HOST_ONLY_FIELDS``, which change
    no number and so may differ on ``--resume``), the seeds, the sweep assignments and the code version
    (``SHWM_CODE_VERSION`` overrides the latter: a test hook, so that tests running beside edits of
    the source tree can resume their own checkpoints)."""
    import os

    from shwm_jax.core.config import HOST_ONLY_FIELDS
    from shwm_jax.run import checkpoint

    version = os.environ.get("SHWM_CODE_VERSION") or checkpoint.code_version()
    payload = {
        "configs": [
            {k: v for k, v in plan.configs[i].to_dict().items() if k not in HOST_ONLY_FIELDS} for i in group
        ],
        "seeds": plan.seeds,
        "points": [plan.points[i].assign for i in group],
    }
    return checkpoint.fingerprint(payload, version)


def checkpoint_dir(plan: Plan, g: int) -> Path:
    d = plan.out / "checkpoints"
    return d / f"group-{g}" if len(plan.groups) > 1 else d


def quiet_closed_loop_noise() -> None:
    """Drop the "Event loop is closed" errors that tensorstore's reader threads raise after orbax has
    given up on a corrupt checkpoint (see shwm_jax/checkpoint.py); the CheckpointError is what counts."""
    default = sys.unraisablehook

    def hook(u):
        if isinstance(u.exc_value, RuntimeError) and "Event loop is closed" in str(u.exc_value):
            return
        default(u)

    sys.unraisablehook = hook


class Interrupt:
    """Ctrl-C (SIGINT) or SIGTERM (how a cluster scheduler preempts a job): the first sets a flag (the
    runner finishes the current phase or chunk, saves its checkpoint and stops; the exit status is
    then ``status``: 130 after Ctrl-C, 143 after SIGTERM); a second signal aborts at once."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.signum: int | None = None
        self._old = {s: signal.signal(s, self._handle) for s in self.SIGNALS}

    @property
    def flag(self) -> bool:
        return self.signum is not None

    @property
    def status(self) -> int:
        """128 + the signal number: 143 after SIGTERM, else 130 (Ctrl-C)."""
        return 128 + int(signal.SIGTERM if self.signum == signal.SIGTERM else signal.SIGINT)

    def describe(self) -> str:
        return "terminated (SIGTERM)" if self.signum == signal.SIGTERM else "interrupted"

    def _handle(self, signum, frame):
        if self.flag:
            if signum == signal.SIGINT:
                raise KeyboardInterrupt
            import os

            signal.signal(signum, signal.SIG_DFL)  # a second SIGTERM: die as if unhandled (status 143)
            os.kill(os.getpid(), signum)
            return
        self.signum = signum
        if signum == signal.SIGTERM:
            notice = "\nSIGTERM: finishing the current step and saving a checkpoint (a second SIGTERM aborts)"
        else:
            notice = "\ninterrupt: finishing the current step and saving a checkpoint (Ctrl-C again to abort)"
        print(notice, file=sys.stderr, flush=True)

    def __call__(self) -> bool:
        return self.flag

    def restore(self):
        for s, old in self._old.items():
            signal.signal(s, old)


def main(args: Args) -> dict:
    plan = make_plan(args)  # check_args included
    setup_jax(args, plan_rows(plan))
    return execute(plan)


def execute(plan: Plan) -> dict:
    import jax

    from shwm_jax.core import calibration, evaluate
    from shwm_jax.run import results, sharding
    from shwm_jax.run.checkpoint import CheckpointError
    from shwm_jax.run.runner import Interrupted, NonFiniteError, SeedRunner
    from shwm_jax.run.sharding import SeedMesh, barrier

    args = plan.args
    t_start = time.perf_counter()
    pid, nproc = jax.process_index(), jax.process_count()
    try:
        mesh = SeedMesh(args.devices)
    except ValueError as e:
        fail(str(e))

    # Build every runner and, on --resume, read every checkpoint before anything is written.
    quiet_closed_loop_noise()
    runners, ckpts, restored = [], [], []
    for g, group in enumerate(plan.groups):
        try:
            runner = SeedRunner([plan.configs[i] for i in group], plan.seeds, mesh=mesh)
        except ValueError as e:
            fail(str(e))
        ck = None
        if args.checkpoints or args.resume:
            ck = sharding.checkpointer(checkpoint_dir(plan, g), fingerprint=run_fingerprint(plan, group))
        rs = None
        if args.resume:
            try:
                if ck.latest_step() is None and g == 0:
                    raise CheckpointError(
                        f"no checkpoint found in {ck.directory}; nothing to resume "
                        "(start the run again without --resume)"
                    )
                rs = runner.restore(ck) if ck.latest_step() is not None else None
            except CheckpointError as e:
                fail(f"cannot resume: {e}")
        runners.append(runner)
        ckpts.append(ck if args.checkpoints else None)
        restored.append(rs)

    out = plan.out
    if not args.resume:
        if pid == 0:
            out.mkdir(parents=True, exist_ok=True)
            if args.overwrite and (out / "checkpoints").exists():
                shutil.rmtree(out / "checkpoints")
            write_config_json(plan, mesh, results)
        barrier("shwm-run-dir")

    interrupt = Interrupt()
    local_rows: list[dict] = []
    group_info = []
    timing = {"compile_s": 0.0, "collect_s": 0.0, "pretrain_s": 0.0, "policy_s": 0.0, "eval_s": 0.0}
    try:
        for g, group in enumerate(plan.groups):
            runner = runners[g]
            label = f"[group {g + 1}/{len(plan.groups)}]" if len(plan.groups) > 1 else ""
            prog = Progress(args.quiet, runner.config, label)
            if restored[g] is not None:
                rs = restored[g]
                done = (
                    f"pretrain, {rs.epochs_done} of {runner.config.wm_epochs} epochs done"
                    if rs.phase == "pretrain_epochs"
                    else f"{rs.phase}, {rs.updates_done} updates done"
                )
                prog.log(f"resuming from checkpoint step {rs.step} ({done})")
            try:
                tout = runner.run(
                    on_phase=prog.phase,
                    on_phase_end=prog.phase_end,
                    on_chunk=lambda d, m, s, h, r=runner, p=prog: p.chunk(r, d, m),
                    checkpointer=ckpts[g],
                    restored=restored[g],
                    should_stop=interrupt,
                )
            finally:
                prog.close()
                if ckpts[g] is not None:
                    ckpts[g].close()
            if pid == 0:
                save_agents(plan, group, runner)
            for k in timing:
                timing[k] += runner.timing[k]
            group_info.append(
                {"points": group, "compiles": dict(runner.compiles), "timing": dict(runner.timing)}
            )
            local_rows += row_results(plan, group, runner, tout, calibration, results)
    except NonFiniteError as e:
        fail(str(e), 3)
    except Interrupted as e:
        where = (
            f"checkpoint step {e.step} is saved in {out / 'checkpoints'}"
            if e.step is not None
            else "no checkpoint was saved (checkpoints are off)"
        )
        print(
            f"{interrupt.describe()} after {e.phase}: {where}; continue with: python train.py --resume {out}",
            file=sys.stderr,
        )
        raise SystemExit(interrupt.status) from None
    except CheckpointError as e:
        fail(f"checkpointing failed: {e}", 1)
    finally:
        interrupt.restore()

    # Reference policies, per (env, eval episodes, seed) of this process's rows.
    refs = {}
    for r in local_rows:
        cfg = plan.configs[r["point"]]
        key = (cfg.env_id, cfg.eval_episodes, r["seed"])
        if key not in refs:
            refs[key] = {
                name: {
                    k: float(v)
                    for k, v in evaluate.evaluate_reference(
                        jax.random.PRNGKey(r["seed"]), cfg.env_id, name, cfg.eval_episodes
                    ).items()
                }
                for name in ("random", "oracle")
            }
        r["references"] = refs[key]

    timing["devices"] = mesh.size
    shard = {"process": pid, "rows": local_rows, "timing": timing, "groups": group_info}
    if nproc > 1:
        (out / "shards").mkdir(exist_ok=True)
        results.write_json(out / "shards" / f"process-{pid}.json", shard)
        barrier("shwm-shards")
        if pid != 0:
            print(f"process {pid}: wrote {out / 'shards' / f'process-{pid}.json'}")
            return {}
        shards = [json.loads((out / "shards" / f"process-{i}.json").read_text()) for i in range(nproc)]
    else:
        shards = [shard]
    all_rows = [r for s in shards for r in s["rows"]]
    timing["total_s"] = time.perf_counter() - t_start
    return write_results(plan, all_rows, timing, shards, results)


def agent_dir(plan: Plan, point: int) -> Path:
    """Where the saved agent of a point goes: ``<run>/agent``, or ``<run>/points/<p>/agent`` in a sweep."""
    from shwm_jax.run.saved_agent import AGENT_DIR

    base = plan.out / "points" / plan.points[point].dirname if plan.is_sweep else plan.out
    return base / AGENT_DIR


def save_agents(plan: Plan, group: list[int], runner) -> None:
    """Write the final parameters of every seed of every point of ``group`` (``shwm_jax.run.saved_agent``)."""
    import jax

    from shwm_jax.run import saved_agent
    from shwm_jax.run.checkpoint import CheckpointError

    n = len(plan.seeds)
    for p_local, p in enumerate(group):  # runner rows are point-major: (p_local, seed) at p_local * n + k
        rows = jax.tree.map(lambda x, a=p_local * n: x[a : a + n], runner.final_params)
        try:
            saved_agent.save_agent(
                agent_dir(plan, p),
                plan.configs[p],
                plan.seeds,
                rows["agent_params"],
                rows["wm_params"],
                meta={"point": plan.points[p].assign},
            )
        except (CheckpointError, OSError) as e:
            fail(f"saving the trained agent to {agent_dir(plan, p)} failed: {e}", 1)


def next_commands(run: Path, cfg) -> str:
    """What to do with the saved agent next, with the run directory filled in."""
    import shlex

    q = shlex.quote(str(run))
    other = "GridNav-PO-8x8" if cfg.env_id == "GridNav-Paper-8x8" else "GridNav-Paper-8x8"
    cmds = [(f"python -m shwm_jax.evaluate {q}", "re-evaluate the saved agent (table + JSON)")]
    if envs_obs_shape(other) == envs_obs_shape(cfg.env_id):
        cmds.append((f"python -m shwm_jax.evaluate {q} --env {other}", "evaluate it on another env preset"))
    gif = shlex.quote(str(run / "replay.gif"))
    cmds.append((f"python -m shwm_jax.evaluate {q} --replay {gif} --episodes 2", "watch two episodes"))
    width = max(len(c) for c, _ in cmds)
    lines = [
        f"next (the trained agent of every seed is saved in {run / 'agent'}; "
        f"in Python: shwm_jax.load_policy({str(run)!r}, seed=0)):"
    ]
    lines += [f"  {c:<{width}}  # {why}" for c, why in cmds]
    return "\n".join(lines)


def envs_obs_shape(env_id: str) -> tuple:
    import envs

    return tuple(envs.PRESETS[env_id].obs_shape)


PAPER_PRESET_NOTE = (
    "note: preset paper reproduces Algorithm 1 at the paper's own budget (100 PPO updates of one env, one "
    "episode each).  At that budget the policy is still close to uniform, so its greedy argmax mostly "
    "repeats one action and scores below the random policy (README, 'Algorithm 1 at the paper's own "
    "budget'); the default --preset full trains an agent that solves this env."
)


def scalar_columns(hist: dict) -> dict:
    """History arrays [seeds, steps, ...] -> one [seeds, steps] column per element (``key_0``, ...)."""
    out = {}
    for k, v in hist.items():
        v = np.asarray(v)
        if v.ndim <= 2:
            out[k] = v
        else:
            flat = v.reshape(*v.shape[:2], -1)
            out.update({f"{k}_{j}": flat[:, :, j] for j in range(flat.shape[-1])})
    return out


def row_results(plan: Plan, group: list[int], runner, tout, calibration, results) -> list[dict]:
    """One dict per local real row: point, seed, eval block, history rows."""
    calib = calibration.calibration_metrics(tout.wm_metrics)
    out = []
    for i, r in enumerate(runner.local_real):
        p_local, seed = runner.rows[r]
        ev = results.per_seed_eval(i, tout.eval, tout.wm_metrics, calib)
        ev_sampled = results.per_seed_sampled_eval(i, tout.eval_sampled)
        wm_h = scalar_columns({k: v[i : i + 1] for k, v in tout.wm_history.items()})
        ppo_h = scalar_columns({k: v[i : i + 1] for k, v in tout.ppo_history.items()})
        hist_rows, cols = results.history_rows([seed], wm_h, ppo_h)
        out.append(
            {
                "point": group[p_local],
                "seed": seed,
                "eval": ev,
                "eval_sampled": ev_sampled,
                "history": hist_rows,
                "columns": cols,
            }
        )
    return out


def write_config_json(plan: Plan, mesh, results) -> None:
    args = dataclasses.asdict(plan.args)
    body = {
        "config": plan.configs[0].to_dict(),
        "seeds": plan.seeds,
        "args": args,
        "environment": results.environment_info(),
        "devices": mesh.size,
    }
    if plan.is_sweep:
        body["sweep"] = [
            {"label": p.label, "dir": f"points/{p.dirname}", "assign": p.assign} for p in plan.points
        ]
    results.write_json(plan.out / "config.json", body)


def write_results(plan: Plan, rows: list[dict], timing: dict, shards: list[dict], results) -> dict:
    from shwm_jax.core.algorithm import ppo_env_steps

    out = plan.out
    per_point = {}
    for p in plan.points:
        cfg = plan.configs[p.index]
        mine = sorted((r for r in rows if r["point"] == p.index), key=lambda r: r["seed"])
        seeds = [r["seed"] for r in mine]
        per_seed = [{"seed": r["seed"], "eval": r["eval"], "eval_sampled": r["eval_sampled"]} for r in mine]
        refs = {}
        for name in ("random", "oracle"):
            ref_rows = [{"seed": r["seed"], "eval": r["references"][name]} for r in mine]
            refs[name] = {
                "per_seed": ref_rows,
                "summary": results.summarize_seeds(ref_rows, results.TABLE_KEYS),
            }
        t = dict(timing)  # of the whole run (every point)
        t["env_steps"] = sum(ppo_env_steps(c, len(plan.seeds)) for c in plan.configs)
        metrics = results.build_metrics(cfg, seeds, per_seed, t, refs)
        d = out / "points" / p.dirname if plan.is_sweep else out
        d.mkdir(parents=True, exist_ok=True)
        if plan.is_sweep:
            results.write_json(
                d / "config.json", {"config": cfg.to_dict(), "seeds": seeds, "assign": p.assign}
            )
        results.write_json(d / "metrics.json", metrics)
        hist = [h for r in mine for h in r["history"]]
        results.write_history(d / "history.csv", hist, mine[0]["columns"])
        per_point[p.index] = metrics

    if not plan.is_sweep:
        metrics = per_point[0]
        cfg = plan.configs[0]
        table = results.results_table(
            {
                f"{cfg.variant} (greedy)": metrics["summary"],
                f"{cfg.variant} (sampled)": metrics["summary_sampled"],
                "random": metrics["references"]["random"]["summary"],
                "oracle": metrics["references"]["oracle"]["summary"],
            }
        )
        print(
            f"\n{cfg.env_id}, preset {cfg.preset}, {len(plan.seeds)} seeds "
            f"({plan.seeds[0]}..{plan.seeds[-1]}); "
            f"mean ± std [95% bootstrap CI] across seeds, {cfg.eval_episodes} episodes per seed and row\n"
            f"{SAMPLED_LEGEND}\n"
        )
        print(table)
        wm_keys = ("latent_mse", "recon_mse", "reward_mse", "u_enc", "u_dyn", "u_map", "u_total")
        print("\nworld model (test split) and uncertainty (along the greedy episodes):\n")
        print(results.results_table({cfg.variant: metrics["summary"]}, wm_keys))
        print_timing(metrics["timing"])
        if cfg.preset == "paper":
            print(f"\n{PAPER_PRESET_NOTE}")
        print(f"run directory: {out}")
        print(f"\n{next_commands(out, cfg)}")
        return metrics

    rows_tbl = {}
    for p in plan.points:
        rows_tbl[p.label] = per_point[p.index]["summary"]
        rows_tbl[f"{p.label} (sampled)"] = per_point[p.index]["summary_sampled"]
    cfg0 = plan.configs[0]
    ref = per_point[0]["references"]
    rows_tbl["random"] = ref["random"]["summary"]
    rows_tbl["oracle"] = ref["oracle"]["summary"]
    table = results.results_table(rows_tbl)
    groups = [g for s in shards[:1] for g in s["groups"]]
    summary = {
        "points": [
            {
                "index": p.index,
                "label": p.label,
                "assign": p.assign,
                "dir": f"points/{p.dirname}",
                "summary": per_point[p.index]["summary"],
                "summary_sampled": per_point[p.index]["summary_sampled"],
            }
            for p in plan.points
        ],
        "seeds": plan.seeds,
        "groups": groups,
        "timing": results.to_jsonable(timing),
    }
    results.write_json(out / "sweep.json", summary)
    head = (
        f"{cfg0.env_id}, preset {cfg0.preset}, {len(plan.points)} sweep points x {len(plan.seeds)} seeds, "
        f"{len(groups)} compiled group(s); mean ± std [95% bootstrap CI] across seeds\n"
        "rows <point> = greedy (argmax of π, no ε; metrics.json `eval`), <point> (sampled) = "
        "actions drawn from π (no ε; `eval_sampled`); random and oracle are the reference policies"
    )
    results.atomic_write_text(out / "summary.md", f"{head}\n\n{table}\n")
    print(f"\n{head}\n")
    print(table)
    print_timing(timing)
    if cfg0.preset == "paper":
        print(f"\n{PAPER_PRESET_NOTE}")
    print(f"run directory: {out} (per point: {out / 'points'}, each with its own agent/)")
    print(f"\n{next_commands(out / 'points' / plan.points[0].dirname, cfg0)}")
    return summary


SAMPLED_LEGEND = (
    "(greedy) = argmax of π, no ε (metrics.json `eval`); (sampled) = actions drawn from π, "
    "no ε (`eval_sampled`); random and oracle are the reference policies"
)


def print_timing(t: dict) -> None:
    print(
        f"\ntiming: compile {t['compile_s']:.1f}s, collect {t['collect_s']:.1f}s, pretrain "
        f"{t['pretrain_s']:.1f}s, policy {t['policy_s']:.1f}s, eval {t['eval_s']:.1f}s, "
        f"total {t['total_s']:.1f}s"
        f" on {t.get('devices', 1)} device(s)"
    )


if __name__ == "__main__":
    main(parse_args())
