"""Test-session settings shared by every test package."""

import os

# Tests build their FMUs and meshes fresh: the cache of meshes and FMUs
# (orchestrator/cache.py) is off unless a test switches it on for itself.
os.environ["BONE_COSIM_CACHE"] = "off"

import signal  # noqa: E402

import pytest  # noqa: E402


@pytest.fixture(autouse=True)
def _sigpipe_stays_ignored():
    """Fail a test that leaves SIGPIPE at its default action (terminate), and put it back.

    Python ignores SIGPIPE, so a write to a closed pipe (a parallel run's parent telling an
    exited worker to stop) raises BrokenPipeError; a library that resets it (the gmsh
    library does when it is first initialized in a process) makes such a write kill the
    whole test process later, exit status 141, in whatever test it happens.
    """
    yield
    if not _sigpipe_ignored():
        signal.signal(signal.SIGPIPE, signal.SIG_IGN)  # the C-level disposition, put back
        pytest.fail("this test left SIGPIPE at its default action (terminate)")


def _sigpipe_ignored() -> bool:
    """The process's real SIGPIPE disposition (``signal.getsignal`` reports Python's own
    record, which a C library that calls ``signal()`` does not change)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("SigIgn"):
                    return bool(int(line.split()[1], 16) & (1 << (signal.SIGPIPE - 1)))
    except OSError:  # pragma: no cover - no /proc
        pass
    return True
