"""One greedy episode of a trained agent, recorded step by step (for the paper's Figs. 4-7).

``record_episodes(key, agent_params, wm_params, config, num_episodes)`` plays independent greedy
episodes (argmax, no epsilon, the latent of ``config.policy_latent``: ``agent.act_fn``'s step,
i.e. ``agent.forward``) for exactly ``max_steps`` = T steps with ``env.reset`` +
``env.step_env`` (no auto-reset), one jitted ``lax.scan`` vmapped over episodes, and keeps:
``pos`` [T + 1, 2] (the agent's cell before step t; row T after the last step), ``obs``
[T, N, N, C] (what step t's action responds to), ``action``, ``reward``, ``alive`` (still running
at t), ``u_enc``, ``u_dyn``, ``u_map`` (read *before* step t's write), ``u_total``, ``map_norm``
[T], and the dense ``neural_map.MapState`` right *after* step t's write: ``map_features``
[T, H, W, F], ``map_uncertainty`` [T, H, W] (start-relative frame, docs/design.md §3: map cell = grid cell
+ map_size // 2 - start).  After the episode ends nothing changes (``evaluate.scan_episodes``'s
masked scan); ``select_episode`` cuts one episode to its own length.  ``reconstruct(wm_params,
obs, config)``: the world model's reconstruction (encode with the latent mean, decode), Fig. 7.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from shwm_jax.core import agent, evaluate, world_model

__all__ = ["record_episodes", "select_episode", "pick_episode", "reconstruct", "record_greedy_episode"]


def _record(key, agent_params, wm_params, config, num_episodes: int, sampled: bool = False):
    env, params = config.make_env()
    act = agent.act_fn(agent_params, wm_params, config, sampled=sampled)
    carry0 = agent.carry_init(config)

    def one(key):
        k_reset, k_run = jax.random.split(key)
        obs, state = env.reset(k_reset, params)

        def observe(success, s: evaluate.Step):
            map_after = s.new_carry[0]
            success = success | (env.is_success(s.terminated, s.reward) & s.alive)
            rec = {
                "pos": s.state.agent_pos, "obs": s.obs, "action": s.action,
                "reward": jnp.where(s.alive, s.reward, 0.0), "terminated": s.terminated & s.alive,
                "alive": s.alive, "map_features": map_after.features,
                "map_uncertainty": map_after.uncertainty, **s.aux,
            }  # fmt: skip
            return success, rec

        keys = jax.random.split(k_run, params.max_steps)
        final, success, recs = evaluate.scan_episodes(
            act, env.step_env, params, obs, state, carry0, keys, jax.random.split, observe, jnp.bool_(False)
        )
        recs["pos"] = jnp.concatenate([recs["pos"], final.agent_pos[None]], axis=0)
        episode = {
            "start": state.start_pos,
            "goal": state.goal_pos,
            "walls": state.walls,
            "length": final.time,
            "optimal_length": final.episode_optimal_steps,
            "success": success,  # env.is_success on the ending step
        }
        return {**recs, **episode}

    return jax.vmap(one)(jax.random.split(key, num_episodes))


_record_jit = jax.jit(_record, static_argnames=("num_episodes", "sampled"))  # config: a pytree argument


def record_episodes(
    key, agent_params, wm_params, config, num_episodes: int = 4, sampled: bool = False
) -> dict[str, np.ndarray]:
    """``num_episodes`` recorded greedy episodes (``sampled=True``: actions drawn from pi, no epsilon,
    as ``agent.act_fn``); numpy arrays with a leading episode axis (module doc)."""
    if not isinstance(num_episodes, int) or num_episodes < 1:
        raise ValueError(f"num_episodes={num_episodes!r} is invalid; allowed: an integer >= 1")
    if not config.uses_world_model:
        raise ValueError(
            f"record_episodes records the neural map and U; the baseline {config.variant!r} has neither "
            "(allowed: a world-model variant)"
        )
    out = _record_jit(key, agent_params, wm_params, config, num_episodes, sampled)
    return jax.tree.map(np.asarray, jax.device_get(out))


def select_episode(rec: dict[str, np.ndarray], i: int) -> dict:
    """Episode ``i`` of ``record_episodes``'s output, cut to its own length T (``pos`` has T + 1 rows)."""
    t = int(rec["length"][i])
    out = {}
    for k, v in rec.items():
        v = v[i]
        if k == "pos":
            v = v[: t + 1]
        elif np.ndim(v) >= 1 and k not in ("start", "goal", "walls"):
            v = v[:t]
        out[k] = v
    out["index"] = int(i)
    out["success"] = bool(rec["success"][i])
    out["length"] = t
    out["optimal_length"] = int(rec["optimal_length"][i])
    out["return"] = float(np.sum(out["reward"]))
    return out


def pick_episode(rec: dict[str, np.ndarray]) -> int:
    """The first successful episode, else episode 0 (the choice is reported with the figures)."""
    hits = np.nonzero(rec["success"])[0]
    return int(hits[0]) if hits.size else 0


def map_offset(episode: dict, map_size: int) -> np.ndarray:
    """``(dr, dc)`` with ``map cell = grid cell + (dr, dc)`` (start-relative frame, docs/design.md §3)."""
    return np.asarray([map_size // 2, map_size // 2]) - np.asarray(episode["start"])


@jax.jit
def _reconstruct(wm_params, obs, config):
    latent = world_model.encode(wm_params, obs, config)  # latent mean (no sampling)
    return world_model.decode(wm_params, latent.z, obs.shape[-3:])


def reconstruct(wm_params, obs, config) -> np.ndarray:
    """Decoder(encode(obs)) with the latent mean z = [d; mu], for obs [K, N, N, C]."""
    return np.asarray(_reconstruct(wm_params, jnp.asarray(obs), config))


def record_greedy_episode(key, agent_params, wm_params, config, num_candidates: int = 4) -> dict:
    """Record ``num_candidates`` greedy episodes and return the first successful one (else the first),
    cut to its length, with ``"candidates"`` (how many were played) and ``"candidate_successes"``."""
    rec = record_episodes(key, agent_params, wm_params, config, num_candidates)
    ep = select_episode(rec, pick_episode(rec))
    ep["candidates"] = num_candidates
    ep["candidate_successes"] = int(np.sum(rec["success"]))
    return ep
