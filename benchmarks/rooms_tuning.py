"""Phase-3 tuning on GridNav-Rooms-13x13: one pre-training per seed, many phase-3 settings.

    python benchmarks/rooms_tuning.py --settings full r128 ...   # 2 seeds each
    python benchmarks/rooms_tuning.py --list
    python benchmarks/rooms_tuning.py --env MiniGrid-Memory-S13 --settings gru-rooms mlp-rooms \
        --set collect_episodes=100                               # another env; overrides for all

Phases 1-2 depend only on ``algorithm.PRETRAIN_FIELDS``, so the world models of the seeds are
pre-trained once (``full`` preset's pre-training; none for the PPO baselines ``ppo-mlp`` and
``ppo-gru``, which have no world model) and cached in ``--cache``; every setting then runs
phase 3 (``ppo.run_updates``, vmapped over the seeds) and the greedy and sampled evaluations of
Algorithm 1 with the seeds' own phase keys, i.e. what ``train.py --preset full --env
GridNav-Rooms-13x13`` with the same overrides computes.  One JSON line per setting is appended to
``--out`` (greedy/sampled success, lengths, env steps, wall time of phase 3 + evaluation); the tuning
log in docs/experiments/rooms-tuning.md is made from it.  ``--env`` runs the same settings on
another env (the budget probes of docs/experiments/minigrid.md), ``--set KEY=VALUE`` overrides a
field in every setting and in the shared pre-training (each record names both; the baselines' own
fields, ``baseline_*``, e.g. ``--set baseline_encoder=conv baseline_prev_action_reward=true``, only
in the settings, and a setting of a world-model variant refuses the two that apply to the baselines
only).
"""

from __future__ import annotations

import argparse
import ast
import json
import pickle
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from shwm_jax.core import algorithm, ppo  # noqa: E402
from shwm_jax.core.config import get_preset  # noqa: E402

ENV = "GridNav-Rooms-13x13"
# name -> Config overrides (phase-3 fields only) on top of the ``full`` preset, or of ``preset``
SETTINGS = {
    "full": {},
    "e128-t100-lin1e3": dict(num_envs=128, rollout_steps=100, num_updates=100, num_minibatches=4,
                             policy_lr=1e-3, lr_schedule="linear", updates_per_chunk=10),
    "e128-t100-lin1e3-ent003": dict(num_envs=128, rollout_steps=100, num_updates=100, num_minibatches=4,
                                    policy_lr=1e-3, lr_schedule="linear", ent_coef=0.003,
                                    updates_per_chunk=10),
    "e128-t100-lin3e3": dict(num_envs=128, rollout_steps=100, num_updates=100, num_minibatches=4,
                             policy_lr=3e-3, lr_schedule="linear", updates_per_chunk=10),
    "e128-t100-lin1e3-u200": dict(num_envs=128, rollout_steps=100, num_updates=200, num_minibatches=4,
                                  policy_lr=1e-3, lr_schedule="linear", updates_per_chunk=10),
    "rooms-u100": dict(preset="rooms", num_updates=100),  # = e128-t100-lin1e3-ent003
    "rooms": dict(preset="rooms"),  # 300 updates (tried as "rooms-u300" before it was the default)
    "rooms-lr3e3": dict(preset="rooms", policy_lr=3e-3),
    "rooms-u600": dict(preset="rooms", num_updates=600),
    "rooms-no-map": dict(preset="rooms", variant="no-map"),  # the same budget without the neural map
    # the PPO baselines (docs/design.md §6; no pre-training) at the rooms preset's phase 3, and variations
    "gru-rooms": dict(preset="rooms", variant="ppo-gru"),
    "mlp-rooms": dict(preset="rooms", variant="ppo-mlp"),
    "mlp-rooms-lr3e4-ent01": dict(preset="rooms", variant="ppo-mlp", policy_lr=3e-4, ent_coef=0.01),
    "mlp-rooms-h256": dict(preset="rooms", variant="ppo-mlp", baseline_hidden=256),
    "gru-rooms-lr3e4-ent01": dict(preset="rooms", variant="ppo-gru", policy_lr=3e-4, ent_coef=0.01),
    "rnd-rooms": dict(preset="rooms", variant="ppo-gru-rnd"),  # the RND baseline
    # the repaired agent with the bonuses that decay with visitation (docs/design-choices.md)
    "gain-rooms": dict(preset="rooms", variant="shwm-obs-gain"),
    "disagree-rooms": dict(preset="rooms", variant="shwm-obs-disagree"),
    # SHWM-NM at the rooms preset without Eq. 25's epsilon-random actions in the on-policy data
    "rooms-eps0": dict(preset="rooms", eps_max=0.0, eps_min=0.0),
    # the heads also see a trainable embedding of the observation (Config.obs_embed_dim; not in the paper)
    "rooms-obs64": dict(preset="rooms", obs_embed_dim=64),
    "rooms-obs64-eps0": dict(preset="rooms", obs_embed_dim=64, eps_max=0.0, eps_min=0.0),
    # the repaired agent (shwm-obs: obs embedding + potential-based bonus, eta = 0.1), smaller etas, eta = 0
    "obs-rooms": dict(preset="rooms", variant="shwm-obs"),
    "obs-rooms-eta0": dict(preset="rooms", variant="shwm-obs-no-bonus"),
    "obs-rooms-eta003": dict(preset="rooms", variant="shwm-obs", eta=0.03),
    "obs-rooms-eta001": dict(preset="rooms", variant="shwm-obs", eta=0.01),
    # the baselines at the `full` preset's budget (64 envs x 50 steps x 150 updates = 0.48 M env steps),
    # for the PO-8x8 / Paper-8x8 tables (--env GridNav-PO-8x8): full's phase 3 as is, then variations
    "mlp-full": dict(variant="ppo-mlp"),
    "gru-full": dict(variant="ppo-gru"),
    "mlp-full-lin1e3": dict(variant="ppo-mlp", policy_lr=1e-3, lr_schedule="linear"),
    "gru-full-lin1e3": dict(variant="ppo-gru", policy_lr=1e-3, lr_schedule="linear"),
    "mlp-full-lin2e3": dict(variant="ppo-mlp", policy_lr=2e-3, lr_schedule="linear"),
    "gru-full-lin2e3": dict(variant="ppo-gru", policy_lr=2e-3, lr_schedule="linear"),
    "mlp-full-lin1e3-ent003": dict(variant="ppo-mlp", policy_lr=1e-3, lr_schedule="linear", ent_coef=0.003),
    "gru-full-lin1e3-ent003": dict(variant="ppo-gru", policy_lr=1e-3, lr_schedule="linear", ent_coef=0.003),
    "gru-full-lr2.5e4": dict(variant="ppo-gru", policy_lr=2.5e-4),
    "gru-full-h256": dict(variant="ppo-gru", baseline_hidden=256),
    "mlp-full-h256": dict(variant="ppo-mlp", baseline_hidden=256),
    "gru-full-e8": dict(variant="ppo-gru", ppo_epochs=8),
}  # fmt: skip


def pretrained(seeds, cfg, cache: Path):
    key = (tuple(seeds), algorithm.pretrain_signature(cfg))
    store = pickle.loads(cache.read_bytes()) if cache.exists() else {}
    if key in store:
        return jax.tree.map(jnp.asarray, store[key]), 0.0
    t0 = time.perf_counter()
    ks = jax.vmap(algorithm.phase_keys)(algorithm.seed_keys(seeds))

    def one(k):
        return algorithm.phase2(k.pretrain, algorithm.phase1(k.collect, cfg), cfg)[0]

    wm = jax.block_until_ready(jax.jit(jax.vmap(one))(ks))
    store[key] = jax.tree.map(np.asarray, wm)
    cache.write_bytes(pickle.dumps(store))
    return wm, time.perf_counter() - t0


def setting_config(name, env=ENV, extra=None):
    """The setting's Config on ``env``: its ``preset`` key (default ``full``) and ``variant``
    (default ``shwm-nm``) with the other keys, then ``extra`` (``--set``), as overrides."""
    over = dict(SETTINGS[name])
    cfg = get_preset(over.pop("preset", "full"), env_id=env).for_variant(over.pop("variant", "shwm-nm"))
    return cfg.replace(**over, **(extra or {})).validate()


def run_setting(name, seeds, wm, env=ENV, extra=None):
    cfg = setting_config(name, env, extra)
    ks = jax.vmap(algorithm.phase_keys)(algorithm.seed_keys(seeds))
    t0 = time.perf_counter()
    state = jax.jit(jax.vmap(lambda k, w: algorithm.phase3_init(k, w, cfg)))(ks.ppo, wm)
    chunk = jax.jit(jax.vmap(lambda s: ppo.run_updates(s, cfg, cfg.updates_per_chunk)))
    done, hist = 0, []
    while done < cfg.num_updates:
        state, m = chunk(state)
        done += cfg.updates_per_chunk
        sr = float(np.mean(np.asarray(m["success_rate"])[:, -3:]))
        ent = float(np.mean(np.asarray(m["entropy"])[:, -1]))
        hist.append({"updates": done, "train_success": sr, "entropy": ent})
        print(
            f"  {name} update {done}/{cfg.num_updates}: train success {sr:.3f}, entropy {ent:.3f}", flush=True
        )
    t_ppo = time.perf_counter() - t0
    greedy = jax.jit(jax.vmap(lambda k, s: algorithm.phase4(k, s, cfg)))(ks.eval, state)
    sampled = jax.jit(jax.vmap(lambda k, s: algorithm.phase4_sampled(k, s, cfg)))(ks.eval, state)
    greedy, sampled = jax.device_get((greedy, sampled))
    wall = time.perf_counter() - t0
    steps = cfg.num_updates * cfg.num_envs * cfg.rollout_steps
    return {
        "setting": name,
        "env": env,
        "overrides": SETTINGS[name],
        "set": extra or {},
        "env_params": {k: v for k, v in vars(cfg.env_params).items() if isinstance(v, bool | int | str)},
        "seeds": list(seeds),
        "greedy_success": np.asarray(greedy["success_rate"]).tolist(),
        "sampled_success": np.asarray(sampled["success_rate"]).tolist(),
        "greedy_length": np.asarray(greedy["trajectory_length"]).tolist(),
        "sampled_length": np.asarray(sampled["trajectory_length"]).tolist(),
        "optimal_length": np.asarray(greedy["optimal_length"]).tolist(),
        "env_steps_per_seed": steps,
        "phase3_s": t_ppo,
        "phase3_steps_per_s": steps * len(seeds) / t_ppo,
        "wall_s": wall,
        "history": hist,
        "commit": _commit(),
    }


def _commit() -> str:
    import subprocess

    r = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True)
    return r.stdout.strip()


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--settings", nargs="*", default=["full"])
    ap.add_argument("--seeds", type=int, nargs="*", default=[0, 1])
    ap.add_argument("--cache", default="/tmp/shwm-rooms-wm.pkl")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "rooms_tuning.jsonl"))
    ap.add_argument("--env", default=ENV, help=f"env preset (default {ENV})")
    ap.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="Config overrides for every setting and the shared pre-training",
    )
    ap.add_argument(
        "--env-set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="replace fields of the env preset's params for this process (e.g. see_through_walls=False)",
    )
    ap.add_argument("--list", action="store_true")
    a = ap.parse_args()
    if a.list:
        for k, v in SETTINGS.items():
            print(k, v)
        return
    import envs

    if a.env not in envs.PRESETS:
        ap.error(f"--env {a.env!r} is not an environment; allowed: {', '.join(envs.PRESETS)}")
    unknown = [s for s in a.settings if s not in SETTINGS]
    if unknown:
        ap.error(f"unknown setting(s) {unknown}; allowed: {', '.join(SETTINGS)}")
    from shwm_jax.run.sweep import parse_set

    try:
        env_extra = {k: ast.literal_eval(v) for k, v in (e.split("=", 1) for e in a.env_set)}
        if env_extra:  # every config reads the preset's params (Config.env_params)
            envs.PRESETS[a.env] = envs.make(a.env, **env_extra)[1]
        extra = parse_set(a.set)
        # the shared pre-training's config: the baselines' own fields (baseline_*) do not apply to it
        base_extra = {k: v for k, v in extra.items() if not k.startswith("baseline_")}
        base = get_preset("full", env_id=a.env).replace(**base_extra).validate()
        for name in a.settings:  # every setting's config, before any runs (e.g. a baseline_* field for SHWM)
            try:
                setting_config(name, a.env, extra)
            except ValueError as e:
                raise ValueError(f"{e} (setting {name!r})") from None
    except (ValueError, TypeError) as e:
        ap.error(str(e))
    wm = None
    for name in a.settings:
        cfg = setting_config(name, a.env, extra)
        if not cfg.uses_world_model:  # a baseline: no world model (an empty tree per seed)
            res = run_setting(name, a.seeds, {}, a.env, extra)
        else:
            if algorithm.pretrain_signature(cfg) != algorithm.pretrain_signature(base):
                ap.error(f"setting {name!r} changes pre-training; only phase-3 fields may differ")
            if wm is None:
                wm, t_pre = pretrained(a.seeds, base, Path(a.cache))
                print(f"pre-training: {t_pre:.0f} s (0 = cached)", flush=True)
            res = run_setting(name, a.seeds, wm, a.env, extra)
        print(
            f"{name}: greedy {np.mean(res['greedy_success']):.3f} {res['greedy_success']}, "
            f"sampled {np.mean(res['sampled_success']):.3f}, length {np.mean(res['greedy_length']):.1f} "
            f"(oracle {np.mean(res['optimal_length']):.1f}), {res['env_steps_per_seed']:,} steps/seed, "
            f"{res['wall_s']:.0f} s ({res['phase3_steps_per_s']:,.0f} steps/s)",
            flush=True,
        )
        with open(a.out, "a") as f:
            f.write(json.dumps(res) + "\n")


if __name__ == "__main__":
    main()
