"""Does the world model's latent carry MiniGrid-Memory's cue?  A linear probe of z for the cue's
identity (ball or key) on the steps where the cue's cell is in the agent's view.

    python benchmarks/memory_cue_probe.py                      # grid frame and egocentric view, seeds 0 1
    python benchmarks/memory_cue_probe.py --observations egocentric --seeds 0 1 2

For each observation and seed: phases 1-2 of Algorithm 1 with the Memory table's settings (``rooms``
preset, 150 random pre-training episodes), then ``--episodes`` fresh random-policy episodes; on the
steps where the cue cell (2, 1) is in view, a ridge-regression probe (labels +-1, threshold 0) is fit
on the z = [d; mu] of 70% of the episodes and scored on the other 30%, beside the same probe on the
flattened observation itself (what the observation holds) and the majority guess.  Prints a table
and writes JSON (``--out``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from envs import minigrid  # noqa: E402
from shwm_jax.core import algorithm, world_model  # noqa: E402
from shwm_jax.core.config import get_preset  # noqa: E402

ENV = "MiniGrid-Memory-S8"
CUE = (2, 1)  # xminigrid's Memory: the object to remember


def config(observation: str):
    return (
        get_preset("rooms", env_id=ENV, observation=observation, collect_episodes=150, num_updates=100)
        .for_variant("shwm-obs-no-bonus")
        .validate()
    )


def probe_data(key, cfg, episodes: int):
    """obs [E, T, ...], cue identity [E] (1 = key), cue in view [E, T], alive [E, T] of random episodes."""
    env, params = cfg.make_env()

    def episode(k):
        k_reset, k_steps = jax.random.split(k)
        obs0, s0 = env.reset(k_reset, params)

        def step(carry, k):
            obs, s, alive = carry
            seen = minigrid.view_mask(s.agent_pos, s.direction, params.height, params.width, params.view_size)
            a = jax.random.randint(k, (), 0, params.num_actions)
            obs2, s2, _, term, trunc, _ = env.step_env(k, s, a, params)
            out = (obs, seen[CUE] & alive, alive)
            return (obs2, s2, alive & ~(term | trunc)), out

        _, (obs, seen, alive) = jax.lax.scan(
            step, (obs0, s0, jnp.bool_(True)), jax.random.split(k_steps, params.max_steps)
        )
        return obs, s0.xm.grid[CUE[0], CUE[1], 0] == minigrid.KEY, seen, alive

    return jax.jit(jax.vmap(episode))(jax.random.split(key, episodes))


def ridge_accuracy(x_train, y_train, x_test, y_test, lam: float = 1e-2) -> float:
    mu, sd = x_train.mean(0), x_train.std(0) + 1e-6
    a = np.c_[(x_train - mu) / sd, np.ones(len(x_train))]
    w = np.linalg.solve(a.T @ a + lam * len(a) * np.eye(a.shape[1]), a.T @ y_train)
    pred = np.c_[(x_test - mu) / sd, np.ones(len(x_test))] @ w
    return float(np.mean((pred > 0) == (y_test > 0)))


def one(seed: int, observation: str, episodes: int) -> dict:
    cfg = config(observation)
    ks = algorithm.phase_keys(jax.random.PRNGKey(seed))
    t0 = time.perf_counter()
    pretrain = jax.jit(lambda k1, k2: algorithm.phase2(k2, algorithm.phase1(k1, cfg), cfg)[0])
    wm = pretrain(ks.collect, ks.pretrain)
    t_pre = time.perf_counter() - t0
    obs, cue, seen, _ = jax.device_get(probe_data(jax.random.fold_in(ks.eval, 7), cfg, episodes))
    e_idx, t_idx = np.nonzero(seen)
    x_obs = obs[e_idx, t_idx].reshape(len(e_idx), -1)
    lat = world_model.encode(wm, jnp.asarray(obs[e_idx, t_idx]), cfg)
    x_z = np.asarray(jnp.concatenate([lat.d, lat.mu], axis=-1))
    y = np.where(cue[e_idx], 1.0, -1.0)
    train = e_idx < int(0.7 * episodes)
    out = {"seed": seed, "observation": observation, "obs_shape": list(cfg.env_params.obs_shape),
           "cue_steps": int(len(y)), "episodes": episodes, "pretrain_s": t_pre,
           "majority": float(max(np.mean(y[~train] > 0), np.mean(y[~train] < 0)))}  # fmt: skip
    for name, x in (("z", x_z), ("d", x_z[:, : cfg.det_dim]), ("mu", x_z[:, cfg.det_dim :]), ("obs", x_obs)):
        out[f"probe_{name}"] = ridge_accuracy(x[train], y[train], x[~train], y[~train])
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--observations", nargs="*", default=["grid", "egocentric"])
    ap.add_argument("--seeds", type=int, nargs="*", default=[0, 1])
    ap.add_argument("--episodes", type=int, default=400)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "memory_cue_probe.json"))
    a = ap.parse_args()
    rows = []
    for observation in a.observations:
        for seed in a.seeds:
            r = one(seed, observation, a.episodes)
            rows.append(r)
            print(
                f"{observation:>10} seed {seed}: cue in view on {r['cue_steps']} steps; probe accuracy "
                f"z {r['probe_z']:.3f} (d {r['probe_d']:.3f}, mu {r['probe_mu']:.3f}), "
                f"obs {r['probe_obs']:.3f}, majority {r['majority']:.3f}",
                flush=True,
            )
    commit = (
        __import__("subprocess")
        .run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True)
        .stdout.strip()
    )
    command = "python benchmarks/memory_cue_probe.py " + " ".join(sys.argv[1:])
    body = {"command": command, "git_commit": commit, "env": ENV, "rows": rows}
    Path(a.out).write_text(json.dumps(body, indent=1) + "\n")
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
