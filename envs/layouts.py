"""Wall layouts for GridNav (docs/design.md §2).

Every layout returns a boolean ``walls[N, N]`` whose border is always wall, plus a
boolean mask of cells a start or goal may be drawn from.  All functions are pure and
jittable; the layout *name* is static (it selects Python code), the obstacle density is
a traced number.

* ``empty``      -- border only (the paper's environment, §3.3.1).
* ``four_rooms`` -- a cross of inner walls through the centre with one door at a random
  position in each of its four segments, so every free cell is reachable.
* ``obstacles``  -- each interior cell is a wall with probability ``obstacle_density``;
  the goal is drawn only among cells reachable from the start (see ``grid_nav``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

LAYOUTS = ("empty", "four_rooms", "obstacles")


def border_walls(size: int) -> jax.Array:
    """bool[N, N] with the outer ring set."""
    idx = jnp.arange(size)
    edge = (idx == 0) | (idx == size - 1)
    return edge[:, None] | edge[None, :]


def has_inner_walls(layout: str) -> bool:
    """Whether the observation carries a wall channel (docs/design.md §2: only with inner walls)."""
    return layout != "empty"


def four_rooms_walls(key: jax.Array, size: int) -> jax.Array:
    """A cross of walls at row/col ``size // 2`` with one random door per segment."""
    mid = size // 2
    walls = border_walls(size)
    walls = walls.at[mid, :].set(True).at[:, mid].set(True)
    k1, k2, k3, k4 = jax.random.split(key, 4)
    # Segments of the cross: interior cells [1, mid) and (mid, size-1).
    lo = jax.random.randint(k1, (), 1, mid)  # door in row `mid`, left segment (column)
    hi = jax.random.randint(k2, (), mid + 1, size - 1)  # row `mid`, right segment
    up = jax.random.randint(k3, (), 1, mid)  # door in column `mid`, upper segment (row)
    dn = jax.random.randint(k4, (), mid + 1, size - 1)  # column `mid`, lower segment
    walls = walls.at[mid, lo].set(False).at[mid, hi].set(False)
    walls = walls.at[up, mid].set(False).at[dn, mid].set(False)
    return walls


def four_rooms_distance(walls: jax.Array, a: jax.Array, b: jax.Array) -> jax.Array:
    """Shortest-path length (int32) from cell ``a`` to cell ``b`` on a ``four_rooms`` layout, in
    closed form: within a room (an empty rectangle) it is the Manhattan distance, between rooms the
    cheapest way round the ring of rooms through the doors (each leg Manhattan).  Equals
    ``distance_map(walls, b)[a]`` (tested) without its BFS sweeps."""
    n = walls.shape[0]
    mid = n // 2
    idx = jnp.arange(n)
    row, col = ~walls[mid], ~walls[:, mid]
    lo, hi = jnp.argmax(row & (idx < mid)), jnp.argmax(row & (idx > mid))
    up, dn = jnp.argmax(col & (idx < mid)), jnp.argmax(col & (idx > mid))
    # rooms in ring order TL, TR, BR, BL; door k joins room k and room k + 1 (mod 4)
    doors = jnp.stack(
        [jnp.stack([up, mid]), jnp.stack([mid, hi]), jnp.stack([dn, mid]), jnp.stack([mid, lo])]
    )
    doors = doors.astype(jnp.int32)

    def rooms_of(x):  # bool[4]: the rooms the cell opens into (a door cell: two)
        r, c = x[0], x[1]
        inside = jnp.stack(
            [(r < mid) & (c < mid), (r < mid) & (c > mid), (r > mid) & (c > mid), (r > mid) & (c < mid)]
        )
        door = jnp.all(doors == x[None, :], axis=1)
        return inside | door | jnp.roll(door, 1)

    def l1(p, q):
        return jnp.sum(jnp.abs(p - q))

    def via(p, q, ks):  # p -> doors ks in order -> q
        pts = [p] + [doors[k] for k in ks] + [q]
        return sum(l1(u, v) for u, v in zip(pts[:-1], pts[1:], strict=True))

    in_a, in_b = rooms_of(a), rooms_of(b)
    best = jnp.int32(n * n)
    for ra in range(4):
        for rb in range(4):
            if ra == rb:
                cost = l1(a, b)
            else:
                cw = [(ra + i) % 4 for i in range((rb - ra) % 4)]
                ccw = [(ra - 1 - i) % 4 for i in range((ra - rb) % 4)]
                cost = jnp.minimum(via(a, b, cw), via(a, b, ccw))
            best = jnp.where(in_a[ra] & in_b[rb], jnp.minimum(best, cost), best)
    return best.astype(jnp.int32)


def obstacle_walls(key: jax.Array, size: int, density: jax.Array) -> jax.Array:
    """Border plus i.i.d. interior obstacles with probability ``density``."""
    inner = jax.random.uniform(key, (size, size)) < density
    return border_walls(size) | inner


def make_walls(key: jax.Array, size: int, layout: str, density: jax.Array) -> jax.Array:
    """Dispatch on the (static) layout name."""
    if layout == "empty":
        return border_walls(size)
    if layout == "four_rooms":
        return four_rooms_walls(key, size)
    if layout == "obstacles":
        return obstacle_walls(key, size, density)
    raise ValueError(f"layout={layout!r} is not a layout; allowed: {', '.join(LAYOUTS)}")


def distance_map(walls: jax.Array, target: jax.Array) -> jax.Array:
    """Breadth-first-search distance (int32[N, N]) from every cell to ``target``.

    Jittable: a ``lax.while_loop`` of 4-neighbour relaxations that stops once no
    distance changes (at most N*N sweeps).  Walls and unreachable cells get a large
    sentinel ``N*N``.
    """
    n = walls.shape[0]
    inf = jnp.int32(n * n)
    dist = jnp.full(walls.shape, inf, jnp.int32).at[target[0], target[1]].set(0)

    def relax(d):
        pad = jnp.pad(d, 1, constant_values=inf)
        nb = jnp.minimum(
            jnp.minimum(pad[:-2, 1:-1], pad[2:, 1:-1]), jnp.minimum(pad[1:-1, :-2], pad[1:-1, 2:])
        )
        new = jnp.minimum(d, nb + 1)
        return jnp.where(walls, inf, new)

    def cond(carry):
        d, prev_changed, i = carry
        return prev_changed & (i < n * n)

    def body(carry):
        d, _, i = carry
        new = relax(d)
        return new, jnp.any(new != d), i + 1

    dist, _, _ = jax.lax.while_loop(cond, body, (dist, jnp.bool_(True), jnp.int32(0)))
    return dist
