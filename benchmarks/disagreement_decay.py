"""Does the ensemble's disagreement U_dyn fall where the world model keeps training?  The curve of
mean U_dyn on transitions it is trained on (Eq. 28's ``world_model.joint_update``, what phase 3's
``joint_training`` runs on the rollouts) and on transitions it never sees, against training steps.

    python benchmarks/disagreement_decay.py                          # GridNav-Paper-8x8, seeds 0 1 2
    python benchmarks/disagreement_decay.py --env MiniGrid-UnlockPickUp --parts ensemble

Transitions: one random action from each of ``--transitions`` fresh episodes of ``--env``; "visited"
are those whose agent starts in the upper half of the grid's rows, "never visited" those in the
lower half (the middle row left out), so the two sets differ in where the agent is.  A fresh world
model (the ``smoke`` preset's sizes) takes ``--steps`` Adam steps of the joint loss on the visited
set, training everything (``--parts all``: ``Config.joint_parts="all"``) or the ensemble alone on
the fresh encoder's latents (``ensemble``); every ``--every`` steps the mean U_dyn of both sets is
recorded.  Writes JSON (``--out``) and a figure (``--figure``): per setting of ``--parts`` both
curves (mean and range over the seeds) and their ratio.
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

import envs  # noqa: E402
from shwm_jax.core import uncertainty, world_model  # noqa: E402
from shwm_jax.core.config import get_preset  # noqa: E402


def split_transitions(env_id: str, n: int, key) -> tuple[dict, dict]:
    """(visited, never visited): one-step random transitions from ``n`` resets, split by the row of
    the agent's cell (upper half / lower half)."""
    env, params = envs.make(env_id)
    k_reset, k_act, k_step = jax.random.split(key, 3)
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, n), params)
    action = jax.random.randint(k_act, (n,), 0, params.num_actions)
    step = jax.vmap(env.step_env, in_axes=(0, 0, 0, None))
    _, _, reward, _, _, info = step(jax.random.split(k_step, n), state, action, params)
    rows = np.asarray(state.agent_pos[:, 0])
    mid = (getattr(params, "height", params.size) - 1) / 2  # GridNav's grid is size x size
    data = {"obs": obs, "next_obs": info["final_obs"], "action": action, "reward": reward}
    upper, lower = rows < mid - 0.5, rows > mid + 0.5
    return ({k: v[upper] for k, v in data.items()}, {k: v[lower] for k, v in data.items()})


def curves(config, visited: dict, never: dict, steps: int, every: int, key) -> np.ndarray:
    """[steps // every + 1, 2]: mean U_dyn of (visited, never visited) before training and after
    every ``every`` joint steps on the visited set."""
    params = world_model.init_world_model(jax.random.fold_in(key, 0), config, visited["obs"].shape[1:])
    opt = world_model.joint_init(params, config)
    train = {**visited, "mask": jnp.ones(visited["action"].shape[0])}

    def mean_u_dyn(p, batch):
        z = world_model.encode(p, batch["obs"], config).z
        return jnp.mean(uncertainty.u_dyn(world_model.predict_next(p, z, batch["action"], config)))

    def chunk(carry, k):
        def one(c, kk):
            p, o, _ = world_model.joint_update(*c, train, kk, config)
            return (p, o), None

        carry = jax.lax.scan(one, carry, jax.random.split(k, every))[0]
        return carry, jnp.stack([mean_u_dyn(carry[0], visited), mean_u_dyn(carry[0], never)])

    start = jnp.stack([mean_u_dyn(params, visited), mean_u_dyn(params, never)])
    run = jax.jit(lambda c, ks: jax.lax.scan(chunk, c, ks)[1])
    rest = run((params, opt), jax.random.split(jax.random.fold_in(key, 1), steps // every))
    return np.concatenate([np.asarray(start)[None], np.asarray(rest)])


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="GridNav-Paper-8x8")
    ap.add_argument("--seeds", type=int, nargs="*", default=[0, 1, 2])
    ap.add_argument("--transitions", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--every", type=int, default=20)
    ap.add_argument("--parts", nargs="*", default=["all", "ensemble"], choices=["all", "ensemble"])
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "disagreement_decay.json"))
    ap.add_argument("--figure", default=str(ROOT / "benchmarks" / "results" / "disagreement_decay.png"))
    args = ap.parse_args()
    if args.steps < args.every or args.every < 1:
        ap.error(f"--steps {args.steps} / --every {args.every}: allowed: 1 <= every <= steps")
    t0 = time.perf_counter()
    command = " ".join(["python", "benchmarks/disagreement_decay.py", *sys.argv[1:]])
    record = {"env": args.env, "seeds": args.seeds, "transitions": args.transitions, "steps": args.steps,
              "every": args.every, "command": command, "parts": {}}  # fmt: skip
    x = np.arange(args.steps // args.every + 1) * args.every
    record["train_steps"] = x.tolist()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(args.parts), 2, figsize=(9, 3.2 * len(args.parts)), squeeze=False)
    for parts, (ax, ax_r) in zip(args.parts, axes, strict=True):
        config = (
            get_preset("smoke", env_id=args.env).replace(joint_training=True, joint_parts=parts).validate()
        )
        per_seed = []
        for seed in args.seeds:
            visited, never = split_transitions(args.env, args.transitions, jax.random.PRNGKey(1000 + seed))
            c = curves(config, visited, never, args.steps, args.every, jax.random.PRNGKey(seed))
            per_seed.append(c)
            sizes = f"n = {visited['action'].shape[0]}, {never['action'].shape[0]}"
            print(f"{parts} seed {seed}: visited {c[0, 0]:.4g} -> {c[-1, 0]:.4g}, never visited "
                  f"{c[0, 1]:.4g} -> {c[-1, 1]:.4g} ({sizes})")  # fmt: skip
        arr = np.stack(per_seed)  # [seeds, points, 2]
        ratio = arr[..., 0] / arr[..., 1]
        record["parts"][parts] = {
            "u_dyn_visited": arr[..., 0].tolist(), "u_dyn_never_visited": arr[..., 1].tolist(),
            "ratio_start": ratio[:, 0].tolist(), "ratio_end": ratio[:, -1].tolist(),
        }  # fmt: skip
        for i, (label, colour) in enumerate([("trained on (visited)", "C0"), ("never trained on", "C3")]):
            ax.plot(x, arr[..., i].mean(0), color=colour, label=label)
            ax.fill_between(x, arr[..., i].min(0), arr[..., i].max(0), color=colour, alpha=0.2)
        ax.set(
            yscale="log", xlabel="joint steps", ylabel="mean U_dyn", title=f"{args.env}, joint_parts={parts}"
        )
        ax.legend()
        ax_r.plot(x, ratio.mean(0), color="k")
        ax_r.fill_between(x, ratio.min(0), ratio.max(0), color="k", alpha=0.15)
        ax_r.axhline(1.0, color="grey", lw=0.8, ls="--")
        ax_r.set(xlabel="joint steps", ylabel="U_dyn visited / never visited")
    record["wall_s"] = time.perf_counter() - t0
    Path(args.out).write_text(json.dumps(record, indent=1) + "\n")
    fig.tight_layout()
    fig.savefig(args.figure, dpi=120)
    print(f"wrote {args.out} and {args.figure}")


if __name__ == "__main__":
    main()
