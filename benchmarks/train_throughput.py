"""Phase-3 throughput: environment steps per second of the full ``shwm-nm`` agent (rollout +
PPO update) at a preset's batch and env, beside random-policy env steps/s of the same env and
batch in the same process, the phase's FLOPs per env step (XLA's cost analysis) against a large
matmul's rate in the same process, and optionally the wall-clock of ``python train.py --preset
paper --num-seeds 10`` split into compile and phases.

    python benchmarks/train_throughput.py                      # rooms on Rooms-13x13, full on Paper-8x8
    python benchmarks/train_throughput.py --runs full:GridNav-PO-8x8
    python benchmarks/train_throughput.py --num-envs 128 256 512   # the first run at other batches too
    python benchmarks/train_throughput.py --paper-run          # also time the 10-seed paper run

Compile time is excluded from steps/s (one warm-up call first); the figure is the median of
``--repeats`` runs of ``--updates`` updates each.  FLOPs per env step = one rollout step's
(compiled with ``rollout_steps=1``, so no scan hides a trip count) / num_envs + the
``ppo_epochs x num_minibatches`` gradient steps' (one compiled minibatch gradient) / (T x E); the
per-update plan and bootstrap are left out.  ``bound`` = the 2048^3 matmul's FLOP/s on one
device / FLOPs per env step: an upper bound for a one-device run, whose small matmuls run slower
than a large one.  Target (2-core CPU, default devices): >= 40,000 env steps/s for
``shwm-nm`` at the Rooms budget's batch.  Writes JSON to ``benchmarks/results/train_throughput.json``.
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

TARGET = 40_000  # env steps/s of shwm-nm at the Rooms budget's batch


def median_time(fn, *args, repeats):
    jax.block_until_ready(fn(*args))  # compile + warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def make_config(preset: str, env_id: str, num_envs: int | None, variant: str = "shwm-nm"):
    overrides = {} if num_envs is None else {"num_envs": num_envs}
    return get_preset(preset, env_id=env_id, **overrides).for_variant(variant).validate()


def init_state(cfg):
    _, params = cfg.make_env()
    wm = world_model.init_world_model(jax.random.PRNGKey(0), cfg, params.obs_shape)
    return wm, ppo.init_ppo(jax.random.PRNGKey(1), wm, cfg)


def phase3_steps_per_s(cfg, updates: int, repeats: int) -> float:
    _, state = init_state(cfg)

    def fn(s, c):  # return values that depend on every part of the update (no dead code)
        s, m = ppo.run_updates(s, c, updates)
        return s.agent_params, s.actor, m

    t = median_time(jax.jit(fn, static_argnums=1), state, cfg, repeats=repeats)
    return updates * cfg.rollout_steps * cfg.num_envs / t


def compiled_flops(fn, *args) -> float:
    cost = jax.jit(fn).lower(*args).compile().cost_analysis()
    return float((cost[0] if isinstance(cost, list) else cost)["flops"])


def flops_per_env_step(cfg) -> dict:
    """Model FLOPs of phase 3 per env step: the rollout's and the gradient steps' (see module doc)."""
    one = cfg.replace(rollout_steps=1)
    wm, state = init_state(one)
    rollout = compiled_flops(lambda s: ppo.rollout(s, one)[1], state) / cfg.num_envs
    state = ppo.init_ppo(jax.random.PRNGKey(1), wm, cfg)
    _, traj = jax.jit(lambda s: ppo.rollout(s, cfg))(state)
    mb = cfg.num_envs // cfg.num_minibatches
    sub = jax.tree.map(lambda x: x[:, :mb], traj._replace(next_obs=None, obs=None))
    sub_map = jax.tree.map(lambda x: x[:mb], state.actor.map_state)
    plans = ppo.segment_plans(sub_map, sub, cfg)
    adv = jnp.ones((cfg.rollout_steps, mb))

    def grad(p, m, tr, adv, pl):
        return jax.grad(ppo.ppo_loss, has_aux=True)(p, m, tr, adv, adv, 0, cfg, pl)

    steps = cfg.ppo_epochs * cfg.num_minibatches
    learn = compiled_flops(grad, state.agent_params, sub_map, sub, adv, plans) * steps
    learn /= cfg.rollout_steps * cfg.num_envs
    return {"rollout": rollout, "learn": learn, "total": rollout + learn}


def matmul_flops_per_s(repeats: int, n: int = 2048) -> float:
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n))
    return 2 * n**3 / median_time(jax.jit(lambda x: x @ x), a, repeats=repeats)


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
    cmd = [sys.executable, str(ROOT / "train.py"), "--preset", "paper"]
    cmd += ["--num-seeds", str(num_seeds), "--out", str(out), "--quiet"]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=ROOT, capture_output=True)
    wall = time.perf_counter() - t0
    timing = json.loads((out / "metrics.json").read_text())["timing"]
    return {"wall_s": wall, **timing}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--runs",
        nargs="*",
        default=["rooms:GridNav-Rooms-13x13", "full:GridNav-Paper-8x8"],
        help="PRESET:ENV pairs to measure (the first, at its preset's batch, is checked against the target)",
    )
    ap.add_argument(
        "--num-envs", type=int, nargs="*", default=[], help="also measure the first run at these batches"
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
    matmul = matmul_flops_per_s(a.repeats)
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
        "matmul_2048_gflop_per_s": matmul / 1e9,
        "runs": [],
    }
    print(f"2048^3 matmul: {matmul / 1e9:.1f} GFLOP/s")
    print(
        "| preset | env | envs x steps | phase-3 env steps/s | random policy | ratio "
        "| MFLOP / env step (rollout + learn) | GFLOP/s | bound at the matmul rate |\n"
        "|---|---|---|---|---|---|---|---|---|"
    )
    specs = [(spec, None) for spec in a.runs]
    if a.runs:
        specs[1:1] = [(a.runs[0], n) for n in a.num_envs]
    for spec, num_envs in specs:
        preset, env_id = spec.split(":")
        cfg = make_config(preset, env_id, num_envs)
        rate = phase3_steps_per_s(cfg, a.updates, a.repeats)
        rand = random_steps_per_s(env_id, cfg.num_envs, 2000, a.repeats)
        fl = flops_per_env_step(cfg)
        res["runs"].append(
            {
                "preset": preset,
                "env": env_id,
                "num_envs": cfg.num_envs,
                "preset_batch": num_envs is None,
                "rollout_steps": cfg.rollout_steps,
                "phase3_steps_per_s": rate,
                "random_policy_steps_per_s": rand,
                "phase3_vs_random": rate / rand,
                "flops_per_env_step": fl,
                "achieved_gflop_per_s": rate * fl["total"] / 1e9,
                "steps_per_s_bound_at_matmul_rate": matmul / fl["total"],
            }
        )
        print(
            f"| {preset} | {env_id} | {cfg.num_envs} x {cfg.rollout_steps} | {rate:,.0f} "
            f"| {rand:,.0f} | {rate / rand:.4f} | {fl['total'] / 1e6:.2f} ({fl['rollout'] / 1e6:.2f} + "
            f"{fl['learn'] / 1e6:.2f}) | {rate * fl['total'] / 1e9:.1f} | {matmul / fl['total']:,.0f} |"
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
