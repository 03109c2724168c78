"""Tests for shwm_jax.run.checkpoint: bitwise round trips, retention, refusals that leave the directory
untouched, corrupt/truncated files, unfinished (tmp) saves and a SIGKILL in the middle of a save."""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
import queue
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import struct

from shwm_jax.run.checkpoint import Checkpointer, CheckpointError, code_version, fingerprint

REPO = pathlib.Path(__file__).resolve().parents[1]
ROOT = pathlib.Path(__file__).resolve().parents[1]  # the repository, for subprocesses
FP = fingerprint({"lr": 3e-4, "layers": [64, 64], "variant": "full"}, "test-version")


@struct.dataclass
class RunState:
    """A flax struct dataclass inside the carry (with a static, non-pytree field)."""

    key: jax.Array
    updates: jax.Array
    typed_keys: jax.Array
    name: str = struct.field(pytree_node=False, default="run")


def _params(seed: int):
    return nn.Dense(8).init(jax.random.PRNGKey(seed), jnp.ones((1, 5)))


def make_carry(seed: int = 0, history_rows: int = 2):
    """A carry with every kind of leaf a training loop holds."""
    params = _params(seed)
    tx = optax.adam(1e-3)
    opt_state = tx.init(params)
    grads = jax.tree.map(lambda p: jnp.full_like(p, 0.5), params)
    _, opt_state = tx.update(grads, opt_state, params)  # non-trivial mu/nu/count
    special = np.array([np.nan, -0.0, np.inf, -np.inf, 1e-45, 0.1], np.float32)
    special[0] = np.array([0x7FC00123], np.uint32).view(np.float32)[0]  # a NaN with a payload
    history = [
        {"loss": np.float32(1.0 / (r + 1)), "returns": np.linspace(0.0, 1.0, 4) + r, "bits": special.copy()}
        for r in range(history_rows)
    ]
    state = RunState(
        key=jax.random.PRNGKey(seed + 1),  # raw uint32 key
        updates=jnp.int32(17 + seed),
        typed_keys=jax.random.split(jax.random.key(seed + 2), 3),  # typed keys
    )
    return {
        "params": params,
        "opt_state": opt_state,
        "state": state,
        "counter": jnp.asarray(5 + seed, jnp.int32),
        "epoch": 3 + seed,  # a Python int leaf comes back as a Python int
        "bf16": jnp.arange(4, dtype=jnp.bfloat16) / 3,
        "big": jax.random.normal(jax.random.PRNGKey(seed + 9), (64, 256)),  # big enough for its own data file
        "history": history,
    }


def _bits(x):
    if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
        return ("key", str(jax.random.key_impl(x)), _bits(jax.random.key_data(x)))
    a = np.asarray(x)
    return (type(x), a.dtype, a.shape, a.tobytes())


def assert_bitwise_equal(a, b):
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        assert _bits(x) == _bits(y)


def tree_hash(root: pathlib.Path) -> str:
    """Hash of every path, its kind, size, mtime and content under ``root``."""
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        st = p.lstat()
        h.update(str(p.relative_to(root)).encode() + b"\0")
        if p.is_file():
            h.update(f"f{st.st_size}:{st.st_mtime_ns}".encode() + p.read_bytes())
        else:
            h.update(b"d")
    return h.hexdigest()


@pytest.fixture(scope="module")
def carry():
    return make_carry(0)


@pytest.fixture
def saved(tmp_path, carry):
    """A directory with steps 1 and 2 saved; yields (dir, checkpointer)."""
    d = tmp_path / "ckpt"
    ck = Checkpointer(d, fingerprint=FP)
    ck.save(1, carry, meta={"phase": "wm", "step": 1})
    ck.save(2, carry, meta={"phase": "ppo", "step": 2, "history_rows": 2})
    yield d, ck
    ck.close()


# --------------------------------------------------------------------------- happy paths


def test_round_trip_bitwise_and_meta(saved, carry):
    d, ck = saved
    out, meta = ck.restore(carry)
    assert_bitwise_equal(out, carry)
    assert meta == {"phase": "ppo", "step": 2, "history_rows": 2}
    assert isinstance(out["state"], RunState) and out["state"].name == "run"
    assert out["state"].key.dtype == jnp.uint32 and out["state"].key.shape == (2,)
    # A fresh Checkpointer (a new process would look the same) restores from an eval_shape'd like.
    with Checkpointer(d, fingerprint=FP) as ck2:
        like = jax.eval_shape(lambda: {k: v for k, v in carry.items() if k not in ("history", "epoch")})
        # host-side leaves stay concrete: eval_shape would turn float64 numpy into float32 and int into int32
        like.update(history=carry["history"], epoch=0)
        out2, meta2 = ck2.restore(like, step=1)
    assert meta2 == {"phase": "wm", "step": 1}
    assert_bitwise_equal(out2, carry)


def test_keeps_last_two_and_latest_step(tmp_path, carry):
    d = tmp_path / "ckpt"
    ck = Checkpointer(d, fingerprint=FP)
    assert ck.latest_step() is None and ck.all_steps() == []
    for step in (10, 20, 30, 40):
        ck.save(step, carry, meta={"step": step})
        assert ck.latest_step() == step
    assert ck.all_steps() == [30, 40]
    assert sorted(p.name for p in d.iterdir()) == ["30", "40"]
    assert ck.read_meta() == {"step": 40} and ck.read_meta(30) == {"step": 30}
    with pytest.raises(CheckpointError, match="increasing"):
        ck.save(40, carry)
    ck.close()
    assert Checkpointer(d, fingerprint=FP).latest_step() == 40


def test_process_local_managers_round_trip_and_interoperate(tmp_path, carry):
    """``process_local`` (multi-process runs) opens the same on-disk format with process-local orbax
    options: it writes, keeps the last two, and reads back what a plain Checkpointer wrote."""
    d = tmp_path / "ckpt"
    ck = Checkpointer(d, fingerprint=FP, process_local=True)
    assert ck._mp is not None and ck._mp.active_processes == {jax.process_index()}
    for step in (1, 2, 3):
        ck.save(step, carry, meta={"step": step})
    assert ck.all_steps() == [2, 3]
    out, meta = ck.restore(carry)
    assert_bitwise_equal(out, carry)
    assert meta == {"step": 3}
    ck.close()
    out2, meta2 = Checkpointer(d, fingerprint=FP).restore(carry, step=2)
    assert_bitwise_equal(out2, carry)
    assert meta2 == {"step": 2}
    with pytest.raises(CheckpointError, match="another config or code version"):
        Checkpointer(d, fingerprint=fingerprint({"lr": 1.0}, "v"), process_local=True).restore(carry)


def test_seed_axis_and_typed_keys(tmp_path):
    seeds = jax.random.split(jax.random.PRNGKey(3), 4)

    def init(k):
        params = nn.Dense(3).init(k, jnp.ones((1, 2)))
        return {"params": params, "key": k, "tkey": jax.random.wrap_key_data(k)}

    batch = jax.vmap(init)(seeds)
    ck = Checkpointer(tmp_path / "c", fingerprint=FP)
    ck.save(1, batch)
    out, _ = ck.restore(jax.eval_shape(jax.vmap(init), seeds))
    assert out["params"]["params"]["kernel"].shape == (4, 2, 3)
    assert out["tkey"].shape == (4,) and jnp.issubdtype(out["tkey"].dtype, jax.dtypes.prng_key)
    assert_bitwise_equal(out, batch)
    # raw and typed keys are different leaves
    wrong = dict(batch, tkey=jax.random.key_data(batch["tkey"]))
    with pytest.raises(CheckpointError, match=r"\['tkey'\]"):
        ck.restore(wrong)
    # ... the other way round too (a saved raw key into a typed-key like)
    ck.save(2, wrong)
    with pytest.raises(CheckpointError, match=r"\['tkey'\] of like has shape \(4,\) dtype key<fry>"):
        ck.restore(batch)
    ck.close()


def test_mismatch_reads_no_array(saved, carry):
    """``mismatch`` compares ``like`` with orbax's metadata of the step only: it still answers when the
    chunk data files are gone, and names the first differing leaf."""
    d, ck = saved
    assert ck.mismatch(carry) is None
    for p in (d / "2" / "state").glob("ocdbt.process_*/d/*"):
        p.unlink()
    assert ck.mismatch(carry) is None
    assert "['big'] of like has shape (64, 255)" in ck.mismatch(dict(carry, big=jnp.zeros((64, 255))))
    with pytest.raises(CheckpointError, match="corrupt"):
        ck.restore(carry)


def test_fingerprint_is_canonical():
    a = fingerprint({"b": [1, 2.5], "a": {"y": (1,), "x": np.float32(0.5)}}, "v1")
    b = fingerprint({"a": {"x": 0.5, "y": [1]}, "b": [1, 2.5]}, "v1")
    assert a == b and len(a) == 64 and int(a, 16) >= 0
    assert fingerprint({"a": 1}, "v1") != fingerprint({"a": 1}, "v2")
    assert fingerprint({"a": 1}, "v1") != fingerprint({"a": 1.5}, "v1")
    canonical = b'{"code_version":"v1","config":{"a":1,"b":[2.5,"x"]}}'  # sorted keys, no spaces
    assert fingerprint({"b": (2.5, "x"), "a": 1}, "v1") == hashlib.sha256(canonical).hexdigest()
    with pytest.raises(TypeError, match="not JSON-able"):
        fingerprint({"a": object()}, "v1")


def test_code_version_tracks_source_files(tmp_path, monkeypatch):
    import shwm_jax

    v = code_version()
    assert v == code_version() and v.startswith(f"{shwm_jax.__version__}+src.")
    fake = tmp_path / "envs"  # a stand-in for the envs package, found through its __file__
    fake.mkdir()
    (fake / "__init__.py").write_text("X = 1\n")
    monkeypatch.setitem(sys.modules, "envs", type(sys)("envs"))
    sys.modules["envs"].__file__ = str(fake / "__init__.py")
    v1 = code_version()
    (fake / "__init__.py").write_text("X = 2\n")
    v2 = code_version()
    (fake / "util.py").write_text("")
    assert len({v, v1, v2, code_version()}) == 4


# --------------------------------------------------------------------------- refusals


def test_fingerprint_mismatch_refused_and_dir_unchanged(saved, carry):
    d, _ = saved
    before = tree_hash(d)
    other = fingerprint({"lr": 1e-3}, "test-version")
    ck = Checkpointer(d, fingerprint=other)
    with pytest.raises(CheckpointError) as err:
        ck.restore(carry)
    msg = str(err.value)
    assert "checkpoint was written by another config or code version" in msg
    assert f"stored {FP}, current {other}" in msg and str(d) in msg and "\n" not in msg
    with pytest.raises(CheckpointError, match="another config"):
        ck.read_meta()
    with pytest.raises(CheckpointError, match="another config or code version"):
        ck.save(3, carry)  # would mix two runs' checkpoints in one directory
    ck.close()
    assert tree_hash(d) == before


def test_wrong_structure_shape_dtype_refused(saved, carry):
    d, ck = saved
    before = tree_hash(d)
    missing = {k: v for k, v in carry.items() if k != "counter"}
    with pytest.raises(CheckpointError, match=r"tree structure.*saved but not in like: \['counter'\]"):
        ck.restore(missing)
    longer = dict(carry, history=carry["history"] + carry["history"][:1])
    with pytest.raises(CheckpointError, match="in like but not saved"):
        ck.restore(longer)
    with pytest.raises(CheckpointError, match=r"\['counter'\] of like has shape \(\) dtype float32"):
        ck.restore(dict(carry, counter=jnp.float32(0)))
    with pytest.raises(CheckpointError, match=r"shape \(3,\)"):
        ck.restore(dict(carry, counter=jnp.zeros(3, jnp.int32)))
    assert tree_hash(d) == before


def test_no_checkpoint(tmp_path, carry):
    missing = tmp_path / "nope"
    ck = Checkpointer(missing, fingerprint=FP)
    assert ck.latest_step() is None
    with pytest.raises(CheckpointError, match="no checkpoint found in"):
        ck.restore(carry)
    assert not missing.exists()  # reading never creates the directory
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(CheckpointError, match=f"no checkpoint found in {empty}"):
        Checkpointer(empty, fingerprint=FP).restore(carry)
    assert list(empty.iterdir()) == []


def test_unknown_step_refused(saved, carry):
    _, ck = saved
    with pytest.raises(CheckpointError, match=r"no checkpoint for step 7 .*available: \[1, 2\]"):
        ck.restore(carry, step=7)


def _largest_data_file(step_dir: pathlib.Path) -> pathlib.Path:
    """The biggest array data file of a step (OCDBT keeps chunk data under ``ocdbt.process_<i>/d/``).

    Small files there can be B-tree nodes that the merged top-level manifest no longer uses, so
    truncating them is harmless; the largest one holds the ``big`` leaf's chunk."""
    files = [p for p in (step_dir / "state").glob("ocdbt.process_*/d/*") if p.is_file()]
    return max(files, key=lambda p: p.stat().st_size)


@pytest.mark.parametrize("target", ["data", "manifest", "state_metadata"])
def test_truncated_array_files_refused(saved, target):
    d, _ = saved
    step_dir = d / "2"
    if target == "data":
        victim = _largest_data_file(step_dir)
    elif target == "manifest":
        victim = step_dir / "state" / "manifest.ocdbt"  # the merged manifest that restore reads
    else:
        victim = step_dir / "state" / "_METADATA"
    assert victim.is_file(), sorted(str(p) for p in step_dir.rglob("*"))
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
    before = tree_hash(d)
    big = make_carry(0)
    with Checkpointer(d, fingerprint=FP) as ck:
        with pytest.raises(CheckpointError, match=f"{step_dir}.*corrupt") as err:
            ck.restore(big)
        assert "\n" not in str(err.value)
        # the older step is still fine and can be chosen explicitly
        out, meta = ck.restore(big, step=1)
    assert meta["step"] == 1
    assert_bitwise_equal(out, big)
    assert tree_hash(d) == before


def test_flipped_bits_in_data_file_refused(saved, carry):
    d, ck = saved
    victim = _largest_data_file(d / "2")
    raw = bytearray(victim.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    victim.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match=r"state/ocdbt.process_0/d/\w+ does not match the checksum"):
        ck.restore(carry)


def test_a_step_without_its_file_table_is_refused_as_incomplete(saved, carry):
    d, ck = saved
    (d / "2" / "files.json").unlink()  # the save was interrupted after orbax finalized the step
    before = tree_hash(d)
    with pytest.raises(CheckpointError, match=f"step 2 in {d / '2'} is incomplete: it has no files.json"):
        ck.restore(carry)
    assert tree_hash(d) == before
    assert ck.restore(carry, step=1)[1] == {"phase": "wm", "step": 1}


def test_an_older_format_is_refused_with_the_format_message(saved, carry):
    d, ck = saved
    meta = d / "2" / "meta" / "metadata"
    rec = json.loads(meta.read_text())
    rec["format"] = 2
    meta.write_text(json.dumps(rec))
    with pytest.raises(CheckpointError, match="has format 2, this code reads format 3"):
        ck.restore(carry)


def test_truncated_restore_prints_one_line_and_no_traceback(saved, tmp_path):
    """A fresh process restoring a truncated step: stderr holds the one-line error and nothing else
    (orbax's abandoned reads used to print tracebacks at exit, depending on timing)."""
    d, _ = saved
    victim = _largest_data_file(d / "2")
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
    script = tmp_path / "restore.py"
    script.write_text(
        "import sys\n"
        f"sys.path[:0] = [{str(pathlib.Path(__file__).parent)!r}, {str(ROOT)!r}]\n"
        "from test_checkpoint import FP, make_carry\n"
        "from shwm_jax.run.checkpoint import Checkpointer, CheckpointError\n"
        "try:\n"
        f"    Checkpointer({str(d)!r}, fingerprint=FP).restore(make_carry(0))\n"
        "except CheckpointError as e:\n"
        "    print(e, file=sys.stderr)\n"
        "    sys.exit(2)\n"
    )
    p = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    assert p.stderr.count("\n") == 1 and "corrupt or truncated" in p.stderr, p.stderr


def test_deleting_a_refused_step_falls_back_to_the_previous_one(saved, carry):
    d, ck = saved  # ck has written steps 1 and 2
    (d / "2" / "meta" / "metadata").write_text("{not json")
    with pytest.raises(CheckpointError, match=f"delete {d / '2'} to fall back"):
        ck.restore(carry)
    shutil.rmtree(d / "2")  # what the message says to do
    assert ck.latest_step() == 1
    assert ck.restore(carry)[1] == {"phase": "wm", "step": 1}
    ck.save(2, carry, meta={"step": "2 again"})
    assert ck.all_steps() == [1, 2] and ck.read_meta() == {"step": "2 again"}


@pytest.mark.parametrize("damage", ["garbage", "truncated", "deleted"])
def test_corrupt_meta_json_refused(saved, carry, damage):
    d, _ = saved
    meta_file = d / "2" / "meta" / "metadata"
    assert meta_file.is_file()
    if damage == "garbage":
        meta_file.write_text("{not json")
    elif damage == "truncated":
        meta_file.write_bytes(meta_file.read_bytes()[: meta_file.stat().st_size // 2])
    else:
        meta_file.unlink()
    before = tree_hash(d)
    with Checkpointer(d, fingerprint=FP) as ck:
        with pytest.raises(CheckpointError, match=r"metadata in .*2/meta is corrupt or missing"):
            ck.restore(carry)
        with pytest.raises(CheckpointError, match="corrupt or missing"):
            ck.read_meta()
    assert tree_hash(d) == before


def test_unsupported_leaf_and_meta_rejected_before_writing(tmp_path, carry):
    d = tmp_path / "c"
    ck = Checkpointer(d, fingerprint=FP)
    with pytest.raises(CheckpointError, match=r"\['bad'\] has unsupported type str"):
        ck.save(1, {"bad": "text"})
    with pytest.raises(CheckpointError, match="not JSON-able"):
        ck.save(1, carry, meta={"obj": object()})
    assert ck.latest_step() is None
    ck.save(1, carry, meta={"loss": np.float32(0.25), "shape": (2, 3)})
    assert ck.read_meta() == {"loss": 0.25, "shape": [2, 3]}
    ck.close()


# --------------------------------------------------------------------------- interrupted saves


@pytest.mark.parametrize("suffix", [".orbax-checkpoint-tmp", ".orbax-checkpoint-tmp-1712345678901234"])
def test_unfinished_tmp_step_ignored(saved, carry, suffix):
    d, _ = saved
    # What an unfinished orbax save looks like: the step's items written into "<step><suffix>", not yet
    # renamed to "<step>" (the rename is orbax's commit).  Even a complete-looking copy is ignored.
    shutil.copytree(d / "2", d / f"3{suffix}")
    (d / f"4{suffix}").mkdir()
    before = tree_hash(d)
    with Checkpointer(d, fingerprint=FP) as ck:
        assert ck.latest_step() == 2 and ck.all_steps() == [1, 2]
        out, meta = ck.restore(carry)
        assert meta["step"] == 2
        assert_bitwise_equal(out, carry)
    assert tree_hash(d) == before  # reading does not clean anything up
    with Checkpointer(d, fingerprint=FP) as ck:  # the next save clears the leftovers and reuses step 3
        ck.save(3, carry, meta={"step": 3})
        assert ck.all_steps() == [2, 3]
    assert sorted(p.name for p in d.iterdir()) == ["2", "3"]


_CHILD = textwrap.dedent(
    """
    import sys, time
    import jax, jax.numpy as jnp, numpy as np
    from orbax.checkpoint.path import atomicity
    from shwm_jax.run.checkpoint import Checkpointer

    def make(step):
        return {"w": jnp.arange(64 * 1024, dtype=jnp.float32) * step, "key": jax.random.PRNGKey(step),
                "n": jnp.int32(step), "hist": [{"r": np.full(3, step, np.float64)} for _ in range(step)]}

    if __name__ == "__main__":
        original = atomicity.AtomicRenameTemporaryPath.finalize

        async def finalize(self):  # hold the save of step 3 just before orbax's commit (the rename)
            if self.get_final().name == "3":
                print("BLOCKED 3", flush=True)
                time.sleep(120)
            return await original(self)

        atomicity.AtomicRenameTemporaryPath.finalize = finalize
        ck = Checkpointer(sys.argv[1], fingerprint="fp-kill")
        for step in (1, 2, 3):
            ck.save(step, make(step), meta={"step": step})
            print("SAVED", step, flush=True)
    """
)


def test_sigkill_during_save_leaves_complete_checkpoint(tmp_path):
    d = tmp_path / "ckpt"
    script = tmp_path / "child.py"
    script.write_text(_CHILD)
    env = dict(os.environ, PYTHONPATH=f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")
    env.setdefault("JAX_PLATFORMS", "cpu")
    child = subprocess.Popen(
        [sys.executable, str(script), str(d)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line.strip()) for line in child.stdout], daemon=True).start()
    seen, deadline = [], time.monotonic() + 60
    try:
        while "BLOCKED 3" not in seen:
            assert child.poll() is None or not lines.empty(), f"child exited early: {seen}"
            try:
                seen.append(lines.get(timeout=max(0.1, deadline - time.monotonic())))
            except queue.Empty:
                pytest.fail(f"child did not reach the blocked save in time: {seen}")
        os.kill(child.pid, signal.SIGKILL)  # in the middle of saving step 3, right after step 2 returned
    finally:
        if child.poll() is None:
            child.kill()
        child.wait(timeout=30)
    assert child.returncode == -signal.SIGKILL
    assert seen[-3:] == ["SAVED 1", "SAVED 2", "BLOCKED 3"], seen
    tmp_dirs = [p for p in d.iterdir() if ".orbax-checkpoint-tmp" in p.name]
    assert [p.name.split(".")[0] for p in tmp_dirs] == ["3"]  # a half-finished step 3 is on disk ...
    assert any(p.is_file() for p in (tmp_dirs[0] / "state").rglob("*"))

    ns: dict = {}
    exec(compile(_CHILD, "child", "exec"), ns)  # the child's make(); __name__ is not "__main__" here
    ck = Checkpointer(d, fingerprint="fp-kill")
    assert ck.latest_step() == 2 and ck.all_steps() == [1, 2]  # ... and ignored
    out, meta = ck.restore(ns["make"](2))
    assert meta == {"step": 2}
    assert_bitwise_equal(out, ns["make"](2))
    ck.save(3, ns["make"](3), meta={"step": 3})  # resuming overwrites the leftover and prunes step 1
    assert ck.all_steps() == [2, 3] and not any(".orbax-checkpoint-tmp" in p.name for p in d.iterdir())
    ck.close()
