"""The uncertainty bonus of phase 3 in three forms (``Config.bonus``; docs/design.md §3,
docs/design-choices.md, "The bonus's form").

* ``"eq27"`` (the default, the paper's Eq. 27): the per-step reward r_t + eta * U_total_t.  Every
  term is >= 0, so with gamma = 0.99 an episode that goes on is worth up to eta * U / (1 - gamma) =
  100 * eta * U more than one that ends: the bonus pays for staying alive, and reaching a goal that
  ends the episode forfeits it (``eq27_rewards``).
* ``"potential"``: potential-based shaping (Ng, Harada & Russell 1999, "Policy invariance under
  reward transformations"), F_t = eta * (gamma * Phi(s_{t+1}) - Phi(s_t)) with Phi = U_total, added
  to r_t (``potential_shaping``).  Phi(s_{t+1}) = 0 after a termination (Grzes 2017, "Reward shaping
  in episodic reinforcement learning": in an episodic task the potential of the terminal state must
  be 0, else the shaping changes which policy is optimal), so over a terminated episode the
  discounted shaping sum telescopes to -eta * Phi(s_0), whatever the policy did.  Where the episode
  goes on within the segment Phi(s_{t+1}) is the next step's U_total; after a truncation and at the
  segment end the next U_total is not at hand (it is the next segment's, or that of a pre-reset
  observation whose map read the rollout does not make) and Phi(s_t) stands in for it
  (``next_potential``), i.e. F_t = -eta * (1 - gamma) * Phi(s_t) there.
* ``"non-episodic"``: the intrinsic return of RND (Burda, Edwards, Storkey & Klimov 2018,
  "Exploration by random network distillation"): the intrinsic reward U_total_t divided by a running
  std of the never-reset discounted intrinsic return (RND's reward forward filter and running
  mean/std, ``IntStats``, ``intrinsic_rewards``), learned by a second value head (``agent``'s
  ``value_int``) with a GAE that neither a termination nor a truncation cuts (discount
  ``int_discount``); the advantage is A_ext + eta * A_int (``ppo.update``).  Ending an episode then
  does not end the intrinsic return, so the bonus cannot pay for staying alive.  The baseline
  ``ppo-gru-rnd`` (``shwm_jax.core.rnd``) passes RND's own intrinsic reward, the predictor's
  error, through the same normalisation.
* ``"map-gain"`` (not in the paper): an episodic information gain of the neural map, r_t + eta * g_t
  with g_t = U(c_t) before step t's write minus after it, at the cell c_t the step writes (Eq. 18:
  g_t = (1 - beta) (U(c_t) - u_t)).  U decays with visits within an episode and the map starts
  fresh with each episode, so a first visit pays most (U = 1 before it), a revisit less (geometric in
  beta), and the gains of one cell telescope: an episode earns at most sum_cells (1 - U_end) <= the
  map's initial uncertainty (its cell count), however long it lasts; a policy that circles visited
  cells earns ~0 (``map_gain_rewards``).  It rewards what this episode has not seen yet, as
  episodic novelty does (E3B, NovelD's episodic restriction), which a frozen world model's
  U_enc and U_dyn cannot.

Pure functions of time-major [T, E] arrays; the forward filter is a ``lax.scan`` over T.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct

from shwm_jax.core.config import INTRINSIC_FORMS, Config


def eq27_rewards(reward: jax.Array, u_total: jax.Array, eta) -> jax.Array:
    """Eq. 27: r_t + eta * U_total_t (the paper's bonus; the exact expression ``ppo.update`` used)."""
    return reward + eta * u_total


def next_potential(u_total: jax.Array, terminated: jax.Array, truncated: jax.Array) -> jax.Array:
    """Phi(s_{t+1}) [T, E] with Phi = U_total: 0 after a termination; the next step's U_total where
    the episode goes on within the segment; Phi(s_t) (a stand-in) after a truncation and at the
    segment end, where the next U_total is not at hand."""
    nxt = jnp.concatenate([u_total[1:], u_total[-1:]], axis=0)  # the segment end: Phi(s_t) itself
    nxt = jnp.where(truncated, u_total, nxt)
    return jnp.where(terminated, jnp.zeros_like(nxt), nxt)


def potential_shaping(u_total, terminated, truncated, eta, discount) -> jax.Array:
    """F_t = eta * (gamma * Phi(s_{t+1}) - Phi(s_t)), Phi = U_total (Ng et al. 1999; Phi(s_{t+1}) of
    ``next_potential``).  Over a terminated episode sum_t gamma^t F_t = -eta * Phi(s_0)."""
    return eta * (discount * next_potential(u_total, terminated, truncated) - u_total)


def map_gain_rewards(reward, map_gain, eta) -> jax.Array:
    """r_t + eta * g_t, g_t the write's drop of the map's uncertainty at the agent's cell."""
    return reward + eta * map_gain


def episodic_rewards(reward, u_total, terminated, truncated, config: Config, map_gain=None) -> jax.Array:
    """The rewards of the (extrinsic) GAE: Eq. 27's r + eta * U_total, r + F (``"potential"``),
    r + eta * g (``"map-gain"``, ``map_gain`` [T, E] required) or r alone (``"non-episodic"``: its
    bonus is the intrinsic return, ``intrinsic_rewards``)."""
    if config.bonus == "map-gain":
        if map_gain is None:
            raise ValueError("Config.bonus='map-gain' needs the map's gains (ppo.Transition.map_gain)")
        return map_gain_rewards(reward, map_gain, config.eta)
    if config.bonus == "potential":
        return reward + potential_shaping(u_total, terminated, truncated, config.eta, config.discount)
    if config.bonus in INTRINSIC_FORMS:
        return reward
    return eq27_rewards(reward, u_total, config.eta)


# --------------------------------------------------------------------- the non-episodic form
@struct.dataclass
class IntStats:
    """RND's normalisation state, carried in ``ppo.PPOState.int_stats`` across updates (never reset).

    ``rff`` [E]: the reward forward filter, the discounted intrinsic return of each env's stream of
    steps so far (rff_t = int_discount * rff_{t-1} + U_total_t); ``count``, ``mean``, ``var``: the
    running moments of every rff value seen (Chan et al.'s parallel update, population variance)."""

    rff: jax.Array
    count: jax.Array
    mean: jax.Array
    var: jax.Array


def init_int_stats(num_envs: int) -> IntStats:
    """No step seen: rff = 0, count = 0 (the first batch's moments replace mean and var)."""
    return IntStats(jnp.zeros((num_envs,)), jnp.float32(0.0), jnp.float32(0.0), jnp.float32(1.0))


def update_moments(count, mean, var, x: jax.Array, axis=None):
    """(count, mean, var) of the values seen so far and of the batch ``x`` together: Chan, Golub &
    LeVeque's parallel combination, as RND's ``RunningMeanStd``; with count = 0 the batch's own
    moments.  ``axis=None``: scalar moments of all of ``x``'s elements; a tuple of axes: moments per
    entry of the others (RND's observation normalisation, ``rnd.update_obs_moments``), ``count``
    the number of samples along ``axis``."""
    n = jnp.asarray(x.size if axis is None else math.prod(x.shape[a] for a in axis), jnp.float32)
    b_mean = jnp.mean(x, axis=axis)
    b_var = jnp.var(x, axis=axis)
    tot = count + n
    delta = b_mean - mean
    new_mean = mean + delta * n / tot
    m2 = var * count + b_var * n + delta**2 * count * n / tot
    return tot, new_mean, m2 / tot


def forward_filter(rff: jax.Array, u_total: jax.Array, discount) -> jax.Array:
    """rff_t = discount * rff_{t-1} + U_total_t over a segment [T, E] from ``rff`` [E] (RND's
    ``RewardForwardFilter``; no episode boundary resets it).  Returns rff_t [T, E]."""

    def step(acc, u):
        acc = acc * discount + u
        return acc, acc

    return jax.lax.scan(step, rff, u_total)[1]


INT_STD_FLOOR = 1e-8  # var floor of the normalisation (a constant stream of U_total has var 0)


def intrinsic_rewards(stats: IntStats, u_total: jax.Array, discount) -> tuple[IntStats, jax.Array]:
    """RND's intrinsic reward: U_total_t / std of the discounted intrinsic return, the running
    moments updated with this segment's forward-filter values first (as RND does).  Returns the
    new ``IntStats`` and the rewards [T, E]."""
    rff = forward_filter(stats.rff, u_total, discount)
    count, mean, var = update_moments(stats.count, stats.mean, stats.var, rff)
    new = IntStats(rff[-1], count, mean, var)
    return new, u_total / jnp.sqrt(jnp.maximum(var, INT_STD_FLOOR))
