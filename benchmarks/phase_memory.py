"""Memory of every phase's compiled program (XLA's memory analysis), before anything runs.

    python benchmarks/phase_memory.py --env MiniGrid-FourRooms --variant shwm-nm --num-seeds 10 \\
        --set collect_episodes=150
    python benchmarks/phase_memory.py --env MiniGrid-DoorKey-8x8 --variant shwm-nm no-map ppo-gru \\
        --num-seeds 10 --set collect_episodes=150 --out benchmarks/results/phase_memory.json

For each variant it builds the ``SeedRunner`` of a run (``--preset``, ``--env``, ``--set``, seeds
0..N-1 on ``--devices`` CPU devices, 2 by default as on the 2-core machine), compiles the programs
that ``run`` calls from their shapes alone (``SeedRunner.compiled_memory``) and prints, per
program, the bytes it holds while it runs: its arguments, outputs and temporaries (less what its
outputs alias).  Every run checks phases 1-2 with ``preflight.check_dataset_memory`` and phases 3-4
with ``SeedRunner.check_policy_memory`` (these numbers plus ``preflight.RUNTIME_BYTES``); this
shows every program's bytes, phase 2's included.  Add the runtime's own resident memory (about
1.5-2 GB) to compare a number with a run's peak resident memory.  Compiling a
world-model variant's programs takes a minute or two; nothing is trained.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

PHASE_OF = {"collect": 1, "pretrain_init": 2, "pretrain_metrics": 2, "init_policy": 3, "eval": 4}


def phase_of(program: str) -> int:
    """The phase of Algorithm 1 a program of ``SeedRunner.compiled_memory`` belongs to."""
    if program in PHASE_OF:
        return PHASE_OF[program]
    if program.startswith("pretrain"):
        return 2
    if program.startswith("chunk"):
        return 3
    raise ValueError(f"unknown program {program!r}; allowed: {', '.join(PHASE_OF)}, pretrain<k>, chunk<n>")


def measure(args, variant: str) -> dict:
    from shwm_jax.run.plan import build_config
    from shwm_jax.run.preflight import check_dataset_memory
    from shwm_jax.run.runner import SeedRunner

    cfg = build_config(args.preset, variant, args.env, base=args.overrides)
    seeds = list(range(args.num_seeds))
    t0 = time.perf_counter()
    try:
        check_dataset_memory(cfg, -(-len(seeds) // args.devices) * args.devices)
        dataset_check = None
    except ValueError as e:  # phases 1-2 do not fit: still report phases 3-4 (phase 1's shapes change)
        dataset_check = str(e)
        cfg = cfg.replace(collect_episodes=1)
    runner = SeedRunner(cfg, seeds, devices=args.devices)
    programs = runner.compiled_memory()
    wall = time.perf_counter() - t0
    by_phase: dict[int, int] = {}
    for name, m in programs.items():
        p = phase_of(name)
        by_phase[p] = max(by_phase.get(p, 0), m["peak"])
    return {
        "variant": variant,
        "rows": runner.num_rows,
        "padded_rows": runner.padded_rows,
        "programs": programs,
        "peak_by_phase": {str(k): v for k, v in sorted(by_phase.items())},
        "dataset_check": dataset_check,
        "compile_s": wall,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="MiniGrid-DoorKey-8x8")
    ap.add_argument("--preset", default="rooms")
    ap.add_argument("--variant", nargs="+", default=["shwm-nm"])
    ap.add_argument("--num-seeds", type=int, default=10)
    ap.add_argument("--set", dest="overrides", nargs="*", default=[], metavar="FIELD=VALUE")
    ap.add_argument("--devices", type=int, default=2, help="CPU devices of the runner (default 2)")
    ap.add_argument("--out", type=Path, default=None, help="write the numbers as JSON here")
    args = ap.parse_args(argv)
    if args.num_seeds < 1:
        ap.error(f"--num-seeds {args.num_seeds}: allowed: 1 or more")
    if args.devices < 1:
        ap.error(f"--devices {args.devices}: allowed: 1 or more")
    os.environ.setdefault("JAX_NUM_CPU_DEVICES", str(args.devices))
    from shwm_jax.run.sweep import SweepError, parse_set

    try:
        args.overrides = parse_set(args.overrides)
    except SweepError as e:
        ap.error(str(e))
    try:
        results = [measure(args, v) for v in args.variant]
    except ValueError as e:
        sys.exit(f"error: {e}")
    for r in results:
        print(f"{args.env}, {r['variant']}, {r['rows']} rows on {args.devices} devices:")
        for name, m in r["programs"].items():
            print(
                f"  phase {phase_of(name)} {name:<17} {m['peak'] / 2**30:7.2f} GiB  (arguments "
                f"{m['argument'] / 2**30:.2f}, outputs {m['output'] / 2**30:.2f}, temporaries "
                f"{m['temp'] / 2**30:.2f}, aliased {m['alias'] / 2**30:.2f})"
            )
        if r["dataset_check"]:
            print(f"  phases 1-2 refused by check_dataset_memory: {r['dataset_check']}")
    if args.out is not None:
        from shwm_jax.run import results as res

        record = {
            "env": args.env,
            "preset": args.preset,
            "overrides": dict(args.overrides),
            "num_seeds": args.num_seeds,
            "devices": args.devices,
            "variants": results,
            "environment": res.environment_info(),
        }
        args.out.parent.mkdir(parents=True, exist_ok=True)
        res.write_json(args.out, record)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
