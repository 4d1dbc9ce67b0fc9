"""Ctrl-C between macro steps, never inside an FMU call.

An FMU loaded in this process (fmpy) runs its Python code in this interpreter, so a
``KeyboardInterrupt`` raised by Python's default SIGINT handler lands inside whatever the
FMU is doing: pythonfmu turns it into fmi2Fatal, the FMU is unusable, and the run ends
with a coupling failure instead of a clean stop. While :func:`deferred` is active a first
SIGINT only records the request; the run loop calls :func:`check` after each step's
checkpoint, which raises ``KeyboardInterrupt`` there, when every finished step is on disk
and the FMUs are between calls. A second SIGINT raises at once (the user insists).

Outside the main thread, or where SIGINT is ignored (the worker processes of a parallel
run leave Ctrl-C to their parent), :func:`deferred` changes nothing.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager

_pending = False
_active = 0


def _handler(signum, frame) -> None:  # noqa: ARG001 - the signal module's signature
    global _pending
    if _pending:
        raise KeyboardInterrupt
    _pending = True


@contextmanager
def deferred() -> Iterator[None]:
    """Within the block, a first SIGINT waits for the next :func:`check`."""
    global _pending, _active
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.getsignal(signal.SIGINT)
    if old is signal.SIG_IGN or (_active and old is _handler):
        yield
        return
    signal.signal(signal.SIGINT, _handler)
    _active += 1
    try:
        yield
        check()
    finally:
        _active -= 1
        signal.signal(signal.SIGINT, old)
        _pending = False


def pending() -> bool:
    """Whether a SIGINT came since the last :func:`check` (without consuming it)."""
    return _pending


def check() -> None:
    """Raise ``KeyboardInterrupt`` if a SIGINT came since the last look."""
    global _pending
    if _pending:
        _pending = False
        raise KeyboardInterrupt


def _as_interrupt(signum, frame) -> None:  # noqa: ARG001 - the signal module's signature
    """SIGTERM (a batch system's stop, ``kill``) handled as Ctrl-C: at the end of the step."""
    handler = signal.getsignal(signal.SIGINT)
    if callable(handler):
        handler(signal.SIGINT, frame)
    else:
        raise KeyboardInterrupt


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Within the block (main thread only), SIGTERM does what Ctrl-C does."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _as_interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
