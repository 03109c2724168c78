"""Phase 1 data: random-policy episodes, the split by episode, masks, minibatch orders."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shwm_jax import get_preset
from shwm_jax.core import data

CFG = get_preset("smoke", collect_episodes=40)


@pytest.fixture(scope="module")
def ds():
    return jax.tree.map(np.asarray, data.collect(jax.random.PRNGKey(3), CFG))


def test_shapes_and_dtypes(ds):
    e, t = 40, 50
    assert ds.obs.shape == ds.next_obs.shape == (e, t, 8, 8, 3) and ds.obs.dtype == np.float32
    assert ds.action.shape == ds.reward.shape == ds.mask.shape == ds.done.shape == (e, t)
    assert ds.pos.shape == ds.next_pos.shape == (e, t, 2)
    assert ds.start_pos.shape == ds.goal_pos.shape == (e, 2)
    assert ds.length.shape == ds.split.shape == (e,)
    assert ds.action.dtype == np.int32 and ds.split.dtype == np.int8 and ds.mask.dtype == np.bool_


def test_split_by_episode(ds):
    n_train, n_val, n_test = data.split_sizes(CFG)
    assert (n_train, n_val, n_test) == (28, 6, 6)
    assert np.bincount(ds.split, minlength=3).tolist() == [n_train, n_val, n_test]
    seen = []
    for name in ("train", "val", "test"):
        part = data.split_episodes(jax.tree.map(jnp.asarray, ds), name, CFG)
        assert part.mask.shape[0] == data.split_sizes(CFG)[data.SPLITS[name]]
        assert np.all(np.asarray(part.split) == data.SPLITS[name])
        # identify episodes by their (start, goal, first observation)
        seen.append(
            {
                (tuple(s), tuple(g), o.tobytes())
                for s, g, o in zip(
                    np.asarray(part.start_pos),
                    np.asarray(part.goal_pos),
                    np.asarray(part.obs[:, 0]),
                    strict=True,
                )
            }
        )
    assert sum(len(s) for s in seen) == 40
    assert not (seen[0] & seen[1]) and not (seen[0] & seen[2]) and not (seen[1] & seen[2])
    # a different key permutes the assignment
    other = np.asarray(data.collect(jax.random.PRNGKey(4), CFG).split)
    assert not np.array_equal(other, ds.split)


def test_mask_is_a_prefix_and_padding_is_zero(ds):
    t = np.arange(50)
    np.testing.assert_array_equal(ds.mask, t[None, :] < ds.length[:, None])
    assert ds.length.min() >= 1
    pad = ~ds.mask
    for name in ("obs", "next_obs", "reward", "action", "pos", "next_pos", "done"):
        x = getattr(ds, name)
        assert not np.any(x[pad]), name
    # exactly one done per episode, at its last valid step
    np.testing.assert_array_equal(ds.done.sum(1), np.ones(40))
    np.testing.assert_array_equal(ds.done[np.arange(40), ds.length - 1], np.ones(40, bool))
    # termination <=> the goal reward; truncation at max_steps otherwise
    term = ds.terminated[np.arange(40), ds.length - 1]
    assert term[ds.length < 50].all()  # shorter than max_steps only by reaching the goal
    assert ds.terminated.sum() == term.sum()  # terminated only on the last step
    np.testing.assert_allclose(ds.reward[ds.terminated], 10.0)
    np.testing.assert_allclose(ds.reward[ds.mask & ~ds.terminated], -0.01)


def test_transitions_are_consistent(ds):
    for e in range(40):
        n = ds.length[e]
        # o_{t+1} of a step is o_t of the next step (what pretrain.encode_split relies on)
        np.testing.assert_array_equal(ds.next_obs[e, : n - 1], ds.obs[e, 1:n])
        np.testing.assert_array_equal(ds.pos[e, 1:n], ds.next_pos[e, : n - 1])
        np.testing.assert_array_equal(ds.pos[e, 0], ds.start_pos[e])
        # the agent channel is the one-hot of pos; the goal channel of goal_pos
        agent = np.argwhere(ds.obs[e, :n, :, :, 0] == 1.0)
        np.testing.assert_array_equal(agent[:, 1:], ds.pos[e, :n])
        assert np.all(ds.obs[e, :n, ds.goal_pos[e, 0], ds.goal_pos[e, 1], 1] == 1.0)
        assert np.all(np.abs(ds.next_pos[e, :n] - ds.pos[e, :n]).sum(-1) <= 1)
    noise = ds.obs[ds.mask][..., 2]
    assert noise.min() >= 0.0 and noise.max() <= 0.1 and noise.std() > 0.01


def test_final_obs_and_next_step_values(ds):
    dsj = jax.tree.map(jnp.asarray, ds)
    fin = np.asarray(data.final_obs(dsj))
    np.testing.assert_array_equal(fin, ds.next_obs[np.arange(40), ds.length - 1])
    # shifting per-o_t values reproduces per-o_{t+1} values on every valid step
    v_obs = jnp.asarray(ds.obs.sum(axis=(2, 3, 4)))
    v_next = np.asarray(data.next_step_values(v_obs, jnp.asarray(fin.sum(axis=(1, 2, 3))), dsj.length))
    np.testing.assert_allclose(v_next[ds.mask], ds.next_obs.sum(axis=(2, 3, 4))[ds.mask], rtol=1e-6)


def test_collect_13x13_rooms():
    cfg = get_preset("smoke", env_id="GridNav-Rooms-13x13", collect_episodes=6)
    d = data.collect(jax.random.PRNGKey(0), cfg)
    assert d.obs.shape == (6, 100, 13, 13, 4)
    assert int(jnp.sum(d.mask)) == int(jnp.sum(d.length))


def test_epoch_orders_put_each_valid_transition_first_once():
    mask = jnp.asarray(np.random.default_rng(0).random(203) < 0.7)
    n_valid = int(mask.sum())
    orders = np.asarray(data.epoch_orders(jax.random.PRNGKey(0), mask, 3, 32))
    assert orders.shape == (3, 224)  # padded to a multiple of the batch
    for o in orders:
        head = o[:n_valid]
        assert sorted(head.tolist()) == np.flatnonzero(np.asarray(mask)).tolist()
        assert not np.asarray(mask)[o[n_valid:203]].any()
    assert not np.array_equal(orders[0], orders[1])  # each consumer has its own order
    assert int(data.num_batches(jnp.int32(n_valid), 32)) == -(-n_valid // 32)
    # the minibatches of an epoch (positions [k*B, (k+1)*B) of an order, k < num_batches): every
    # valid index once, padding masked
    seen = orders[0][: -(-n_valid // 32) * 32]
    valid = np.asarray(mask)[seen]
    assert valid.sum() == n_valid and sorted(seen[valid].tolist()) == sorted(orders[0][:n_valid].tolist())


def test_dataset_nbytes_is_the_collected_datasets_size(ds):
    """``dataset_nbytes`` (what the dataset memory check counts) is the Dataset's size, field for field."""
    assert data.dataset_nbytes(CFG) == sum(x.nbytes for x in jax.tree.leaves(ds))
    mg = get_preset("smoke", env_id="MiniGrid-Memory-S8", collect_episodes=2)
    got = data.collect(jax.random.PRNGKey(0), mg)
    assert data.dataset_nbytes(mg) == sum(x.nbytes for x in jax.tree.leaves(got))


def test_dataset_memory_check_names_the_largest_collect_that_fits(monkeypatch):
    import re

    from shwm_jax.run import preflight

    one = data.dataset_nbytes(CFG)  # 40 episodes
    avail = int(preflight.DATASET_PEAK * 4 * one * 0.5)  # room for 20 of them at 4 rows
    with pytest.raises(ValueError, match=r"collect_episodes=40 needs at least") as e:
        preflight.check_dataset_memory(CFG, 4, avail)
    msg = str(e.value)
    assert "GridNav-Paper-8x8" in msg and "8x8x3" in msg and "fewer seeds" in msg, msg
    fits = int(re.search(r"allowed: collect_episodes <= (\d+) at 4 rows", msg).group(1))
    assert fits == 20
    preflight.check_dataset_memory(CFG.replace(collect_episodes=fits), 4, avail)  # fits: no error
    with pytest.raises(ValueError):
        preflight.check_dataset_memory(CFG.replace(collect_episodes=fits + 1), 4, avail)
    preflight.check_dataset_memory(CFG.replace(variant="ppo-mlp"), 4, 0)  # a baseline collects nothing
    monkeypatch.setattr(preflight, "available_memory", lambda: None)
    preflight.check_dataset_memory(CFG, 4)  # nothing to check against: no error
    monkeypatch.setattr(preflight, "available_memory", lambda: 1)
    with pytest.raises(ValueError, match="allowed: collect_episodes <= 0"):
        preflight.check_dataset_memory(CFG, 1)
    assert preflight.available_memory() == 1


def test_dataset_peak_covers_the_committed_memory_measurement():
    """``preflight.DATASET_PEAK`` is at least every per-byte factor that benchmarks/dataset_memory.py
    measured (benchmarks/results/dataset_memory.json), and the script's arithmetic is the peak's
    growth over the datasets' growth between consecutive points."""
    import importlib.util
    import json
    from pathlib import Path

    from shwm_jax.run import preflight

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("dataset_memory", root / "benchmarks" / "dataset_memory.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    pts = [
        {"episodes": 10, "rows": 2, "datasets": 100, "phase1": 1000 + 150, "phase2": 1400 + 200},
        {"episodes": 30, "rows": 2, "datasets": 300, "phase1": 1000 + 450, "phase2": 1400 + 620},
        {"episodes": 30, "rows": 2, "datasets": 300, "phase1": 0, "phase2": 0},  # no growth: skipped
    ]
    fs = bench.factors(pts)
    assert len(fs) == 1 and fs[0]["from"] == "10:2" and fs[0]["to"] == "30:2"
    assert fs[0]["phase1"] == pytest.approx(1.5) and fs[0]["phase2"] == pytest.approx(2.1)
    res = json.loads((root / "benchmarks" / "results" / "dataset_memory.json").read_text())
    measured = [max(f["phase1"], f["phase2"]) for f in res["factors"]]
    assert measured and max(measured) <= preflight.DATASET_PEAK
    assert res["factors"] == bench.factors(res["points"])
