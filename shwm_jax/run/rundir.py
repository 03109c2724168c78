"""A train run's directory (docs/design.md §5): created with ``config.json`` before training
(``create_run_dir``), the saved agents and TensorBoard logs per group, then ``metrics.json``,
``history.csv`` (and, for a sweep, ``points/``, ``sweep.json``, ``summary.md``) with the printed
tables, timing and next commands (``write_results``).  With several processes each writes its rows
to ``shards/process-<i>.json`` and process 0 merges them (``merge_shards``)."""

from __future__ import annotations

import dataclasses
import json
import shlex
import shutil
from pathlib import Path

import jax
import numpy as np

from shwm_jax.core import algorithm, calibration
from shwm_jax.core.config import REFERENCE_POLICIES
from shwm_jax.run import results, saved_agent, tblog
from shwm_jax.run.checkpoint import CheckpointError
from shwm_jax.run.errors import fail
from shwm_jax.run.plan import Plan, agent_dir, point_dir
from shwm_jax.run.references import summarize_references
from shwm_jax.run.sharding import barrier

SAMPLED_LEGEND = (
    "(greedy) = argmax of π, no ε (metrics.json `eval`); (sampled) = actions drawn from π, "
    "no ε (`eval_sampled`); random and oracle are the reference policies"
)
PAPER_PRESET_NOTE = (
    "note: preset paper reproduces Algorithm 1 at the paper's own budget (100 PPO updates of one env, one "
    "episode each).  At that budget the policy is still close to uniform, so its greedy argmax mostly "
    "repeats one action and scores below the random policy (docs/experiments/results.md, 'Algorithm 1 at "
    "the paper's own budget'); the default --preset full trains an agent that solves this env."
)


# --------------------------------------------------------------------------- before training
def create_run_dir(plan: Plan, devices: int) -> None:
    """Create the run directory (process 0; an ``--overwrite`` drops the old checkpoints and
    TensorBoard events) with ``config.json``; every process waits for it."""
    out = plan.out
    if jax.process_index() == 0:
        out.mkdir(parents=True, exist_ok=True)
        if plan.args.overwrite and (out / "checkpoints").exists():
            shutil.rmtree(out / "checkpoints")
        if plan.args.overwrite:  # an old run's TensorBoard events would mix with this run's
            for old in [out / tblog.TB_DIR, *out.glob(f"points/*/{tblog.TB_DIR}")]:
                shutil.rmtree(old, ignore_errors=True)
        write_config_json(plan, devices)
    barrier("shwm-run-dir")


def write_config_json(plan: Plan, devices: int) -> None:
    args = dataclasses.asdict(plan.args)
    body = {
        "config": plan.configs[0].to_dict(),
        **plan.configs[0].observation_record(),
        "seeds": plan.seeds,
        "args": args,
        "environment": results.environment_info(),
        "devices": devices,
    }
    if plan.is_sweep:
        body["sweep"] = [
            {"label": p.label, "dir": f"points/{p.dirname}", "assign": p.assign} for p in plan.points
        ]
    results.write_json(plan.out / "config.json", body)


# --------------------------------------------------------------------------- per group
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


# --------------------------------------------------------------------------- after training
def merge_shards(plan: Plan, shard: dict) -> list[dict] | None:
    """Every process's ``shard`` (its rows, timing and groups), on process 0 (``[shard]`` with one
    process); None on the other processes, after writing their ``shards/process-<i>.json``."""
    pid, nproc, out = jax.process_index(), jax.process_count(), plan.out
    if nproc == 1:
        return [shard]
    (out / "shards").mkdir(exist_ok=True)
    results.write_json(out / "shards" / f"process-{pid}.json", shard)
    barrier("shwm-shards")
    if pid != 0:
        print(f"process {pid}: wrote {out / 'shards' / f'process-{pid}.json'}")
        return None
    return [json.loads((out / "shards" / f"process-{i}.json").read_text()) for i in range(nproc)]


def write_results(plan: Plan, rows: list[dict], timing: dict, shards: list[dict]) -> dict:
    """Write every point's ``metrics.json`` and ``history.csv`` (and a sweep's ``sweep.json`` and
    ``summary.md``) from all processes' ``rows``, print the tables; returns the metrics (plain run)
    or the sweep summary."""
    per_point = {p.index: write_point(plan, p, rows, timing) for p in plan.points}
    if not plan.is_sweep:
        print_run(plan, per_point[0])
        return per_point[0]
    return write_sweep(plan, per_point, timing, shards)


def write_point(plan: Plan, p, rows: list[dict], timing: dict) -> dict:
    """``metrics.json`` and ``history.csv`` of point ``p`` (``sweep.Point``); returns its metrics."""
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
    d = point_dir(plan, p.index)
    d.mkdir(parents=True, exist_ok=True)
    if plan.is_sweep:
        body = {"config": cfg.to_dict(), **cfg.observation_record(), "seeds": seeds, "assign": p.assign}
        results.write_json(d / "config.json", body)
    results.write_json(d / "metrics.json", metrics)
    hist = [h for r in mine for h in r["history"]]
    results.write_history(d / "history.csv", hist, mine[0]["columns"])
    return metrics


def print_run(plan: Plan, metrics: dict) -> None:
    """The results table of a plain run (greedy, sampled and the references), the world model's
    numbers, timing and the next commands."""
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
    print(f"run directory: {plan.out}")
    print(f"\n{next_commands(plan.out, cfg)}")


def write_sweep(plan: Plan, per_point: dict, timing: dict, shards: list[dict]) -> dict:
    """A sweep's ``sweep.json`` and ``summary.md`` (every point beside the references), printed too;
    returns the summary."""
    out = plan.out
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


def print_timing(t: dict) -> None:
    print(
        f"\ntiming: compile {t['compile_s']:.1f}s, collect {t['collect_s']:.1f}s, pretrain "
        f"{t['pretrain_s']:.1f}s, policy {t['policy_s']:.1f}s, eval {t['eval_s']:.1f}s, "
        f"total {t['total_s']:.1f}s"
        f" on {t.get('devices', 1)} device(s)"
    )


def next_commands(run: Path, cfg) -> str:
    """What to do with the saved agent next, with the run directory filled in."""
    q = shlex.quote(str(run))
    other = "GridNav-PO-8x8" if cfg.env_id == "GridNav-Paper-8x8" else "GridNav-Paper-8x8"
    cmds = [(f"shwm-evaluate {q}", "re-evaluate the saved agent (table + JSON)")]
    if cfg.replace(env_id=other).env_params.obs_shape == cfg.env_params.obs_shape:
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
