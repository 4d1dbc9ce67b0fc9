"""Peak resident memory of a process tree (the sum over the process and its children).

``/usr/bin/time -v`` and ``getrusage`` report the peak of the largest single process;
the parallel study (``bone-cosim run --jobs 2``) runs two worker processes at once, so
the memory a machine needs is the peak of their *sum*. This samples ``/proc`` every
``--interval`` seconds until the command ends and prints that peak.

Usage::

    python tests/benchmarks/tree_rss.py -- bone-cosim run example2 --set geometry.size=paper -q
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(x) for x in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def tree_rss_mb(root: int) -> tuple[float, int]:
    """Sum of VmRSS over ``root`` and all its descendants (MB), number of processes."""
    total, n, stack = 0, 0, [root]
    while stack:
        pid = stack.pop()
        try:
            for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1])
                    n += 1
                    break
        except OSError:
            continue
        stack += _children(pid)
    return total / 1024.0, n


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--interval", type=float, default=0.5)
    ap.add_argument("cmd", nargs=argparse.REMAINDER)
    a = ap.parse_args(argv)
    cmd = a.cmd[1:] if a.cmd[:1] == ["--"] else a.cmd
    if not cmd:
        ap.error("give the command to run after --")
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd)
    peak, peak_n = 0.0, 0
    while proc.poll() is None:
        mb, n = tree_rss_mb(proc.pid)
        if mb > peak:
            peak, peak_n = mb, n
        time.sleep(a.interval)
    wall = time.perf_counter() - t0
    print(
        f"tree_rss: exit {proc.returncode}, wall {wall:.1f} s, peak resident memory of the "
        f"process tree {peak:.0f} MB ({peak_n} processes at that sample)",
        file=sys.stderr,
    )
    return proc.returncode


if __name__ == "__main__":
    raise SystemExit(main())
