"""Pure-JAX GridNav environments (DESIGN §2) and their gymnasium adapter.

    env, params = envs.make("GridNav-Paper-8x8")

Importing ``envs`` also registers the gymnasium ids ``shwm/<preset>-v0`` (string entry
points, so it costs only gymnasium's ~0.1 s import; see docs/design-choices.md, envs.gym_adapter).
"""

from __future__ import annotations

import dataclasses

from envs.grid_nav import NUM_ACTIONS, EnvParams, EnvState, GridNav
from envs.policies import REFERENCE_POLICIES, oracle_policy, random_policy

PRESETS: dict[str, EnvParams] = {
    # The paper's environment (§3.3.1): 8x8 with a wall border, full view, no slip.
    "GridNav-Paper-8x8": EnvParams(size=8, max_steps=50, view_radius=None, layout="empty"),
    # Partial observability: the goal is visible only inside a 3x3 window; 10% slip.
    "GridNav-PO-8x8": EnvParams(size=8, max_steps=50, view_radius=1, layout="empty", slip_prob=0.1),
    # Four rooms with random doors, 5x5 view window, 5% slip.
    "GridNav-Rooms-13x13": EnvParams(
        size=13, max_steps=100, view_radius=2, layout="four_rooms", slip_prob=0.05
    ),
}


def make(name: str, **overrides) -> tuple[GridNav, EnvParams]:
    """Return ``(env, params)`` for a preset; keyword overrides replace fields of its params."""
    if name not in PRESETS:
        raise ValueError(f"unknown environment {name!r}; allowed presets: {', '.join(PRESETS)}")
    params = PRESETS[name]
    if overrides:
        unknown = set(overrides) - {f.name for f in dataclasses.fields(EnvParams)}
        if unknown:
            raise ValueError(
                f"unknown EnvParams field(s) {sorted(unknown)}; allowed: "
                f"{', '.join(f.name for f in dataclasses.fields(EnvParams))}"
            )
        params = params.replace(**overrides)
    return GridNav(), params


def register_gymnasium() -> list[str]:
    """Register every preset as ``shwm/<preset>-v0`` (idempotent); return the ids.

    ``import envs`` already calls this (string entry points only, so it is cheap); call it
    again after adding a preset to ``PRESETS``.
    """
    from envs.gym_adapter import register_all

    return register_all()


__all__ = [
    "NUM_ACTIONS",
    "PRESETS",
    "REFERENCE_POLICIES",
    "EnvParams",
    "EnvState",
    "GridNav",
    "make",
    "oracle_policy",
    "random_policy",
    "register_gymnasium",
]

# `gym.make("shwm/GridNav-Paper-8x8-v0")` works after `import envs`.
register_gymnasium()
