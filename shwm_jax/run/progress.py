"""A train run's progress on stderr: a tqdm bar per phase (env steps/s, latest mean return), or one
log line per phase and chunk with ``--quiet``; ``chunk_rate``: a PPO chunk's env steps/s."""

from __future__ import annotations

import sys
import time

import numpy as np
from tqdm.auto import tqdm


class Progress:
    """A tqdm bar per phase (env steps/s, latest mean return), or log lines with ``quiet``."""

    def __init__(self, quiet: bool, cfg, label: str = ""):
        self.quiet, self.cfg, self.label = quiet, cfg, (f"{label} " if label else "")
        self.bar = None
        self.t0 = time.perf_counter()
        self.n_rows = 1

    def log(self, msg: str) -> None:
        print(f"[{time.strftime('%H:%M:%S')}] {self.label}{msg}", file=sys.stderr, flush=True)

    def phase(self, name: str) -> None:
        self.close()
        self.t0 = time.perf_counter()
        if self.quiet:
            self.log(f"{name}: started")
            return
        total = self.cfg.num_updates if name == "policy" else 1
        self.bar = tqdm(
            total=total,
            desc=f"{self.label}{name:>8}",
            unit="upd" if name == "policy" else "phase",
            leave=True,
            dynamic_ncols=True,
            file=sys.stderr,
        )

    def phase_end(self, name: str, info: dict) -> None:
        sec = info.get("seconds") or (time.perf_counter() - self.t0)
        post = {}
        if "env_steps" in info and sec > 0:
            post["env_steps/s"] = f"{info['env_steps'] / sec:,.0f}"
        if "episodes" in info and sec > 0:
            post["episodes/s"] = f"{info['episodes'] / sec:,.0f}"
        if "val_loss" in info:
            post["val_loss"] = f"{info['val_loss']:.4f}"
        if self.quiet:
            extra = ", ".join(f"{k} {v}" for k, v in post.items())
            self.log(f"{name}: done in {sec:.1f}s" + (f" ({extra})" if extra else ""))
        elif self.bar is not None:
            self.bar.update(self.bar.total - self.bar.n)
            if post:
                self.bar.set_postfix(post)

    def chunk(self, runner, done, metrics) -> None:
        c = self.cfg
        steps = runner.env_steps(updates=next(iter(metrics.values())).shape[1])
        rate = f"{steps / runner.last_chunk_s:,.0f}" if runner.last_chunk_s > 0 else "-"
        ret = float(np.mean(metrics["episode_return"][:, -1]))
        succ = float(np.mean(metrics["success_rate"][:, -1]))
        if self.quiet:
            self.log(
                f"policy: update {done}/{c.num_updates}, mean return {ret:.3f}, success {succ:.2f}, "
                f"{rate} env steps/s"
            )
        elif self.bar is not None:
            self.bar.update(done - self.bar.n)
            self.bar.set_postfix({"env_steps/s": rate, "ret": f"{ret:.2f}", "succ": f"{succ:.2f}"})

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def chunk_rate(runner, metrics: dict) -> float | None:
    """Env steps/s of the chunk that produced ``metrics`` (all this process's rows), None if not timed."""
    if runner.last_chunk_s <= 0:
        return None
    return runner.env_steps(updates=next(iter(metrics.values())).shape[1]) / runner.last_chunk_s
