"""The reference policies (``random`` and ``oracle``, ``config.REFERENCE_POLICIES``) beside every
trained row: ``reference_rows`` is their one evaluation (train, ``shwm_jax.run.experiments`` and
``shwm-evaluate``), ``attach_references`` puts them beside a train run's rows."""

from __future__ import annotations

from collections.abc import Sequence

import jax

from shwm_jax.core import evaluate
from shwm_jax.core.config import REFERENCE_POLICIES
from shwm_jax.run import results


def reference_rows(env_id: str, seeds: Sequence[int], episodes: int) -> dict:
    """The one evaluation of the reference policies: ``random`` and ``oracle`` on ``env_id``, ``episodes``
    episodes per seed with the key ``PRNGKey(seed)`` (``evaluate.evaluate_reference``), per seed and
    summarised across seeds: ``{name: {"per_seed": [{"seed", "eval"}], "summary"}}``.  Used by train
    (per process, for its rows' seeds), ``shwm_jax.run.experiments`` and ``shwm-evaluate``."""
    per_seed = {
        name: [
            {
                "seed": int(s),
                "eval": {
                    k: float(v)
                    for k, v in evaluate.evaluate_reference(
                        jax.random.PRNGKey(int(s)), env_id, name, episodes
                    ).items()
                },
            }
            for s in seeds
        ]
        for name in REFERENCE_POLICIES
    }
    return summarize_references(per_seed)


def summarize_references(per_seed: dict[str, list[dict]]) -> dict:
    """``{name: [{"seed", "eval"}]}`` -> ``{name: {"per_seed", "summary"}}`` (``results.TABLE_KEYS``)."""
    return {
        name: {"per_seed": rows, "summary": results.summarize_seeds(rows, results.TABLE_KEYS)}
        for name, rows in per_seed.items()
    }


def attach_references(rows: list[dict], configs: Sequence) -> None:
    """Set ``row["references"]`` (``{name: eval}``) of every train row (``rundir.row_results``: this
    process's rows; ``configs``: the plan's config per point), evaluated once per (env, eval episodes)
    for the seeds of those rows."""
    wanted: dict[tuple, list[int]] = {}
    for r in rows:
        cfg = configs[r["point"]]
        seeds = wanted.setdefault((cfg.env_id, cfg.eval_episodes), [])
        if r["seed"] not in seeds:
            seeds.append(r["seed"])
    refs = {(env, eps): reference_rows(env, seeds, eps) for (env, eps), seeds in wanted.items()}
    for r in rows:
        cfg = configs[r["point"]]
        block, k = (
            refs[(cfg.env_id, cfg.eval_episodes)],
            wanted[(cfg.env_id, cfg.eval_episodes)].index(r["seed"]),
        )
        r["references"] = {name: block[name]["per_seed"][k]["eval"] for name in REFERENCE_POLICIES}
