"""World-model pre-training throughput: ms per step at batch 32 for 1, 4 and 10 vmapped seeds.

    python benchmarks/world_model_throughput.py [--quick] [--seeds 1 4 10] [--steps 100] [--devices N]

Measures ``pretrain.train_block`` (what ``pretrain`` runs: per block of M steps one forward
encoding of the block's transitions for the members, then per step the world-model minibatch
and each member's own minibatch, loss, gradient, Adam) for ``--steps`` steps inside one jitted
``lax.fori_loop`` per seed count, ``jax.vmap``ped over seeds, on real phase-1 data of the
``paper`` preset, and reports the median of ``--repeats`` timings (after a warm-up call).  Every
seed count is timed on one CPU device and, when it divides, sharded over all of them
(``--devices``, default one per usable core, set before JAX starts): XLA:CPU runs a batched
matmul on one thread, so one device uses about one core (``train.py`` shards the same way).  It
also times one whole epoch of ``pretrain`` (snapshot + steps + validation) divided by its steps,
and a large float32 matmul (and an ensemble-shaped batched matmul) as this machine's ceiling in
the same run.

FLOPs are counted analytically (``step_flops``): for every matmul of the step, 2*M*K*N for the
forward product, the same for the weight gradient and again for the input gradient where one is
needed (not for the encoder's first conv, whose input is the observation, nor for the ensemble's
first layer, whose input is the stop-gradiented snapshot latent).  Convolutions count their
im2col matmul over the live taps only (taps that only ever read zero padding are not computed;
``networks.live_taps``).  Bias adds, activations, im2col copies, losses and Adam are not counted.
The machine is shared: wall-clock numbers move with the other processes' load (the JSON records
the 1-minute load average before and after).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))


from shwm_jax.run import sharding  # noqa: E402 (imports jax but starts no backend)


def _cpu_devices_from_argv(argv) -> None:
    """``--devices N`` (default: one per usable core) must reach XLA before JAX starts."""
    n = argv[argv.index("--devices") + 1] if "--devices" in argv[:-1] else None
    if n is None and not os.environ.get("JAX_NUM_CPU_DEVICES"):
        n = sharding.usable_cores()
    if n is not None:
        sharding.set_cpu_device_count(int(n))


_cpu_devices_from_argv(sys.argv)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import NamedSharding  # noqa: E402
from jax.sharding import PartitionSpec as P  # noqa: E402

import envs  # noqa: E402
from shwm_jax import get_preset  # noqa: E402
from shwm_jax.core import data, networks, pretrain  # noqa: E402
from shwm_jax.core import world_model as wm  # noqa: E402


def _mm(m: int, k: int, n: int, dx: bool = True) -> tuple[int, int]:
    """(forward, backward) FLOPs of an [m, k] @ [k, n] product."""
    f = 2 * m * k * n
    return f, f * (2 if dx else 1)


def _encoder_flops(config, obs_shape, n_obs: int, backward: bool) -> tuple[int, int]:
    n, _, c = obs_shape
    fw = bw = 0
    h, cin = n, c
    for i, ch in enumerate(networks.ENCODER_CHANNELS):
        taps = len(networks.live_taps(h, 3, 2, 1)) ** 2
        h = networks.conv_out_size(h)
        f, g = _mm(n_obs * h * h, taps * cin, ch, dx=i > 0)
        fw, bw, cin = fw + f, bw + g, ch
    f, g = _mm(n_obs, h * h * cin, config.det_dim + 2 * config.sto_dim)
    return fw + f, (bw + g) if backward else 0


def step_flops(config, obs_shape) -> dict[str, int]:
    """Analytic FLOPs of one pre-training step for one seed (forward + backward), by module.

    * ``encoder``: the world-model batch's B next observations, forward + backward (the KL's
      re-evaluation of the mu/logvar heads on the stop-gradiented trunk is not counted: 0.5%);
    * ``encoder_block``: the block's forward-only encoding of o_t and o_{t+1} for the members
      (2 * M * B observations per M steps = 2 * B per step);
    * ``decoder``, ``reward``: B latents, forward + backward (their input gradients reach z);
    * ``ensemble``: M members on their own B transitions; no input gradient for the first layer.
    """
    b, m_ens = config.wm_batch_size, config.ensemble_size
    n, _, c = obs_shape
    out = {
        "encoder": _encoder_flops(config, obs_shape, b, True),
        "encoder_block": _encoder_flops(config, obs_shape, 2 * b, False),
    }
    h3 = networks.encoder_spatial(n)
    fw, bw = _mm(b, config.latent_dim, h3 * h3 * networks.ENCODER_CHANNELS[-1])
    h, cin = h3, networks.ENCODER_CHANNELS[-1]
    for ch in tuple(networks.DECODER_CHANNELS) + (c,):
        taps = (3 if h > 1 else 2) ** 2
        f, g = _mm(b * h * h, cin, taps * ch)
        fw, bw, h, cin = fw + f, bw + g, 2 * h, ch
    out["decoder"] = (fw, bw)
    dims = [config.latent_dim + envs.NUM_ACTIONS, 256, 256, config.latent_dim]
    fw = bw = 0
    for i in range(3):
        f, g = _mm(b, dims[i], dims[i + 1], dx=i > 0)
        fw, bw = fw + m_ens * f, bw + m_ens * g
    out["ensemble"] = (fw, bw)
    dims = [config.latent_dim, 128, 64, 1]
    fw = bw = 0
    for i in range(3):
        f, g = _mm(b, dims[i], dims[i + 1])
        fw, bw = fw + f, bw + g
    out["reward"] = (fw, bw)
    flops = {k: f + g for k, (f, g) in out.items()}
    flops["total"] = sum(flops.values())
    return flops


def _time(fn, *args, repeats: int) -> float:
    """Median wall-clock of ``repeats`` calls after one warm-up call (compile time excluded)."""
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def matmul_ceiling(repeats: int) -> dict[str, float]:
    """GFLOP/s of a 2048^3 float32 matmul and of a [50] x [32, 256] @ [256, 256] batched matmul."""
    res = {}
    for name, (bb, m, k, n, iters) in {
        "matmul_2048": (1, 2048, 2048, 2048, 4),
        "batched_50x32x256x256": (50, 32, 256, 256, 200),
    }.items():
        a = jnp.full((bb, m, k), 1e-3, jnp.float32)
        w = jnp.full((bb, k, n), 1e-3, jnp.float32)

        def run(a, w, iters=iters):  # each product depends on the last (k == n), so nothing is hoisted
            return jax.lax.fori_loop(0, iters, lambda _, x: x + 1e-6 * jnp.einsum("bmk,bkn->bmn", x, w), a)

        dt = _time(jax.jit(run), a, w, repeats=repeats)
        res[name] = 2 * bb * m * k * n * iters / dt / 1e9
    return res


def bench_steps(config, seeds: int, blocks: int, repeats: int, group: int = 0, devices: int = 1) -> dict:
    """``blocks`` blocks of ``pretrain.train_block`` (M steps each) per seed, vmapped over seeds.

    ``group`` > 0: ``lax.map`` over ``seeds // group`` groups of ``group`` vmapped seeds instead
    (the seeds' parameters and Adam state then stream through the cache group by group).
    ``devices`` > 1: the seeds are split over that many CPU devices with ``jax.shard_map`` (as
    ``train.py`` does), each device running its own ``vmap`` (``seeds`` must be a multiple).
    """
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    ds = jax.jit(jax.vmap(data.collect, in_axes=(0, None)))(keys, config)
    nb = pretrain.block_size(config)
    steps = blocks * nb

    def setup(key, ds):
        flat = pretrain.training_transitions(ds, config)
        params = wm.init_output_bias(
            wm.init_world_model(key, config, ds.obs_shape), flat["next_obs"], flat["mask"]
        )
        opt_state = wm.optimizer(config).init(params)
        order = data.epoch_orders(key, flat["mask"], 1, nb * config.wm_batch_size)[0]
        return params, opt_state, flat, order

    state = jax.jit(jax.vmap(setup))(keys, ds)

    def run(key, params, opt_state, flat, order):
        def body(b, c):
            p, o, acc = c
            p, o, a = pretrain.train_block(b, p, o, flat, order, jnp.int32(steps), key, config, masked=False)
            return p, o, acc + a[1]

        return jax.lax.fori_loop(0, blocks, body, (params, opt_state, jnp.float32(0)))

    if group:
        per = seeds // devices
        regroup = lambda x: x.reshape((per // group, group) + x.shape[1:])
        merge = lambda x: x.reshape((per,) + x.shape[2:])
        inner = lambda *a: jax.tree.map(
            merge, jax.lax.map(lambda b: jax.vmap(run)(*b), jax.tree.map(regroup, a))
        )
    else:
        inner = jax.vmap(run)
    if devices > 1:
        mesh = jax.make_mesh((devices,), ("seed",), devices=jax.devices()[:devices])
        f = jax.jit(jax.shard_map(inner, mesh=mesh, in_specs=P("seed"), out_specs=P("seed"), check_vma=False))
        keys, state = jax.device_put((keys, state), NamedSharding(mesh, P("seed")))
    else:
        f = jax.jit(inner)
    t0 = time.perf_counter()
    f = f.lower(keys, *state).compile()
    compile_s = time.perf_counter() - t0
    dt = _time(f, keys, *state, repeats=repeats) / steps
    return {
        "seeds": seeds,
        "group": group,
        "devices": devices,
        "ms_per_step": 1e3 * dt,
        "compile_s": compile_s,
        "steps_timed": steps,
    }


def bench_epoch(config, seeds: int, devices: int = 1) -> dict[str, float]:
    """Phase 1 (collect) and one whole epoch of ``pretrain`` (steps + validation), vmapped over seeds.

    ``pretrain_50_epochs_s_estimate`` = compile + 50 x (the epoch's run time): the paper budget.
    """
    cfg = config.replace(wm_epochs=1)
    keys = jax.random.split(jax.random.PRNGKey(1), seeds)
    t = time.perf_counter()
    col = jax.jit(jax.vmap(data.collect, in_axes=(0, None))).lower(keys, cfg).compile()
    collect_compile_s = time.perf_counter() - t
    t = time.perf_counter()
    ds = jax.block_until_ready(col(keys, cfg))
    collect_s = time.perf_counter() - t
    t = time.perf_counter()
    fn = jax.vmap(lambda k, d: pretrain.pretrain(k, d, cfg))
    if devices > 1:
        mesh = jax.make_mesh((devices,), ("seed",), devices=jax.devices()[:devices])
        fn = jax.shard_map(fn, mesh=mesh, in_specs=P("seed"), out_specs=P("seed"), check_vma=False)
        keys, ds = jax.device_put((keys, ds), NamedSharding(mesh, P("seed")))
    f = jax.jit(fn).lower(keys, ds).compile()
    compile_s = time.perf_counter() - t
    jax.block_until_ready(f(keys, ds))
    t = time.perf_counter()
    _, hist = jax.block_until_ready(f(keys, ds))
    dt = time.perf_counter() - t
    steps = int(jnp.max(hist["steps"]))
    return {
        "seeds": seeds,
        "devices": devices,
        "collect_compile_s": collect_compile_s,
        "collect_s": collect_s,
        "pretrain_compile_s": compile_s,
        "epoch_s": dt,
        "steps": steps,
        "ms_per_step_incl_epoch_overheads": 1e3 * dt / steps,
        "pretrain_50_epochs_s_estimate": compile_s + config.wm_epochs * dt,
    }


def config_steps_per_block() -> int:
    return pretrain.block_size(get_preset("paper"))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer steps and repeats, seeds 1 and 10")
    ap.add_argument("--seeds", type=int, nargs="+", default=None)
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--no-epoch", action="store_true", help="skip the whole-epoch timing")
    ap.add_argument(
        "--groups",
        type=int,
        nargs="*",
        default=[1, 2],
        help="also time the largest seed count as lax.map over groups of this many vmapped seeds",
    )
    ap.add_argument(
        "--devices",
        type=int,
        default=None,
        help="CPU devices (default: one per usable core); every seed count that divides is also timed "
        "sharded over all of them",
    )
    ap.add_argument(
        "--out", default=os.path.join(os.path.dirname(__file__), "results", "world_model_throughput.json")
    )
    args = ap.parse_args(argv)
    seeds = args.seeds or ([1, 10] if args.quick else [1, 4, 10])
    blocks = max(1, (args.steps or (30 if args.quick else 100)) // config_steps_per_block())
    repeats = args.repeats or (2 if args.quick else 3)
    config = get_preset("paper")
    env_obs = (8, 8, 3)
    flops = step_flops(config, env_obs)
    load0 = os.getloadavg()[0]
    ceiling = matmul_ceiling(repeats)
    rows = []
    ndev = jax.device_count()
    top = max(seeds)
    runs = [(s, 0, 1) for s in seeds]
    runs += [(s, 0, ndev) for s in seeds if ndev > 1 and s % ndev == 0]
    runs += [(top, g, 1) for g in args.groups if top % g == 0]
    runs += [(top, g, ndev) for g in args.groups if ndev > 1 and top % (g * ndev) == 0]
    for s, g, nd in runs:
        r = bench_steps(config, s, blocks, repeats, g, nd)
        r["gflops_per_s"] = s * flops["total"] / (r["ms_per_step"] * 1e-3) / 1e9
        rows.append(r)
    epoch_devices = [] if args.no_epoch else [nd for nd in sorted({1, ndev}) if top % nd == 0]
    epoch_rows = [bench_epoch(config, top, nd) for nd in epoch_devices]
    load1 = os.getloadavg()[0]

    print(
        f"FLOPs per seed-step (fwd+bwd): {flops['total'] / 1e6:.1f} M "
        + ", ".join(f"{k} {v / 1e6:.1f} M" for k, v in flops.items() if k != "total")
    )
    print(
        f"ceiling: 2048^3 matmul {ceiling['matmul_2048']:.1f} GFLOP/s, "
        f"batched 50x[32x256x256] {ceiling['batched_50x32x256x256']:.1f} GFLOP/s"
    )
    print(f"{'seeds':>5} {'devices':>7} {'layout':>22} {'ms/step':>9} {'GFLOP/s':>9} {'compile s':>10}")
    for r in rows:
        lay = "vmap" if not r["group"] else f"lax.map of vmap({r['group']})"
        ms, gf, cs = r["ms_per_step"], r["gflops_per_s"], r["compile_s"]
        print(f"{r['seeds']:>5} {r['devices']:>7} {lay:>22} {ms:>9.2f} {gf:>9.1f} {cs:>10.1f}")
    best = max((r for r in rows if r["seeds"] == top), key=lambda r: r["gflops_per_s"])
    target = {"value": best["gflops_per_s"], "target": 100.0, "pass": best["gflops_per_s"] >= 100.0,
              "seeds": top, "devices": best["devices"], "group": best["group"]}  # fmt: skip
    print(
        f"target: >= 100 GFLOP/s at {top} seeds; best {best['gflops_per_s']:.1f} GFLOP/s "
        f"({best['devices']} device(s)) -> {'PASS' if target['pass'] else 'FAIL'}"
    )
    for r in epoch_rows:
        print(
            f"{r['seeds']} seeds on {r['devices']} device(s): "
            f"phase 1 {r['collect_compile_s']:.1f} s compile + {r['collect_s']:.2f} s; "
            f"one epoch {r['epoch_s']:.1f} s for {r['steps']} steps = "
            f"{r['ms_per_step_incl_epoch_overheads']:.2f} ms/step incl. block encodings + validation; "
            f"phase 2 at {config.wm_epochs} epochs ~ {r['pretrain_50_epochs_s_estimate']:.0f} s "
            f"(compile {r['pretrain_compile_s']:.1f} s + {config.wm_epochs} epochs)"
        )
    print(f"load average {load0:.2f} -> {load1:.2f} (2 cores; other processes share them)")
    out = {
        "flops_per_seed_step": flops,
        "ceiling_gflops": ceiling,
        "target_gflops_at_top_seeds": target,
        "steps": rows,
        "epoch": epoch_rows,
        "batch_size": config.wm_batch_size,
        "ensemble_size": config.ensemble_size,
        "loadavg_before_after": [load0, load1],
        "devices": [str(d) for d in jax.devices()],
        "cpu_count": os.cpu_count(),
        "quick": args.quick,
    }
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(out, f, indent=2)
    print("wrote", args.out)


if __name__ == "__main__":
    main()
