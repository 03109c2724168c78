"""Seed scaling: wall-clock of Algorithm 1 (``SeedRunner``, the driver of ``train.py``) for 1, 2, 4, 8
and 16 seeds on one device and for 16 seeds on 2 devices, compile time separately.

    python benchmarks/sweep_scaling.py                          # paper preset (expensive on 2 CPU cores)
    python benchmarks/sweep_scaling.py --preset smoke --quick   # smoke check: 1, 2, 4 seeds + 4 on 2 devices

Every setting is a fresh ``SeedRunner`` (its own compilation: the shapes depend on the seed count) and
runs all phases once; ``run_s`` is the sum of the phases' run times (compilation excluded),
``compile_s`` the lowering + compilation time, ``s_per_seed = run_s / seeds``.  On CPU the devices are
virtual (``JAX_NUM_CPU_DEVICES``, set before JAX starts) and share the machine's cores; XLA:CPU runs
a batched matmul on one thread, so on a 2-core machine one device uses about one core and 2 devices
about two (``train.py`` defaults to one device per core).  ``--set KEY=VALUE`` overrides config fields
(e.g. ``wm_epochs=10`` for a cheaper paper-shaped run; recorded in the JSON).  The persistent
compilation cache is switched off (unless ``--keep-cache``) so that compile times are real.

Target: seconds per seed at 16 seeds <= half of that at 1 seed (``targets`` in the JSON; with
``--quick`` the largest seed count stands in for 16).  Writes ``benchmarks/results/sweep_scaling.json``
(``--out`` to change).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "benchmarks" / "results" / "sweep_scaling.json"


def parse() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="paper", choices=("paper", "full", "rooms", "smoke"))
    p.add_argument("--quick", action="store_true", help="seeds 1, 2, 4 on one device and 4 on 2 devices")
    p.add_argument(
        "--seeds", default=None, help="comma-separated seed counts on one device (default 1,2,4,8,16)"
    )
    p.add_argument("--multi", default=None, help="SEEDSxDEVICES settings, comma-separated (default 16x2)")
    p.add_argument(
        "--eval-episodes", type=int, default=None, help="override the preset's evaluation episodes"
    )
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides")
    p.add_argument("--keep-cache", action="store_true", help="keep the persistent compilation cache if set")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    return p.parse_args()


def main() -> dict:
    args = parse()
    single = [int(s) for s in (args.seeds or ("1,2,4" if args.quick else "1,2,4,8,16")).split(",")]
    multi = [
        tuple(int(x) for x in m.split("x"))
        for m in (args.multi or ("4x2" if args.quick else "16x2")).split(",")
    ]
    max_dev = max([1] + [d for _, d in multi])
    os.environ.setdefault("JAX_NUM_CPU_DEVICES", str(max_dev))  # before JAX starts (CPU only)
    if not args.keep_cache:
        os.environ.pop("JAX_COMPILATION_CACHE_DIR", None)
    sys.path.insert(0, str(ROOT))

    import jax

    if not args.keep_cache:
        jax.config.update("jax_compilation_cache_dir", None)
        jax.config.update("jax_enable_compilation_cache", False)

    from shwm_jax.core.config import get_preset
    from shwm_jax.run import sweep
    from shwm_jax.run.runner import SeedRunner
    from shwm_jax.run.sharding import SeedMesh

    over = {} if args.eval_episodes is None else {"eval_episodes": args.eval_episodes}
    over.update(sweep.parse_set(args.set))
    cfg = get_preset(args.preset, **over).validate()
    if jax.local_device_count() < max_dev:
        raise SystemExit(f"need {max_dev} devices, have {jax.local_device_count()}")

    settings = [(n, 1) for n in single] + multi
    rows = []
    for n, d in settings:
        t0 = time.perf_counter()
        runner = SeedRunner(cfg, list(range(n)), mesh=SeedMesh(d))
        runner.run()
        wall = time.perf_counter() - t0
        t = runner.timing
        run_s = t["collect_s"] + t["pretrain_s"] + t["policy_s"] + t["eval_s"]
        row = {
            "seeds": n,
            "devices": d,
            "compile_s": t["compile_s"],
            "run_s": run_s,
            "wall_s": wall,
            "s_per_seed": run_s / n,
            "phases": {k: v for k, v in t.items() if k != "compile_s"},
            "compiles": dict(runner.compiles),
        }
        rows.append(row)
        print(
            f"{n:3d} seeds on {d} device(s): compile {t['compile_s']:7.1f}s  run {run_s:8.2f}s  "
            f"{run_s / n:8.3f} s/seed  (wall {wall:.1f}s)",
            flush=True,
        )

    one = next(r for r in rows if r["seeds"] == min(single) and r["devices"] == 1)
    big = max((r for r in rows if r["devices"] == 1), key=lambda r: r["seeds"])
    ratio = big["s_per_seed"] / one["s_per_seed"]
    best = min((r for r in rows if r["seeds"] == big["seeds"]), key=lambda r: r["s_per_seed"])
    best_ratio = best["s_per_seed"] / one["s_per_seed"]
    result = {
        "benchmark": "sweep_scaling",
        "preset": args.preset,
        "overrides": list(args.set),
        "quick": args.quick,
        "config": cfg.to_dict(),
        "settings": rows,
        "targets": {
            f"s_per_seed_{big['seeds']}_over_{one['seeds']}": {
                "value": ratio,
                "target": "<= 0.5",
                "pass": bool(ratio <= 0.5),
                "note": "quick run: the largest seed count stands in for 16" if args.quick else "",
            },
            f"best_s_per_seed_{big['seeds']}_over_{one['seeds']}": {
                "value": best_ratio,
                "devices": best["devices"],
                "target": "<= 0.5",
                "pass": bool(best_ratio <= 0.5),
            },
        },
        "machine": {
            "python": platform.python_version(),
            "platform": platform.platform(),
            "jax": jax.__version__,
            "backend": jax.default_backend(),
            "devices": [str(x) for x in jax.devices()],
            "cpu_count": os.cpu_count(),
            "compilation_cache": jax.config.jax_compilation_cache_dir,
        },
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    print(
        f"s/seed at {big['seeds']} seeds / s/seed at {one['seeds']} seed: {ratio:.3f} (target <= 0.5: "
        f"{'pass' if ratio <= 0.5 else 'FAIL'}); best layout at {big['seeds']} seeds ({best['devices']} "
        f"device(s)): {best_ratio:.3f} ({'pass' if best_ratio <= 0.5 else 'FAIL'})"
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
