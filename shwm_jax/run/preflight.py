"""The memory preflight of a run: refuse, before anything runs or is written, a run whose datasets
(phases 1-2) or whose phase 3-4 programs cannot fit in the memory there is, instead of the kernel
killing it mid-run.

``SeedRunner.preflight`` is the one caller for a run (``run`` calls it before phase 1; the train
driver calls it first, before it writes the run directory, which leaves ``run``'s call nothing to
do); ``shwm_jax.run.experiments`` checks every variant's datasets once before its ``--out``
directory exists.  Measured factors: ``DATASET_PEAK`` (phases 1-2) and ``RUNTIME_BYTES`` (the
runtime beside the programs' buffers on CPU); docs/design-choices.md, "The seed runner".
"""

from __future__ import annotations

import jax

from shwm_jax.core import data
from shwm_jax.core.config import Config
from shwm_jax.run.errors import InsufficientMemoryError

# Peak host memory of phases 1-2 over the datasets' bytes (they live until phase 2 ends), measured
# with ru_maxrss on CPU by ``benchmarks/dataset_memory.py`` (MiniGrid-DoorKey-8x8, ``rooms`` preset,
# 2 devices, through ``SeedRunner``): from 20 to 60 episodes x 2 rows and from 2 to 4 rows x 60
# episodes, phase 1's peak grows 1.46-1.65x the added bytes and phase 2's 1.94-2.17x, above 1.42 GB
# that does not grow (the runtime and compiled programs).  A full run (150 episodes x 10 rows, 6.42 GB
# of datasets, 20 epochs) peaked at 16.0 GB, 2.49x.  Phase 2 holds the datasets, the train split's
# shuffled copy and the losses' buffers.
DATASET_PEAK = 2.5

# Host memory a CPU run holds besides its programs' buffers (the Python process, jax's runtime, the
# compiled programs): ``/usr/bin/time -v``'s peak of full 10-seed MiniGrid runs minus their largest
# program's peak (``SeedRunner.compiled_memory``): 1.48 GiB (DoorKey-8x8 ``shwm-nm``, phases 3-4
# only) and 1.93 GiB (DoorKey-8x8 ``no-map``, phase 2), docs/benchmarks.md "Phase memory".
RUNTIME_BYTES = 2 * 2**30

__all__ = [
    "DATASET_PEAK",
    "RUNTIME_BYTES",
    "InsufficientMemoryError",
    "available_memory",
    "check_dataset_memory",
    "check_policy_memory",
    "check_program_memory",
    "program_memory",
]


def available_memory() -> int | None:
    """Bytes that phases 1-2 may fill: the local devices' memory limit on an accelerator, the host's
    ``MemAvailable`` (``/proc/meminfo``) on CPU; None where neither can be read."""
    devs = jax.local_devices()
    if devs[0].platform != "cpu":
        try:
            return sum(int(d.memory_stats()["bytes_limit"]) for d in devs)
        except Exception:  # noqa: BLE001 - no memory_stats on this backend: nothing to check against
            return None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def check_dataset_memory(config: Config, rows: int, available: int | None = None) -> None:
    """Raise ``ValueError`` if ``rows`` datasets of ``config`` (``data.dataset_nbytes``, times
    ``DATASET_PEAK``, the peak of phases 1-2) cannot fit in ``available`` bytes (default
    ``available_memory()``): a clear error before anything runs, instead of the kernel killing the
    run mid-collect or mid-pre-training.  Baselines collect nothing.  Phase 3 is not counted."""
    if not config.uses_world_model:
        return
    available = available_memory() if available is None else available
    if available is None:
        return
    one = data.dataset_nbytes(config)
    need = DATASET_PEAK * rows * one
    if need <= available:
        return
    _, params = config.make_env()
    fits = int(available // (need / config.collect_episodes))
    shape = "x".join(str(int(d)) for d in params.obs_shape)
    raise ValueError(
        f"collect_episodes={config.collect_episodes} needs at least {_size(need)} for the datasets of "
        f"phases 1-2 ({rows} rows (seeds x sweep points) x {config.collect_episodes} episodes x "
        f"{params.max_steps} steps of {config.env_id}, obs and next_obs float32 {shape}; "
        f"x{DATASET_PEAK} at phase 2's peak), more than the {_size(available)} available; allowed: "
        f"collect_episodes <= {fits} at {rows} rows, or fewer seeds or sweep points"
    )


def program_memory(compiled, local_devices: int) -> dict[str, int] | None:
    """XLA's memory analysis of a compiled sharded program: ``argument``, ``output``, ``temp`` and
    ``alias`` bytes summed over this process's ``local_devices`` (the analysis is per device, and
    every device holds its block of rows), and ``peak`` = argument + output + temp - alias, the bytes
    the program holds while it runs; None where the backend has no memory analysis."""
    m = compiled.memory_analysis()
    if m is None:
        return None
    stats = {
        "argument": int(m.argument_size_in_bytes),
        "output": int(m.output_size_in_bytes),
        "temp": int(m.temp_size_in_bytes),
        "alias": int(m.alias_size_in_bytes),
    }
    stats = {key: v * local_devices for key, v in stats.items()}
    stats["peak"] = stats["argument"] + stats["output"] + stats["temp"] - stats["alias"]
    return stats


def check_program_memory(
    label: str, programs: dict[str, dict[str, int]], what: dict[str, str], available: int | None, runtime: int
) -> None:
    """Raise ``InsufficientMemoryError`` if a program of ``programs`` (``program_memory``'s stats)
    holds more than ``available`` bytes with ``runtime`` bytes added; the error starts with ``label``
    (what runs) and ``what[name]`` says what to lower.  ``available`` None: nothing to check against."""
    if available is None:
        return
    for name, m in programs.items():
        need = m["peak"] + runtime
        if need > available:
            raise InsufficientMemoryError(
                f"{label}: the program {name!r} needs about {_size(need)} ({_size(m['peak'])} of buffers "
                f"by XLA's memory analysis + {_size(runtime)} for the runtime), more than the "
                f"{_size(available)} available; allowed: {what[name]}"
            )


def check_policy_memory(
    config: Config, programs: dict[str, dict[str, int] | None], *, rows: int, devices: int, available: int
) -> None:
    """Raise ``InsufficientMemoryError`` if phase 3's PPO chunk or phase 4's evaluation of ``config``
    (``programs``: their ``program_memory`` stats, as ``SeedRunner.check_policy_memory`` compiles
    them, for ``rows`` rows on ``devices`` devices) plus, on CPU, ``RUNTIME_BYTES`` cannot fit in
    ``available`` bytes."""
    n = min(config.updates_per_chunk, config.num_updates)
    fewer = f"fewer rows (now {rows}: seeds x sweep points)"
    what = {
        f"chunk{n}": f"{fewer}, or a smaller num_envs (now {config.num_envs}) or rollout_steps "
        f"(now {config.rollout_steps}) for phase 3's PPO updates",
        "eval": f"{fewer}, or fewer eval_episodes (now {config.eval_episodes}) for phase 4's evaluation",
    }
    programs = {k: v for k, v in programs.items() if v is not None}
    runtime = RUNTIME_BYTES if jax.local_devices()[0].platform == "cpu" else 0
    label = f"{config.variant} on {config.env_id} ({rows} rows on {devices} devices)"
    check_program_memory(label, programs, what, available, runtime)


def _size(n: float) -> str:
    return f"{n / 2**30:.1f} GiB" if n >= 2**28 else f"{n / 2**20:.1f} MiB"
