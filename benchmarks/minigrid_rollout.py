"""MiniGrid training-rollout steps/s: ``envs.make``'s params against ``envs.rollout_params``.

    python benchmarks/minigrid_rollout.py                  # every MiniGrid preset, 1,280 envs
    python benchmarks/minigrid_rollout.py --envs 128 --repeats 3 --out PATH

``MiniGrid.step`` auto-resets: it computes a fresh episode for every env at every step and
selects it where an episode ended.  With ``make``'s params that reset runs the breadth-first
search behind ``optimal_steps``; ``envs.rollout_params`` (what PPO's rollouts use) skips it,
with the same transitions.  For each preset and both params: ``jit(lax.scan(vmap(env.step)))``
of ``--steps`` steps with random actions drawn inside the scan and the observation summed into
the carry (so XLA keeps it), at ``--envs`` envs (1,280 = the ``rooms`` preset's 128 envs x 10
seeds), on one CPU device.  Each number is the median of ``--repeats`` timed calls after one
untimed call (compile excluded); the ratio is of two settings measured in the same process.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DEFAULT_OUT = ROOT / "benchmarks" / "results" / "minigrid_rollout.json"


def steps_per_s(env_id: str, rollout: bool, n: int, steps: int, repeats: int, **overrides) -> list[float]:
    """Steps/s of ``repeats`` timed calls; ``overrides`` replace fields of the preset's params."""
    import jax
    import jax.numpy as jnp

    import envs

    env, params = envs.make(env_id, **overrides)
    if rollout:
        params = envs.rollout_params(params)
    _, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(jax.random.PRNGKey(0), n), params)

    def run(state, key):
        def body(carry, k):
            st, acc = carry
            k_act, k_env = jax.random.split(k)
            action = jax.random.randint(k_act, (n,), 0, env.num_actions)
            obs, st, reward, _, _, _ = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                jax.random.split(k_env, n), st, action, params
            )
            return (st, acc + obs.sum() + reward.sum()), None

        return jax.lax.scan(body, (state, jnp.float32(0.0)), jax.random.split(key, steps))[0]

    fn = jax.jit(run)
    jax.block_until_ready(fn(state, jax.random.PRNGKey(1)))  # compile
    out = []
    for i in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(state, jax.random.PRNGKey(2 + i)))
        out.append(n * steps / (time.perf_counter() - t0))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", nargs="+", default=None, help="MiniGrid presets (default: all)")
    ap.add_argument("--envs", type=int, default=1280, help="parallel envs (default 1280)")
    ap.add_argument("--steps", type=int, default=50, help="steps per timed call (default 50)")
    ap.add_argument("--repeats", type=int, default=5, help="timed calls per setting (default 5)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="write the numbers as JSON here")
    args = ap.parse_args(argv)
    for name in ("envs", "steps", "repeats"):
        if getattr(args, name) < 1:
            ap.error(f"--{name} {getattr(args, name)}: allowed: 1 or more")
    import envs

    minigrid = [k for k, p in envs.PRESETS.items() if isinstance(p, envs.MiniGridParams)]
    chosen = args.env or minigrid
    bad = [e for e in chosen if e not in minigrid]
    if bad:
        ap.error(f"--env {' '.join(bad)}: not a MiniGrid preset; allowed: {', '.join(minigrid)}")
    from shwm_jax.run import results as res

    rows = []
    print("| preset | envs | make's params, steps/s | rollout_params, steps/s | ratio |")
    print("|---|---:|---:|---:|---:|")
    for env_id in chosen:
        full = steps_per_s(env_id, False, args.envs, args.steps, args.repeats)
        fast = steps_per_s(env_id, True, args.envs, args.steps, args.repeats)
        a, b = statistics.median(full), statistics.median(fast)
        rows.append({"env": env_id, "make_runs": full, "rollout_runs": fast, "make": a, "rollout": b,
                     "ratio": b / a})  # fmt: skip
        print(f"| {env_id} | {args.envs} | {a:,.0f} | {b:,.0f} | {b / a:.1f} |", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    env_info = res.environment_info()
    res.write_json(args.out, {**{k: getattr(args, k) for k in ("envs", "steps", "repeats")}, "rows": rows,
                              "environment": env_info})  # fmt: skip
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
