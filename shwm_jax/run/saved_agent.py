"""Saved agents: the ``agent/`` directory of a run directory, and ``load_run``.

Every ``train.py`` run ends by writing every seed's final ``PPOState.agent_params`` and
``PPOState.wm_params`` with ``shwm_jax.run.checkpoint.Checkpointer``: ``<run>/agent/0/state/``
holds ``{"agent_params", "wm_params"}``, every leaf float32 with a leading seed axis (the order of
config.json's "seeds"); ``<run>/agent/0/meta/`` the format, fingerprint, the arrays' sha256 and meta.  A
sweep writes one per point (``<run>/points/<NNN-key=value...>/agent/``), none at its root.

    run = load_run("runs/full-shwm-nm-GridNav-Paper-8x8")
    run.config, run.seeds                  # Config, [0, 1, 2, 3, 4]
    run.agent_params, run.wm_params        # pytrees, leading axis = seed: ready for jax.vmap
    agent0, wm0 = run.params(seed=0)       # one seed's parameters

The fingerprint hashes the sibling config.json's config and seeds and ``AGENT_FORMAT``;
``load_run`` refuses anything else with one line (``AgentLoadError``).  Layout and refusals in
full: docs/design-choices.md, "shwm_jax.run.saved_agent".
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np

from shwm_jax.core.config import Config
from shwm_jax.run import checkpoint

__all__ = ["AGENT_FORMAT", "AgentLoadError", "SavedRun", "agent_fingerprint", "load_run", "save_agent"]

AGENT_FORMAT = 1
AGENT_DIR = "agent"


class AgentLoadError(ValueError):
    """A run's saved agent cannot be loaded; the one-line message names the directory and the problem."""


class SavedRun(NamedTuple):
    """What ``load_run`` returns: the config, the seeds and the per-seed parameters (leading axis = seed)."""

    run_dir: Path
    config: Config
    seeds: list[int]
    agent_params: Any
    wm_params: Any
    meta: dict

    def index(self, seed: int) -> int:
        """Position of ``seed`` along the parameters' leading axis (``AgentLoadError`` if absent)."""
        if seed not in self.seeds:
            raise AgentLoadError(f"seed {seed} is not in {self.run_dir}; allowed: one of {self.seeds}")
        return self.seeds.index(seed)

    def params(self, seed: int | None = None) -> tuple[Any, Any]:
        """``(agent_params, wm_params)`` of one seed (default: the first)."""
        i = 0 if seed is None else self.index(int(seed))
        take = lambda t: jax.tree.map(lambda x: x[i], t)  # noqa: E731
        return take(self.agent_params), take(self.wm_params)


def agent_fingerprint(config_dict: dict, seeds) -> str:
    """The ``Checkpointer`` fingerprint of an ``agent/``: config, seeds and ``AGENT_FORMAT``."""
    if isinstance(config_dict, Config):
        config_dict = config_dict.to_dict()
    return checkpoint.fingerprint(
        {"config": config_dict, "seeds": [int(s) for s in seeds]}, f"shwm-agent/{AGENT_FORMAT}"
    )


def params_like(config: Config, num_seeds: int) -> dict:
    """``jax.ShapeDtypeStruct`` tree of ``{"agent_params", "wm_params"}`` with a leading seed axis,
    as this code's networks build them for ``config`` (nothing is computed)."""
    from shwm_jax.core import agent, world_model

    obs_shape = config.env_params.obs_shape

    def init(key):
        return {
            "agent_params": agent.init_agent_params(key, config),
            # a baseline (docs/design.md §6) has no world model
            "wm_params": world_model.init_world_model(key, config, obs_shape)
            if config.uses_world_model
            else {},
        }

    shapes = jax.eval_shape(init, jax.random.PRNGKey(0))
    return jax.tree.map(lambda s: jax.ShapeDtypeStruct((num_seeds, *s.shape), s.dtype), shapes)


def save_agent(
    directory, config: Config, seeds, agent_params, wm_params, *, meta: dict | None = None
) -> Path:
    """Write ``directory`` (a run's ``agent/``): the parameters of every seed, leading axis = seed.

    An existing ``directory`` is replaced (a resumed or overwritten run saves its agent again).  In a
    multi-process run call this from process 0 only.  Raises ``checkpoint.CheckpointError`` if the
    save fails, ``ValueError`` if a leaf's leading axis is not ``len(seeds)``.
    """
    from shwm_jax.run import sharding

    seeds = [int(s) for s in seeds]
    tree = {"agent_params": agent_params, "wm_params": wm_params}
    tree = jax.tree.map(lambda x: np.asarray(jax.device_get(x)), tree)
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        if leaf.ndim < 1 or leaf.shape[0] != len(seeds):
            raise ValueError(
                f"save_agent: leaf {jax.tree_util.keystr(path)} has shape {leaf.shape}; "
                f"allowed: a leading seed axis of length {len(seeds)}"
            )
    directory = Path(directory)
    if directory.exists():
        shutil.rmtree(directory)
    body = {
        "agent_format": AGENT_FORMAT,
        "config": config.to_dict(),
        "seeds": seeds,
        "env": config.env_id,
        "variant": config.variant,
        "preset": config.preset,
        "code_version": checkpoint.code_version(),
        **(meta or {}),
    }
    ck = sharding.checkpointer(directory, fingerprint=agent_fingerprint(config, seeds), max_to_keep=1)
    try:
        ck.save(0, tree, meta=body)
    finally:
        ck.close()
    return directory


# --------------------------------------------------------------------------- loading
def _run_config(run: Path) -> tuple[dict, list[int]]:
    path = run / "config.json"
    if not run.is_dir():
        raise AgentLoadError(f"{run} is not a directory; allowed: a run directory written by train.py")
    try:
        body = json.loads(path.read_text())
        cfg, seeds = body["config"], [int(s) for s in body["seeds"]]
    except FileNotFoundError:
        raise AgentLoadError(
            f"{run} has no config.json; allowed: a run directory written by train.py"
        ) from None
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise AgentLoadError(
            f"{path} cannot be read ({type(e).__name__}: {e}); allowed: an intact run directory"
        ) from None
    if "sweep" in body:
        points = [p["dir"] for p in body["sweep"]]
        raise AgentLoadError(
            f"{run} is a sweep of {len(points)} points, each with its own agent; load one of them, "
            f"e.g. {run / points[0]}"
        )
    return cfg, seeds


def _where(run: Path) -> Path:
    return run / AGENT_DIR


def load_run(run_dir) -> SavedRun:
    """Load the saved agent of a run directory (or of a sweep point directory); see the module doc.

    ``run_dir`` may also name the ``agent/`` directory itself.  Raises ``AgentLoadError``.
    """
    run = Path(run_dir)
    if run.name == AGENT_DIR and (run.parent / "config.json").is_file():
        run = run.parent
    cfg_dict, seeds = _run_config(run)
    try:
        config = Config.from_dict(cfg_dict).validate()
    except (TypeError, ValueError) as e:
        raise AgentLoadError(
            f"{run / 'config.json'} holds a config this code does not accept ({e}); "
            "it was written by an incompatible code version"
        ) from None
    where = _where(run)
    if not where.is_dir():
        raise AgentLoadError(
            f"{run} has no saved agent ({AGENT_DIR}/ is missing: the run did not finish, or was made before "
            "train.py saved agents); train it again"
        )
    ck = checkpoint.Checkpointer(where, fingerprint=agent_fingerprint(cfg_dict, seeds))
    try:
        try:
            steps = ck.all_steps()
        except checkpoint.CheckpointError as e:
            raise AgentLoadError(f"{where} is corrupt: {e}") from None
        if not steps:
            raise AgentLoadError(
                f"{where} holds no finished save (the run was stopped while saving it); resume the run "
                f"with: python train.py --resume {run}"
            )
        try:
            record = ck.read_record()
        except checkpoint.CheckpointError:
            raise AgentLoadError(f"{where} is corrupt or truncated: its metadata cannot be read") from None
        meta = record.get("meta") or {}
        fmt = meta.get("agent_format")
        if fmt != AGENT_FORMAT or record.get("format") != checkpoint.FORMAT_VERSION:
            raise AgentLoadError(
                f"{where} was saved by an incompatible code version (agent format {fmt!r}, checkpoint "
                f"format {record.get('format')!r}; this code reads {AGENT_FORMAT} and "
                f"{checkpoint.FORMAT_VERSION}); load it with the code that saved it, or train again"
            )
        if record.get("fingerprint") != ck.fingerprint:
            raise AgentLoadError(
                f"{where} does not belong to {run / 'config.json'} (it was saved for another config or "
                "seed list); keep every run's agent/ next to its own config.json"
            )
        like = params_like(config, len(seeds))
        try:
            problem = ck.mismatch(like)  # another tree, shape or dtype than this code's networks
            if problem is not None:
                raise AgentLoadError(
                    f"{where} was saved by an incompatible code version: {problem}; train again"
                )
            tree, _ = ck.restore(like)
        except checkpoint.CheckpointError as e:
            raise AgentLoadError(f"{where} is corrupt or truncated: {_short(e)}") from None
    finally:
        ck.close()
    return SavedRun(run, config, seeds, tree["agent_params"], tree["wm_params"], meta)


def _short(e: Exception) -> str:
    text = " ".join(str(e).split())
    return text.split("; delete ")[0]  # drop the Checkpointer's "delete <step> to fall back" hint
