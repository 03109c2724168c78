"""Re-evaluate or replay the saved agent of a run: ``python -m shwm_jax.evaluate RUN_DIR ...``.

    python -m shwm_jax.evaluate runs/full-shwm-nm-GridNav-Paper-8x8                    # as in training
    python -m shwm_jax.evaluate RUN --episodes 5000 --sampled --seeds 0 1 --out eval.json
    python -m shwm_jax.evaluate RUN --env GridNav-PO-8x8                                # transfer
    python -m shwm_jax.evaluate RUN --replay replay.gif --episodes 2                    # watch

Evaluation: every selected seed's saved agent (``shwm_jax.load_run``) plays ``--episodes``
episodes (default: the run's ``eval_episodes``) on ``--env`` (default: the training env), greedy
(argmax of pi) or, with ``--sampled``, with actions drawn from pi; no epsilon in either.  The
episodes use the training run's evaluation keys (``algorithm.phase_keys(PRNGKey(seed)).eval``,
``fold_in(., 1)`` for ``--sampled``), so with the defaults the numbers are those of the run's
``metrics.json`` (``eval``, or ``eval_sampled`` with ``--sampled``).  Prints the table (mean ± std
[95% bootstrap CI] across seeds) with the ``random`` and ``oracle`` reference policies beside it,
evaluated on the same env, episodes and seeds, and writes JSON to ``--out`` (default
``RUN_DIR/evaluations/<env>-<greedy|sampled>-<episodes>.json``).  Another env is allowed when its
observations have the trained shape (GridNav-Paper-8x8 and GridNav-PO-8x8 are both 8x8x3).

Replay (``--replay OUT.gif``, or ``.mp4`` where ffmpeg exists): ``--episodes`` (default 1) episodes
of the first selected seed's agent, recorded step by step and drawn by ``shwm_jax.analysis.replay``.

Exit status: 0 done; 2 a bad argument or an agent that cannot be loaded (one line on stderr,
nothing written).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

PROG = "python -m shwm_jax.evaluate"


def fail(msg: str, code: int = 2):
    print(f"error: {msg}", file=sys.stderr)
    raise SystemExit(code)


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (exit 2), like train.py's."""

    def error(self, message):
        fail(f"{message} (see {PROG} --help)")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run directory of train.py (or a sweep point)")
    p.add_argument(
        "--episodes",
        type=int,
        default=None,
        help="episodes per seed (default: the run's eval_episodes); --replay: episodes shown (default 1)",
    )
    p.add_argument("--env", default=None, help="env preset to evaluate on (default: the training env)")
    p.add_argument("--sampled", action="store_true", help="actions drawn from pi instead of its argmax")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="seeds of the run (default: all)")
    p.add_argument("--out", default=None, help="JSON file (default: RUN_DIR/evaluations/ENV-MODE-N.json)")
    p.add_argument("--replay", default=None, metavar="OUT.gif", help="write a replay instead (.gif, .mp4)")
    return p


def check_env(env: str, trained_env: str) -> None:
    """Exit 2 unless ``env`` is a preset whose observations have the shape the agent was trained on."""
    import envs

    if env not in envs.PRESETS:
        fail(f"--env {env!r} is not an environment; allowed: {', '.join(envs.PRESETS)}")
    want = tuple(envs.PRESETS[trained_env].obs_shape)
    got = tuple(envs.PRESETS[env].obs_shape)
    if got != want:
        ok = [name for name, p in envs.PRESETS.items() if tuple(p.obs_shape) == want]
        fail(
            f"--env {env} has observations of shape {got}, the agent was trained on {trained_env} "
            f"with {want}; allowed: {', '.join(ok)}"
        )


def eval_keys(seeds: Sequence[int], sampled: bool):
    """The training run's evaluation keys of ``seeds`` (``runner.phase4`` / ``phase4_sampled``)."""
    import jax
    import jax.numpy as jnp

    from shwm_jax.core import algorithm

    keys = [algorithm.phase_keys(jax.random.PRNGKey(int(s))).eval for s in seeds]
    if sampled:
        keys = [jax.random.fold_in(k, algorithm.SAMPLED_EVAL_FOLD) for k in keys]
    return jnp.stack(keys)


def evaluate_seeds(run, config, seeds: Sequence[int], episodes: int, sampled: bool) -> list[dict]:
    """Per-seed metric dicts (``evaluate.evaluate_agent``), all seeds vmapped in one program."""
    import jax
    import numpy as np

    from shwm_jax.core import evaluate

    idx = np.asarray([run.index(s) for s in seeds])
    agent_p = jax.tree.map(lambda x: x[idx], run.agent_params)
    wm_p = jax.tree.map(lambda x: x[idx], run.wm_params)
    # one copy of the config's numeric leaves per seed (float32), as runner.SeedRunner passes them
    cfg_rows = jax.tree.map(lambda x: np.full((len(seeds),), x, np.float32), config)

    def one(key, a, w, c):
        return evaluate.evaluate_agent(key, a, w, c, episodes, sampled=sampled)

    out = jax.jit(jax.vmap(one))(eval_keys(seeds, sampled), agent_p, wm_p, cfg_rows)
    out = jax.device_get(out)
    return [{k: float(np.asarray(v)[i]) for k, v in out.items()} for i in range(len(seeds))]


def references(env: str, seeds: Sequence[int], episodes: int) -> dict:
    """random and oracle on the same env, seeds and episode count (as train.py reports them)."""
    import jax

    from shwm_jax.core import evaluate
    from shwm_jax.run import results

    out = {}
    for name in ("random", "oracle"):
        rows = [
            {"seed": s, "eval": evaluate.evaluate_reference(jax.random.PRNGKey(int(s)), env, name, episodes)}
            for s in seeds
        ]
        out[name] = {"per_seed": rows, "summary": results.summarize_seeds(rows, results.TABLE_KEYS)}
    return out


def run_replay(args, run, config, seed: int, episodes: int) -> str:
    import jax

    from shwm_jax.analysis import replay
    from shwm_jax.core import algorithm

    agent_p, wm_p = run.params(seed)
    key = algorithm.phase_keys(jax.random.PRNGKey(int(seed))).eval
    eps = replay.record_replay(key, agent_p, wm_p, config, episodes, sampled=args.sampled)
    try:
        path = replay.write_replay(eps, args.replay)
    except ValueError as e:
        fail(str(e))
    for i, ep in enumerate(eps):
        what = "reached the goal" if ep["success"] else "timed out"
        print(
            f"episode {i + 1}/{len(eps)}: {what} after {ep['length']} steps (shortest path "
            f"{ep['optimal_length']}), return {ep['return']:.2f}"
        )
    h, w = replay.frame_pixel_size()
    print(
        f"replay of seed {seed} on {config.env_id} ({'sampled' if args.sampled else 'greedy'}): {path} "
        f"({replay.frame_count(eps)} frames of {w}x{h} px at {replay.REPLAY_FPS} fps)"
    )
    return path


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.episodes is not None and args.episodes < 1:
        fail(f"--episodes {args.episodes} is invalid; allowed: an integer >= 1")
    if args.replay is not None and Path(args.replay).suffix.lower() not in (".gif", ".mp4"):
        fail(f"--replay {args.replay!r} is invalid; allowed: a path ending in .gif (.mp4 with ffmpeg)")
    if args.replay is not None and args.out is not None:
        fail("--out and --replay exclude each other; allowed: one of them")

    from shwm_jax.run import checkpoint, results, saved_agent

    checkpoint.quiet_orbax_logging()
    try:
        run = saved_agent.load_run(args.run_dir)
    except saved_agent.AgentLoadError as e:
        fail(str(e))
    trained_env = run.config.env_id
    env = args.env or trained_env
    check_env(env, trained_env)
    seeds = run.seeds if args.seeds is None else list(dict.fromkeys(args.seeds))
    bad = [s for s in seeds if s not in run.seeds]
    if bad:
        fail(f"--seeds {' '.join(map(str, bad))}: not a seed of {run.run_dir}; allowed: {run.seeds}")
    try:
        config = run.config.replace(env_id=env).validate()
    except ValueError as e:
        fail(str(e))

    if args.replay is not None:
        run_replay(args, run, config, seeds[0], args.episodes or 1)
        return 0

    episodes = args.episodes or config.eval_episodes
    mode = "sampled" if args.sampled else "greedy"
    out = Path(args.out) if args.out else run.run_dir / "evaluations" / f"{env}-{mode}-{episodes}.json"
    if out.exists() and out.is_dir():
        fail(f"--out {out} is a directory; allowed: a file path")
    t0 = time.perf_counter()
    per_seed = [
        {"seed": s, "eval": m}
        for s, m in zip(seeds, evaluate_seeds(run, config, seeds, episodes, args.sampled), strict=True)
    ]
    t_agent = time.perf_counter() - t0
    refs = references(env, seeds, episodes)
    keys = (*results.TABLE_KEYS, "u_enc", "u_dyn", "u_map", "u_total")
    summary = results.summarize_seeds(per_seed, keys)
    label = f"{run.config.variant} ({mode})"
    body = {
        "run_dir": str(run.run_dir),
        "trained_env": trained_env,
        "env": env,
        "variant": run.config.variant,
        "preset": run.config.preset,
        "policy": mode,
        "episodes": episodes,
        "seeds": seeds,
        "keys": "training evaluation keys: algorithm.phase_keys(PRNGKey(seed)).eval"
        + (", fold_in(., 1)" if args.sampled else ""),
        "per_seed": per_seed,
        "summary": summary,
        "references": refs,
        "timing": {"agent_s": t_agent, "total_s": time.perf_counter() - t0},
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    results.write_json(out, body)
    transfer = f", trained on {trained_env}" if env != trained_env else ""
    how = "actions drawn from π" if args.sampled else "argmax of π"
    print(
        f"\n{env}{transfer}: the saved {run.config.variant} agent of {run.run_dir} "
        f"(preset {run.config.preset}), {len(seeds)} seed(s) {seeds}, {episodes} episodes per seed "
        f"and row; mean ± std [95% bootstrap CI] across seeds\n({mode}) = {how}, no ε; "
        "random and oracle are the reference policies\n"
    )
    print(results.results_table({label: summary, **{k: v["summary"] for k, v in refs.items()}}))
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
