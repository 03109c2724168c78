"""Train a plan: phases via ``SeedRunner``, checkpoints, agents, reference rows, run-directory files.

The command line (``shwm_jax.run.cli``) checks the arguments, then calls ``make_plan`` (every
config validated, the run directory chosen; writes nothing, starts no JAX backend),
``cli.setup_jax`` (devices, multi-host) and ``execute``: one ``runner.SeedRunner`` per static
group of sweep points (phases, checkpoints, Ctrl-C / SIGTERM, non-finite stops), then the saved
agents, the ``random`` and ``oracle`` reference rows and the run directory of docs/design.md §5
(``config.json``, ``metrics.json``, ``history.csv``, ``agent/``, ``tb/``; a sweep adds ``points/``,
``sweep.json``, ``summary.md``).  A run goes down the layers: cli -> driver -> runner -> core.
Shared with the other front ends: ``build_config`` (the one config builder), ``reference_rows``
(the one evaluation of the reference policies) and ``evaluate_run`` (``shwm-evaluate``).
Exit statuses (``errors.fail``): 2 bad value or unusable checkpoint or agent, 3 a non-finite
loss, 1 a failed write; 130 / 143 after Ctrl-C / SIGTERM (``Interrupt``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shlex
import shutil
import signal
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

import envs
from shwm_jax.analysis import replay
from shwm_jax.core import algorithm, calibration, evaluate
from shwm_jax.core.config import HOST_ONLY_FIELDS, REFERENCE_POLICIES, VARIANTS, Config, get_preset
from shwm_jax.run import checkpoint, results, saved_agent, sharding, sweep, tblog
from shwm_jax.run.checkpoint import CheckpointError
from shwm_jax.run.errors import Interrupted, NonFiniteError, fail
from shwm_jax.run.hooks import NO_HOOKS, TestHooks
from shwm_jax.run.runner import SeedRunner
from shwm_jax.run.sharding import SeedMesh, barrier


# --------------------------------------------------------------------------- configs and plans
def build_config(
    preset: str,
    variant: str,
    env: str,
    eval_episodes: int | None = None,
    *,
    base: dict | None = None,
    overrides: dict | None = None,
) -> Config:
    """The one config builder: preset (``env``, ``base`` fields, ``eval_episodes``) -> variant (and the
    numbers it implies) -> ``overrides`` -> ``Config.validate``.

    ``train`` passes its ``--set`` values and sweep assignment as ``overrides`` (they win over the
    variant's numbers); ``shwm_jax.run.experiments`` passes its ``--set`` values as ``base`` (applied
    to the preset before each variant's switch).  Raises ``ValueError`` with a one-line message
    naming the field, the value and what is allowed.
    """
    if variant in REFERENCE_POLICIES:
        raise ValueError(
            f"--variant {variant!r} is a reference policy; it is always reported beside the agent. "
            f"Allowed variants: {', '.join(VARIANTS)}"
        )
    if variant not in VARIANTS:
        raise ValueError(f"--variant {variant!r} is not a variant; allowed: {', '.join(VARIANTS)}")
    fields = {"env_id": env, **(base or {})}
    if eval_episodes is not None:
        fields["eval_episodes"] = eval_episodes
    cfg = get_preset(preset, **fields).for_variant(variant)
    if overrides:
        cfg = cfg.replace(**overrides)
    return cfg.validate()


def point_config(args, overrides: dict | None = None, assign: dict | None = None) -> Config:
    """The config of one point of a train plan: ``build_config`` with ``--set`` (``overrides``) and the
    sweep ``assign``ment, whose ``variant`` and ``env_id`` (if any) replace ``--variant``/``--env``."""
    merged = {**(overrides or {}), **(assign or {})}
    variant = merged.pop("variant", args.variant)
    env = merged.pop("env_id", args.env)
    return build_config(args.preset, variant, env, args.eval_episodes, overrides=merged)


class Plan(NamedTuple):
    args: Any  # cli.TrainArgs
    seeds: list[int]
    points: list  # sweep.Point
    configs: list  # Config per point
    groups: list[list[int]]  # point indices per static group
    out: Path
    is_sweep: bool


def plan_rows(plan: Plan) -> int:
    """The most rows (sweep points x seeds) one ``SeedRunner`` of the plan shards over the devices."""
    return max(len(g) for g in plan.groups) * len(plan.seeds)


def make_plan(args) -> Plan:
    """Validate every config and choose the run directory; writes nothing and starts no JAX backend.

    ``args``: checked ``cli.TrainArgs`` (``cli.parse_train_args``)."""
    try:
        overrides = sweep.parse_set(args.overrides)
        axes = sweep.parse_sweep(args.sweep)
    except sweep.SweepError as e:
        fail(str(e))
    pts = sweep.points(axes)
    configs = []
    for p in pts:
        try:
            configs.append(point_config(args, overrides, p.assign))
        except ValueError as e:
            fail(f"{e}" + (f" (in sweep point {p.label})" if p.label else ""))
    seeds = list(range(args.seed, args.seed + args.num_seeds))
    out = Path(args.resume) if args.resume else choose_run_dir(args)
    return Plan(args, seeds, pts, configs, sweep.groups(configs), out, bool(axes))


def choose_run_dir(args) -> Path:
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
def run_fingerprint(plan: Plan, group: list[int], code_version: str | None = None) -> str:
    """Checkpoint fingerprint of one group: its configs (less ``config.HOST_ONLY_FIELDS``, which change
    no number and so may differ on ``--resume``), the seeds, the sweep assignments and the code version
    (``checkpoint.code_version()``, or ``code_version`` if given: ``TestHooks.code_version``, so that
    tests running beside edits of the source tree can resume their own checkpoints)."""
    version = code_version or checkpoint.code_version()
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
    given up on a corrupt checkpoint (see shwm_jax/run/checkpoint.py); the CheckpointError is what counts."""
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


def execute(plan: Plan, hooks: TestHooks = NO_HOOKS) -> dict:
    """Train every group of ``plan`` (after ``cli.setup_jax``) and write the run directory; returns the
    metrics (plain run) or the sweep summary.  ``hooks``: the tests' fault injection (``TestHooks``)."""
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
            runner = SeedRunner([plan.configs[i] for i in group], plan.seeds, mesh=mesh, hooks=hooks)
        except ValueError as e:
            fail(str(e))
        ck = None
        if args.checkpoints or args.resume:
            fp = run_fingerprint(plan, group, hooks.code_version)
            ck = sharding.checkpointer(checkpoint_dir(plan, g), fingerprint=fp)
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
        try:  # the memory preflight, before anything is written (run then has nothing left to check)
            runner.preflight(None if rs is None else rs.phase)
        except ValueError as e:
            fail(str(e))
        runners.append(runner)
        ckpts.append(ck if args.checkpoints else None)
        restored.append(rs)

    out = plan.out
    if not args.resume:
        if pid == 0:
            out.mkdir(parents=True, exist_ok=True)
            if args.overwrite and (out / "checkpoints").exists():
                shutil.rmtree(out / "checkpoints")
            if args.overwrite:  # an old run's TensorBoard events would mix with this run's
                for old in [out / tblog.TB_DIR, *out.glob(f"points/*/{tblog.TB_DIR}")]:
                    shutil.rmtree(old, ignore_errors=True)
            write_config_json(plan, mesh)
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
            tb = tb_log(plan, group, runner, restored[g])

            def on_phase_end(name, info, p=prog, t=tb):
                p.phase_end(name, info)
                t.phase_end(name, info)

            def on_chunk(d, m, s, h, r=runner, p=prog, t=tb):
                p.chunk(r, d, m)
                t.chunk(d, m, chunk_rate(r, m))

            try:
                tout = runner.run(
                    on_phase=prog.phase,
                    on_phase_end=on_phase_end,
                    on_chunk=on_chunk,
                    checkpointer=ckpts[g],
                    restored=restored[g],
                    should_stop=interrupt,
                )
                tb.finish(tout.wm_history)
            finally:
                tb.close()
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
            local_rows += row_results(plan, group, runner, tout)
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

    # Reference policies, per (env, eval episodes) of this process's rows, for their seeds.
    wanted: dict[tuple, list[int]] = {}
    for r in local_rows:
        cfg = plan.configs[r["point"]]
        seeds = wanted.setdefault((cfg.env_id, cfg.eval_episodes), [])
        if r["seed"] not in seeds:
            seeds.append(r["seed"])
    refs = {(env, eps): reference_rows(env, seeds, eps) for (env, eps), seeds in wanted.items()}
    for r in local_rows:
        cfg = plan.configs[r["point"]]
        block, k = (
            refs[(cfg.env_id, cfg.eval_episodes)],
            wanted[(cfg.env_id, cfg.eval_episodes)].index(r["seed"]),
        )
        r["references"] = {name: block[name]["per_seed"][k]["eval"] for name in REFERENCE_POLICIES}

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
    return write_results(plan, all_rows, timing, shards)


def point_dir(plan: Plan, point: int) -> Path:
    """The directory of a point's files: the run directory, or ``<run>/points/<p>`` in a sweep."""
    return plan.out / "points" / plan.points[point].dirname if plan.is_sweep else plan.out


def tb_log(plan: Plan, group: list[int], runner, restored=None) -> tblog.TBLog:
    """The TensorBoard log of a group's local rows: ``<point dir>/tb/seed_<s>/`` each
    (``shwm_jax.run.tblog``), or one that writes nothing with ``--no-tensorboard``.  On ``--resume``
    the updates (and the pre-training, if it had ended) that the interrupted run logged are not
    written again."""
    if not plan.args.tensorboard:
        return tblog.TBLog(None)
    dirs = []
    for r in runner.local_real:
        p_local, seed = runner.rows[r]
        dirs.append(tblog.seed_dir(point_dir(plan, group[p_local]), seed))
    log = tblog.TBLog(dirs, resumed_updates=0 if restored is None else restored.updates_done)
    if restored is not None and restored.phase in ("pretrain", "policy"):
        log.pretrain_written = True  # the interrupted run logged it when its phase 2 ended
    return log


def chunk_rate(runner, metrics: dict) -> float | None:
    """Env steps/s of the chunk that produced ``metrics`` (all this process's rows), None if not timed."""
    if runner.last_chunk_s <= 0:
        return None
    return runner.env_steps(updates=next(iter(metrics.values())).shape[1]) / runner.last_chunk_s


def agent_dir(plan: Plan, point: int) -> Path:
    """Where the saved agent of a point goes: ``<run>/agent``, or ``<run>/points/<p>/agent`` in a sweep."""
    return point_dir(plan, point) / saved_agent.AGENT_DIR


def save_agents(plan: Plan, group: list[int], runner) -> None:
    """Write the final parameters of every seed of every point of ``group`` (``shwm_jax.run.saved_agent``)."""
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
    q = shlex.quote(str(run))
    other = "GridNav-PO-8x8" if cfg.env_id == "GridNav-Paper-8x8" else "GridNav-Paper-8x8"
    cmds = [(f"shwm-evaluate {q}", "re-evaluate the saved agent (table + JSON)")]
    if envs_obs_shape(other) == envs_obs_shape(cfg.env_id):
        cmds.append((f"shwm-evaluate {q} --env {other}", "evaluate it on another env preset"))
    if cfg.uses_world_model:  # the replay draws the map and U_total: a baseline has neither
        gif = shlex.quote(str(run / "replay.gif"))
        cmds.append((f"shwm-evaluate {q} --replay {gif} --episodes 2", "watch two episodes"))
    width = max(len(c) for c, _ in cmds)
    lines = [
        f"next (the trained agent of every seed is saved in {run / 'agent'}; "
        f"in Python: shwm_jax.load_policy({str(run)!r}, seed=0)):"
    ]
    lines += [f"  {c:<{width}}  # {why}" for c, why in cmds]
    return "\n".join(lines)


def envs_obs_shape(env_id: str) -> tuple:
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


def row_results(plan: Plan, group: list[int], runner, tout) -> list[dict]:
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


def write_config_json(plan: Plan, mesh) -> None:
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


def write_results(plan: Plan, rows: list[dict], timing: dict, shards: list[dict]) -> dict:
    out = plan.out
    per_point = {}
    for p in plan.points:
        cfg = plan.configs[p.index]
        mine = sorted((r for r in rows if r["point"] == p.index), key=lambda r: r["seed"])
        seeds = [r["seed"] for r in mine]
        per_seed = [{"seed": r["seed"], "eval": r["eval"], "eval_sampled": r["eval_sampled"]} for r in mine]
        refs = summarize_references(
            {
                name: [{"seed": r["seed"], "eval": r["references"][name]} for r in mine]
                for name in REFERENCE_POLICIES
            }
        )
        t = dict(timing)  # of the whole run (every point)
        t["env_steps"] = sum(algorithm.ppo_env_steps(c, len(plan.seeds)) for c in plan.configs)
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
        if cfg.uses_world_model:  # a baseline has no world model and no uncertainty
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


# --------------------------------------------------------------------------- reference policies
def reference_rows(env_id: str, seeds: Sequence[int], episodes: int) -> dict:
    """The one evaluation of the reference policies: ``random`` and ``oracle`` on ``env_id``, ``episodes``
    episodes per seed with the key ``PRNGKey(seed)`` (``evaluate.evaluate_reference``), per seed and
    summarised across seeds: ``{name: {"per_seed": [{"seed", "eval"}], "summary"}}``.  Used by train
    (per process, for its rows' seeds), ``shwm_jax.run.experiments`` and ``shwm-evaluate``."""
    per_seed = {
        name: [
            {
                "seed": int(s),
                "eval": {
                    k: float(v)
                    for k, v in evaluate.evaluate_reference(
                        jax.random.PRNGKey(int(s)), env_id, name, episodes
                    ).items()
                },
            }
            for s in seeds
        ]
        for name in REFERENCE_POLICIES
    }
    return summarize_references(per_seed)


def summarize_references(per_seed: dict[str, list[dict]]) -> dict:
    """``{name: [{"seed", "eval"}]}`` -> ``{name: {"per_seed", "summary"}}`` (``results.TABLE_KEYS``)."""
    return {
        name: {"per_seed": rows, "summary": results.summarize_seeds(rows, results.TABLE_KEYS)}
        for name, rows in per_seed.items()
    }


# --------------------------------------------------------------------------- a run's saved agents
def check_env(env: str, trained_env: str) -> None:
    """Exit 2 unless ``env`` is a preset whose observations have the shape the agent was trained on."""
    if env not in envs.PRESETS:
        fail(f"--env {env!r} is not an environment; allowed: {', '.join(envs.PRESETS)}")
    want = tuple(envs.PRESETS[trained_env].obs_shape)
    got = tuple(envs.PRESETS[env].obs_shape)
    if got != want:
        ok = [name for name, p in envs.PRESETS.items() if tuple(p.obs_shape) == want]
        fail(
            f"--env {env} has observations of shape {got}, the agent was trained on {trained_env} "
            f"with {want}; allowed: {', '.join(ok)}"
        )


def eval_keys(seeds: Sequence[int], sampled: bool):
    """The training run's evaluation keys of ``seeds`` (``algorithm.phase4`` / ``phase4_sampled``)."""
    keys = [algorithm.phase_keys(jax.random.PRNGKey(int(s))).eval for s in seeds]
    if sampled:
        keys = [jax.random.fold_in(k, algorithm.SAMPLED_EVAL_FOLD) for k in keys]
    return jnp.stack(keys)


def evaluate_seeds(run, config, seeds: Sequence[int], episodes: int, sampled: bool) -> list[dict]:
    """Per-seed metric dicts (``evaluate.evaluate_agent``) of a saved run, all seeds vmapped in one
    program, on the training run's evaluation keys (``eval_keys``)."""
    idx = np.asarray([run.index(s) for s in seeds])
    agent_p = jax.tree.map(lambda x: x[idx], run.agent_params)
    wm_p = jax.tree.map(lambda x: x[idx], run.wm_params)
    # one copy of the config's numeric leaves per seed (float32), as runner.SeedRunner passes them
    cfg_rows = jax.tree.map(lambda x: np.full((len(seeds),), x, np.float32), config)

    def one(key, a, w, c):
        return evaluate.evaluate_agent(key, a, w, c, episodes, sampled=sampled)

    out = jax.jit(jax.vmap(one))(eval_keys(seeds, sampled), agent_p, wm_p, cfg_rows)
    out = jax.device_get(out)
    return [{k: float(np.asarray(v)[i]) for k, v in out.items()} for i in range(len(seeds))]


def run_replay(run, config, seed: int, episodes: int, sampled: bool, path: str) -> str:
    """Record ``episodes`` episodes of ``seed``'s saved agent and write them to ``path`` (.gif / .mp4)."""
    agent_p, wm_p = run.params(seed)
    key = algorithm.phase_keys(jax.random.PRNGKey(int(seed))).eval
    eps = replay.record_replay(key, agent_p, wm_p, config, episodes, sampled=sampled)
    try:
        path = replay.write_replay(eps, path)
    except ValueError as e:
        fail(str(e))
    for i, ep in enumerate(eps):
        what = "reached the goal" if ep["success"] else "timed out"
        print(
            f"episode {i + 1}/{len(eps)}: {what} after {ep['length']} steps (shortest path "
            f"{ep['optimal_length']}), return {ep['return']:.2f}"
        )
    h, w = replay.frame_pixel_size()
    print(
        f"replay of seed {seed} on {config.env_id} ({'sampled' if sampled else 'greedy'}): {path} "
        f"({replay.frame_count(eps)} frames of {w}x{h} px at {replay.REPLAY_FPS} fps)"
    )
    return path


def evaluate_run(
    run_dir: str,
    *,
    env: str | None = None,
    episodes: int | None = None,
    sampled: bool = False,
    seeds: Sequence[int] | None = None,
    out: str | None = None,
    replay_path: str | None = None,
) -> int:
    """Re-evaluate (or, with ``replay_path``, replay) the saved agents of ``run_dir``: the work of
    ``shwm-evaluate`` (``cli.evaluate_main`` checks the arguments first).  Prints the table beside the
    reference policies and writes the JSON file ``out`` (default
    ``RUN_DIR/evaluations/<env>-<greedy|sampled>-<episodes>.json``); returns the exit status 0."""
    checkpoint.quiet_orbax_logging()
    try:
        run = saved_agent.load_run(run_dir)
    except saved_agent.AgentLoadError as e:
        fail(str(e))
    trained_env = run.config.env_id
    env = env or trained_env
    check_env(env, trained_env)
    seeds = run.seeds if seeds is None else list(dict.fromkeys(seeds))
    bad = [s for s in seeds if s not in run.seeds]
    if bad:
        fail(f"--seeds {' '.join(map(str, bad))}: not a seed of {run.run_dir}; allowed: {run.seeds}")
    try:
        config = run.config.replace(env_id=env).validate()
    except ValueError as e:
        fail(str(e))

    if replay_path is not None:
        if not config.uses_world_model:
            fail(
                f"--replay draws the neural map and U_total; the baseline {config.variant!r} of "
                f"{run.run_dir} has neither (allowed: a run of a world-model variant); "
                "evaluate it without --replay"
            )
        run_replay(run, config, seeds[0], episodes or 1, sampled, replay_path)
        return 0

    episodes = episodes or config.eval_episodes
    mode = "sampled" if sampled else "greedy"
    path = Path(out) if out else run.run_dir / "evaluations" / f"{env}-{mode}-{episodes}.json"
    if path.exists() and path.is_dir():
        fail(f"--out {path} is a directory; allowed: a file path")
    t0 = time.perf_counter()
    per_seed = [
        {"seed": s, "eval": m}
        for s, m in zip(seeds, evaluate_seeds(run, config, seeds, episodes, sampled), strict=True)
    ]
    t_agent = time.perf_counter() - t0
    refs = reference_rows(env, seeds, episodes)
    keys = (*results.TABLE_KEYS, "u_enc", "u_dyn", "u_map", "u_total")
    summary = results.summarize_seeds(per_seed, keys)
    label = f"{run.config.variant} ({mode})"
    body = {
        "run_dir": str(run.run_dir),
        "trained_env": trained_env,
        "env": env,
        "variant": run.config.variant,
        "preset": run.config.preset,
        "policy": mode,
        "episodes": episodes,
        "seeds": seeds,
        "keys": "training evaluation keys: algorithm.phase_keys(PRNGKey(seed)).eval"
        + (", fold_in(., 1)" if sampled else ""),
        "per_seed": per_seed,
        "summary": summary,
        "references": refs,
        "timing": {"agent_s": t_agent, "total_s": time.perf_counter() - t0},
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    results.write_json(path, body)
    transfer = f", trained on {trained_env}" if env != trained_env else ""
    how = "actions drawn from π" if sampled else "argmax of π"
    print(
        f"\n{env}{transfer}: the saved {run.config.variant} agent of {run.run_dir} "
        f"(preset {run.config.preset}), {len(seeds)} seed(s) {seeds}, {episodes} episodes per seed "
        f"and row; mean ± std [95% bootstrap CI] across seeds\n({mode}) = {how}, no ε; "
        "random and oracle are the reference policies\n"
    )
    print(results.results_table({label: summary, **{k: v["summary"] for k, v in refs.items()}}))
    print(f"\nwrote {path}")
    return 0
