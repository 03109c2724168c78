"""Multi-host: two local processes (``jax.distributed.initialize`` over localhost, one CPU device each)
train 2 seeds; each writes its own seed's shard, process 0 merges ``metrics.json`` and
``history.csv`` and writes the checkpoints (all rows).

Opt-in (``SHWM_MULTIHOST_TEST=1``): the 2-process programs are compiled separately by both processes,
which costs minutes on a 2-core machine.
"""

import os
import socket
import subprocess

import pytest
from train_runs import CODE_VERSION, ROOT, SMOKE, load, train_cmd

from shwm_jax.run import results

pytestmark = pytest.mark.skipif(
    not os.environ.get("SHWM_MULTIHOST_TEST"),
    reason="set SHWM_MULTIHOST_TEST=1 (two processes compile for minutes)",
)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def test_two_processes_write_their_own_seeds_and_process_0_merges(tmp_path):
    out = tmp_path / "mh"
    port = free_port()
    env = {**os.environ, **CODE_VERSION, "JAX_NUM_CPU_DEVICES": "1"}
    args = (
        *SMOKE,
        "--num-seeds",
        "2",
        "--out",
        str(out),
        "--coordinator",
        f"localhost:{port}",
        "--num-processes",
        "2",
    )
    procs = [
        subprocess.Popen(
            train_cmd(*args, "--process-id", str(i)),
            cwd=ROOT,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    outs = [p.communicate(timeout=1500) for p in procs]
    for p, (_, e) in zip(procs, outs, strict=True):
        assert p.returncode == 0, e[-3000:]
    s0, s1 = load(out / "shards" / "process-0.json"), load(out / "shards" / "process-1.json")
    assert [r["seed"] for r in s0["rows"]] == [0] and [r["seed"] for r in s1["rows"]] == [1]
    m = load(out / "metrics.json")
    assert m["seeds"] == [0, 1] and m["timing"]["devices"] == 2
    assert [e["seed"] for e in m["per_seed"]] == [0, 1]
    assert (out / "checkpoints").is_dir()
    results.validate_metrics(m)
    hist = (out / "history.csv").read_text().splitlines()
    assert {line.split(",")[1] for line in hist[1:]} == {"0", "1"}
    # the trained agent of every seed (rows gathered from both processes), written by process 0
    import jax
    import numpy as np

    from shwm_jax import load_run

    run = load_run(out)
    assert run.seeds == [0, 1]
    kernel = np.asarray(run.agent_params["policy"]["Dense_0"]["kernel"])
    assert kernel.shape[0] == 2 and not np.array_equal(kernel[0], kernel[1])
    assert all(bool(np.all(np.isfinite(x))) for x in jax.tree.leaves(run.wm_params))
