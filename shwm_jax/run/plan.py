"""A train run's plan: every config validated, the sweep's points and static groups, the seeds and
the run directory, before anything is written or a JAX backend starts.

``build_config`` is the one config builder (train, ``shwm_jax.run.experiments``, the benchmarks);
``make_plan`` turns checked ``cli.TrainArgs`` into a ``Plan``; ``group_plans`` splits it into the
``GroupPlan`` of each ``SeedRunner`` (its configs, seeds, checkpoint directory and fingerprint),
which the driver hands down to the runner.  Also where a plan's files go (``point_dir``,
``agent_dir``, ``checkpoint_dir``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple

from shwm_jax.core.config import HOST_ONLY_FIELDS, REFERENCE_POLICIES, VARIANTS, Config, get_preset
from shwm_jax.run import checkpoint, saved_agent, sweep
from shwm_jax.run.errors import fail


def build_config(
    preset: str,
    variant: str,
    env: str,
    eval_episodes: int | None = None,
    *,
    base: dict | None = None,
    overrides: dict | None = None,
) -> Config:
    """The one config builder: preset (``env``, ``base`` fields, ``eval_episodes``) -> variant (and the
    numbers it implies) -> ``overrides`` -> ``Config.validate``.

    ``train`` passes its ``--set`` values and sweep assignment as ``overrides`` (they win over the
    variant's numbers); ``shwm_jax.run.experiments`` passes the directory's ``--set`` values as
    ``base`` (applied to the preset before each variant's switch) and an ``--append`` row's own
    ones as ``overrides``.  Raises ``ValueError`` with a one-line message naming the field, the
    value and what is allowed.
    """
    if variant in REFERENCE_POLICIES:
        raise ValueError(
            f"--variant {variant!r} is a reference policy; it is always reported beside the agent. "
            f"Allowed variants: {', '.join(VARIANTS)}"
        )
    if variant not in VARIANTS:
        raise ValueError(f"--variant {variant!r} is not a variant; allowed: {', '.join(VARIANTS)}")
    fields = {"env_id": env, **(base or {})}
    if eval_episodes is not None:
        fields["eval_episodes"] = eval_episodes
    cfg = get_preset(preset, **fields).for_variant(variant)
    if overrides:
        cfg = cfg.replace(**overrides)
    return cfg.validate()


def point_config(args, overrides: dict | None = None, assign: dict | None = None) -> Config:
    """The config of one point of a train plan: ``build_config`` with ``--set`` (``overrides``) and the
    sweep ``assign``ment, whose ``variant`` and ``env_id`` (if any) replace ``--variant``/``--env``."""
    merged = {**(overrides or {}), **(assign or {})}
    variant = merged.pop("variant", args.variant)
    env = merged.pop("env_id", args.env)
    return build_config(args.preset, variant, env, args.eval_episodes, overrides=merged)


class Plan(NamedTuple):
    args: Any  # cli.TrainArgs
    seeds: list[int]
    points: list  # sweep.Point
    configs: list  # Config per point
    groups: list[list[int]]  # point indices per static group
    out: Path
    is_sweep: bool


class GroupPlan(NamedTuple):
    """One static group of a plan: what its ``SeedRunner`` runs and where its checkpoints go."""

    index: int
    points: list[int]  # plan point indices (the runner's rows are point-major over them)
    configs: list[Config]
    seeds: list[int]
    checkpoint_dir: Path
    label: str  # "[group g/G]" with several groups, else ""


def plan_rows(plan: Plan) -> int:
    """The most rows (sweep points x seeds) one ``SeedRunner`` of the plan shards over the devices."""
    return max(len(g) for g in plan.groups) * len(plan.seeds)


def make_plan(args) -> Plan:
    """Validate every config and choose the run directory; writes nothing and starts no JAX backend.

    ``args``: checked ``cli.TrainArgs`` (``cli.parse_train_args``)."""
    try:
        overrides = sweep.parse_set(args.overrides)
        axes = sweep.parse_sweep(args.sweep)
    except sweep.SweepError as e:
        fail(str(e))
    pts = sweep.points(axes)
    configs = []
    for p in pts:
        try:
            configs.append(point_config(args, overrides, p.assign))
        except ValueError as e:
            fail(f"{e}" + (f" (in sweep point {p.label})" if p.label else ""))
    seeds = list(range(args.seed, args.seed + args.num_seeds))
    out = Path(args.resume) if args.resume else choose_run_dir(args)
    return Plan(args, seeds, pts, configs, sweep.groups(configs), out, bool(axes))


def group_plans(plan: Plan) -> list[GroupPlan]:
    """The ``GroupPlan`` of every static group of ``plan``, in run order."""
    n = len(plan.groups)
    return [
        GroupPlan(
            g,
            list(group),
            [plan.configs[i] for i in group],
            plan.seeds,
            checkpoint_dir(plan, g),
            f"[group {g + 1}/{n}]" if n > 1 else "",
        )
        for g, group in enumerate(plan.groups)
    ]


def choose_run_dir(args) -> Path:
    if args.process_id > 0:  # process 0 checks (and creates) the directory; the others follow it
        return Path(args.out)
    if args.out is not None:
        out = Path(args.out)
        if out.exists() and not out.is_dir():
            fail(f"--out {out} exists and is not a directory; allowed: a new or empty directory")
        if out.exists() and any(out.iterdir()) and not args.overwrite:
            fail(f"run directory {out} exists; pass --overwrite to write into it, or choose another --out")
        return out
    base = Path("runs") / f"{args.preset}-{args.variant}-{args.env}"
    out, k = base, 1
    while out.exists():
        out = base.with_name(f"{base.name}-{k}")
        k += 1
    return out


def run_fingerprint(plan: Plan, group: list[int], code_version: str | None = None) -> str:
    """Checkpoint fingerprint of one group: its configs (less ``config.HOST_ONLY_FIELDS``, which change
    no number and so may differ on ``--resume``), the seeds, the sweep assignments and the code version
    (``checkpoint.code_version()``, or ``code_version`` if given: ``TestHooks.code_version``, so that
    tests running beside edits of the source tree can resume their own checkpoints)."""
    version = code_version or checkpoint.code_version()
    payload = {
        "configs": [
            {k: v for k, v in plan.configs[i].to_dict().items() if k not in HOST_ONLY_FIELDS} for i in group
        ],
        "seeds": plan.seeds,
        "points": [plan.points[i].assign for i in group],
    }
    return checkpoint.fingerprint(payload, version)


def checkpoint_dir(plan: Plan, g: int) -> Path:
    """Where group ``g`` checkpoints: ``<run>/checkpoints``, or ``<run>/checkpoints/group-<g>``."""
    d = plan.out / "checkpoints"
    return d / f"group-{g}" if len(plan.groups) > 1 else d


def point_dir(plan: Plan, point: int) -> Path:
    """The directory of a point's files: the run directory, or ``<run>/points/<p>`` in a sweep."""
    return plan.out / "points" / plan.points[point].dirname if plan.is_sweep else plan.out


def agent_dir(plan: Plan, point: int) -> Path:
    """Where the saved agent of a point goes: ``<run>/agent``, or ``<run>/points/<p>/agent`` in a sweep."""
    return point_dir(plan, point) / saved_agent.AGENT_DIR
