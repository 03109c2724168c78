"""Phase-3 throughput: environment steps per second of the full ``shwm-nm`` agent (rollout +
PPO update) at a preset's batch and env, beside random-policy env steps/s of the same env and
batch in the same process, and optionally the wall-clock of ``python train.py --preset paper
--num-seeds 10`` split into compile and phases.

    python benchmarks/train_throughput.py                      # rooms preset on GridNav-Rooms-13x13
    python benchmarks/train_throughput.py --preset full --env GridNav-Paper-8x8
    python benchmarks/train_throughput.py --paper-run          # also time the 10-seed paper run

Compile time is excluded from steps/s (one warm-up call first); the figure is the median of
``--repeats`` runs of ``--updates`` updates each.  Target (issue 12, 2-core CPU, default devices):
>= 40,000 env steps/s for ``shwm-nm`` at the Rooms budget's batch.  Writes JSON to
``benchmarks/results/train_throughput.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import envs  # noqa: E402
from shwm_jax.core import ppo, world_model  # noqa: E402
from shwm_jax.core.config import get_preset  # noqa: E402


def median_time(fn, *args, repeats):
    jax.block_until_ready(fn(*args))  # compile + warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def phase3_steps_per_s(preset: str, env_id: str, updates: int, repeats: int, variant: str = "shwm-nm"):
    cfg = get_preset(preset, env_id=env_id).for_variant(variant).validate()
    num_envs = cfg.num_envs
    env, params = envs.make(cfg.env_id)
    wm = world_model.init_world_model(jax.random.PRNGKey(0), cfg, params.obs_shape)
    state = ppo.init_ppo(jax.random.PRNGKey(1), wm, cfg)

    def fn(s, c):  # return values that depend on every part of the update (no dead code)
        s, m = ppo.run_updates(s, c, updates)
        return s.agent_params, s.actor, m

    fn = jax.jit(fn)
    t = median_time(fn, state, cfg, repeats=repeats)
    return updates * cfg.rollout_steps * num_envs / t


def random_steps_per_s(env_id: str, num_envs: int, steps: int, repeats: int) -> float:
    env, params = envs.make(env_id)
    keys = jax.random.split(jax.random.PRNGKey(0), num_envs)
    _, state0 = jax.vmap(env.reset, in_axes=(0, None))(keys, params)

    @jax.jit
    def run(state, key):
        def body(carry, k):
            st, acc = carry
            ka, ks = jax.random.split(k)
            a = jax.random.randint(ka, (num_envs,), 0, 4)
            obs, st, r, *_ = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                jax.random.split(ks, num_envs), st, a, params
            )
            return (st, acc + obs.sum() + r.sum()), None

        return jax.lax.scan(body, (state, jnp.float32(0)), jax.random.split(key, steps))[0][1]

    t = median_time(run, state0, jax.random.PRNGKey(1), repeats=repeats)
    return steps * num_envs / t


def paper_run(num_seeds: int) -> dict:
    out = Path("/tmp") / f"shwm-bench-paper-{os.getpid()}"
    cmd = [
        sys.executable,
        str(ROOT / "train.py"),
        "--preset",
        "paper",
        "--num-seeds",
        str(num_seeds),
        "--out",
        str(out),
        "--quiet",
    ]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=ROOT, capture_output=True)
    wall = time.perf_counter() - t0
    timing = json.loads((out / "metrics.json").read_text())["timing"]
    return {"wall_s": wall, **timing}


TARGET = 40_000  # env steps/s of shwm-nm at the Rooms budget's batch (issue 12)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--runs",
        nargs="*",
        default=["rooms:GridNav-Rooms-13x13", "full:GridNav-Paper-8x8"],
        help="PRESET:ENV pairs to measure (the first is checked against the target)",
    )
    ap.add_argument("--updates", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--paper-run", action="store_true", help="also time train.py --preset paper")
    ap.add_argument("--paper-seeds", type=int, default=10)
    ap.add_argument("--quick", action="store_true", help="1 update, 2 repeats")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "train_throughput.json"))
    a = ap.parse_args()
    if a.quick:
        a.updates, a.repeats = 1, 2
    res = {
        "machine": {
            "platform": platform.platform(),
            "cpu_count": os.cpu_count(),
            "devices": len(jax.devices()),
            "jax": jax.__version__,
            "backend": jax.default_backend(),
        },
        "commit": subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
        ).stdout.strip(),
        "updates_per_run": a.updates,
        "repeats": a.repeats,
        "runs": [],
    }
    print(
        "| preset | env | envs x steps | phase-3 env steps/s | random policy | ratio |\n"
        "|---|---|---|---|---|---|"
    )
    for spec in a.runs:
        preset, env_id = spec.split(":")
        cfg = get_preset(preset, env_id=env_id)
        rate = phase3_steps_per_s(preset, env_id, a.updates, a.repeats)
        rand = random_steps_per_s(env_id, cfg.num_envs, 2000, a.repeats)
        res["runs"].append(
            {
                "preset": preset,
                "env": env_id,
                "num_envs": cfg.num_envs,
                "rollout_steps": cfg.rollout_steps,
                "phase3_steps_per_s": rate,
                "random_policy_steps_per_s": rand,
                "phase3_vs_random": rate / rand,
            }
        )
        print(
            f"| {preset} | {env_id} | {cfg.num_envs} x {cfg.rollout_steps} | {rate:,.0f} "
            f"| {rand:,.0f} | {rate / rand:.4f} |"
        )
    first = res["runs"][0]
    targets = {f"{first['preset']} phase3_steps_per_s >= {TARGET:,}": first["phase3_steps_per_s"] >= TARGET}
    if a.paper_run:
        res["paper_run"] = paper_run(a.paper_seeds)
        p = res["paper_run"]
        print(
            f"paper run wall-clock, {a.paper_seeds} seeds: {p['wall_s']:.1f} s "
            f"(compile {p['compile_s']:.1f}, "
            f"collect {p['collect_s']:.1f}, pretrain {p['pretrain_s']:.1f}, policy {p['policy_s']:.1f}, "
            f"eval {p['eval_s']:.1f})"
        )
    res["targets"] = targets
    for k, v in targets.items():
        print(f"target {k}: {'PASS' if v else 'FAIL'}")
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
