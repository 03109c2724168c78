"""What an accelerator (or this CPU) does with the code: one table, one JSON file.

Rows, all measured in one process on ``jax.devices()[0]``:

* ``env``: random-policy env steps/s of ``GridNav-Paper-8x8``, ``jit(vmap(env.step))`` in a
  ``lax.scan`` (``benchmarks/env_throughput.py``'s ``bench_jax_scan``) at 4,096 / 16,384 / 65,536 envs;
* ``phase3``: phase-3 env steps/s (rollout + PPO update) of ``shwm-nm`` on
  ``GridNav-Rooms-13x13`` at the ``rooms`` preset's batch (128 envs x 100 steps) and at 4x / 16x
  its envs (512, 2,048) (``benchmarks/train_throughput.py``'s ``phase3_steps_per_s``);
* ``paper``: the wall time of Algorithm 1 at the ``paper`` preset for 10 seeds vmapped in one
  ``runner.SeedRunner`` (collect, pre-train, PPO, evaluate; no run directory, no reference
  policies), split into compile and phases.

Compile time is excluded from the steps/s (a warm-up call first); each is the median of
``--repeats`` timed runs.  ``--budget-s`` (default 420 s) bounds the script: a row that would
start after it is recorded as skipped (``null`` in the JSON; a started row runs to its end), so
that the full size ends within ~8 minutes on one GPU (sized for it; not yet measured on one).
``--tiny`` measures a tiny size of every row (256 / 512 / 1,024 envs; the ``smoke`` preset's
model at 4 / 16 / 64 envs x 16 steps; a 2-seed ``smoke`` run) for the CPU test: about 80 s on
the 2-core CPU with a warm compilation cache, nearly all of it compilation.

    python benchmarks/accelerator.py                 # writes benchmarks/results/accelerator-<platform>.json
    python benchmarks/accelerator.py --tiny --out /tmp/acc.json

On a GPU: ``pip install -e ".[cuda]"`` first; docs/benchmarks.md, "On a GPU".
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path[:0] = [str(ROOT), str(HERE)]

from shwm_jax.run import sharding  # noqa: E402

FULL = {
    "env_envs": (4096, 16384, 65536),
    "env_min_run_s": 0.5,
    "phase3": ("rooms", "GridNav-Rooms-13x13", (128, 512, 2048)),
    "phase3_updates": 1,
    "paper": ("paper", 10),
}
TINY = {
    "env_envs": (256, 512, 1024),
    "env_min_run_s": 0.05,
    "phase3": ("smoke", "GridNav-Rooms-13x13", (4, 16, 64)),
    "phase3_updates": 1,
    "paper": ("smoke", 2),
}


def device_info() -> dict:
    import jax

    d = jax.devices()[0]
    return {
        "platform": d.platform,
        "device_kind": d.device_kind,
        "device_count": jax.device_count(),
        "jax": jax.__version__,
        "host": platform.platform(),
    }


def env_row(num_envs: int, min_run_s: float, repeats: int) -> dict:
    from env_throughput import bench_jax_scan

    rates = bench_jax_scan(num_envs, min_run_s, repeats)
    return {"num_envs": num_envs, "steps_per_s": statistics.median(rates)}


def phase3_row(preset: str, env_id: str, num_envs: int, updates: int, repeats: int) -> dict:
    from train_throughput import make_config, phase3_steps_per_s

    cfg = make_config(preset, env_id, num_envs)
    return {
        "preset": preset,
        "env": env_id,
        "num_envs": cfg.num_envs,
        "rollout_steps": cfg.rollout_steps,
        "updates_per_run": updates,
        "steps_per_s": phase3_steps_per_s(cfg, updates, repeats),
    }


def paper_row(preset: str, num_seeds: int) -> dict:
    """Wall seconds of ``SeedRunner.run`` (building the runner included) and its per-phase timing."""
    from shwm_jax.core.config import get_preset
    from shwm_jax.run.runner import SeedRunner

    cfg = get_preset(preset).for_variant("shwm-nm").validate()
    t0 = time.perf_counter()
    runner = SeedRunner(cfg, list(range(num_seeds)))
    runner.run()
    wall = time.perf_counter() - t0
    timing = {k: float(v) for k, v in runner.timing.items()}
    return {
        "preset": preset,
        "num_seeds": num_seeds,
        "devices": runner.mesh.size,
        "wall_s": wall,
        "timing": timing,
    }


def commit() -> str:
    return subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()


def fmt(x) -> str:
    return "skipped (budget)" if x is None else f"{x:,.0f}"


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiny", action="store_true", help="a tiny size of every row (the CPU test)")
    ap.add_argument("--out", help="JSON path (default benchmarks/results/accelerator-<platform>.json)")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per steps/s row (the median)")
    ap.add_argument("--budget-s", type=float, default=420.0, help="rows starting later are skipped")
    a = ap.parse_args(argv)
    if a.repeats < 1:
        ap.error(f"--repeats {a.repeats} is invalid; allowed: an integer >= 1")
    if not a.budget_s > 0:
        ap.error(f"--budget-s {a.budget_s} is invalid; allowed: a number > 0")
    size = TINY if a.tiny else FULL
    sharding.auto_cpu_devices(size["paper"][1])  # the runs' CPU default (one device per core); no-op on GPU
    t_start = time.perf_counter()

    def within_budget() -> bool:
        return time.perf_counter() - t_start < a.budget_s

    dev = device_info()
    res = {
        "device": dev,
        "commit": commit(),
        "tiny": a.tiny,
        "repeats": a.repeats,
        "budget_s": a.budget_s,
        "env": [],
        "phase3": [],
        "paper": None,
    }
    for n in size["env_envs"]:
        row = env_row(n, size["env_min_run_s"], a.repeats) if within_budget() else {"num_envs": n}
        res["env"].append({"steps_per_s": None, **row})
    preset, env_id, batches = size["phase3"]
    for n in batches:
        if within_budget():
            row = phase3_row(preset, env_id, n, size["phase3_updates"], a.repeats)
        else:
            from train_throughput import make_config

            steps = make_config(preset, env_id, n).rollout_steps
            row = {
                "preset": preset,
                "env": env_id,
                "num_envs": n,
                "rollout_steps": steps,
                "steps_per_s": None,
            }
        res["phase3"].append(row)
    p_preset, p_seeds = size["paper"]
    if within_budget():
        res["paper"] = paper_row(p_preset, p_seeds)
    else:
        res["paper"] = {"preset": p_preset, "num_seeds": p_seeds, "wall_s": None}
    res["elapsed_s"] = time.perf_counter() - t_start

    print(f"{dev['device_kind']} ({dev['platform']}, {dev['device_count']} device(s)), jax {dev['jax']}")
    print("| row | size | value |\n|---|---|---|")
    for r in res["env"]:
        name = "random-policy env steps/s (GridNav-Paper-8x8)"
        print(f"| {name} | {r['num_envs']:,} envs | {fmt(r['steps_per_s'])} |")
    for r in res["phase3"]:
        size_s = f"{r['num_envs']:,} envs x {r['rollout_steps']} steps ({r['preset']})"
        print(f"| phase-3 env steps/s, shwm-nm ({r['env']}) | {size_s} | {fmt(r['steps_per_s'])} |")
    p = res["paper"]
    wall = "skipped (budget)" if p["wall_s"] is None else f"{p['wall_s']:.1f} s"
    if p.get("timing"):
        t = p["timing"]
        wall += (
            f" (compile {t['compile_s']:.1f}, collect {t['collect_s']:.1f}, pretrain {t['pretrain_s']:.1f}, "
            f"policy {t['policy_s']:.1f}, eval {t['eval_s']:.1f})"
        )
    print(f"| Algorithm 1 wall time, preset {p['preset']} | {p['num_seeds']} seeds | {wall} |")
    print(f"total {res['elapsed_s']:.1f} s")

    out = Path(a.out) if a.out else HERE / "results" / f"accelerator-{dev['platform']}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2, allow_nan=False) + "\n")
    print(f"wrote {out}")
    return res


if __name__ == "__main__":
    main()
