"""Algorithm 1 as one pure function of a PRNG key (paper §3.2.5), PureJaxRL style.

    train = make_train(config)
    out = jax.jit(jax.vmap(train))(jax.random.split(key, num_seeds))

Phases: 1 collect random-policy episodes (``data.collect``), 2 pre-train the world model
(``pretrain.pretrain``, Eq. 28-35), 3 PPO with the uncertainty bonus (``ppo``, Eq. 25-27),
4 evaluation: greedy (``TrainOutput.eval``) and sampled from pi (``TrainOutput.eval_sampled``,
with ``fold_in(eval key, 1)``, so the greedy numbers do not depend on it).  The seed's key is
split once into one key per phase (``phase_keys``), so the chunked driver
(``shwm_jax.run.runner.SeedRunner``) computes the same numbers as ``train``.
The baselines (``ppo-mlp``, ``ppo-gru``; ``baselines``) skip phases 1-2: their world-model
outputs are empty dicts.  ``train_fn(key, config)`` takes the config as an argument: configs that
differ only in numeric leaves share one compilation and can be vmapped together (sweeps).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from shwm_jax.core import calibration, data, evaluate, ppo, pretrain
from shwm_jax.core.config import Config


class TrainOutput(NamedTuple):
    wm_params: Any
    agent_params: Any
    wm_history: dict  # per pre-training epoch
    ppo_history: dict  # per PPO update
    wm_metrics: dict  # test split (Eq. 33-35) + calibration inputs
    eval: dict  # greedy evaluation (docs/design.md §5): argmax of pi, no epsilon
    eval_sampled: dict  # the same metrics with actions drawn from pi (no epsilon)


class PhaseKeys(NamedTuple):
    collect: jax.Array
    pretrain: jax.Array
    ppo: jax.Array
    eval: jax.Array


def phase_keys(key: jax.Array) -> PhaseKeys:
    return PhaseKeys(*jax.random.split(key, 4))


def phase1(key, config: Config):
    return data.collect(key, config)


def phase2(key, dataset, config: Config):
    params, history = pretrain.pretrain(key, dataset, config)
    return params, history, phase2_metrics(params, dataset, config)


def phase2_metrics(params, dataset, config: Config) -> dict:
    """The test-split metrics (Eq. 33-35) and calibration inputs of the pre-trained world model."""
    metrics = pretrain.world_model_metrics(params, dataset, config, "test")
    metrics.update(calibration.calibration_inputs(params, dataset, config))
    return metrics


def phase3_init(key, wm_params, config: Config) -> ppo.PPOState:
    return ppo.init_ppo(key, wm_params, config)


def phase4(key, state: ppo.PPOState, config: Config) -> dict:
    """Greedy evaluation (``TrainOutput.eval``)."""
    return evaluate.evaluate_agent(key, state.agent_params, state.wm_params, config)


SAMPLED_EVAL_FOLD = 1  # the sampled evaluation's key: fold_in(eval phase key, 1)


def phase4_sampled(key, state: ppo.PPOState, config: Config) -> dict:
    """Sampled evaluation (``TrainOutput.eval_sampled``); ``key`` is the eval phase key, as for
    ``phase4``: its own key is derived from it, independent of the greedy evaluation's."""
    k = jax.random.fold_in(key, SAMPLED_EVAL_FOLD)
    return evaluate.evaluate_agent(k, state.agent_params, state.wm_params, config, sampled=True)


# The Config fields phases 1-2 read (data, world_model, the calibration inputs), besides the
# variant's ``stochastic_latent``.  Two configs equal on them collect and pre-train identically for
# the same seed (``phase_keys`` does not depend on the variant), so one pre-training can serve
# several variants (``SeedRunner.run(pretrained=...)``; tested in tests/test_experiments.py).
PRETRAIN_FIELDS = (
    "env_id", "collect_episodes", "train_frac", "val_frac", "wm_epochs", "wm_batch_size", "det_dim",
    "sto_dim", "ensemble_size", "wm_lr", "kl_weight", "logvar_min", "logvar_max", "reward_encoder_grad",
    "u_enc_scale", "u_dyn_scale", "kl_free_bits",
)  # fmt: skip


def pretrain_signature(config: Config) -> tuple:
    """What phases 1-2 depend on: configs with equal signatures share their world model per seed."""
    d = config.to_dict()
    derived = (("stochastic_latent", config.stochastic_latent), ("observation", config.observation_kind))
    return tuple((f, d[f]) for f in PRETRAIN_FIELDS) + derived


def train_fn(key: jax.Array, config: Config) -> TrainOutput:
    """The whole of Algorithm 1 for one seed; jittable and vmappable."""
    ks = phase_keys(key)
    if config.uses_world_model:
        dataset = phase1(ks.collect, config)
        wm_params, wm_hist, wm_metrics = phase2(ks.pretrain, dataset, config)
    else:  # a baseline (docs/design.md §6): no world model, phases 1-2 skipped
        wm_params, wm_hist, wm_metrics = {}, {}, {}
    state = phase3_init(ks.ppo, wm_params, config)
    state, ppo_hist = ppo.run_updates(state, config, config.num_updates)
    ev = phase4(ks.eval, state, config)
    ev_sampled = phase4_sampled(ks.eval, state, config)
    return TrainOutput(wm_params, state.agent_params, wm_hist, ppo_hist, wm_metrics, ev, ev_sampled)


def make_train(config: Config) -> Callable[[jax.Array], TrainOutput]:
    """``train(key) -> TrainOutput`` for a validated config."""
    config.validate()
    return lambda key: train_fn(key, config)


def seed_keys(seeds: Sequence[int]) -> jax.Array:
    return jnp.stack([jax.random.PRNGKey(int(s)) for s in seeds])


def ppo_env_steps(config: Config, rows: int = 1, updates: int | None = None) -> int:
    """Env steps of phase 3 for ``rows`` rows: rows x updates (default ``num_updates``) x rollout_steps
    x num_envs (the ``env_steps`` of metrics.json's timing)."""
    n = config.num_updates if updates is None else updates
    return int(rows * n * config.rollout_steps * config.num_envs)
