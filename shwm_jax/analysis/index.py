"""The results index: one table row per results directory, written to ``results/README.md``.

    python -m shwm_jax report --index results       # (re)write results/README.md

It reads only what each directory records about itself.  An experiment directory of
``shwm-experiments``: ``experiment.json`` (env, preset, ``--set`` overrides, seeds, the first
command's ``git_commit``, ``started``/``finished``, ``environment``, the load averages of
``timing``, and one ``appended`` record per ``--append``) and ``runs/<row>/metrics.json``
(which rows ran, ``timing.env_steps``).  A ``train.py`` run directory: ``config.json`` (its
arguments and ``environment``) and ``metrics.json``; ``train.py`` records no commit or date, so
an ``experiment.json`` beside them with ``"kind": "train.py run"`` (``command``, ``git_commit``,
``started``, ``finished``; written from the run's log) supplies them when present.
Other directories are skipped.

A row was made by the last command that listed it (the first command or an ``--append``): an
append trains only the rows its directory lacks, so a later command lists a row only if no earlier
one finished it.  A command that made no row is shown as stopped.  The output is deterministic:
directories sorted by name, variants in ``config.VARIANTS`` order, nothing about when the index was
built.
"""

from __future__ import annotations

import json
from pathlib import Path

from shwm_jax.analysis import rows
from shwm_jax.analysis.report import atomic_write_text
from shwm_jax.core.config import VARIANTS

__all__ = [
    "INDEX_NAME",
    "describe",
    "build_index",
    "write_index",
    "budget_name",
    "observation_suffix",
    "scheme_name",
]

INDEX_NAME = "README.md"
COLUMNS = (
    "directory",
    "env",
    "preset (overrides)",
    "PPO env steps / seed",
    "seeds",
    "rows, by the commit that made them",
    "UTC, first start – last finish",
    "machine (1-minute load)",
)
NOT_RECORDED = "not recorded"

HEADER = """# Results

One directory per (env, budget), named `<env>-<budget>` (the PPO env steps per seed: `5k`, `480k`,
`1.28m`, `3.84m`); a row run with settings of its own beyond the directory's `--set` overrides is
named `<variant>@<key>=<value>` in `runs/` and labelled with them in the tables.  TensorBoard event
files are not committed: each row's `history.csv` holds the same scalars.

One row per directory of committed results, written by `python -m shwm_jax report --index results`
from the files each directory holds (`experiment.json` and `runs/*/metrics.json`, or a `train.py`
run's `config.json` and `metrics.json`); rebuild it after adding or appending to a directory
rather than editing it.  Each directory's `report.md` holds its tables, figures and statistics;
its `README.md`, where there is one, the commands and what else ran on the machine meanwhile.
"""

FOOTER = """
**PPO env steps / seed**: `timing.env_steps` of each row's `metrics.json` over its seeds (phase 1's
random episodes of the world-model rows not counted).  **Rows, by the commit that made them**: the
`git_commit` of the first command and of every `--append` (`experiment.json`'s `appended`); a row
was made by the last command that listed it, and a command that made no row is marked stopped.
**Machine**: `experiment.json`'s `environment` (backend, CPU cores, devices) and the range of the
1-minute load averages recorded at the start of each command and at the end of each row (the run
itself keeps about one core per device busy; above that, other work shared the machine).
"""


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _order(rows_) -> list[str]:
    return rows.order(rows_, VARIANTS)


def _code(variants) -> str:
    return ", ".join(f"`{v}`" for v in variants)


def _commit(c: str | None) -> str:
    return (c or "?")[:7]


def _seeds(seeds) -> str:
    seeds = list(seeds or [])
    if not seeds:
        return NOT_RECORDED
    if seeds == list(range(seeds[0], seeds[0] + len(seeds))) and len(seeds) > 1:
        return f"{len(seeds)} ({seeds[0]}–{seeds[-1]})"
    return f"{len(seeds)} ({', '.join(map(str, seeds))})"


def _budget(preset, overrides) -> str:
    text = f"`{preset}`" if preset else NOT_RECORDED
    if overrides:
        text += " (" + ", ".join(f"`{o}`" for o in overrides) + ")"
    return text


def _steps(metrics: list[dict]) -> str:
    per_seed = set()
    for m in metrics:
        steps, seeds = (m.get("timing") or {}).get("env_steps"), m.get("seeds") or []
        if steps and seeds:
            per_seed.add(steps / len(seeds))
    text = " / ".join(f"{s / 1e6:.2f} M" if s >= 1e5 else f"{s:,.0f}" for s in sorted(per_seed))
    return text or NOT_RECORDED


def budget_name(steps_per_seed: float) -> str:
    """A budget in a directory name: PPO env steps per seed, ``5k``, ``480k``, ``1.28m``."""
    if steps_per_seed < 1e6:
        return f"{round(steps_per_seed / 1e3, 1):g}k"
    return f"{round(steps_per_seed / 1e6, 2):g}m"


def observation_suffix(env: str, observation: str | None) -> str:
    """``-grid-frame`` for a MiniGrid table whose agents saw the grid frame (``observation`` "grid";
    None = a record from before the field: the grid frame), else "" (MiniGrid's egocentric view,
    and GridNav's one observation)."""
    if not str(env).startswith("MiniGrid-"):
        return ""
    return "-grid-frame" if observation in (None, "grid") else ""


def scheme_name(d: Path) -> str | None:
    """The name results directory ``d`` has under the one naming scheme, ``<env>-<budget>``: its
    env in lower case and ``budget_name`` of its rows' PPO env steps per seed (the directory's
    ``--set`` overrides and a row's own are in the index and the row labels, not in the name),
    then ``observation_suffix`` (a MiniGrid table of the grid-frame observation); None
    when ``d`` is not a results directory or its rows do not share one budget (then it is two
    tables and needs two directories)."""
    d = Path(d)
    e = _read_json(d / "experiment.json")
    if e is not None and e.get("kind") != TRAIN_RUN:
        env, found = e.get("env"), [_read_json(p) for p in sorted((d / "runs").glob("*/metrics.json"))]
        observation = e.get("observation")
    else:
        m = _read_json(d / "metrics.json")
        env, found = (m or {}).get("env"), [m]
        observation = (m or {}).get("observation")
    per_seed = {
        (m.get("timing") or {}).get("env_steps", 0) / len(m["seeds"]) for m in found if m and m.get("seeds")
    }
    if not env or len(per_seed) != 1 or not min(per_seed):
        return None
    return f"{env.lower()}-{budget_name(per_seed.pop())}{observation_suffix(env, observation)}"


def _time(stamp: str | None) -> str | None:
    return stamp[:16] if stamp else None  # "2026-12-17 10:08:47 UTC" -> "2026-12-17 10:08"


def _machine(environment: dict | None, loads) -> str:
    env = environment or {}
    if not env:
        return NOT_RECORDED
    parts = [env.get("backend", "?")]
    if env.get("cpu_count"):
        parts.append(f"{env['cpu_count']} cores")
    parts.append(f"{len(env.get('devices') or [])} devices")
    ones = [la[0] for la in loads if la]
    load = f"load {min(ones):.2f}–{max(ones):.2f}" if ones else "load not recorded"
    return ", ".join(parts) + f"; {load}"


def _experiment_row(d: Path, e: dict) -> dict:
    runs = d / "runs"
    metrics = {}
    for v in _order(p.name for p in runs.glob("*") if (p / "metrics.json").is_file()):
        m = _read_json(runs / v / "metrics.json")
        if m is not None:
            metrics[v] = m
    ran = list(metrics)
    commands = [{"git_commit": e.get("git_commit"), "variants": ran, "finished": e.get("finished")}]
    commands += list(e.get("appended") or [])
    maker = {}  # row -> index of the command that made it
    for i, cmd in enumerate(commands):
        for v in cmd.get("variants") or []:
            if v in metrics:
                maker[v] = i
    groups: dict[str, list[str]] = {}
    for i, cmd in enumerate(commands):
        made = [v for v in ran if maker.get(v) == i]
        c = _commit(cmd.get("git_commit"))
        if made:
            groups.setdefault(c, []).extend(made)
        elif cmd.get("variants") and not cmd.get("finished"):
            groups.setdefault(c, [])
    parts = [f"{c}: {_code(_order(vs))}" if vs else f"{c}: stopped, no row" for c, vs in groups.items()]
    unfinished = [v for v in _order(e.get("variants") or []) if v not in metrics]
    failed = [v for v in unfinished if v in (e.get("failed") or {})]
    if failed:
        parts.append(f"failed: {_code(failed)}")
    if [v for v in unfinished if v not in failed]:
        parts.append(f"listed without a row: {_code([v for v in unfinished if v not in failed])}")

    t = e.get("timing") or {}
    loads = [t.get("loadavg_start"), t.get("loadavg_end")]
    loads += [r.get("loadavg_end") for _, r in sorted((t.get("variants") or {}).items())]
    loads += [a.get("loadavg_start") for a in e.get("appended") or []]
    finishes = [s for s in [e.get("finished")] + [a.get("finished") for a in e.get("appended") or []] if s]
    starts = [s for s in [e.get("started")] + [a.get("started") for a in e.get("appended") or []] if s]
    start, end = _time(min(starts)) if starts else None, _time(max(finishes)) if finishes else None
    return {
        "env": f"`{e.get('env')}`" if e.get("env") else NOT_RECORDED,
        "preset (overrides)": _budget(e.get("preset"), e.get("overrides")),
        "PPO env steps / seed": _steps(list(metrics.values())),
        "seeds": _seeds(e.get("seeds")),
        "rows, by the commit that made them": "; ".join(parts) or "none",
        "UTC, first start – last finish": f"{start or NOT_RECORDED} – {end or NOT_RECORDED}",
        "machine (1-minute load)": _machine(e.get("environment"), loads),
    }


def _train_run_row(config: dict, metrics: dict, prov: dict) -> dict:
    args = config.get("args") or {}
    variant = metrics.get("variant") or args.get("variant")
    commit = prov.get("git_commit")
    made = f"{_code([variant])}: one `train.py` run, commit {commit[:7] if commit else NOT_RECORDED}"
    started, finished = prov.get("started"), prov.get("finished")
    when = f"{started} – {finished}" if started and finished else NOT_RECORDED
    return {
        "env": f"`{metrics.get('env') or args.get('env')}`",
        "preset (overrides)": _budget(args.get("preset"), args.get("overrides")),
        "PPO env steps / seed": _steps([metrics]),
        "seeds": _seeds(metrics.get("seeds") or config.get("seeds")),
        "rows, by the commit that made them": made,
        "UTC, first start – last finish": when,
        "machine (1-minute load)": _machine(config.get("environment"), []),
    }


TRAIN_RUN = "train.py run"  # experiment.json's "kind" for the provenance of one train.py run directory


def describe(d: Path) -> dict | None:
    """The index row of results directory ``d`` (column -> Markdown cell), or None if ``d`` is not
    one (neither an experiment directory nor a ``train.py`` run directory)."""
    d = Path(d)
    e = _read_json(d / "experiment.json")
    if e is not None and e.get("kind") != TRAIN_RUN:
        row = _experiment_row(d, e)
    else:
        config, metrics = _read_json(d / "config.json"), _read_json(d / "metrics.json")
        if config is None or metrics is None:
            return None
        row = _train_run_row(config, metrics, e or {})
    return {"directory": f"[{d.name}]({d.name}/)", **row}


def build_index(results: str | Path) -> str:
    """The Markdown of the index of every results directory directly under ``results``."""
    results = Path(results)
    rows = [r for d in sorted(p for p in results.iterdir() if p.is_dir()) if (r := describe(d))]
    if not rows:
        raise ValueError(f"{results}: no results directory (experiment.json, or config.json + metrics.json)")
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(r[c].replace("|", "\\|") for c in COLUMNS) + " |" for r in rows]
    return HEADER + "\n" + "\n".join(lines) + "\n" + FOOTER


def write_index(results: str | Path, out: str | Path | None = None) -> Path:
    """Write ``build_index(results)`` to ``out`` (default ``results/README.md``); returns the path."""
    path = Path(out) if out is not None else Path(results) / INDEX_NAME
    atomic_write_text(path, build_index(results))
    return path
