"""Train SHWM-NM: the whole of Algorithm 1 for several vmapped seeds.

    python train.py                                  # paper preset, shwm-nm, 5 seeds, paper env
    python train.py --preset smoke --num-seeds 2 --out runs/smoke
    python train.py --preset full --variant no-map --env GridNav-PO-8x8 --num-seeds 10

Prints a progress bar per phase, then a results table (mean ± std [95% CI] across
seeds, with the ``random`` and ``oracle`` reference policies beside it), and writes the
run directory of DESIGN §5: ``config.json``, ``metrics.json``, ``history.csv``.  An
existing run directory is never overwritten unless ``--overwrite`` is given (without
``--out`` a fresh ``runs/<preset>-<variant>-<env>[-k]`` name is chosen).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Literal

import tyro


@dataclasses.dataclass
class Args:
    preset: Literal["paper", "full", "smoke"] = "paper"
    """Budget preset (see shwm_jax/config.py)."""
    variant: str = "shwm-nm"
    """shwm-nm | no-map | no-uncertainty-propagation | no-ensemble | no-bonus | deterministic-latent."""
    env: str = "GridNav-Paper-8x8"
    """GridNav-Paper-8x8 | GridNav-PO-8x8 | GridNav-Rooms-13x13."""
    num_seeds: int = 5
    """Number of seeds, run vmapped."""
    seed: int = 0
    """First seed; seeds are seed, seed+1, ..."""
    out: str | None = None
    """Run directory (default: a fresh runs/<preset>-<variant>-<env>)."""
    overwrite: bool = False
    """Allow writing into an existing run directory."""
    eval_episodes: int | None = None
    """Override the number of evaluation episodes per seed."""
    quiet: bool = False
    """No progress bars."""


def fail(msg: str) -> None:
    print(f"error: {msg}", file=sys.stderr)
    raise SystemExit(2)


def build_config(args: Args):
    from shwm_jax.config import REFERENCE_POLICIES, VARIANTS, get_preset

    if args.variant in REFERENCE_POLICIES:
        fail(f"--variant {args.variant!r} is a reference policy; it is always reported beside the agent. "
             f"Allowed variants: {', '.join(VARIANTS)}")
    if args.variant not in VARIANTS:
        fail(f"--variant {args.variant!r} is not a variant; allowed: {', '.join(VARIANTS)}")
    if args.num_seeds < 1:
        fail(f"--num-seeds {args.num_seeds} is invalid; allowed: an integer >= 1")
    if args.seed < 0:
        fail(f"--seed {args.seed} is invalid; allowed: an integer >= 0")
    overrides = {"env_id": args.env}
    if args.eval_episodes is not None:
        overrides["eval_episodes"] = args.eval_episodes
    try:
        cfg = get_preset(args.preset, **overrides).for_variant(args.variant)
        cfg.validate()
    except ValueError as e:
        fail(str(e))
    return cfg


def choose_run_dir(args: Args) -> Path:
    if args.out is not None:
        out = Path(args.out)
        if out.exists() and any(out.iterdir()) and not args.overwrite:
            fail(f"run directory {out} exists; pass --overwrite to write into it, or choose another --out")
        return out
    base = Path("runs") / f"{args.preset}-{args.variant}-{args.env}"
    out, k = base, 1
    while out.exists():
        out = base.with_name(f"{base.name}-{k}")
        k += 1
    return out


def main(args: Args) -> dict:
    cfg = build_config(args)
    out = choose_run_dir(args)

    import time

    import jax
    import numpy as np
    from tqdm.auto import tqdm

    from shwm_jax import calibration, evaluate, results
    from shwm_jax.pipeline import SeedRunner

    seeds = list(range(args.seed, args.seed + args.num_seeds))
    t_start = time.perf_counter()
    runner = SeedRunner(cfg, seeds)
    bars: dict[str, tqdm] = {}

    def on_phase(name):
        for b in bars.values():
            b.close()
        if not args.quiet:
            total = cfg.num_updates if name == "policy" else 1
            bars[name] = tqdm(total=total, desc=f"{name:>8}", unit="upd" if name == "policy" else "phase",
                              leave=True, dynamic_ncols=True)

    def on_chunk(done, metrics, state, hist):
        bar = bars.get("policy")
        if bar is not None:
            bar.update(done - bar.n)
            bar.set_postfix(ret=f"{float(np.mean(metrics['episode_return'][:, -1])):.2f}",
                            succ=f"{float(np.mean(metrics['success_rate'][:, -1])):.2f}")

    train_out = runner.run(on_phase=on_phase, on_chunk=on_chunk)
    for b in bars.values():
        b.update(b.total - b.n)
        b.close()
    calib = calibration.calibration_metrics(train_out.wm_metrics)
    ev = jax.tree.map(np.asarray, train_out.eval)
    wm_m = jax.tree.map(np.asarray, train_out.wm_metrics)
    per_seed = [
        {"seed": s, "eval": results.per_seed_eval(i, ev, wm_m, calib)} for i, s in enumerate(seeds)
    ]
    refs = {}
    for name in ("random", "oracle"):
        rows = []
        for s in seeds:
            r = evaluate.evaluate_reference(jax.random.PRNGKey(s), cfg.env_id, name, cfg.eval_episodes)
            rows.append({"seed": s, "eval": {k: float(v) for k, v in r.items()}})
        refs[name] = {"per_seed": rows, "summary": results.summarize_seeds(rows, results.TABLE_KEYS)}
    timing = dict(runner.timing)
    timing["devices"] = jax.device_count()
    timing["total_s"] = time.perf_counter() - t_start
    timing["env_steps"] = int(len(seeds) * cfg.num_updates * cfg.rollout_steps * cfg.num_envs)
    metrics = results.build_metrics(cfg, seeds, per_seed, timing, refs)

    out.mkdir(parents=True, exist_ok=True)
    results.write_json(out / "config.json", {"config": cfg.to_dict(), "seeds": seeds,
                                             "environment": results.environment_info()})
    results.write_json(out / "metrics.json", metrics)
    rows, cols = results.history_rows(seeds, jax.tree.map(np.asarray, train_out.wm_history),
                                      train_out.ppo_history)
    results.write_history(out / "history.csv", rows, cols)

    table = results.results_table(
        {f"{cfg.variant}": metrics["summary"], "random": refs["random"]["summary"],
         "oracle": refs["oracle"]["summary"]}
    )
    print(f"\n{cfg.env_id}, preset {cfg.preset}, {len(seeds)} seeds ({seeds[0]}..{seeds[-1]}); "
          f"mean ± std [95% bootstrap CI] across seeds, {cfg.eval_episodes} greedy episodes per seed\n")
    print(table)
    wm_keys = ("latent_mse", "recon_mse", "reward_mse", "u_enc", "u_dyn", "u_map", "u_total")
    print("\nworld model (test split) and uncertainty:\n")
    print(results.results_table({cfg.variant: metrics["summary"]}, wm_keys))
    t = metrics["timing"]
    print(f"\ntiming: compile {t['compile_s']:.1f}s, collect {t['collect_s']:.1f}s, pretrain "
          f"{t['pretrain_s']:.1f}s, policy {t['policy_s']:.1f}s, eval {t['eval_s']:.1f}s, total {t['total_s']:.1f}s")
    print(f"run directory: {out}")
    return metrics


if __name__ == "__main__":
    main(tyro.cli(Args))
