"""MiniGrid training-rollout steps/s of each observation: the grid frame, MiniGrid's egocentric view
transparent (``see_through_walls=True``) and occluded (``False``).

    python benchmarks/minigrid_views.py                    # every table's MiniGrid preset, 1,280 envs
    python benchmarks/minigrid_views.py --envs 256 --repeats 5 --out PATH

``minigrid_rollout.steps_per_s`` with ``envs.rollout_params`` (what PPO's rollouts step), the
observation summed into the scan's carry so that XLA computes it; the three settings of a preset
run in one process, one after the other, on one CPU device.  Each number is the median of
``--repeats`` timed calls after one untimed call (compile excluded); the ratios are against the
transparent egocentric view measured in the same process.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from minigrid_rollout import steps_per_s  # noqa: E402

PRESETS = ("MiniGrid-FourRooms", "MiniGrid-DoorKey-8x8", "MiniGrid-Memory-S8")
VIEWS = {
    "grid": {"observation": "grid"},
    "egocentric": {"observation": "egocentric", "see_through_walls": True},
    "egocentric-occluded": {"observation": "egocentric", "see_through_walls": False},
}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--envs", type=int, default=1280)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--presets", nargs="*", default=list(PRESETS))
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "minigrid_views.json"))
    a = ap.parse_args()
    import jax

    rows = []
    for env_id in a.presets:
        med = {}
        for view, over in VIEWS.items():
            runs = steps_per_s(env_id, True, a.envs, a.steps, a.repeats, **over)
            med[view] = statistics.median(runs)
            rows.append({"env": env_id, "view": view, "steps_per_s": runs, "median": med[view]})
        for r in rows[-len(VIEWS) :]:
            r["ratio_to_egocentric"] = r["median"] / med["egocentric"]
            print(
                f"{env_id} {r['view']:>20}: {r['median']:>12,.0f} steps/s ({r['ratio_to_egocentric']:.2f}x)"
            )
    body = {"command": "python benchmarks/minigrid_views.py " + " ".join(sys.argv[1:]), "envs": a.envs,
            "steps": a.steps, "repeats": a.repeats, "devices": str(jax.devices()), "rows": rows}  # fmt: skip
    Path(a.out).write_text(json.dumps(body, indent=1) + "\n")
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
