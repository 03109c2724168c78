"""The per-row phase functions that ``SeedRunner`` maps over its rows: one row = one (config, seed),
each ``sharding.SeedMesh.map``-ped into one ``jit(shard_map(vmap(fn)))`` program
(``shwm_jax.run.programs``).  They call ``shwm_jax.core.algorithm``'s phases and nothing else: a
row computes what ``algorithm.train_fn`` computes for its config and seed."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from shwm_jax.core import ppo, pretrain
from shwm_jax.core.algorithm import phase1, phase2_metrics, phase3_init, phase4, phase4_sampled
from shwm_jax.run.sharding import all_finite


def collect_row(key, cfg):
    """Phase 1: the dataset of random-policy episodes."""
    return phase1(key, cfg)


def pretrain_init_row(key, dataset, cfg):
    """(wm_params, opt_state) before the first pre-training epoch."""
    return pretrain.pretrain_init(key, dataset, cfg)


def pretrain_epochs_row(n: int):
    """Phase 2 as chunks: ``n`` epochs from epoch ``start`` (``pretrain.pretrain_epochs``)."""

    def _pretrain_epochs_fn(key, dataset, params, opt_state, start, cfg):
        params, opt_state, hist = pretrain.pretrain_epochs(key, dataset, params, opt_state, start, n, cfg)
        return params, opt_state, hist, all_finite(params)

    return _pretrain_epochs_fn


def pretrain_metrics_row(params, dataset, cfg):
    """The test-split metrics and calibration inputs of the pre-trained world model."""
    return phase2_metrics(params, dataset, cfg)


def init_row(key, wm_params, cfg):
    """Phase 3's initial PPO state."""
    return phase3_init(key, wm_params, cfg)


def chunk_row(n: int):
    """``n`` PPO updates; ``nan_at``: the NaN test hook (``hooks.TestHooks``), compiled in always."""

    def _chunk_fn(state, cfg, nan_at):
        def body(s, _):
            # The NaN test hook (TestHooks): eta is exactly cfg.eta unless updates_done == nan_at.
            c = cfg.replace(eta=jnp.where(s.updates_done == nan_at, jnp.nan, cfg.eta))
            return ppo.update(s, c)

        state, metrics = jax.lax.scan(body, state, None, length=n)
        return state, metrics, all_finite(state.agent_params)

    return _chunk_fn


def eval_row(key, state, cfg):
    """(greedy, sampled) evaluation: one program, both timed in ``eval_s``."""
    return phase4(key, state, cfg), phase4_sampled(key, state, cfg)
