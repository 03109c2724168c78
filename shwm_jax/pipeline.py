"""Algorithm 1 as one pure function of a PRNG key (paper §3.2.5).

    train = make_train(config)          # PureJaxRL style
    out = jax.jit(jax.vmap(train))(jax.random.split(key, num_seeds))

Phases: 1 collect random-policy episodes (``data.collect``), 2 pre-train the world
model (``world_model.pretrain``), 3 PPO with the uncertainty bonus (``ppo``), then
greedy evaluation (``evaluate.evaluate_agent``).  The seed's key is split once into
one key per phase (``phase_keys``), so the chunked driver ``SeedRunner`` — which runs
the same phase functions one jitted, seed-vmapped call at a time, with phase 3 as
chunks of ``config.updates_per_chunk`` updates and a Python loop (progress, logging,
checkpoints) between chunks — computes the same numbers as ``train``.

``train_fn(key, config)`` takes the config as an argument: configs that differ only in
numeric leaves share one compilation and can be vmapped together (sweeps).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from shwm_jax import calibration, data, evaluate, ppo, world_model
from shwm_jax.config import Config


class TrainOutput(NamedTuple):
    wm_params: Any
    agent_params: Any
    wm_history: dict  # per pre-training epoch
    ppo_history: dict  # per PPO update
    wm_metrics: dict  # test split (Eq. 33-35) + calibration inputs
    eval: dict  # greedy evaluation (DESIGN §5)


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
    params, history = world_model.pretrain(key, dataset, config)
    metrics = world_model.world_model_metrics(params, dataset, config, "test")
    metrics.update(calibration.calibration_inputs(params, dataset, config))
    return params, history, metrics


def phase3_init(key, wm_params, config: Config) -> ppo.PPOState:
    return ppo.init_ppo(key, wm_params, config)


def phase4(key, state: ppo.PPOState, config: Config) -> dict:
    return evaluate.evaluate_agent(key, state.agent_params, state.wm_params, config)


def train_fn(key: jax.Array, config: Config) -> TrainOutput:
    """The whole of Algorithm 1 for one seed; jittable and vmappable."""
    ks = phase_keys(key)
    dataset = phase1(ks.collect, config)
    wm_params, wm_hist, wm_metrics = phase2(ks.pretrain, dataset, config)
    state = phase3_init(ks.ppo, wm_params, config)
    state, ppo_hist = ppo.run_updates(state, config, config.num_updates)
    ev = phase4(ks.eval, state, config)
    return TrainOutput(wm_params, state.agent_params, wm_hist, ppo_hist, wm_metrics, ev)


def make_train(config: Config) -> Callable[[jax.Array], TrainOutput]:
    """``train(key) -> TrainOutput`` for a validated config."""
    config.validate()
    return lambda key: train_fn(key, config)


def seed_keys(seeds: Sequence[int]) -> jax.Array:
    return jnp.stack([jax.random.PRNGKey(int(s)) for s in seeds])


def _timed_compile(fn, *args):
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - t0


def _run(compiled, *args):
    t0 = time.perf_counter()
    out = jax.block_until_ready(compiled(*args))
    return out, time.perf_counter() - t0


class SeedRunner:
    """Runs Algorithm 1 for many seeds, one jitted ``vmap``-over-seeds call per phase.

    Phase 3 runs as chunks of ``config.updates_per_chunk`` updates; ``on_chunk`` (if
    given) is called between chunks with ``(updates_done, chunk_metrics, state,
    history_so_far)`` on the host, which is where progress bars, logging and checkpoints sit.  ``timing``
    records compile and run seconds per phase.
    """

    def __init__(self, config: Config, seeds: Sequence[int]):
        self.config = config.validate()
        self.seeds = list(seeds)
        self.keys = jax.vmap(phase_keys)(seed_keys(self.seeds))
        self.timing = {"compile_s": 0.0, "collect_s": 0.0, "pretrain_s": 0.0, "policy_s": 0.0, "eval_s": 0.0}
        self._chunk_cache: dict[int, Any] = {}

    def _phase(self, name, fn, *args):
        compiled, tc = _timed_compile(fn, *args)
        out, tr = _run(compiled, *args)
        self.timing["compile_s"] += tc
        self.timing[name] += tr
        return out

    def collect(self):
        fn = jax.vmap(phase1, in_axes=(0, None))
        return self._phase("collect_s", fn, self.keys.collect, self.config)

    def pretrain(self, dataset):
        fn = jax.vmap(phase2, in_axes=(0, 0, None))
        return self._phase("pretrain_s", fn, self.keys.pretrain, dataset, self.config)

    def init_policy(self, wm_params):
        fn = jax.vmap(phase3_init, in_axes=(0, 0, None))
        return self._phase("policy_s", fn, self.keys.ppo, wm_params, self.config)

    def chunk(self, state, n: int):
        if n not in self._chunk_cache:
            fn = jax.vmap(lambda s, c: ppo.run_updates(s, c, n), in_axes=(0, None))
            compiled, tc = _timed_compile(fn, state, self.config)
            self.timing["compile_s"] += tc
            self._chunk_cache[n] = compiled
        out, tr = _run(self._chunk_cache[n], state, self.config)
        self.timing["policy_s"] += tr
        return out

    def policy(self, state, on_chunk: Callable[[int, dict], None] | None = None, start: int = 0,
               history: list | None = None):
        """Run the remaining updates from ``start``; returns (state, history dict [S, U])."""
        cfg = self.config
        hist = list(history or [])
        done = start
        while done < cfg.num_updates:
            n = min(cfg.updates_per_chunk, cfg.num_updates - done)
            state, metrics = self.chunk(state, n)
            metrics = jax.tree.map(np.asarray, metrics)
            hist.append(metrics)
            done += n
            if on_chunk is not None:
                on_chunk(done, metrics, state, hist)
        merged = {k: np.concatenate([h[k] for h in hist], axis=1) for k in hist[0]} if hist else {}
        return state, merged

    def evaluate(self, state):
        fn = jax.vmap(phase4, in_axes=(0, 0, None))
        return self._phase("eval_s", fn, self.keys.eval, state, self.config)

    def run(self, on_phase: Callable[[str], None] | None = None, on_chunk=None) -> TrainOutput:
        note = on_phase or (lambda _: None)
        note("collect")
        dataset = self.collect()
        note("pretrain")
        wm_params, wm_hist, wm_metrics = self.pretrain(dataset)
        note("policy")
        state = self.init_policy(wm_params)
        state, ppo_hist = self.policy(state, on_chunk)
        note("eval")
        ev = self.evaluate(state)
        return TrainOutput(wm_params, state.agent_params, wm_hist, ppo_hist, wm_metrics, ev)
