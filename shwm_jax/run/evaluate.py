"""``shwm-evaluate``: re-evaluate (``evaluate_run``) or replay (``run_replay``) the saved agents of a
run directory (``shwm_jax.run.saved_agent``), on the training run's evaluation keys, beside the
reference policies (``references.reference_rows``).  ``cli.evaluate_main`` checks the arguments
first; exit 2 (``errors.fail``) for an agent that cannot be loaded or a bad ``--env``/``--seeds``."""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import envs
from shwm_jax.analysis import replay
from shwm_jax.core import algorithm
from shwm_jax.core import evaluate as core_evaluate
from shwm_jax.run import checkpoint, results, saved_agent
from shwm_jax.run.errors import fail
from shwm_jax.run.references import reference_rows


def check_env(env: str, trained) -> None:
    """Exit 2 unless ``env`` is a preset whose observations (as the ``trained`` config sees them) have
    the shape the agent was trained on."""
    if env not in envs.PRESETS:
        fail(f"--env {env!r} is not an environment; allowed: {', '.join(envs.PRESETS)}")

    def shape(name):
        return tuple(trained.replace(env_id=name).env_params.obs_shape)

    want, got = shape(trained.env_id), shape(env)
    if got != want:
        ok = [name for name in envs.PRESETS if shape(name) == want]
        fail(
            f"--env {env} has observations of shape {got}, the agent was trained on {trained.env_id} "
            f"with {want}; allowed: {', '.join(ok)}"
        )


def eval_keys(seeds: Sequence[int], sampled: bool):
    """The training run's evaluation keys of ``seeds`` (``algorithm.phase4`` / ``phase4_sampled``)."""
    keys = [algorithm.phase_keys(jax.random.PRNGKey(int(s))).eval for s in seeds]
    if sampled:
        keys = [jax.random.fold_in(k, algorithm.SAMPLED_EVAL_FOLD) for k in keys]
    return jnp.stack(keys)


def evaluate_seeds(run, config, seeds: Sequence[int], episodes: int, sampled: bool) -> list[dict]:
    """Per-seed metric dicts (``evaluate.evaluate_agent``) of a saved run, all seeds vmapped in one
    program, on the training run's evaluation keys (``eval_keys``)."""
    idx = np.asarray([run.index(s) for s in seeds])
    agent_p = jax.tree.map(lambda x: x[idx], run.agent_params)
    wm_p = jax.tree.map(lambda x: x[idx], run.wm_params)
    # one copy of the config's numeric leaves per seed (float32), as runner.SeedRunner passes them
    cfg_rows = jax.tree.map(lambda x: np.full((len(seeds),), x, np.float32), config)

    def one(key, a, w, c):
        return core_evaluate.evaluate_agent(key, a, w, c, episodes, sampled=sampled)

    out = jax.jit(jax.vmap(one))(eval_keys(seeds, sampled), agent_p, wm_p, cfg_rows)
    out = jax.device_get(out)
    return [{k: float(np.asarray(v)[i]) for k, v in out.items()} for i in range(len(seeds))]


def run_replay(run, config, seed: int, episodes: int, sampled: bool, path: str) -> str:
    """Record ``episodes`` episodes of ``seed``'s saved agent and write them to ``path`` (.gif / .mp4)."""
    agent_p, wm_p = run.params(seed)
    key = algorithm.phase_keys(jax.random.PRNGKey(int(seed))).eval
    eps = replay.record_replay(key, agent_p, wm_p, config, episodes, sampled=sampled)
    try:
        path = replay.write_replay(eps, path)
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
        f"replay of seed {seed} on {config.env_id} ({'sampled' if sampled else 'greedy'}): {path} "
        f"({replay.frame_count(eps)} frames of {w}x{h} px at {replay.REPLAY_FPS} fps)"
    )
    return path


def evaluate_run(
    run_dir: str,
    *,
    env: str | None = None,
    episodes: int | None = None,
    sampled: bool = False,
    seeds: Sequence[int] | None = None,
    out: str | None = None,
    replay_path: str | None = None,
) -> int:
    """Re-evaluate (or, with ``replay_path``, replay) the saved agents of ``run_dir``: the work of
    ``shwm-evaluate`` (``cli.evaluate_main`` checks the arguments first).  Prints the table beside the
    reference policies and writes the JSON file ``out`` (default
    ``RUN_DIR/evaluations/<env>-<greedy|sampled>-<episodes>.json``); returns the exit status 0."""
    run, config, seeds = load_for_evaluation(run_dir, env, seeds)
    if replay_path is not None:
        if not config.uses_world_model:
            fail(
                f"--replay draws the neural map and U_total; the baseline {config.variant!r} of "
                f"{run.run_dir} has neither (allowed: a run of a world-model variant); "
                "evaluate it without --replay"
            )
        run_replay(run, config, seeds[0], episodes or 1, sampled, replay_path)
        return 0

    episodes = episodes or config.eval_episodes
    mode = "sampled" if sampled else "greedy"
    path = Path(out) if out else run.run_dir / "evaluations" / f"{config.env_id}-{mode}-{episodes}.json"
    if path.exists() and path.is_dir():
        fail(f"--out {path} is a directory; allowed: a file path")
    body = evaluation(run, config, seeds, episodes, sampled)
    path.parent.mkdir(parents=True, exist_ok=True)
    results.write_json(path, body)
    print_evaluation(body)
    print(f"\nwrote {path}")
    return 0


def load_for_evaluation(run_dir: str, env: str | None, seeds: Sequence[int] | None):
    """(saved run, its config on ``env`` (default the training env), the seeds (default all)); exit 2
    for an agent that cannot be loaded, an ``env`` of another observation shape or a seed not run."""
    checkpoint.quiet_orbax_logging()
    try:
        run = saved_agent.load_run(run_dir)
    except saved_agent.AgentLoadError as e:
        fail(str(e))
    trained_env = run.config.env_id
    env = env or trained_env
    check_env(env, run.config)
    seeds = run.seeds if seeds is None else list(dict.fromkeys(seeds))
    bad = [s for s in seeds if s not in run.seeds]
    if bad:
        fail(f"--seeds {' '.join(map(str, bad))}: not a seed of {run.run_dir}; allowed: {run.seeds}")
    try:
        config = run.config.replace(env_id=env).validate()
    except ValueError as e:
        fail(str(e))
    return run, config, seeds


def evaluation(run, config, seeds: list[int], episodes: int, sampled: bool) -> dict:
    """The JSON body of one evaluation: per seed, summarised, beside the reference policies."""
    t0 = time.perf_counter()
    per_seed = [
        {"seed": s, "eval": m}
        for s, m in zip(seeds, evaluate_seeds(run, config, seeds, episodes, sampled), strict=True)
    ]
    t_agent = time.perf_counter() - t0
    refs = reference_rows(config.env_id, seeds, episodes)
    keys = (*results.TABLE_KEYS, "u_enc", "u_dyn", "u_map", "u_total")
    return {
        "run_dir": str(run.run_dir),
        "trained_env": run.config.env_id,
        "env": config.env_id,
        "variant": run.config.variant,
        "preset": run.config.preset,
        "policy": "sampled" if sampled else "greedy",
        "episodes": episodes,
        "seeds": seeds,
        "keys": "training evaluation keys: algorithm.phase_keys(PRNGKey(seed)).eval"
        + (", fold_in(., 1)" if sampled else ""),
        "per_seed": per_seed,
        "summary": results.summarize_seeds(per_seed, keys),
        "references": refs,
        "timing": {"agent_s": t_agent, "total_s": time.perf_counter() - t0},
    }


def print_evaluation(body: dict) -> None:
    """The table of an ``evaluation``, the agent beside the reference policies."""
    env, trained_env, mode = body["env"], body["trained_env"], body["policy"]
    transfer = f", trained on {trained_env}" if env != trained_env else ""
    how = "actions drawn from π" if mode == "sampled" else "argmax of π"
    seeds, refs = body["seeds"], body["references"]
    print(
        f"\n{env}{transfer}: the saved {body['variant']} agent of {body['run_dir']} "
        f"(preset {body['preset']}), {len(seeds)} seed(s) {seeds}, {body['episodes']} episodes per seed "
        f"and row; mean ± std [95% bootstrap CI] across seeds\n({mode}) = {how}, no ε; "
        "random and oracle are the reference policies\n"
    )
    label = f"{body['variant']} ({mode})"
    print(results.results_table({label: body["summary"], **{k: v["summary"] for k, v in refs.items()}}))
