"""The paper's evaluation (§4), measured: Tables 3-5, Figures 2-8 and a results report, from one command.

    shwm-experiments --tables 3 4 5 --preset full --env GridNav-PO-8x8 --num-seeds 10

Every trained row of the chosen tables is a variant of ``shwm_jax.core.config``; the variants run
one after another (the variant is a static field of ``Config``), each with all its seeds vmapped
inside one ``runner.SeedRunner``; variants with equal ``algorithm.pretrain_signature`` share the
pre-training.  The reference policies (``random``, ``oracle``) use the same seeds and episode
counts (``references.reference_rows``).  ``--out`` gets ``experiment.json``, ``runs/<row>/``
(metrics.json, history.csv, config.json, ``tb/seed_<s>/``: TensorBoard events),
``runs/references.json``, ``artifacts/*.npz``, ``figures/*.png``, ``table{3,4,5}.md/.csv`` and
``report.md`` (``analysis.report``); they are written after every variant, so a partial sweep can
be reported.  ``--append`` adds missing
rows to a matching ``--out``, reusing the world models kept in ``pretrained/``
(``world_model_store``) when the code and pre-training match; ``--set`` values beyond the
directory's own overrides make rows of their own, ``runs/<variant>@<key>=<value>/``
(``analysis.rows``), trained at those values (applied after the variant's switch, where the
directory's own are applied before it), so one directory holds one table per (env, budget).
A non-finite variant is recorded as failed and the sweep goes on.
Details: docs/design-choices.md, "shwm_jax.run.experiments"; flags: docs/cli.md.
"""

from __future__ import annotations

import copy
import datetime
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

import jax
import numpy as np

import envs
from envs import grid_nav
from shwm_jax.analysis import plots, report, trajectory
from shwm_jax.analysis.rows import order as order_rows
from shwm_jax.analysis.rows import row_id, split_row, variant_of
from shwm_jax.core import calibration
from shwm_jax.core.algorithm import ppo_env_steps, pretrain_signature
from shwm_jax.core.config import BASELINES, PAPER_VARIANTS, VARIANTS, Config
from shwm_jax.run import checkpoint, preflight, results, sweep, tblog, world_model_store
from shwm_jax.run.errors import InsufficientMemoryError, NonFiniteError, fail
from shwm_jax.run.hooks import NO_HOOKS, TestHooks
from shwm_jax.run.plan import build_config
from shwm_jax.run.progress import chunk_rate
from shwm_jax.run.references import reference_rows
from shwm_jax.run.runner import SeedRunner

TABLE_VARIANTS = {
    3: ("deterministic-latent", "no-ensemble", "no-map", "shwm-nm", "ppo-mlp", "ppo-gru"),
    4: PAPER_VARIANTS,  # every ablation and the PPO baselines (the repaired agent's rows: --variants)
    5: ("shwm-nm",),
}
RUN_ORDER = VARIANTS  # shwm-nm first: the variants sharing its pre-training reuse it
PACKAGES = ("jax", "jaxlib", "flax", "optax", "distrax", "chex", "numpy", "scipy", "matplotlib", "gymnasium")
EXTRA_CALIBRATION_KEYS = ("ece_scaled", "nll_scaled", "variance_scale")
# Fields that only phase 1's data reads: a PPO baseline (no phases 1-2) is the same agent whatever
# they are, so --append does not compare them for a baseline's row (tests/test_baselines.py).
DATA_ONLY_FIELDS = ("collect_episodes", "train_frac", "val_frac")
OUTPUT_FILES = (
    "experiment.json",
    "report.md",
    "headline.md",
    "table[345].md",
    "table[345].csv",
    "table5_variants.csv",
)


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def variants_for(tables: Sequence[int], only: Sequence[str] | None = None) -> list[str]:
    """The trained variants the tables need, in run order (``shwm-nm`` first), restricted to ``only``."""
    need = {v for t in tables for v in TABLE_VARIANTS[t]}
    if only:
        need = set(only)
    return [v for v in RUN_ORDER if v in need]


def build_configs(args: Any, variants: Sequence[str], own: dict[str, str] | None = None) -> dict:
    """``{variant: Config}``: ``plan.build_config`` with the ``--set`` values of ``args`` applied to the
    preset before each variant's switch, and a row's ``own`` overrides ({field: value as typed},
    ``own_overrides``) after it, so that the row ``<variant>@<key>=<value>`` is trained at its value
    even where the variant sets the field itself (``eta`` of ``shwm-obs``).  Exit 2 naming the
    variant (and the row) on a bad value (``Config.validate``)."""
    try:
        base = sweep.parse_set(args.overrides)
        after = sweep.parse_set([f"{k}={x}" for k, x in (own or {}).items()])
    except sweep.SweepError as e:
        fail(str(e))
    out = {}
    for v in variants:
        try:
            out[v] = build_config(args.preset, v, args.env, args.eval_episodes, base=base, overrides=after)
        except (ValueError, TypeError) as e:
            fail(f"{e} (variant {v}" + (f", row {row_id(v, own)})" if own else ")"))
    return out


# ----------------------------------------------------------------------------- provenance
def versions() -> dict:
    out = {}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def git_commit() -> str | None:
    """``git rev-parse HEAD`` (read-only), or None outside a checkout."""
    try:
        r = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parents[1],
            capture_output=True,
            text=True,
            timeout=10,
        )
        return r.stdout.strip() or None if r.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def _now() -> str:
    return datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


# ----------------------------------------------------------------------------- one variant
def run_variant(
    cfg,
    seeds: Sequence[int],
    label: str,
    quiet: bool,
    pretrained: dict | None = None,
    hooks: TestHooks = NO_HOOKS,
    on_pretrained=None,
    tb_base: Path | None = None,
):
    """Train ``cfg`` for every seed (one SeedRunner); returns (TrainOutput, runner.timing, wall seconds).

    ``pretrained``: another variant's world model for the same seeds (equal ``pretrain_signature``),
    which phases 1-2 would reproduce exactly; they are skipped.  ``on_pretrained``: called with the
    world models when this run's phase 2 ends (``SeedRunner.run``).  ``hooks``: the tests' ``TestHooks``.
    ``tb_base``: the variant's run directory, whose ``tb/seed_<s>/`` get the TensorBoard scalars
    (``shwm_jax.run.tblog``; the old ``tb/`` is removed first), or None for none.
    """
    t0 = time.perf_counter()
    runner = SeedRunner(cfg, seeds, hooks=hooks)
    if tb_base is not None:
        shutil.rmtree(Path(tb_base) / tblog.TB_DIR, ignore_errors=True)
        tb = tblog.TBLog([tblog.seed_dir(tb_base, runner.rows[r][1]) for r in runner.local_real])
    else:
        tb = tblog.TBLog(None)

    def on_phase(name):
        log(f"{label}: {name}")

    def on_chunk(done, metrics, *_):
        tb.chunk(done, metrics, chunk_rate(runner, metrics))
        if quiet:
            return
        ret = float(np.mean(np.asarray(metrics["episode_return"])[:, -1]))
        succ = float(np.mean(np.asarray(metrics["success_rate"])[:, -1]))
        log(f"{label}: policy update {done}/{cfg.num_updates}, training return {ret:.2f}, success {succ:.2f}")

    try:
        tout = runner.run(
            on_phase=on_phase,
            on_chunk=on_chunk,
            on_phase_end=tb.phase_end,
            pretrained=pretrained,
            on_pretrained=on_pretrained,
        )
        tb.finish(tout.wm_history)  # a shared or stored world model: its history, written here
    finally:
        tb.close()
    return tout, dict(runner.timing), time.perf_counter() - t0


def per_seed_rows(tout, seeds: Sequence[int]) -> list[dict]:
    """``[{"seed", "eval", "eval_sampled"}]``: docs/design.md §5's greedy eval block plus the scaled
    calibration numbers, and the sampled evaluation's block."""
    calib = calibration.calibration_metrics(tout.wm_metrics)
    rows = []
    for i, seed in enumerate(seeds):
        ev = results.per_seed_eval(i, tout.eval, tout.wm_metrics, calib)
        for k in EXTRA_CALIBRATION_KEYS:
            if k in calib:
                ev[k] = float(np.asarray(calib[k])[i])
        ev_sampled = results.per_seed_sampled_eval(i, tout.eval_sampled)
        rows.append({"seed": int(seed), "eval": ev, "eval_sampled": ev_sampled})
    return rows


def _per_step(history: dict) -> dict:
    """The ``[seeds, steps]`` entries of a history (``history.csv`` has one scalar per cell; other shapes,
    e.g. per-member counts, stay in ``artifacts/history-<variant>.npz``)."""
    return {k: v for k, v in history.items() if np.ndim(v) == 2}


def save_history(path: Path, tout) -> None:
    arrays = {f"wm_{k}": np.asarray(v) for k, v in tout.wm_history.items()}
    arrays.update({f"ppo_{k}": np.asarray(v) for k, v in tout.ppo_history.items()})
    np.savez_compressed(path, **arrays)


def save_episode_artifacts(art: Path, tout, cfg, seed: int, candidates: int, variance_scale=None) -> dict:
    """Seed 0's greedy episode (Figs. 4-7) and calibration arrays (Fig. 8); returns the episode's summary."""
    agent0 = jax.tree.map(lambda x: x[0], tout.agent_params)
    wm0 = jax.tree.map(lambda x: x[0], tout.wm_params)
    key = jax.random.fold_in(jax.random.PRNGKey(int(seed)), 2024)
    ep = trajectory.record_greedy_episode(key, agent0, wm0, cfg, candidates)
    obs = ep["obs"][:8]
    recon = trajectory.reconstruct(wm0, obs, cfg)
    feats = ep["map_features"]
    np.savez_compressed(
        art / "episode.npz",
        pos=ep["pos"],
        start=ep["start"],
        goal=ep["goal"],
        walls=ep["walls"],
        u_enc=ep["u_enc"],
        u_dyn=ep["u_dyn"],
        u_map=ep["u_map"],
        u_total=ep["u_total"],
        action=ep["action"],
        map_uncertainty=ep["map_uncertainty"],
        map_feature_norm=np.linalg.norm(feats, axis=-1),
        final_features=feats[-1],
        obs=obs,
        recon=recon,
    )
    wm = tout.wm_metrics
    m = np.asarray(wm["calib_mask"][0], bool)
    calib = {
        "var": np.asarray(wm["calib_var"][0])[m].ravel(),
        "err": np.asarray(wm["calib_err"][0])[m].ravel(),
    }
    if variance_scale is not None:
        calib["variance_scale"] = np.asarray(variance_scale)
    np.savez_compressed(art / "calibration.npz", **calib)
    keys = ("index", "success", "length", "optimal_length", "return", "candidates", "candidate_successes")
    return {"seed": int(seed), **{k: ep[k] for k in keys}}


# ----------------------------------------------------------------------------- figures
SAMPLE_EFFICIENCY_ROWS = ("shwm-nm", "no-map", "ppo-gru", "ppo-mlp")  # Fig. 10's curves


def _env_steps_axis(run_dir: Path) -> tuple[int, int] | None:
    """(env steps before the first PPO update, env steps per update) of a variant's run directory
    (its config.json), per seed: phase 1's episodes at their step limit for a world-model variant."""
    try:
        cfg = json.loads((run_dir / "config.json").read_text())["config"]
        per = int(cfg["num_envs"]) * int(cfg["rollout_steps"])
        offset = 0
        if cfg["variant"] not in BASELINES:
            offset = int(cfg["collect_episodes"]) * int(envs.PRESETS[cfg["env_id"]].max_steps)
        return offset, per
    except (OSError, ValueError, KeyError):
        return None


def _channel_names(out_dir: Path) -> tuple[str, ...]:
    """The observation channels of the env recorded in ``out_dir/experiment.json``, as its agents saw
    it (its ``observation``; a MiniGrid directory that names none is from before the egocentric view:
    the grid frame), GridNav's ``CHANNEL_NAMES`` when it names no env (a hand-made directory)."""
    try:
        record = json.loads((out_dir / "experiment.json").read_text())
        seen = {"observation": record["observation"]} if "observation" in record else {}
        return Config.from_dict({"env_id": record["env"], **seen}).env_params.channel_names
    except (OSError, ValueError, KeyError):
        return grid_nav.CHANNEL_NAMES


def make_figures(out_dir, variants: Sequence[str], main_variant: str = "shwm-nm") -> dict[str, str]:
    """Draw Figs. 2-8 from ``artifacts/`` into ``figures/``; returns {file: error} for figures that failed."""
    out_dir = Path(out_dir)
    art, figs = out_dir / "artifacts", out_dir / "figures"
    figs.mkdir(parents=True, exist_ok=True)
    errors: dict[str, str] = {}

    def attempt(name, fn):
        try:
            fn(figs / name)
        except Exception as e:  # noqa: BLE001 - a broken figure must not lose the tables
            errors[name] = f"{type(e).__name__}: {e}"
            log(f"figure {name} failed: {errors[name]}")

    hist = {
        v: dict(np.load(art / f"history-{v}.npz")) for v in variants if (art / f"history-{v}.npz").exists()
    }
    # Figs. 2 and 9 show the world model's uncertainty: a PPO baseline (a sweep of baselines only)
    # has none, and no ε schedule for Fig. 3's second axis.
    if main_variant in hist and variant_of(main_variant) not in BASELINES:
        h = hist[main_variant]
        fig2 = {"wm_u_enc": h.get("wm_u_enc"), "wm_u_dyn": h.get("wm_u_dyn")}
        fig2.update({k: h.get(f"ppo_{k}") for k in ("u_enc", "u_dyn", "u_map", "u_total")})
        attempt("fig2_uncertainty.png", lambda p: plots.fig2_uncertainty(fig2, p))
        if "ppo_u_total_hist_clip" in h:  # runs made before the health statistic lack it
            fig9 = {k[len("ppo_") :]: v for k, v in h.items() if k.startswith("ppo_u_total_hist_")}
            attempt("fig9_u_total_histogram.png", lambda p: plots.fig9_u_total_histogram(fig9, p))
    if hist:
        eps = hist[main_variant].get("ppo_eps") if main_variant in hist else None
        ret = {v: h["ppo_episode_return"] for v, h in hist.items()}
        succ = {v: h["ppo_success_rate"] for v, h in hist.items()}
        attempt(
            "fig3_learning_curves.png",
            lambda p: plots.fig3_learning_curves(ret, eps, p, "training episode return (env reward)"),
        )
        attempt(
            "fig3_success.png", lambda p: plots.fig3_learning_curves(succ, eps, p, "training success rate")
        )
        steps = {v: _env_steps_axis(out_dir / "runs" / v) for v in succ}
        shown = {v: succ[v] for v in SAMPLE_EFFICIENCY_ROWS if v in succ and steps[v] is not None}
        if shown:
            attempt(
                "fig10_success_vs_env_steps.png",
                lambda p: plots.fig10_success_vs_env_steps(shown, {v: steps[v] for v in shown}, p),
            )
    if (art / "episode.npz").exists():
        _episode_figures(attempt, dict(np.load(art / "episode.npz")), _channel_names(out_dir))
    if (art / "calibration.npz").exists():
        c = dict(np.load(art / "calibration.npz"))
        attempt("fig8_reliability.png", lambda p: plots.fig8_reliability(c["var"], c["err"], p))
        if "variance_scale" in c:
            attempt(
                "fig8_reliability_scaled.png",
                lambda p: plots.fig8_reliability(float(c["variance_scale"]) * c["var"], c["err"], p),
            )
    return errors


def _episode_figures(attempt, ep: dict, names: tuple[str, ...]) -> None:
    """Figs. 4-7 from seed 0's greedy episode (``artifacts/episode.npz``); ``attempt(name, draw)``
    draws one figure, recording its failure (``make_figures``)."""
    ms = ep["map_uncertainty"].shape[-1]
    offset = np.array([ms // 2, ms // 2]) - ep["start"]
    attempt(
        "fig4_uncertainty_heatmap.png",
        lambda p: plots.fig4_uncertainty_heatmap(
            ep["map_uncertainty"][-1], ep["walls"], ep["start"], ep["goal"], ep["pos"], offset, p
        ),
    )
    attempt(
        "fig5_trajectory_uncertainty.png",
        lambda p: plots.fig5_trajectory_uncertainty(
            ep["walls"],
            ep["pos"],
            ep["u_total"],
            p,
            ep["start"],
            ep["goal"],
            {k: ep[k] for k in ("u_enc", "u_dyn", "u_map")},
        ),
    )
    attempt(
        "fig6_map_features.png",
        lambda p: plots.fig6_map_features(ep["final_features"], ep["map_uncertainty"][-1], p),
    )
    attempt(
        "fig7_reconstructions.png",
        lambda p: plots.fig7_reconstructions(ep["obs"], ep["recon"], p, channel_names=names),
    )


# ----------------------------------------------------------------------------- the sweep
def prepare_out(args: Any) -> Path:
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        fail(f"--out {out} exists and is not a directory; allowed: a new or empty directory")
    if out.exists() and any(out.iterdir()):
        if not args.overwrite:
            fail(
                f"output directory {out} exists; pass --overwrite to replace it, --append to add variants "
                "to it, or choose another --out"
            )
        for sub in ("runs", "artifacts", "figures", world_model_store.DIRNAME):  # this module's outputs only
            shutil.rmtree(out / sub, ignore_errors=True)
        for name in OUTPUT_FILES:
            for p in out.glob(name):
                p.unlink()
    out.mkdir(parents=True, exist_ok=True)
    return out


def _jsonable_config(cfg) -> dict:
    return json.loads(json.dumps(results.to_jsonable(cfg.to_dict())))


def own_overrides(entries: Sequence[str], base: Sequence[str], where: Path) -> dict[str, str]:
    """The ``--set`` entries of an ``--append`` beyond the directory's own overrides ``base``
    ({field: value as typed}): they name the command's rows (``analysis.rows``).  Every one of
    ``base`` must be among ``entries`` (a value of its own is an override of the row's own); exit 2
    naming the missing one."""
    try:
        have, want = sweep.parse_set(entries), sweep.parse_set(base)
    except sweep.SweepError as e:
        fail(str(e))
    raw = {sweep.resolve_key(k, "--set"): v for k, _, v in (t.partition("=") for t in sweep.tokens(entries))}
    missing = [k for k in want if k not in have]
    if missing:
        fail(
            f"--append: {where} was made with --set {' '.join(base)}, and this command's --set lacks "
            f"{missing[0]}; allowed: the directory's --set entries, plus entries of the new rows' own"
        )
    return {k: raw[k] for k in have if want.get(k, object()) != have[k]}


def prepare_append(args: Any, seeds: Sequence[int], eval_episodes: int) -> tuple[dict, list, dict]:
    """Check that ``--out`` holds an experiment this command may extend; returns (its experiment.json,
    the trained rows it already has, this command's overrides beyond the directory's own:
    ``own_overrides``).  Nothing is written; every mismatch exits 2 naming the field."""
    out = Path(args.out)
    exp_path = out / "experiment.json"
    if not exp_path.is_file() or not (out / "runs" / "references.json").is_file():
        fail(
            f"--append: {out} has no experiment.json and runs/references.json; "
            "allowed: a directory written by shwm-experiments"
        )
    try:
        experiment = json.loads(exp_path.read_text())
    except ValueError as e:
        fail(f"--append: {exp_path} is not valid JSON ({e}); allowed: an intact experiment.json")
    want = {
        "env": args.env,
        "preset": args.preset,
        "seeds": list(seeds),
        "eval_episodes": eval_episodes,
    }
    for k, v in want.items():
        if experiment.get(k) != v:
            fail(
                f"--append: {k} {v!r} differs from {experiment.get(k)!r} recorded in {exp_path}; "
                f"allowed: the same {k} as the run being extended"
            )
    base = list(experiment.get("overrides") or [])
    own = own_overrides(args.overrides, base, out)
    present = []
    for d in sorted((out / "runs").iterdir()):
        if (d / "metrics.json").is_file():
            try:
                if split_row(d.name)[0] in VARIANTS:
                    present.append(d.name)
            except ValueError:
                pass  # not a row directory of this module
    present = order_rows(present, RUN_ORDER)
    # A present row's stored config must be what this code builds for it now: otherwise the rows
    # would come from two different configurations (a changed preset or default).  A field the stored
    # config lacks is a field added since; at its default it reproduces the code that had none.
    defaults = _jsonable_config(Config())
    for r in present:
        v, ov = split_row(r)
        cfg = build_configs(argparse_like(args, base), [v], ov)[v]
        stored = json.loads((out / "runs" / r / "config.json").read_text())["config"]
        now = _jsonable_config(cfg)
        now = {k: x for k, x in now.items() if k in stored or x != defaults.get(k)}
        diff = sorted(k for k in set(stored) | set(now) if stored.get(k) != now.get(k))
        if not cfg.uses_world_model:
            diff = [k for k in diff if k not in DATA_ONLY_FIELDS]
        if diff:
            k = diff[0]
            fail(
                f"--append: row {r}'s config field {k} is {stored.get(k)!r} in {out / 'runs' / r} but "
                f"{now.get(k)!r} now ({len(diff)} field(s) differ: {', '.join(diff[:5])}); allowed: the "
                "configuration the run was made with (use a new --out to start afresh)"
            )
    return experiment, present, own


def check_own_overrides(own: dict[str, str]) -> None:
    """A row's own overrides are applied after its variant's switch (``build_configs``); ``variant``,
    ``env_id`` and ``observation`` cannot be one of them: the row would be another variant's, or on
    another env or observation than the directory's table.  Exit 2 before anything is written."""
    fixed = {
        "variant": "a row's variant is the one --variants/--tables names; allowed: --variants V",
        "env_id": "a row's env is the directory's; allowed: --env ENV with another --out",
        "observation": "a row sees the directory's observation; allowed: another --out",
    }
    for k, why in fixed.items():
        if k in own:
            fail(f"--set {k}={own[k]}: {why} (and --set entries of other fields)")


def check_observation(experiment: dict, configs: dict, where: Path) -> None:
    """Exit 2 unless every appended row sees the observation the directory's rows saw (its
    experiment.json's ``observation``; a MiniGrid directory that names none is from before the
    egocentric view, the grid frame)."""
    recorded = experiment.get("observation")
    if recorded is None:
        recorded = "grid" if str(experiment.get("env", "")).startswith("MiniGrid-") else None
    for v, cfg in configs.items():
        if recorded is not None and cfg.observation_kind != recorded:
            fail(
                f"--append: {v} would see the {cfg.observation_kind!r} observation, {where} holds rows "
                f"that saw {recorded!r}; allowed: --set observation={recorded} (the directory's), or "
                "another --out"
            )


def append_configs(args: Any, variants: Sequence[str], experiment: dict, own: dict[str, str]) -> dict:
    """``{variant: Config}`` of an ``--append``'s rows: the directory's own overrides (``experiment``'s
    ``overrides``) applied before each variant's switch, the command's ``own`` ones after it."""
    return build_configs(argparse_like(args, list(experiment.get("overrides") or [])), variants, own)


def argparse_like(args: Any, overrides: Sequence[str]) -> Any:
    """``args`` with ``overrides`` as its ``--set`` entries (for ``build_configs``)."""
    a = copy.copy(args)
    a.overrides = list(overrides)
    return a


def check_datasets(configs: dict, num_seeds: int) -> None:
    """The memory preflight of every variant's datasets (``preflight.check_dataset_memory``, at the
    rows of one ``SeedRunner`` of ``num_seeds`` seeds on every local device), once, before ``--out``
    is created or an ``--append`` is recorded; exit 2 naming the variant.  A variant's policy
    programs are checked when it starts (``SeedRunner.preflight``): one that cannot fit is recorded
    as failed."""
    n_dev = jax.local_device_count()
    available = preflight.available_memory()
    for cfg in configs.values():
        try:
            preflight.check_dataset_memory(cfg, -(-num_seeds // n_dev) * n_dev, available)
        except ValueError as e:
            fail(f"{e} (variant {cfg.variant})")


def run(args: Any, hooks: TestHooks = NO_HOOKS) -> Path:
    """Run the sweep described by ``args`` (checked ``cli.ExperimentsArgs``, ``cli.parse_experiments_args``);
    returns the report's path.  ``hooks``: the tests' ``TestHooks`` (default none)."""
    t_start = time.perf_counter()
    variants = variants_for(args.tables, args.variants)
    configs = build_configs(args, variants)
    if not configs:
        fail("no variant to train; allowed: --tables and/or --variants naming at least one variant")
    seeds = list(range(args.seed, args.seed + args.num_seeds))
    first = next(iter(configs.values()))
    if args.append:
        return _run_append(args, t_start, variants, seeds, first, hooks)
    check_datasets(configs, len(seeds))
    out = prepare_out(args)
    (out / "runs").mkdir(exist_ok=True)
    (out / "artifacts").mkdir(exist_ok=True)
    experiment = {
        "command": args.canonical_command(),
        "preset": args.preset, "env": args.env, **first.observation_record(),
        "seeds": seeds, "tables": args.tables, "variants": [],
        "eval_episodes": first.eval_episodes, "overrides": list(args.overrides),
        "versions": versions(), "environment": results.environment_info(), "code_version": _code_version(),
        "git_commit": git_commit(), "started": _now(), "finished": None,
        "timing": {"variants": {}, "references_s": 0.0, "figures_s": 0.0, "total_s": None,
                   "loadavg_start": _loadavg(), "loadavg_end": None},
        "failed": {}, "trajectory": None, "figure_errors": {},
    }  # fmt: skip

    def save_experiment():
        experiment["timing"]["total_s"] = time.perf_counter() - t_start
        results.write_json(out / "experiment.json", experiment)

    save_experiment()
    log(
        f"{args.env}, preset {args.preset}, seeds {seeds[0]}..{seeds[-1]}, variants: {', '.join(variants)}; "
        f"writing {out}"
    )

    t0 = time.perf_counter()
    refs = reference_rows(args.env, seeds, first.eval_episodes)
    experiment["timing"]["references_s"] = time.perf_counter() - t0
    results.write_json(out / "runs" / "references.json", refs)
    log(
        f"references: random success {refs['random']['summary']['success_rate']['mean']:.3f}, oracle success "
        f"{refs['oracle']['summary']['success_rate']['mean']:.3f} "
        f"({experiment['timing']['references_s']:.1f} s)"
    )
    main_variant = report.figure_variant(variants)
    _train_variants(args, out, experiment, configs, seeds, refs, main_variant, save_experiment, hooks)
    return _finish(args, out, experiment, variants, main_variant, save_experiment)


def _run_append(args, t_start, variants, seeds, first, hooks: TestHooks = NO_HOOKS) -> Path:
    """``--append``: train the requested variants that ``--out`` lacks, keep the rest, rebuild the report."""
    out = Path(args.out)
    experiment, present, own = prepare_append(args, seeds, first.eval_episodes)
    check_own_overrides(own)
    configs = append_configs(args, variants, experiment, own)
    check_observation(experiment, configs, out / "experiment.json")
    check_datasets(configs, len(seeds))
    configs = {row_id(v, own): c for v, c in configs.items()}
    todo = {r: c for r, c in configs.items() if r not in present}
    for r in configs:
        if r in present:
            log(f"{r}: already in {out} (kept; delete {out / 'runs' / r} to train it again)")
    refs = json.loads((out / "runs" / "references.json").read_text())
    previous_total = float(experiment["timing"].get("total_s") or 0.0)
    record = {
        "command": args.canonical_command(),
        "variants": list(todo),
        "code_version": _code_version(),
        "git_commit": git_commit(),
        "versions": versions(),
        "started": _now(),
        "finished": None,
        "loadavg_start": _loadavg(),
    }
    experiment.setdefault("appended", []).append(record)
    experiment["tables"] = sorted(set(experiment.get("tables") or []) | set(args.tables))
    # the rows that ran (or failed); a requested one is listed once it has
    experiment["failed"] = {k: e for k, e in (experiment.get("failed") or {}).items() if k not in todo}
    experiment["variants"] = order_rows(set(present) | set(experiment["failed"]), RUN_ORDER)
    was_finished, experiment["finished"] = experiment.get("finished"), None

    def save_experiment():
        experiment["timing"]["total_s"] = previous_total + time.perf_counter() - t_start
        results.write_json(out / "experiment.json", experiment)

    save_experiment()
    log(f"{args.env}, preset {args.preset}: appending {', '.join(todo) or 'nothing'} to {out}")
    # of the variants that will have a run: an earlier append that stopped lists one without
    main_variant = report.figure_variant(order_rows(set(present) | set(todo), RUN_ORDER))
    _train_variants(args, out, experiment, todo, seeds, refs, main_variant, save_experiment, hooks)
    record["finished"] = _now()
    if not todo:
        experiment["finished"] = was_finished
    return _finish(args, out, experiment, experiment["variants"], main_variant, save_experiment)


def _train_variants(
    args, out, experiment, configs, seeds, refs, main_variant, save_experiment, hooks: TestHooks = NO_HOOKS
) -> None:
    """Train each variant of ``configs`` in turn and write its run directory (see ``run``)."""
    world_models = {}  # pretrain_signature -> (variant, phase-2 results): shared by the variants
    for k, (v, cfg) in enumerate(configs.items()):
        label = f"{v} ({k + 1}/{len(configs)})"
        sig = pretrain_signature(cfg)
        shared_from, pretrained = world_models.get(sig, (None, None))
        store_path, covers = world_model_store.entry(out, cfg, seeds)
        if not cfg.uses_world_model:  # a baseline: no phases 1-2, nothing to share or keep
            shared_from, pretrained = None, None  # (its signature may equal a world-model variant's)
        elif shared_from is not None:
            log(f"{label}: phases 1-2 are those of {shared_from} (same data and world-model config)")
        else:
            pretrained, why = world_model_store.load(store_path)
            if pretrained is not None:
                shared_from = str(store_path.relative_to(out))
                world_models[sig] = (shared_from, pretrained)
                log(f"{label}: phases 1-2 from {shared_from} (stored by an earlier run of this code)")
            elif store_path.exists() or store_path.with_suffix(".json").exists():
                log(f"{label}: {why}; pre-training again")

        # kept as soon as phase 2 ends, so a later --append reuses them even if this run stops in phase 3
        def keep(trained, path=store_path, covers=covers):
            if args.keep_world_models and jax.process_index() == 0 and trained["wm_params"]:
                world_model_store.save(path, trained, covers)

        try:
            tb_base = out / "runs" / v if args.tensorboard else None
            tout, timing, wall = run_variant(cfg, seeds, label, args.quiet, pretrained, hooks, keep, tb_base)
        except (NonFiniteError, InsufficientMemoryError) as e:
            experiment["failed"][v] = str(e)
            _list_row(experiment, v)
            log(f"{label}: FAILED: {e}")
            save_experiment()
            continue
        t_post = time.perf_counter()
        if shared_from is None and cfg.uses_world_model:
            world_models[sig] = (
                v,
                {"wm_params": tout.wm_params, "wm_hist": tout.wm_history, "wm_metrics": tout.wm_metrics},
            )
        metrics, per_seed = write_variant_run(out / "runs" / v, cfg, seeds, tout, timing, wall, refs)
        _list_row(experiment, v)
        save_history(out / "artifacts" / f"history-{v}.npz", tout)
        if v == main_variant and args.figures and cfg.uses_world_model:
            experiment["trajectory"] = save_episode_artifacts(
                out / "artifacts",
                tout,
                cfg,
                seeds[0],
                args.trajectory_candidates,
                per_seed[0]["eval"].get("variance_scale"),
            )
        del tout
        experiment["timing"]["variants"][v] = {
            "wall_s": wall,
            **timing,
            "pretrain_shared_with": shared_from,
            "post_s": time.perf_counter() - t_post,
            "loadavg_end": _loadavg(),
        }
        s, ss = metrics["summary"], metrics["summary_sampled"]
        log(
            f"{label}: done in {wall:.1f} s (compile {timing['compile_s']:.1f} s); greedy success "
            f"{s['success_rate']['mean']:.3f} ± {s['success_rate']['std']:.3f}, return "
            f"{s['avg_reward']['mean']:.2f}; sampled success {ss['success_rate']['mean']:.3f} ± "
            f"{ss['success_rate']['std']:.3f}"
        )
        save_experiment()


def _list_row(experiment: dict, row: str) -> None:
    """List ``row`` in ``experiment["variants"]`` (the rows that ran or failed, in run order)."""
    experiment["variants"] = order_rows(set(experiment.get("variants") or []) | {row}, RUN_ORDER)


def write_variant_run(d: Path, cfg, seeds, tout, timing: dict, wall: float, refs: dict) -> tuple[dict, list]:
    """A variant's run directory ``d``: ``metrics.json`` (with the scaled calibration numbers),
    ``config.json`` and ``history.csv``; returns (metrics, ``per_seed_rows``)."""
    d.mkdir(parents=True, exist_ok=True)
    per_seed = per_seed_rows(tout, seeds)
    env_steps = ppo_env_steps(cfg, len(seeds))
    mt = {**timing, "devices": _devices(), "total_s": wall, "env_steps": env_steps}
    metrics = results.build_metrics(cfg, seeds, per_seed, mt, refs)
    metrics["summary"].update(results.to_jsonable(results.summarize_seeds(per_seed, EXTRA_CALIBRATION_KEYS)))
    results.validate_metrics(metrics)
    results.write_json(d / "metrics.json", metrics)
    results.write_json(d / "config.json", {"config": cfg.to_dict(), "seeds": seeds})
    rows, cols = results.history_rows(seeds, _per_step(tout.wm_history), _per_step(tout.ppo_history))
    results.write_history(d / "history.csv", rows, cols)
    return metrics, per_seed


def _finish(args, out, experiment, variants, main_variant, save_experiment) -> Path:
    if args.figures:
        t0 = time.perf_counter()
        ran = [v for v in variants if (out / "runs" / v / "metrics.json").exists()]  # not a stopped append's
        trained = [v for v in ran if v not in experiment["failed"]]
        experiment["figure_errors"] = make_figures(out, trained, main_variant)
        experiment["timing"]["figures_s"] = time.perf_counter() - t0
    experiment["finished"] = experiment.get("finished") or _now()
    experiment["timing"]["loadavg_end"] = _loadavg()
    save_experiment()
    path = report.write_report(out)
    log(f"done in {experiment['timing']['total_s']:.1f} s: {path}")
    return path


def _loadavg() -> list[float] | None:
    """1-, 5- and 15-minute load averages (the machine may be shared; timings depend on it)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def _devices() -> int:
    return jax.device_count()


def _code_version() -> str | None:
    try:
        return checkpoint.code_version()
    except Exception:  # noqa: BLE001 - provenance only
        return None
