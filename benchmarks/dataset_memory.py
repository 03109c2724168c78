"""Peak host memory of phases 1-2 against the datasets' bytes: what ``preflight.DATASET_PEAK`` claims.

    python benchmarks/dataset_memory.py                      # DoorKey-8x8, rooms preset, 2 CPU devices
    python benchmarks/dataset_memory.py --points 20:2 60:2 60:4 --out benchmarks/results/dataset_memory.json

Each point ``EPISODES:ROWS`` runs in a fresh subprocess (``ru_maxrss`` is a process's peak): a
``SeedRunner`` of ROWS seeds collects EPISODES random episodes per seed (phase 1), then pre-trains
one epoch and computes the test metrics (phase 2, the same programs as a full run's, one chunk).
It records the peak after phase 1 and after phase 2.  Between two points the peak's growth over
the datasets' growth is the per-byte factor (the runtime and compiled programs add a constant
that cancels; it is printed too).  The check, ``preflight.check_dataset_memory``, multiplies the
datasets by ``DATASET_PEAK``; the script says whether that covers every measured factor, and exits
1 where it does not.  Memory, not speed: other jobs on the machine do not change the numbers much.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _child(env_id: str, episodes: int, rows: int, devices: int) -> None:
    os.environ.setdefault("JAX_NUM_CPU_DEVICES", str(devices))
    import resource

    import jax

    from shwm_jax.core import config as C
    from shwm_jax.core import data
    from shwm_jax.run.runner import SeedRunner

    def peak() -> int:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # KiB on Linux

    cfg = C.get_preset("rooms").replace(env_id=env_id, collect_episodes=episodes, wm_epochs=1)
    r = SeedRunner(cfg, list(range(rows)), devices=devices)
    start = peak()
    ds = r.collect()
    jax.block_until_ready(ds)
    p1 = peak()
    params, opt = r.pretrain_init(ds)
    params, opt, _, _ = r.pretrain_epochs(ds, params, opt, 0, 1)
    jax.block_until_ready(r.pretrain_metrics(params, ds))
    p2 = peak()
    nbytes = data.dataset_nbytes(cfg) * len(r.local_ids)
    point = {"episodes": episodes, "rows": rows, "datasets": nbytes, "start": start}
    point.update(phase1=p1, phase2=p2)
    print(json.dumps(point))


def measure(env_id: str, points, devices: int) -> list[dict]:
    out = []
    for episodes, rows in points:
        cmd = [sys.executable, __file__, "--child", env_id, str(episodes), str(rows), str(devices)]
        res = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if res.returncode != 0:
            sys.exit(f"error: the point {episodes}:{rows} failed:\n{res.stderr[-2000:]}")
        out.append(json.loads(res.stdout.strip().splitlines()[-1]))
        p = out[-1]
        print(
            f"{episodes:>4} episodes x {rows} rows: datasets {p['datasets'] / 1e9:.3f} GB, peak after "
            f"phase 1 {p['phase1'] / 1e9:.3f} GB, after phase 2 {p['phase2'] / 1e9:.3f} GB",
            flush=True,
        )
    return out


def factors(points: list[dict]) -> list[dict]:
    """Growth of each phase's peak over the datasets' growth, between consecutive points."""
    out = []
    for a, b in zip(points, points[1:], strict=False):
        d = b["datasets"] - a["datasets"]
        if d <= 0:
            continue
        out.append(
            {
                "from": f"{a['episodes']}:{a['rows']}",
                "to": f"{b['episodes']}:{b['rows']}",
                "phase1": (b["phase1"] - a["phase1"]) / d,
                "phase2": (b["phase2"] - a["phase2"]) / d,
            }
        )
    return out


def _point(text: str) -> tuple[int, int]:
    try:
        e, r = (int(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected EPISODES:ROWS, e.g. 60:2") from None
    if e < 1 or r < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: episodes and rows must be >= 1")
    return e, r


def main(argv=None) -> int:
    if argv is None and len(sys.argv) > 1 and sys.argv[1] == "--child":
        _child(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5]))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="MiniGrid-DoorKey-8x8")
    ap.add_argument("--points", nargs="+", type=_point, default=[(20, 2), (60, 2), (60, 4)])
    ap.add_argument("--devices", type=int, default=2, help="CPU devices of the runner (default 2)")
    ap.add_argument("--out", type=Path, default=None, help="write the numbers as JSON here")
    args = ap.parse_args(argv)
    if len(args.points) < 2:
        ap.error("--points needs at least two points: a factor is the growth between two of them")
    from shwm_jax.run.preflight import DATASET_PEAK

    points = measure(args.env, args.points, args.devices)
    fs = factors(points)
    if not fs:
        sys.exit("error: the datasets grow between no two consecutive points; allowed: growing sizes")
    worst = max(max(f["phase1"], f["phase2"]) for f in fs)
    # what does not grow with the datasets (runtime, compiled programs), from the first pair's factor
    fixed = points[0]["phase2"] - fs[0]["phase2"] * points[0]["datasets"]
    for f in fs:
        print(f"{f['from']} -> {f['to']}: phase 1 grows {f['phase1']:.2f}x the added bytes, phase 2 ", end="")
        print(f"{f['phase2']:.2f}x")
    covered = worst <= DATASET_PEAK
    print(f"DATASET_PEAK = {DATASET_PEAK}: covers the largest factor ({worst:.2f}): {covered}")
    print(f"phase 2's peak that does not grow with the datasets: {fixed / 1e9:.2f} GB")
    result = {
        "env": args.env,
        "preset": "rooms",
        "devices": args.devices,
        "points": points,
        "factors": fs,
        "largest_factor": worst,
        "fixed_bytes": fixed,
        "DATASET_PEAK": DATASET_PEAK,
        "covered": covered,
    }
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")
    return 0 if covered else 1


if __name__ == "__main__":
    sys.exit(main())
