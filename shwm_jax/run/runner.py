"""The chunked, sharded, checkpointed driver of Algorithm 1: ``SeedRunner`` (one per static group).

Runs the phase functions of ``shwm_jax.core.algorithm`` (collect, pre-train in chunks, PPO in
chunks of ``config.updates_per_chunk`` updates, greedy and sampled evaluation) as one
``jit(shard_map(vmap(fn)))`` call each over rows = (sweep point, seed), point-major, sharded on
the ``"seed"`` mesh (``sharding.SeedMesh``; padding rows repeat the last row and are dropped).
Between calls: progress callbacks, checkpoints (``checkpoint.Checkpointer``), non-finite checks
(``NonFiniteError``, raised before a bad carry is saved) and ``should_stop`` (``Interrupted``).

Invariants: every row computes what ``algorithm.train_fn`` computes for its (config, seed), bit
for bit on the same device count, whatever the chunk sizes, and so does a run resumed from any of
its checkpoints.  ``TestHooks`` (the tests' NaN and pause injection) change no compiled program.
The detailed reasoning (rows, devices, checkpoint steps, failures, hooks) is in
docs/design-choices.md, "The seed runner".
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import envs
from shwm_jax.core import ppo, pretrain
from shwm_jax.core.algorithm import (
    PhaseKeys,
    TrainOutput,
    phase1,
    phase2_metrics,
    phase3_init,
    phase4,
    phase4_sampled,
    phase_keys,
    ppo_env_steps,
    seed_keys,
)
from shwm_jax.core.config import Config
from shwm_jax.run import preflight
from shwm_jax.run.errors import Interrupted, NonFiniteError
from shwm_jax.run.hooks import NO_HOOKS, TestHooks
from shwm_jax.run.sharding import RowLayout, SeedMesh, all_finite, any_process


# ----------------------------------------------------------------------- per-row phase functions
def _collect_row(key, cfg):
    return phase1(key, cfg)


def _pretrain_init_row(key, dataset, cfg):
    return pretrain.pretrain_init(key, dataset, cfg)


def _pretrain_epochs_row(n: int):
    """Phase 2 as chunks: ``n`` epochs from epoch ``start`` (``pretrain.pretrain_epochs``)."""

    def _pretrain_epochs_fn(key, dataset, params, opt_state, start, cfg):
        params, opt_state, hist = pretrain.pretrain_epochs(key, dataset, params, opt_state, start, n, cfg)
        return params, opt_state, hist, all_finite(params)

    return _pretrain_epochs_fn


def _pretrain_metrics_row(params, dataset, cfg):
    return phase2_metrics(params, dataset, cfg)


def _init_row(key, wm_params, cfg):
    return phase3_init(key, wm_params, cfg)


def _chunk_row(n: int):
    def _chunk_fn(state, cfg, nan_at):
        def body(s, _):
            # The NaN test hook (TestHooks): eta is exactly cfg.eta unless updates_done == nan_at.
            c = cfg.replace(eta=jnp.where(s.updates_done == nan_at, jnp.nan, cfg.eta))
            return ppo.update(s, c)

        state, metrics = jax.lax.scan(body, state, None, length=n)
        return state, metrics, all_finite(state.agent_params)

    return _chunk_fn


def _eval_row(key, state, cfg):
    """(greedy, sampled) evaluation: one program, both timed in ``eval_s``."""
    return phase4(key, state, cfg), phase4_sampled(key, state, cfg)


# ----------------------------------------------------------------------- failures
PRETRAIN_LOSS_TERMS = (
    "train_loss",
    "recon",
    "kl",
    "dyn",
    "reward",
    "val_loss",
    "val_recon",
    "val_kl",
    "val_dyn",
    "val_reward",
    "val_latent_mse",
)
POLICY_LOSS_TERMS = ("pg_loss", "value_loss", "entropy", "smooth_loss", "approx_kl", "grad_norm")


class Restored(NamedTuple):
    step: int
    phase: str  # one of CHECKPOINT_PHASES
    updates_done: int
    carry: dict  # host numpy, this process's real rows
    epochs_done: int = 0  # phase "pretrain_epochs": pre-training epochs done


# The phases a checkpoint can end, in run order ("pretrain_epochs": pre-training partly done).
CHECKPOINT_PHASES = ("collect", "pretrain_epochs", "pretrain", "policy")


def _extend_history(hist: dict, chunk: dict) -> dict:
    """The per-row histories [rows, steps] of the chunks so far, with ``chunk`` appended along steps."""
    return {k: np.concatenate([hist[k], chunk[k]], axis=1) for k in hist} if hist else chunk


def _first_nonfinite(hist: dict[str, np.ndarray], order: Sequence[str]):
    """(index along axis 1, keys non-finite there, row positions) of the first non-finite entry, or None."""
    bad = {
        k: ~np.isfinite(np.asarray(v, np.float64))
        for k, v in hist.items()
        if np.issubdtype(np.asarray(v).dtype, np.floating)
    }
    if not bad or not any(b.any() for b in bad.values()):
        return None
    n = next(iter(bad.values())).shape[1]
    for t in range(n):
        keys = [k for k, b in bad.items() if b[:, t].any()]
        if keys:
            keys.sort(key=lambda k: (order.index(k) if k in order else len(order), k))
            rows = sorted({int(r) for k in keys for r in np.nonzero(bad[k][:, t])[0]})
            return t, keys, rows
    return None


# ----------------------------------------------------------------------- the driver
def _timed(fn, *args):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t0


def _canon_row_leaf(x):
    x = np.asarray(x)
    if x.dtype == np.float64:
        return x.astype(np.float32)
    if x.dtype == np.int64:
        return x.astype(np.int32)
    return x


class SeedRunner:
    """Runs Algorithm 1 for rows = (config, seed) pairs, one sharded, vmapped, jitted call per phase.

    ``config`` is one ``Config`` or a list of configs with the same static fields (a numeric
    sweep); rows are ``[(p, s) for p in points for s in seeds]``.  ``devices`` is the number of
    devices per process for the ``"seed"`` mesh (default all), or pass a ``mesh``; ``hooks``: the
    tests' fault injection (``TestHooks``, default none).  ``timing``
    records compile and run seconds per phase; ``compiles`` counts compilations per program.
    Methods ``collect``/``pretrain`` (or ``pretrain_init``/``pretrain_epochs``/``pretrain_metrics``,
    the chunked phase 2 that ``run`` uses)/``init_policy``/``chunk``/``evaluate`` take and return global
    row-sharded arrays; ``host`` turns them into numpy arrays of this process's real rows,
    ``gather`` into numpy arrays of all real rows (on every process).
    """

    def __init__(
        self,
        config: Config | Sequence[Config],
        seeds: Sequence[int],
        *,
        devices: int | None = None,
        mesh: SeedMesh | None = None,
        hooks: TestHooks = NO_HOOKS,
    ):
        configs = [config] if isinstance(config, Config) else list(config)
        if not configs:
            raise ValueError("SeedRunner needs at least one config")
        for c in configs:
            c.validate()
        treedef = jax.tree.structure(configs[0])
        for c in configs[1:]:
            if jax.tree.structure(c) != treedef:
                raise ValueError("SeedRunner configs must share their static fields; one runner per group")
        self.configs = configs
        self.config = configs[0]
        self.seeds = [int(s) for s in seeds]
        if not self.seeds:
            raise ValueError("SeedRunner needs at least one seed")
        self.rows = [(p, s) for p in range(len(configs)) for s in self.seeds]
        self.num_rows = len(self.rows)
        self.mesh = mesh if mesh is not None else SeedMesh(devices)
        self.row_layout = RowLayout(self.mesh, self.num_rows)
        self.padded_rows = self.row_layout.padded_rows
        self.local_ids = self.row_layout.local_ids
        self.local_real = self.row_layout.local_real

        keys = np.asarray(jax.vmap(phase_keys)(seed_keys([s for _, s in self.rows])))  # [4, R, 2]
        self.keys = PhaseKeys(*[self.put_rows(k) for k in keys])
        # The programs see the host-only fields (config.HOST_ONLY_FIELDS) at their defaults, so those
        # change no compiled program (and share the persistent compilation cache).
        traced = [c.without_host_only() for c in configs]
        cfg_rows = jax.tree.map(
            lambda *xs: np.stack([_canon_row_leaf(x) for x in xs]), *[traced[p] for p, _ in self.rows]
        )
        self.cfg_rows = self.put_rows(cfg_rows)

        self.hooks = hooks
        nan_at = np.full((self.num_rows,), -1, np.int32)
        if hooks.nan_at_policy_update is not None:
            nan_at[:] = int(hooks.nan_at_policy_update) - 1
        self._nan_at = self.put_rows(nan_at)
        self._pretrain_cfg = self.cfg_rows
        if hooks.nan_in_pretrain:
            bad = cfg_rows.replace(kl_weight=np.full_like(cfg_rows.kl_weight, np.nan))
            self._pretrain_cfg = self.put_rows(bad)
        self._pause_at = hooks.pause_at_step

        self.timing = {"compile_s": 0.0, "collect_s": 0.0, "pretrain_s": 0.0, "policy_s": 0.0, "eval_s": 0.0}
        self.compiles: dict[str, int] = {}
        self.last_chunk_s = 0.0
        # After ``run``: {"agent_params", "wm_params"} of the final PPO state, host numpy of *all* real
        # rows (leading axis = row, on every process); train.py saves them to <run>/agent/.
        self.final_params: dict | None = None
        self._programs: dict[str, Any] = {}
        self._shapes: dict[str, Any] = {}
        self._preflighted: set[str] = set()  # the parts of ``preflight`` done

    # ------------------------------------------------------------------ rows and host views
    def host(self, tree):
        """Numpy copies of this process's real rows (padding dropped)."""
        return self.row_layout.host(tree)

    def gather(self, tree):
        """Numpy copies of all real rows, on every process (a collective with several processes)."""
        return self.row_layout.gather(tree)

    def put_rows(self, tree):
        """Global row-sharded arrays from host arrays of all real rows (as returned by ``gather``)."""
        return self.row_layout.put(tree)

    def local_view(self, tree):
        """This process's rows of host arrays of all real rows."""
        return self.row_layout.local_view(tree)

    def row_labels(self, rows: Sequence[int]) -> list[str]:
        """Human labels of real rows (global row indices)."""
        out = []
        for r in rows:
            p, s = self.rows[r]
            out.append(f"seed {s}" + (f", point {p}" if len(self.configs) > 1 else ""))
        return out

    # ------------------------------------------------------------------ programs
    def _fn(self, name: str, row_fn, num_args: int):
        if name not in self._programs:
            self._programs[name] = {"mapped": self.mesh.map(row_fn, num_args), "compiled": None}
        return self._programs[name]

    def _compiled(self, name: str, row_fn, args):
        """The compiled program ``name`` for ``args`` (arrays or row-sharded shapes), compiled once."""
        prog = self._fn(name, row_fn, len(args))
        if prog["compiled"] is None:
            t0 = time.perf_counter()
            prog["compiled"] = prog["mapped"].lower(*args).compile()
            self.timing["compile_s"] += time.perf_counter() - t0
            self.compiles[name] = self.compiles.get(name, 0) + 1
        return prog["compiled"]

    def _call(self, name: str, timing_key: str | None, row_fn, *args):
        out, dt = _timed(self._compiled(name, row_fn, args), *args)
        if timing_key is not None:
            self.timing[timing_key] += dt
        return out, dt

    def _shape(self, name: str, row_fn, *args):
        if name not in self._shapes:
            self._shapes[name] = jax.eval_shape(self._fn(name, row_fn, len(args))["mapped"], *args)
        return self._shapes[name]

    # ------------------------------------------------------------------ phases (global arrays)
    def collect(self):
        return self._call("collect", "collect_s", _collect_row, self.keys.collect, self.cfg_rows)[0]

    def pretrain_init(self, dataset):
        """(wm_params, opt_state) before the first pre-training epoch."""
        return self._call(
            "pretrain_init", "pretrain_s", _pretrain_init_row, self.keys.pretrain, dataset, self._pretrain_cfg
        )[0]

    def _epoch_rows(self, start: int):
        return self.put_rows(np.full((self.num_rows,), start, np.int32))

    def pretrain_epochs(self, dataset, wm_params, opt_state, start: int, n: int):
        """Pre-training epochs ``start + 1 .. start + n``; returns (wm_params, opt_state, history
        [R', n], params_finite [R'])."""
        return self._call(
            f"pretrain{n}",
            "pretrain_s",
            _pretrain_epochs_row(n),
            self.keys.pretrain,
            dataset,
            wm_params,
            opt_state,
            self._epoch_rows(start),
            self._pretrain_cfg,
        )[0]

    def pretrain_metrics(self, wm_params, dataset):
        """The test-split metrics and calibration inputs (``TrainOutput.wm_metrics``)."""
        return self._call(
            "pretrain_metrics", "pretrain_s", _pretrain_metrics_row, wm_params, dataset, self._pretrain_cfg
        )[0]

    def pretrain(self, dataset):
        """All of phase 2 in one chunk; returns (wm_params, history, metrics, params_finite [R'])."""
        params, opt_state = self.pretrain_init(dataset)
        params, _, hist, finite = self.pretrain_epochs(dataset, params, opt_state, 0, self.config.wm_epochs)
        return params, hist, self.pretrain_metrics(params, dataset), finite

    def init_policy(self, wm_params):
        return self._call("init_policy", "policy_s", _init_row, self.keys.ppo, wm_params, self.cfg_rows)[0]

    def chunk(self, state, n: int):
        """``n`` PPO updates; returns (state, metrics [R', n], params_finite [R'])."""
        out, dt = self._call(f"chunk{n}", "policy_s", _chunk_row(n), state, self.cfg_rows, self._nan_at)
        self.last_chunk_s = dt
        return out

    def evaluate(self, state):
        """(greedy, sampled) evaluation dicts of every row (``TrainOutput.eval``, ``eval_sampled``)."""
        return self._call("eval", "eval_s", _eval_row, self.keys.eval, state, self.cfg_rows)[0]

    def compiled_memory(self) -> dict[str, dict[str, int]]:
        """XLA's memory analysis of each program ``run`` calls, compiled from shapes alone.

        Nothing runs.  Each compiled program is kept, so a later ``run`` does not compile it again
        (``compiles`` counts it once).  Per program name (``collect``, ``pretrain_init``,
        ``pretrain<k>``, ``pretrain_metrics``, ``init_policy``, ``chunk<n>``, ``eval``; a baseline
        has the last three): ``argument``, ``output``, ``temp`` and ``alias`` bytes summed over this
        process's devices, and ``peak`` = argument + output + temp - alias, the bytes the program
        holds while it runs.  What ``preflight.check_dataset_memory`` does not count (phases 3-4) is here;
        ``benchmarks/phase_memory.py`` compares it with a run's resident memory.
        """
        cfg = self.config
        self.carry_like("policy")  # fills self._shapes with the padded-row output shapes
        s = self._shapes
        progs = []
        if cfg.uses_world_model:
            k = min(cfg.pretrain_checkpoint_every, cfg.wm_epochs)
            ds = self.row_layout.abstract(s["collect"])
            wm_params, opt_state = self.row_layout.abstract(s["pretrain_init"])
            progs += [
                ("collect", _collect_row, (self.keys.collect, self.cfg_rows)),
                ("pretrain_init", _pretrain_init_row, (self.keys.pretrain, ds, self._pretrain_cfg)),
                (
                    f"pretrain{k}",
                    _pretrain_epochs_row(k),
                    (self.keys.pretrain, ds, wm_params, opt_state, self._epoch_rows(0), self._pretrain_cfg),
                ),
                ("pretrain_metrics", _pretrain_metrics_row, (wm_params, ds, self._pretrain_cfg)),
            ]
        else:
            wm_params = {}
        progs.append(("init_policy", _init_row, (self.keys.ppo, wm_params, self.cfg_rows)))
        progs += self._policy_programs()
        return {name: self._memory_of(name, row_fn, args) for name, row_fn, args in progs}

    def _policy_programs(self) -> list[tuple[str, Any, tuple]]:
        """(name, row function, abstract arguments) of phase 3's first PPO chunk and phase 4's
        evaluation, from ``init_policy``'s shapes (what ``compiled_memory`` and
        ``check_policy_memory`` compile)."""
        self.carry_like("policy")  # fills self._shapes with the padded-row output shapes
        state = self.row_layout.abstract(self._shapes["init_policy"])
        n = min(self.config.updates_per_chunk, self.config.num_updates)
        return [
            (f"chunk{n}", _chunk_row(n), (state, self.cfg_rows, self._nan_at)),
            ("eval", _eval_row, (self.keys.eval, state, self.cfg_rows)),
        ]

    def _memory_of(self, name: str, row_fn, args) -> dict[str, int] | None:
        """The stats of ``compiled_memory`` for one program (compiled here if not yet); None where the
        backend has no memory analysis."""
        return preflight.program_memory(self._compiled(name, row_fn, args), self.row_layout.local_devices)

    def preflight(self, start: str | None = None) -> None:
        """The memory preflight (``shwm_jax.run.preflight``) of a run that starts after checkpoint
        phase ``start`` (None: from the beginning): the datasets of phases 1-2
        (``preflight.check_dataset_memory``, this process's rows, padding included), then, unless
        the run resumes inside phase 3, which passed it when it started, ``check_policy_memory``.
        ``run`` calls it before phase 1; a caller that must refuse before it writes anything (the
        train driver) calls it first.  Each part is done once per runner, so the later call has
        nothing left to do."""
        available = preflight.available_memory()
        if "datasets" not in self._preflighted:
            preflight.check_dataset_memory(self.config, len(self.local_ids), available)
            self._preflighted.add("datasets")
        if start != "policy" and "policy" not in self._preflighted:
            self.check_policy_memory(available)
            self._preflighted.add("policy")

    def check_policy_memory(self, available: int | None = None) -> None:
        """Raise ``InsufficientMemoryError`` if phase 3's PPO chunk or phase 4's evaluation cannot
        fit: its compiled program's peak (``compiled_memory``'s stats) plus, on CPU,
        ``preflight.RUNTIME_BYTES``, against ``available`` bytes (default
        ``preflight.available_memory()``; ``preflight.check_policy_memory``).  The programs are
        compiled from ``init_policy``'s shapes and kept, so ``run`` compiles nothing for this that
        it would not compile anyway."""
        available = preflight.available_memory() if available is None else available
        if available is None:
            return
        progs = {name: self._memory_of(name, fn, args) for name, fn, args in self._policy_programs()}
        preflight.check_policy_memory(
            self.config, progs, rows=self.num_rows, devices=len(self.mesh.devices), available=available
        )

    # ------------------------------------------------------------------ checkpoints
    def layout(self) -> dict:
        """What a checkpoint's arrays depend on besides the fingerprint: the row count (not the devices)."""
        return {"rows": self.num_rows}

    def carry_like(self, phase: str, updates_done: int = 0, epochs_done: int = 0) -> dict:
        """The ``like`` tree of a checkpointed carry (``jax.eval_shape``: nothing is computed)."""
        if not self.config.uses_world_model:  # a baseline: only policy checkpoints, no world model
            return self._policy_like({"wm_hist": {}, "wm_metrics": {}}, {}, updates_done)
        ds = self._shape("collect", _collect_row, self.keys.collect, self.cfg_rows)
        if phase == "collect":
            return {"dataset": self.row_layout.like(ds)}
        wm_params, opt_state = self._shape(
            "pretrain_init", _pretrain_init_row, self.keys.pretrain, ds, self.cfg_rows
        )
        k = min(self.config.pretrain_checkpoint_every, self.config.wm_epochs)
        _, _, epoch_hist, _ = self._shape(
            f"pretrain{k}",
            _pretrain_epochs_row(k),
            self.keys.pretrain,
            ds,
            wm_params,
            opt_state,
            self._epoch_rows(0),
            self.cfg_rows,
        )

        def wm_hist(epochs):
            return {
                name: jax.ShapeDtypeStruct((self.num_rows, epochs, *v.shape[2:]), v.dtype)
                for name, v in epoch_hist.items()
            }

        if phase == "pretrain_epochs":
            return {
                "wm_params": self.row_layout.like(wm_params),
                "opt_state": self.row_layout.like(opt_state),
                "wm_hist": wm_hist(epochs_done),
            }
        wm_metrics = self._shape("pretrain_metrics", _pretrain_metrics_row, wm_params, ds, self.cfg_rows)
        pre = {"wm_hist": wm_hist(self.config.wm_epochs), "wm_metrics": self.row_layout.like(wm_metrics)}
        if phase == "pretrain":
            return {"wm_params": self.row_layout.like(wm_params), **pre}
        return self._policy_like(pre, wm_params, updates_done)

    def _policy_like(self, pre: dict, wm_params, updates_done: int) -> dict:
        state = self._shape("init_policy", _init_row, self.keys.ppo, wm_params, self.cfg_rows)
        n = min(self.config.updates_per_chunk, self.config.num_updates)
        _, metrics, _ = self._shape(f"chunk{n}", _chunk_row(n), state, self.cfg_rows, self._nan_at)
        hist = {k: jax.ShapeDtypeStruct((self.num_rows, updates_done), v.dtype) for k, v in metrics.items()}
        return {**pre, "state": self.row_layout.like(state), "ppo_history": hist}

    def restore(self, checkpointer) -> Restored:
        """Read the latest checkpoint (``CheckpointError`` if absent, mismatching or corrupt)."""
        from shwm_jax.run.checkpoint import CheckpointError

        step = checkpointer.latest_step()
        if step is None:
            raise CheckpointError(f"no checkpoint found in {checkpointer.directory}; nothing to resume")
        meta = checkpointer.read_meta(step)
        if meta.get("layout") != self.layout() or meta.get("phase") not in CHECKPOINT_PHASES:
            raise CheckpointError(
                f"checkpoint step {step} in {checkpointer.directory} holds {meta.get('layout')}, this run "
                f"has {self.layout()}; resume with the arguments the run was started with"
            )
        updates, epochs = int(meta.get("updates_done", 0)), int(meta.get("epochs_done", 0))
        like = self.carry_like(meta["phase"], updates, epochs)
        carry, meta = checkpointer.restore(like, step)
        carry = jax.tree.map(np.asarray, carry)
        return Restored(step, meta["phase"], updates, carry, epochs)

    # ------------------------------------------------------------------ the whole run
    def run(
        self,
        on_phase: Callable[[str], None] | None = None,
        on_chunk=None,
        *,
        checkpointer=None,
        restored: Restored | None = None,
        should_stop: Callable[[], bool] | None = None,
        on_phase_end: Callable[[str, dict], None] | None = None,
        pretrained: dict | None = None,
        on_pretrained: Callable[[dict], None] | None = None,
    ) -> TrainOutput:
        """Algorithm 1 for every row, resuming from ``restored`` (see ``restore``) if given.

        ``pretrained`` (instead of ``restored``): ``{"wm_params", "wm_hist", "wm_metrics"}`` of an
        earlier run of the same rows whose ``pretrain_signature`` equals this config's (host numpy
        of all real rows, as ``on_pretrained`` gets them); phases 1-2 are then skipped, with the
        same results.  ``on_pretrained(that dict)`` is called, on every process, when a phase 2 run
        here ends (not when it was restored or passed in).

        ``on_phase(name)`` is called when a phase starts, ``on_phase_end(name, info)`` when it ends
        (info: seconds, env_steps, ...; for ``"pretrain"`` also ``history``, the per-epoch world-model
        history of this process's real rows), ``on_chunk(updates_done, chunk_metrics, state, history)``
        after every phase-3 chunk (host numpy of this process's real rows).  Returns host numpy
        arrays of this process's real rows.  With several processes every process calls ``run``;
        checkpoints hold all rows and are written by process 0 (``checkpointer`` may be None elsewhere).
        """
        cfg = self.config
        if pretrained is not None:
            if restored is not None:
                raise ValueError("pass either restored or pretrained, not both")
            if not cfg.uses_world_model:
                raise ValueError(f"the baseline {cfg.variant!r} has no world model; pass no pretrained")
            restored = Restored(None, "pretrain", 0, dict(pretrained))
        elif restored is None and not cfg.uses_world_model:  # a baseline: phases 1-2 are skipped
            restored = Restored(None, "pretrain", 0, {"wm_params": {}, "wm_hist": {}, "wm_metrics": {}})
        note = on_phase or (lambda _: None)
        done_cb = on_phase_end or (lambda *_: None)
        stop = should_stop or (lambda: False)
        ckdir = None if checkpointer is None else str(checkpointer.directory)
        writer = checkpointer is not None and self.mesh.process_index == 0
        box = {"step": None if restored is None else restored.step}
        # -1: nothing restored, else the restored phase's index in CHECKPOINT_PHASES:
        # 0 collect, 1 pretrain_epochs (partial pre-training), 2 pretrain, 3 policy
        at = -1 if restored is None else CHECKPOINT_PHASES.index(restored.phase)
        n_local = len(self.local_real)
        self.preflight(None if restored is None else restored.phase)

        def save(phase, carry, updates_done=0, epochs_done=None, label=None):
            if checkpointer is not None:
                step = 0 if box["step"] is None else box["step"] + 1
                if writer:
                    meta = {"phase": phase, "updates_done": int(updates_done), "layout": self.layout()}
                    if epochs_done is not None:
                        meta["epochs_done"] = int(epochs_done)
                    checkpointer.save(step, carry, meta=meta)
                box["step"] = step
                if self._pause_at is not None and step == self._pause_at:
                    print(f"paused after checkpoint step {step}", file=sys.stderr, flush=True)
                    while not stop():
                        time.sleep(0.05)
            if any_process(stop()):
                raise Interrupted(box["step"], label or phase)

        # ---- phase 1 (recomputed when resuming partial pre-training: its checkpoints hold no
        # dataset, and phase 1 is a deterministic function of the seeds)
        if at < 0 or at == 1:
            note("collect")
            dataset = self.collect()
            done_cb(
                "collect",
                {
                    "seconds": self.timing["collect_s"],
                    "env_steps": n_local * cfg.collect_episodes * _max_steps(cfg),
                },
            )
            if at < 0:
                save("collect", {"dataset": self.gather(dataset)})
        elif at == 0:
            dataset = self.put_rows(restored.carry["dataset"])
        # ---- phase 2, in chunks of pretrain_checkpoint_every epochs (a checkpoint after each but the last)
        if at < 2:
            note("pretrain")
            epochs_total = cfg.wm_epochs
            if at == 1:
                wm_params = self.put_rows(restored.carry["wm_params"])
                opt_state = self.put_rows(restored.carry["opt_state"])
                wm_hist_f, epochs = dict(restored.carry["wm_hist"]), restored.epochs_done
            else:
                wm_params, opt_state = self.pretrain_init(dataset)
                wm_hist_f, epochs = {}, 0
            while epochs < epochs_total:
                n = min(cfg.pretrain_checkpoint_every, epochs_total - epochs)
                wm_params, opt_state, wm_hist, finite = self.pretrain_epochs(
                    dataset, wm_params, opt_state, epochs, n
                )
                wm_hist, finite_f = self.gather((wm_hist, finite))
                self._check_pretrain(wm_hist, finite_f, epochs, ckdir, box["step"])
                wm_hist_f = _extend_history(wm_hist_f, wm_hist)
                epochs += n
                if epochs < epochs_total:
                    save(
                        "pretrain_epochs",
                        {
                            "wm_params": self.gather(wm_params),
                            "opt_state": self.gather(opt_state),
                            "wm_hist": wm_hist_f,
                        },
                        epochs_done=epochs,
                        label=f"pretrain epoch {epochs} of {epochs_total}",
                    )
            del opt_state
            wm_metrics_f = self.gather(self.pretrain_metrics(wm_params, dataset))
            del dataset
            done_cb(
                "pretrain",
                {
                    "seconds": self.timing["pretrain_s"],
                    "epochs": cfg.wm_epochs,
                    "val_loss": float(np.mean(wm_hist_f["val_loss"][:, -1])),
                    "history": self.local_view(wm_hist_f),
                },
            )
            trained = {"wm_params": self.gather(wm_params), "wm_hist": wm_hist_f, "wm_metrics": wm_metrics_f}
            if on_pretrained is not None:
                on_pretrained(trained)
            save("pretrain", trained)
        else:
            wm_hist_f, wm_metrics_f = restored.carry["wm_hist"], restored.carry["wm_metrics"]
            if at == 2:
                wm_params = self.put_rows(restored.carry["wm_params"])
        # ---- phase 3
        note("policy")
        if at < 3:
            state = self.init_policy(wm_params)
            done, hist = 0, {}
        else:
            state = self.put_rows(restored.carry["state"])
            done, hist = restored.updates_done, dict(restored.carry["ppo_history"])
            if done and on_chunk is not None:
                on_chunk(
                    done,
                    self.local_view({k: v[:, -1:] for k, v in hist.items()}),
                    state,
                    self.local_view(hist),
                )
        while done < cfg.num_updates:
            n = min(cfg.updates_per_chunk, cfg.num_updates - done)
            state, metrics, finite = self.chunk(state, n)
            metrics_f, finite_f = self.gather((metrics, finite))
            self._check_chunk(metrics_f, finite_f, done, ckdir, box["step"])
            hist = _extend_history(hist, metrics_f)
            done += n
            if on_chunk is not None:
                on_chunk(done, self.local_view(metrics_f), state, self.local_view(hist))
            save(
                "policy",
                {
                    "wm_hist": wm_hist_f,
                    "wm_metrics": wm_metrics_f,
                    "state": self.gather(state),
                    "ppo_history": hist,
                },
                done,
            )
        done_cb("policy", {"seconds": self.timing["policy_s"]})
        self.final_params = self.gather({"agent_params": state.agent_params, "wm_params": state.wm_params})
        # ---- evaluation
        note("eval")
        ev, ev_sampled = self.evaluate(state)
        # greedy + sampled: two sets of eval_episodes episodes per row
        done_cb("eval", {"seconds": self.timing["eval_s"], "episodes": 2 * n_local * cfg.eval_episodes})
        return TrainOutput(
            self.host(state.wm_params),
            self.host(state.agent_params),
            self.local_view(wm_hist_f),
            self.local_view(hist),
            self.local_view(wm_metrics_f),
            self.host(ev),
            self.host(ev_sampled),
        )

    # ------------------------------------------------------------------ non-finite checks
    def _raise_nonfinite(self, phase, hist, terms, at, finite, at_end, params_name, ckdir, last_step):
        """``NonFiniteError`` for the first non-finite loss term of ``hist`` (its step t is ``at(t)``),
        else for non-finite parameters (``finite`` False for a row) at ``at_end``; else nothing."""
        found = _first_nonfinite(hist, terms)
        if found is not None:
            t, keys, rows = found
            where = at(t)
        elif not np.all(finite):
            keys, rows, where = [params_name], [int(i) for i in np.nonzero(~np.asarray(finite))[0]], at_end
        else:
            return
        raise NonFiniteError(phase, where, keys, self.row_labels(rows), last_step, ckdir)

    def _check_pretrain(self, hist, finite, done_before, ckdir, last_step):
        epochs = self.config.wm_epochs
        n = next(iter(hist.values())).shape[1]
        self._raise_nonfinite(
            "phase 2 (pretrain)",
            {k: hist[k] for k in PRETRAIN_LOSS_TERMS if k in hist},
            PRETRAIN_LOSS_TERMS,
            lambda t: f"epoch {done_before + t + 1} of {epochs}",
            finite,
            f"the end of epoch {done_before + n}",
            "world-model parameters",
            ckdir,
            last_step,
        )

    def _check_chunk(self, metrics, finite, done_before, ckdir, last_step):
        total = self.config.num_updates
        n = next(iter(metrics.values())).shape[1]
        self._raise_nonfinite(
            "phase 3 (policy)",
            metrics,
            POLICY_LOSS_TERMS,
            lambda t: f"update {done_before + t + 1} of {total}",
            finite,
            f"update {done_before + n} of {total}",
            "agent parameters",
            ckdir,
            last_step,
        )

    # ------------------------------------------------------------------ accounting
    def env_steps(self, updates: int | None = None) -> int:
        """PPO env steps of this process's real rows (of ``updates`` updates; default all)."""
        return ppo_env_steps(self.config, len(self.local_real), updates)


def _max_steps(cfg: Config) -> int:
    return int(envs.PRESETS[cfg.env_id].max_steps)
