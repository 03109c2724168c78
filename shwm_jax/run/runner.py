"""The chunked, sharded, checkpointed driver of Algorithm 1: ``SeedRunner`` (one per static group).

Runs the phase functions of ``shwm_jax.core.algorithm`` (``row_fns``: collect, pre-train in chunks,
PPO in chunks of ``config.updates_per_chunk`` updates, greedy and sampled evaluation) as one
``jit(shard_map(vmap(fn)))`` program each (``programs.Programs``) over rows = (sweep point, seed),
point-major, laid out on the ``"seed"`` mesh by ``sharding.RowLayout`` (padding rows repeat the
last row and are dropped).  ``run`` is one method per phase; between calls: progress callbacks,
checkpoints (``phase_checkpoints.PhaseCheckpoints``), non-finite checks (``nonfinite``:
``NonFiniteError``, raised before a bad carry is saved) and ``should_stop`` (``Interrupted``).
Before phase 1, the memory preflight (``preflight``, through ``SeedRunner.preflight``).

Invariants: every row computes what ``algorithm.train_fn`` computes for its (config, seed), bit
for bit on the same device count, whatever the chunk sizes, and so does a run resumed from any of
its checkpoints.  ``TestHooks`` (the tests' NaN and pause injection) change no compiled program.
The detailed reasoning (rows, devices, checkpoint steps, failures, hooks) is in
docs/design-choices.md, "The seed runner".
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import numpy as np

from shwm_jax.core.algorithm import PhaseKeys, TrainOutput, phase_keys, ppo_env_steps, seed_keys
from shwm_jax.core.config import Config
from shwm_jax.run import phase_checkpoints, preflight
from shwm_jax.run.hooks import NO_HOOKS, TestHooks
from shwm_jax.run.nonfinite import NonFiniteCheck
from shwm_jax.run.phase_checkpoints import Phase, PhaseCheckpoints, Restored
from shwm_jax.run.programs import Programs
from shwm_jax.run.row_fns import (
    chunk_row,
    collect_row,
    eval_row,
    init_row,
    pretrain_epochs_row,
    pretrain_init_row,
    pretrain_metrics_row,
)
from shwm_jax.run.sharding import RowLayout, SeedMesh


class _Events(NamedTuple):
    """The callbacks of one ``run`` (see ``SeedRunner.run``)."""

    phase: Callable[[str], None]
    phase_end: Callable[[str, dict], None]
    chunk: Callable | None
    pretrained: Callable[[dict], None] | None


class _WorldModel(NamedTuple):
    """Phase 2's results: ``params`` (global arrays; None when the run resumes in phase 3, whose state
    holds them), ``hist`` and ``metrics`` (host numpy of all real rows), ``trained``: here."""

    params: Any
    hist: dict
    metrics: dict
    trained: bool


def _extend_history(hist: dict, chunk: dict) -> dict:
    """The per-row histories [rows, steps] of the chunks so far, with ``chunk`` appended along steps."""
    return {k: np.concatenate([hist[k], chunk[k]], axis=1) for k in hist} if hist else chunk


def _canon_row_leaf(x):
    x = np.asarray(x)
    if x.dtype == np.float64:
        return x.astype(np.float32)
    if x.dtype == np.int64:
        return x.astype(np.int32)
    return x


def _max_steps(cfg: Config) -> int:
    return int(cfg.env_params.max_steps)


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
        self.configs = _check_configs(config)
        self.config = self.configs[0]
        self.seeds = [int(s) for s in seeds]
        if not self.seeds:
            raise ValueError("SeedRunner needs at least one seed")
        self.rows = [(p, s) for p in range(len(self.configs)) for s in self.seeds]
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
        traced = [c.without_host_only() for c in self.configs]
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

        self.programs = Programs(self.row_layout)
        self.timing = self.programs.timing
        self.compiles = self.programs.compiles
        self.last_chunk_s = 0.0
        # After ``run``: {"agent_params", "wm_params"} of the final PPO state, host numpy of *all* real
        # rows (leading axis = row, on every process); train.py saves them to <run>/agent/.
        self.final_params: dict | None = None
        self._nonfinite = NonFiniteCheck(self.row_labels(range(self.num_rows)))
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

    # ------------------------------------------------------------------ phases (global arrays)
    def collect(self):
        return self.programs.call("collect", "collect_s", collect_row, self.keys.collect, self.cfg_rows)[0]

    def pretrain_init(self, dataset):
        """(wm_params, opt_state) before the first pre-training epoch."""
        args = (self.keys.pretrain, dataset, self._pretrain_cfg)
        return self.programs.call("pretrain_init", "pretrain_s", pretrain_init_row, *args)[0]

    def _epoch_rows(self, start: int):
        return self.put_rows(np.full((self.num_rows,), start, np.int32))

    def pretrain_epochs(self, dataset, wm_params, opt_state, start: int, n: int):
        """Pre-training epochs ``start + 1 .. start + n``; returns (wm_params, opt_state, history
        [R', n], params_finite [R'])."""
        args = (
            self.keys.pretrain,
            dataset,
            wm_params,
            opt_state,
            self._epoch_rows(start),
            self._pretrain_cfg,
        )
        return self.programs.call(f"pretrain{n}", "pretrain_s", pretrain_epochs_row(n), *args)[0]

    def pretrain_metrics(self, wm_params, dataset):
        """The test-split metrics and calibration inputs (``TrainOutput.wm_metrics``)."""
        args = (wm_params, dataset, self._pretrain_cfg)
        return self.programs.call("pretrain_metrics", "pretrain_s", pretrain_metrics_row, *args)[0]

    def pretrain(self, dataset):
        """All of phase 2 in one chunk; returns (wm_params, history, metrics, params_finite [R'])."""
        params, opt_state = self.pretrain_init(dataset)
        params, _, hist, finite = self.pretrain_epochs(dataset, params, opt_state, 0, self.config.wm_epochs)
        return params, hist, self.pretrain_metrics(params, dataset), finite

    def init_policy(self, wm_params):
        args = (self.keys.ppo, wm_params, self.cfg_rows)
        return self.programs.call("init_policy", "policy_s", init_row, *args)[0]

    def chunk(self, state, n: int):
        """``n`` PPO updates; returns (state, metrics [R', n], params_finite [R'])."""
        out, dt = self.programs.call(
            f"chunk{n}", "policy_s", chunk_row(n), state, self.cfg_rows, self._nan_at
        )
        self.last_chunk_s = dt
        return out

    def evaluate(self, state):
        """(greedy, sampled) evaluation dicts of every row (``TrainOutput.eval``, ``eval_sampled``)."""
        return self.programs.call("eval", "eval_s", eval_row, self.keys.eval, state, self.cfg_rows)[0]

    # ------------------------------------------------------------------ memory
    def compiled_memory(self) -> dict[str, dict[str, int]]:
        """XLA's memory analysis of each program ``run`` calls, compiled from shapes alone.

        Nothing runs.  Each compiled program is kept, so a later ``run`` does not compile it again
        (``compiles`` counts it once).  Per program name (``collect``, ``pretrain_init``,
        ``pretrain<k>``, ``pretrain_metrics``, ``init_policy``, ``chunk<n>``, ``eval``; a baseline
        has the last three): ``preflight.program_memory``'s ``argument``, ``output``, ``temp``,
        ``alias`` and ``peak`` bytes over this process's devices.  What
        ``preflight.check_dataset_memory`` does not count (phases 3-4) is here;
        ``benchmarks/phase_memory.py`` compares it with a run's resident memory.
        """
        cfg = self.config
        self.carry_like(Phase.POLICY)  # keeps the padded-row output shapes of every program
        shapes, abstract = self.programs.shapes, self.row_layout.abstract
        progs = []
        if cfg.uses_world_model:
            k = min(cfg.pretrain_checkpoint_every, cfg.wm_epochs)
            ds = abstract(shapes("collect"))
            wm_params, opt_state = abstract(shapes("pretrain_init"))
            epochs_args = (
                self.keys.pretrain,
                ds,
                wm_params,
                opt_state,
                self._epoch_rows(0),
                self._pretrain_cfg,
            )
            progs += [
                ("collect", collect_row, (self.keys.collect, self.cfg_rows)),
                ("pretrain_init", pretrain_init_row, (self.keys.pretrain, ds, self._pretrain_cfg)),
                (f"pretrain{k}", pretrain_epochs_row(k), epochs_args),
                ("pretrain_metrics", pretrain_metrics_row, (wm_params, ds, self._pretrain_cfg)),
            ]
        else:
            wm_params = {}
        progs.append(("init_policy", init_row, (self.keys.ppo, wm_params, self.cfg_rows)))
        progs += self._policy_programs()
        return {name: self.programs.memory(name, row_fn, args) for name, row_fn, args in progs}

    def _policy_programs(self) -> list[tuple[str, Any, tuple]]:
        """(name, row function, abstract arguments) of phase 3's first PPO chunk and phase 4's
        evaluation, from ``init_policy``'s shapes (what ``compiled_memory`` and
        ``check_policy_memory`` compile)."""
        self.carry_like(Phase.POLICY)  # keeps the padded-row output shapes of every program
        state = self.row_layout.abstract(self.programs.shapes("init_policy"))
        n = min(self.config.updates_per_chunk, self.config.num_updates)
        return [
            (f"chunk{n}", chunk_row(n), (state, self.cfg_rows, self._nan_at)),
            ("eval", eval_row, (self.keys.eval, state, self.cfg_rows)),
        ]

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
        if start != Phase.POLICY and "policy" not in self._preflighted:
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
        progs = {name: self.programs.memory(name, fn, args) for name, fn, args in self._policy_programs()}
        preflight.check_policy_memory(
            self.config, progs, rows=self.num_rows, devices=len(self.mesh.devices), available=available
        )

    # ------------------------------------------------------------------ checkpoints
    def checkpoint_layout(self) -> dict:
        """What a checkpoint's arrays depend on besides the fingerprint: the row count (not the devices)."""
        return {"rows": self.num_rows}

    def carry_like(self, phase: str, updates_done: int = 0, epochs_done: int = 0) -> dict:
        """The ``like`` tree of a checkpointed carry (``jax.eval_shape``: nothing is computed)."""
        like, shape = self.row_layout.like, self.programs.shape
        if not self.config.uses_world_model:  # a baseline: only policy checkpoints, no world model
            return self._policy_like({"wm_hist": {}, "wm_metrics": {}}, {}, updates_done)
        ds = shape("collect", collect_row, self.keys.collect, self.cfg_rows)
        if phase == Phase.COLLECT:
            return {"dataset": like(ds)}
        wm_params, opt_state = shape(
            "pretrain_init", pretrain_init_row, self.keys.pretrain, ds, self.cfg_rows
        )
        k = min(self.config.pretrain_checkpoint_every, self.config.wm_epochs)
        epochs_args = (self.keys.pretrain, ds, wm_params, opt_state, self._epoch_rows(0), self.cfg_rows)
        _, _, epoch_hist, _ = shape(f"pretrain{k}", pretrain_epochs_row(k), *epochs_args)

        def wm_hist(epochs):
            return {
                name: jax.ShapeDtypeStruct((self.num_rows, epochs, *v.shape[2:]), v.dtype)
                for name, v in epoch_hist.items()
            }

        if phase == Phase.PRETRAIN_EPOCHS:
            return {
                "wm_params": like(wm_params),
                "opt_state": like(opt_state),
                "wm_hist": wm_hist(epochs_done),
            }
        wm_metrics = shape("pretrain_metrics", pretrain_metrics_row, wm_params, ds, self.cfg_rows)
        pre = {"wm_hist": wm_hist(self.config.wm_epochs), "wm_metrics": like(wm_metrics)}
        if phase == Phase.PRETRAIN:
            return {"wm_params": like(wm_params), **pre}
        return self._policy_like(pre, wm_params, updates_done)

    def _policy_like(self, pre: dict, wm_params, updates_done: int) -> dict:
        state = self.programs.shape("init_policy", init_row, self.keys.ppo, wm_params, self.cfg_rows)
        n = min(self.config.updates_per_chunk, self.config.num_updates)
        _, metrics, _ = self.programs.shape(f"chunk{n}", chunk_row(n), state, self.cfg_rows, self._nan_at)
        hist = {k: jax.ShapeDtypeStruct((self.num_rows, updates_done), v.dtype) for k, v in metrics.items()}
        return {**pre, "state": self.row_layout.like(state), "ppo_history": hist}

    def restore(self, checkpointer) -> Restored:
        """Read the latest checkpoint (``CheckpointError`` if absent, mismatching or corrupt)."""
        return phase_checkpoints.restore(checkpointer, self.checkpoint_layout(), self.carry_like)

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
        start = self._start(restored, pretrained)
        self.preflight(None if start is None else start.phase)
        ckpts = PhaseCheckpoints(
            checkpointer,
            self.checkpoint_layout(),
            last_step=None if start is None else start.step,
            writer=self.mesh.process_index == 0,
            pause_at=self.hooks.pause_at_step,
            should_stop=should_stop,
        )
        ev = _Events(on_phase or (lambda _: None), on_phase_end or (lambda *_: None), on_chunk, on_pretrained)
        dataset = self._collect_phase(start, ckpts, ev)
        wm = self._pretrain_phase(start, dataset, ckpts, ev)
        del dataset  # phases 3-4 need no dataset: freed before phase 2's results are saved
        self._end_pretrain(wm, ckpts, ev)
        state, hist = self._policy_phase(start, wm, ckpts, ev)
        return self._eval_phase(state, wm, hist, ev)

    def _start(self, restored: Restored | None, pretrained: dict | None) -> Restored | None:
        """Where ``run`` starts: ``restored``; or after phase 2 with a world model passed in, or with
        none (a baseline: phases 1-2 are skipped); None: from the beginning."""
        if pretrained is not None:
            if restored is not None:
                raise ValueError("pass either restored or pretrained, not both")
            if not self.config.uses_world_model:
                raise ValueError(
                    f"the baseline {self.config.variant!r} has no world model; pass no pretrained"
                )
            return Restored(None, Phase.PRETRAIN, 0, dict(pretrained))
        if restored is None and not self.config.uses_world_model:
            return Restored(None, Phase.PRETRAIN, 0, {"wm_params": {}, "wm_hist": {}, "wm_metrics": {}})
        return restored

    def _collect_phase(self, start: Restored | None, ckpts: PhaseCheckpoints, ev: _Events):
        """Phase 1: the datasets (global arrays), collected or restored; None where phase 2 does not
        run here.  Recomputed when resuming partial pre-training: its checkpoints hold no dataset,
        and phase 1 is a deterministic function of the seeds."""
        at = None if start is None else start.phase
        if at == Phase.COLLECT:
            return self.put_rows(start.carry["dataset"])
        if at not in (None, Phase.PRETRAIN_EPOCHS):
            return None
        cfg = self.config
        ev.phase("collect")
        dataset = self.collect()
        steps = len(self.local_real) * cfg.collect_episodes * _max_steps(cfg)
        ev.phase_end("collect", {"seconds": self.timing["collect_s"], "env_steps": steps})
        if at is None:
            ckpts.save(Phase.COLLECT, {"dataset": self.gather(dataset)})
        return dataset

    def _pretrain_phase(
        self, start: Restored | None, dataset, ckpts: PhaseCheckpoints, ev: _Events
    ) -> _WorldModel:
        """Phase 2 in chunks of ``pretrain_checkpoint_every`` epochs (a checkpoint after each but the
        last), from the start or from a partial checkpoint; or its results, restored or passed in."""
        at = None if start is None else start.phase
        if at in (Phase.PRETRAIN, Phase.POLICY):
            c = start.carry
            params = self.put_rows(c["wm_params"]) if at == Phase.PRETRAIN else None
            return _WorldModel(params, c["wm_hist"], c["wm_metrics"], trained=False)
        cfg = self.config
        ev.phase("pretrain")
        if at == Phase.PRETRAIN_EPOCHS:
            wm_params, opt_state = (
                self.put_rows(start.carry["wm_params"]),
                self.put_rows(start.carry["opt_state"]),
            )
            hist, epochs = dict(start.carry["wm_hist"]), start.epochs_done
        else:
            (wm_params, opt_state), hist, epochs = self.pretrain_init(dataset), {}, 0
        while epochs < cfg.wm_epochs:
            n = min(cfg.pretrain_checkpoint_every, cfg.wm_epochs - epochs)
            wm_params, opt_state, chunk_hist, finite = self.pretrain_epochs(
                dataset, wm_params, opt_state, epochs, n
            )
            chunk_hist, finite = self.gather((chunk_hist, finite))
            self._nonfinite.pretrain(chunk_hist, finite, epochs, cfg.wm_epochs, ckpts)
            hist = _extend_history(hist, chunk_hist)
            epochs += n
            if epochs < cfg.wm_epochs:
                carry = {
                    "wm_params": self.gather(wm_params),
                    "opt_state": self.gather(opt_state),
                    "wm_hist": hist,
                }
                label = f"pretrain epoch {epochs} of {cfg.wm_epochs}"
                ckpts.save(Phase.PRETRAIN_EPOCHS, carry, epochs_done=epochs, label=label)
        del opt_state
        metrics = self.gather(self.pretrain_metrics(wm_params, dataset))
        return _WorldModel(wm_params, hist, metrics, trained=True)

    def _end_pretrain(self, wm: _WorldModel, ckpts: PhaseCheckpoints, ev: _Events) -> None:
        """The end of a phase 2 run here: ``on_phase_end``, ``on_pretrained`` and its checkpoint."""
        if not wm.trained:
            return
        val_loss = float(np.mean(wm.hist["val_loss"][:, -1]))
        info = {"seconds": self.timing["pretrain_s"], "epochs": self.config.wm_epochs, "val_loss": val_loss}
        ev.phase_end("pretrain", {**info, "history": self.local_view(wm.hist)})
        trained = {"wm_params": self.gather(wm.params), "wm_hist": wm.hist, "wm_metrics": wm.metrics}
        if ev.pretrained is not None:
            ev.pretrained(trained)
        ckpts.save(Phase.PRETRAIN, trained)

    def _policy_phase(self, start: Restored | None, wm: _WorldModel, ckpts: PhaseCheckpoints, ev: _Events):
        """Phase 3 in chunks of ``updates_per_chunk`` PPO updates, a checkpoint after each; returns the
        final state (global arrays) and the PPO history (host numpy of all real rows)."""
        cfg = self.config
        ev.phase("policy")
        if start is None or start.phase != Phase.POLICY:
            state, done, hist = self.init_policy(wm.params), 0, {}
        else:
            state = self.put_rows(start.carry["state"])
            done, hist = start.updates_done, dict(start.carry["ppo_history"])
            if done and ev.chunk is not None:
                last = self.local_view({k: v[:, -1:] for k, v in hist.items()})
                ev.chunk(done, last, state, self.local_view(hist))
        while done < cfg.num_updates:
            n = min(cfg.updates_per_chunk, cfg.num_updates - done)
            state, metrics, finite = self.chunk(state, n)
            metrics, finite = self.gather((metrics, finite))
            self._nonfinite.chunk(metrics, finite, done, cfg.num_updates, ckpts)
            hist = _extend_history(hist, metrics)
            done += n
            if ev.chunk is not None:
                ev.chunk(done, self.local_view(metrics), state, self.local_view(hist))
            carry = {
                "wm_hist": wm.hist,
                "wm_metrics": wm.metrics,
                "state": self.gather(state),
                "ppo_history": hist,
            }
            ckpts.save(Phase.POLICY, carry, updates_done=done)
        ev.phase_end("policy", {"seconds": self.timing["policy_s"]})
        self.final_params = self.gather({"agent_params": state.agent_params, "wm_params": state.wm_params})
        return state, hist

    def _eval_phase(self, state, wm: _WorldModel, hist: dict, ev: _Events) -> TrainOutput:
        """Phase 4: greedy + sampled, two sets of ``eval_episodes`` episodes per row; the run's output."""
        ev.phase("eval")
        ev_greedy, ev_sampled = self.evaluate(state)
        episodes = 2 * len(self.local_real) * self.config.eval_episodes
        ev.phase_end("eval", {"seconds": self.timing["eval_s"], "episodes": episodes})
        return TrainOutput(
            self.host(state.wm_params),
            self.host(state.agent_params),
            self.local_view(wm.hist),
            self.local_view(hist),
            self.local_view(wm.metrics),
            self.host(ev_greedy),
            self.host(ev_sampled),
        )

    # ------------------------------------------------------------------ accounting
    def env_steps(self, updates: int | None = None) -> int:
        """PPO env steps of this process's real rows (of ``updates`` updates; default all)."""
        return ppo_env_steps(self.config, len(self.local_real), updates)


def _check_configs(config: Config | Sequence[Config]) -> list[Config]:
    """The runner's configs, validated, sharing their static fields (else ``ValueError``)."""
    configs = [config] if isinstance(config, Config) else list(config)
    if not configs:
        raise ValueError("SeedRunner needs at least one config")
    for c in configs:
        c.validate()
    treedef = jax.tree.structure(configs[0])
    for c in configs[1:]:
        if jax.tree.structure(c) != treedef:
            raise ValueError("SeedRunner configs must share their static fields; one runner per group")
    return configs
