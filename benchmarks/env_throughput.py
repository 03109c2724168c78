"""Environment throughput: pure-JAX GridNav vs Farama MiniGrid (random policy, steps per second).

Settings, all measured in the same run:

* ``jax-scan``: ``jit(vmap(env.step))`` inside ``lax.scan`` on ``GridNav-Paper-8x8`` (auto-reset,
  fresh observation noise every step) with the random actions drawn inside the scan, at
  1, 64, 1,024 and 4,096 envs.  The observation is carried through the scan (as a policy
  would consume it), so XLA cannot drop its computation.  The scan length is sized from a
  short probe so that one call lasts about ``--min-run-s``.
* ``minigrid-single``: one ``MiniGrid-Empty-8x8-v0`` stepped in a Python loop with random
  actions, reset on termination/truncation (the reference for the ratio column).
* ``minigrid-sync``: ``gymnasium.make_vec("MiniGrid-Empty-8x8-v0", 16, "sync")``.
* ``gridnav-vector``: this project's ``GridNavVectorEnv`` (host loop, NumPy random actions).

Each number is the median of ``--repeats`` timed runs of at least ``--min-run-s`` seconds;
compilation is excluded (every function runs once before timing) and every run ends with
``block_until_ready``.  Writes JSON (machine info, per-setting runs, pass/fail ``targets``)::

    python benchmarks/env_throughput.py            # full
    python benchmarks/env_throughput.py --quick    # smoke run
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import gymnasium as gym
import jax
import numpy as np

# Run as a script from a checkout without installing the package: put the repo root on the path.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import envs  # noqa: E402
from envs.gym_adapter import GridNavVectorEnv  # noqa: E402

PRESET = "GridNav-Paper-8x8"
MINIGRID_ID = "MiniGrid-Empty-8x8-v0"
JAX_ENVS = (1, 64, 1024, 4096)
VECTOR_ENVS = (16, 1024)
MINIGRID_SYNC_ENVS = 16
TARGET_JAX_4096 = 3e6
TARGET_RATIO = 200.0
DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "env_throughput.json"


def _timed(fn, min_run_s: float, repeats: int, steps_per_call: int) -> list[float]:
    """Steps/s of ``repeats`` runs; each run calls ``fn`` enough times to last >= ``min_run_s``."""
    fn()  # warm-up (compile / first reset)
    t0 = time.perf_counter()
    fn()
    one = max(time.perf_counter() - t0, 1e-6)
    calls = max(1, int(np.ceil(min_run_s / one)))
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        rates.append(calls * steps_per_call / (time.perf_counter() - t0))
    return rates


def bench_jax_scan(num_envs: int, min_run_s: float, repeats: int) -> list[float]:
    env, params = envs.make(PRESET)
    vstep = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    def make_run(length: int):
        @jax.jit
        def run(key, state, obs):
            def body(carry, _):
                key, state, obs = carry
                key, k_act, k_step = jax.random.split(key, 3)
                actions = jax.random.randint(k_act, (num_envs,), 0, env.num_actions)
                obs, state, reward, _, _, _ = vstep(
                    jax.random.split(k_step, num_envs), state, actions, params
                )
                return (key, state, obs), reward.sum()

            (key, state, obs), rewards = jax.lax.scan(body, (key, state, obs), None, length=length)
            return key, state, obs, rewards.sum()

        return run

    key = jax.random.key(0)
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(key, num_envs), params)
    carry = [key, state, obs]

    def call_with(run):
        out = run(*carry)
        jax.block_until_ready(out)
        carry[:] = out[:3]

    # Probe with a short scan, then size the scan so one call lasts about min_run_s.
    probe_len = 32
    probe = make_run(probe_len)
    call_with(probe)  # compile
    t0 = time.perf_counter()
    call_with(probe)
    per_step = max(time.perf_counter() - t0, 1e-7) / probe_len
    length = int(min(max(probe_len, min_run_s / per_step), 1 << 20))
    run = make_run(length)
    return _timed(lambda: call_with(run), min_run_s, repeats, num_envs * length)


def bench_minigrid_single(min_run_s: float, repeats: int) -> list[float]:
    import minigrid  # noqa: F401  (registers the MiniGrid ids)

    env = gym.make(MINIGRID_ID)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    n_act = env.action_space.n
    chunk = 2000

    def call():
        for a in rng.integers(0, n_act, chunk):
            _, _, terminated, truncated, _ = env.step(int(a))
            if terminated or truncated:
                env.reset()

    rates = _timed(call, min_run_s, repeats, chunk)
    env.close()
    return rates


def bench_minigrid_sync(min_run_s: float, repeats: int) -> list[float]:
    import minigrid  # noqa: F401

    vec = gym.make_vec(MINIGRID_ID, num_envs=MINIGRID_SYNC_ENVS, vectorization_mode="sync")
    vec.reset(seed=0)
    rng = np.random.default_rng(0)
    n_act = vec.single_action_space.n
    chunk = 100

    def call():
        for _ in range(chunk):
            vec.step(rng.integers(0, n_act, MINIGRID_SYNC_ENVS))

    rates = _timed(call, min_run_s, repeats, chunk * MINIGRID_SYNC_ENVS)
    vec.close()
    return rates


def bench_gridnav_vector(num_envs: int, min_run_s: float, repeats: int) -> list[float]:
    vec = GridNavVectorEnv(num_envs, preset=PRESET)
    vec.reset(seed=0)
    rng = np.random.default_rng(0)
    chunk = 50

    def call():
        for _ in range(chunk):
            vec.step(rng.integers(0, 4, num_envs))

    return _timed(call, min_run_s, repeats, chunk * num_envs)


def machine_info() -> dict:
    import minigrid

    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "jax_version": jax.__version__,
        "jax_backend": jax.default_backend(),
        "jax_devices": [str(d) for d in jax.devices()],
        "gymnasium_version": gym.__version__,
        "minigrid_version": getattr(minigrid, "__version__", "unknown"),
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer and shorter runs (smoke test)")
    parser.add_argument(
        "--out", type=Path, default=DEFAULT_OUT, help=f"JSON output path (default {DEFAULT_OUT})"
    )
    parser.add_argument(
        "--repeats", type=int, default=None, help="timed runs per setting (default 5, quick 2)"
    )
    parser.add_argument(
        "--min-run-s", type=float, default=None, help="seconds per run (default 0.2, quick 0.05)"
    )
    args = parser.parse_args(argv)
    repeats = args.repeats or (2 if args.quick else 5)
    min_run_s = args.min_run_s or (0.05 if args.quick else 0.2)
    if repeats < 1 or min_run_s <= 0:
        parser.error(f"--repeats={repeats} must be >= 1 and --min-run-s={min_run_s} > 0")

    rows = []

    def add(setting: str, num_envs: int, rates: list[float]):
        rows.append(
            {
                "setting": setting,
                "num_envs": num_envs,
                "steps_per_s": statistics.median(rates),
                "runs_steps_per_s": rates,
            }
        )
        print(f"  {setting:<34} {num_envs:>5} envs: {statistics.median(rates):>14,.0f} steps/s", flush=True)

    print(f"env throughput ({repeats} runs of >= {min_run_s} s each)", flush=True)
    add(f"MiniGrid {MINIGRID_ID} single (Python loop)", 1, bench_minigrid_single(min_run_s, repeats))
    add(f"MiniGrid {MINIGRID_ID} make_vec sync", MINIGRID_SYNC_ENVS, bench_minigrid_sync(min_run_s, repeats))
    for n in VECTOR_ENVS:
        add(f"GridNavVectorEnv {PRESET} (host loop)", n, bench_gridnav_vector(n, min_run_s, repeats))
    for n in JAX_ENVS:
        add(f"JAX {PRESET} jit(vmap(step)) in lax.scan", n, bench_jax_scan(n, min_run_s, repeats))

    base = rows[0]["steps_per_s"]
    for r in rows:
        r["ratio_vs_minigrid_single"] = r["steps_per_s"] / base
    jax_4096 = next(
        r["steps_per_s"] for r in rows if r["setting"].startswith("JAX") and r["num_envs"] == 4096
    )
    ratio = jax_4096 / base
    targets = {
        "jax_4096_steps_per_s": {
            "value": jax_4096,
            "target": TARGET_JAX_4096,
            "pass": jax_4096 >= TARGET_JAX_4096,
        },
        "ratio_vs_minigrid_single": {"value": ratio, "target": TARGET_RATIO, "pass": ratio >= TARGET_RATIO},
    }
    result = {
        "benchmark": "env_throughput",
        "preset": PRESET,
        "policy": "uniform random",
        "quick": args.quick,
        "repeats": repeats,
        "min_run_s": min_run_s,
        "statistic": "median",
        "machine": machine_info(),
        "results": rows,
        "targets": targets,
    }

    print("\n| setting | envs | steps/s | ratio vs MiniGrid single |")
    print("|---|---:|---:|---:|")
    for r in rows:
        ratio_r = r["ratio_vs_minigrid_single"]
        print(f"| {r['setting']} | {r['num_envs']} | {r['steps_per_s']:,.0f} | {ratio_r:,.1f}x |")
    for name, t in targets.items():
        print(f"target {name}: {t['value']:,.1f} >= {t['target']:,.0f}: {'PASS' if t['pass'] else 'FAIL'}")

    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
