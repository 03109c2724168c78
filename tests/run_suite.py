"""The suite as the README's test command and CI run it: ``pytest`` with the given arguments, then,
only where every failure was a test whose worker process died (a native crash, not a failed
assertion), those tests once more in one fresh process (docs/testing.md, "Crashed workers").

XLA:CPU now and then crashes a long-lived pytest worker that has compiled hundreds of programs
(aborts and segfaults inside compilation and the persistent cache's (de)serialisation, in tests
that pass when run alone).  A test that fails on its own assertions is never run
again: any such failure ends the run with pytest's exit code.

    python tests/run_suite.py [pytest arguments]
"""

from __future__ import annotations

import re
import subprocess
import sys

CRASHED = re.compile(r"worker '[\w-]+' crashed while running '([^']+)'")
FAILED = re.compile(r"^(?:FAILED|ERROR) (\S+)", re.MULTILINE)


def crashed_only(output: str) -> list[str]:
    """The node ids of the crashed tests, if every failure in ``output`` is one; else ``[]``."""
    crashed = set(CRASHED.findall(output))
    return sorted(crashed) if crashed and set(FAILED.findall(output)) <= crashed else []


def main(argv: list[str]) -> int:
    proc = subprocess.Popen(
        [sys.executable, "-m", "pytest", *argv], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    lines = []
    for line in proc.stdout:
        sys.stdout.write(line)
        lines.append(line)
    rc = proc.wait()
    again = crashed_only("".join(lines)) if rc != 0 else []
    if not again:
        return rc
    print(f"\n{len(again)} test(s) lost to a crashed worker, run again in one fresh process:", flush=True)
    for nodeid in again:
        print(f"  {nodeid}", flush=True)
    return subprocess.call([sys.executable, "-m", "pytest", "-n", "0", *again])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
