"""TensorBoard overhead: phase-3 wall time with the per-seed event files on, against off, in one process.

Target: writing the TensorBoard scalars (``shwm_jax.run.tblog``) costs <= 2% of
phase-3 time (median of 5).  One ``runner.SeedRunner`` (its programs compile once; the first
run, which also pre-trains, is the warm-up and is not timed) runs phase 3 ``--repeats`` times
with the TensorBoard log on and as many times off, in alternating order (on/off, off/on, ...) so
that a drift of the machine falls on both.  Phases 1-2 run once: every later run gets the first
run's world model (``SeedRunner.run(pretrained=...)``, the experiments' shared world model path),
so only phase 3 and the evaluation run again.  Per run it records:

* ``phase3_s``: wall seconds from phase 3's start to its end (``on_phase("policy")`` to
  ``on_phase_end("policy")``), host callbacks included: the number the target is about;
* ``tb_s``: seconds spent inside the ``TBLog`` calls (chunk scalars, the pre-training scalars at
  ``finish``, flush and close), measured directly around each call.

Two overhead figures, both medians over the repeats: ``direct`` = tb_s / phase3_s of the runs
with the log on (precise: it does not depend on run-to-run noise), and ``paired`` =
phase3_s(on) / phase3_s(off) - 1 over the pairs (what a user sees, noisier than the target
when the machine is not idle).  The verdict uses ``direct``.

The default is the ``rooms`` preset on ``GridNav-Rooms-13x13`` (its batch, chunks of 10
updates, all of history.csv's columns) with 2 seeds, 40 updates per run and a cut-down phase 1-2
(pre-training is not what is timed); ``--updates``, ``--seeds``, ``--preset``, ``--env``,
``--variant`` change it.  Compile time is excluded (the warm-up run).  Writes JSON to
``benchmarks/results/tensorboard_overhead.json``.

    python benchmarks/tensorboard_overhead.py
    python benchmarks/tensorboard_overhead.py --repeats 2 --updates 4 --preset smoke \
        --env GridNav-Paper-8x8 --out /tmp/tb.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402

from shwm_jax.core.config import get_preset  # noqa: E402
from shwm_jax.run import tblog  # noqa: E402
from shwm_jax.run.progress import chunk_rate  # noqa: E402
from shwm_jax.run.runner import SeedRunner  # noqa: E402

TARGET = 0.02  # <= 2% of phase-3 time


class TimedLog:
    """A ``TBLog`` whose every call is timed (``seconds``), or no log at all (``tb=None``)."""

    def __init__(self, tb: tblog.TBLog | None):
        self.tb = tb
        self.seconds = 0.0

    def _timed(self, name: str, *args) -> None:
        if self.tb is None:
            return
        t0 = time.perf_counter()
        getattr(self.tb, name)(*args)
        self.seconds += time.perf_counter() - t0

    def chunk(self, *args):
        self._timed("chunk", *args)

    def phase_end(self, *args):
        self._timed("phase_end", *args)

    def finish(self, *args):
        self._timed("finish", *args)


def one_run(runner: SeedRunner, log: TimedLog, pretrained: dict | None, box: dict) -> dict:
    """One ``runner.run``; returns phase-3 wall seconds and the log's seconds."""
    marks = {}

    def on_phase(name):
        marks[f"start_{name}"] = time.perf_counter()

    def on_phase_end(name, info):
        marks[f"end_{name}"] = time.perf_counter()
        log.phase_end(name, info)

    def on_chunk(done, metrics, state, history):
        log.chunk(done, metrics, chunk_rate(runner, metrics))

    out = runner.run(
        on_phase=on_phase,
        on_phase_end=on_phase_end,
        on_chunk=on_chunk,
        pretrained=pretrained,
        on_pretrained=lambda d: box.setdefault("pretrained", d),
    )
    log.finish(out.wm_history)
    return {"phase3_s": marks["end_policy"] - marks["start_policy"], "tb_s": log.seconds}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="rooms")
    p.add_argument("--env", default="GridNav-Rooms-13x13")
    p.add_argument("--variant", default="shwm-nm")
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--updates", type=int, default=40, help="PPO updates per run (default 40)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "tensorboard_overhead.json")
    a = p.parse_args(argv)
    if a.repeats < 1 or a.updates < 1 or a.seeds < 1:
        p.error("--repeats, --updates and --seeds must be >= 1")

    cfg = (
        get_preset(
            a.preset,
            env_id=a.env,
            num_updates=a.updates,
            collect_episodes=min(get_preset(a.preset).collect_episodes, 64),
            wm_epochs=min(get_preset(a.preset).wm_epochs, 2),
            eval_episodes=32,
        )
        .for_variant(a.variant)
        .validate()
    )
    runner = SeedRunner(cfg, list(range(a.seeds)))
    box: dict = {}
    tmp = Path(tempfile.mkdtemp(prefix="tb_overhead_"))

    def log(on: bool, r: int) -> TimedLog:
        if not on:
            return TimedLog(None)
        return TimedLog(tblog.TBLog([tblog.seed_dir(tmp / f"run{r}", s) for s in runner.seeds]))

    t0 = time.perf_counter()
    one_run(runner, log(True, -1), None, box)  # warm-up: compiles every program, pre-trains once
    warmup_s = time.perf_counter() - t0
    pretrained = box.get("pretrained")
    runs = {"on": [], "off": []}
    for r in range(a.repeats):
        for on in (True, False) if r % 2 == 0 else (False, True):
            runs["on" if on else "off"].append(one_run(runner, log(on, r), pretrained, box))
    events = sum(1 for _ in tmp.rglob("events*"))
    direct = statistics.median(x["tb_s"] / x["phase3_s"] for x in runs["on"])
    paired = statistics.median(
        on["phase3_s"] / off["phase3_s"] - 1 for on, off in zip(runs["on"], runs["off"], strict=True)
    )
    env_steps = cfg.num_envs * cfg.rollout_steps * cfg.num_updates * a.seeds
    result = {
        "benchmark": "tensorboard_overhead",
        "preset": a.preset,
        "env": a.env,
        "variant": a.variant,
        "seeds": a.seeds,
        "updates": a.updates,
        "updates_per_chunk": cfg.updates_per_chunk,
        "repeats": a.repeats,
        "env_steps_per_run": env_steps,
        "warmup_s": warmup_s,
        "runs": runs,
        "median_phase3_s_on": statistics.median(x["phase3_s"] for x in runs["on"]),
        "median_phase3_s_off": statistics.median(x["phase3_s"] for x in runs["off"]),
        "median_tb_s": statistics.median(x["tb_s"] for x in runs["on"]),
        "overhead_direct": direct,
        "overhead_paired": paired,
        "target": TARGET,
        "meets_target": direct <= TARGET,
        "event_files": events,
        "device": str(jax.devices()[0]),
        "device_count": jax.device_count(),
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "loadavg": list(os.getloadavg()),
        "jax": jax.__version__,
    }
    print(
        f"{a.variant} on {a.env} ({a.preset}, {a.seeds} seeds, {a.updates} updates, chunks of "
        f"{cfg.updates_per_chunk}), median of {a.repeats}:\n"
        f"  phase 3 with TensorBoard {result['median_phase3_s_on']:.2f} s, without "
        f"{result['median_phase3_s_off']:.2f} s; inside TBLog {result['median_tb_s'] * 1e3:.1f} ms\n"
        f"  overhead: direct {100 * direct:.3f}%  paired {100 * paired:+.2f}%  "
        f"(target <= {100 * TARGET:.0f}%: {'met' if result['meets_target'] else 'NOT met'})"
    )
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {a.out}")
    return result


if __name__ == "__main__":
    main()
