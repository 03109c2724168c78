"""Does a trained agent's neural map keep MiniGrid-Memory's cue until the corridor's end, and does
its read return it there?

    python benchmarks/memory_map_probe.py RUN_DIR [RUN_DIR ...]     # train.py run directories

For each seed of each run: ``--episodes`` greedy episodes of the saved agent (``load_policy``, the
map written at the env state's cell); at the first step on the corridor's last column (where the
agent must choose between the two objects) it records, beside the cue's identity (ball or key):
the map's features at the cells written while the cue's cell was in view (their mean), the read's
context c and its attention mass on those cells.  A ridge probe (``memory_cue_probe.ridge_accuracy``,
70/30 split by episode) of the cue from each says where the cue is lost: in what the map stores
(the features) or in the read (c).  Prints one line per seed and writes JSON (``--out``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from memory_cue_probe import CUE, ridge_accuracy  # noqa: E402

from envs import minigrid  # noqa: E402
from shwm_jax import load_policy  # noqa: E402
from shwm_jax.core import agent, neural_map, world_model  # noqa: E402


def probe_seed(run_dir: str, seed: int, episodes: int, max_steps: int) -> dict:
    policy = load_policy(run_dir, seed=seed)
    cfg = policy.config
    env, params = cfg.make_env()
    m = agent.map_size_for(cfg)
    nets = agent.make_nets(cfg)
    gamma = cfg.map_gamma if cfg.propagate_uncertainty else 0.0
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(
        jax.random.split(jax.random.key(1000 + seed), episodes), params
    )
    corridor_end = params.width - 2  # the column beside the two objects (xminigrid's Memory)
    pstate = policy.reset(num_envs=episodes)

    @jax.jit
    def read_now(pstate, obs):
        lat = world_model.encode(policy.wm_params, obs, cfg)

        def one(mp, z, o):
            x = agent.map_input(policy.agent_params, nets, z, o, cfg)
            q = nets.query.apply({"params": policy.agent_params["query"]}, x)
            return neural_map.read(mp, q, gamma, cfg.map_read)

        return jax.vmap(one)(pstate.map, lat.z, obs)

    step = jax.jit(jax.vmap(lambda k, s, a: env.step_env(k, s, a, params)))
    cue = np.asarray(state.xm.grid[:, CUE[0], CUE[1], 0] == minigrid.KEY)
    cue_cells = np.zeros((episodes, m, m), bool)
    done = np.zeros(episodes, bool)
    found = np.zeros(episodes, bool)
    feat = np.zeros((episodes, cfg.feature_dim), np.float32)
    ctx = np.zeros((episodes, cfg.feature_dim), np.float32)
    mass = np.zeros(episodes, np.float32)
    saw = np.zeros(episodes, bool)
    key = jax.random.key(seed)
    for _ in range(max_steps):
        pos, start = np.asarray(state.agent_pos), np.asarray(state.start_pos)
        at_end = (pos[:, 1] == corridor_end) & ~done & ~found
        if at_end.any():
            c, _, attn = jax.device_get(read_now(pstate, obs))
            fm = np.asarray(pstate.map.features)
            for e in np.nonzero(at_end)[0]:
                found[e] = True
                if cue_cells[e].any():
                    saw[e] = True
                    feat[e] = fm[e][cue_cells[e]].mean(0)
                    mass[e] = attn[e][cue_cells[e]].sum()
                ctx[e] = c[e]
        seen = np.asarray(
            jax.vmap(lambda p, d: minigrid.view_mask(p, d, params.height, params.width, params.view_size))(
                state.agent_pos, state.direction
            )[:, CUE[0], CUE[1]]
        )
        cell = np.clip(pos - start + m // 2, 0, m - 1)
        for e in np.nonzero(seen & ~done)[0]:
            cue_cells[e, cell[e, 0], cell[e, 1]] = True  # this step writes at the cell with the cue in view
        key, k_act, k_env = jax.random.split(key, 3)
        action, pstate = policy.act(k_act, obs, pstate, cell=state.agent_pos)
        obs, state, _, term, trunc, _ = step(jax.random.split(k_env, episodes), state, action)
        done |= np.asarray(term | trunc)
        if (done | found).all():
            break
    keep = found & saw
    idx = np.nonzero(keep)[0]
    train, test = idx[: int(0.7 * len(idx))], idx[int(0.7 * len(idx)) :]
    y = np.where(cue, 1.0, -1.0)

    def acc(x):
        return ridge_accuracy(x[train], y[train], x[test], y[test]) if len(test) and len(train) > 2 else None

    return {
        "run": str(run_dir), "seed": seed, "observation": cfg.observation_kind, "variant": cfg.variant,
        "map_input": cfg.map_input, "episodes": episodes, "reached_end": int(found.sum()),
        "saw_cue_before_end": int(keep.sum()),
        "majority": float(max(np.mean(y[test] > 0), np.mean(y[test] < 0))) if len(test) else None,
        "probe_map_features": acc(feat), "probe_context": acc(ctx),
        "attn_mass_on_cue_cells": float(mass[keep].mean()) if keep.any() else None,
    }  # fmt: skip


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--episodes", type=int, default=512)
    ap.add_argument("--max-steps", type=int, default=80)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "memory_map_probe.json"))
    a = ap.parse_args()
    rows = []
    for run in a.runs:
        seeds = json.loads((Path(run) / "config.json").read_text())["seeds"]
        for seed in seeds:
            r = probe_seed(run, seed, a.episodes, a.max_steps)
            rows.append(r)
            print(json.dumps(r), flush=True)
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout
    command = "python benchmarks/memory_map_probe.py " + " ".join(sys.argv[1:])
    body = {"command": command, "git_commit": commit.strip(), "rows": rows}
    Path(a.out).write_text(json.dumps(body, indent=1) + "\n")
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
