"""A worker told to stop (SIGTERM) inside an FMU call stops when the call returns.

Raised inside the call, the stop went up through the FMU's own Python code, which
pythonfmu reports as fmi2Fatal: a Ctrl-C on a parallel run through the FMUs printed
"[FATAL] Fatal py exception encountered" and "instance is unusable" before the clean line.
"""

from __future__ import annotations

import pytest

from orchestrator import participants, workers


class _FakeFmu:
    def __init__(self, during):
        self.during = during

    def doStep(self, *args):  # noqa: N802 - the fmpy name
        self.during()
        return "done"


def _participant(during):
    p = participants.FMUParticipant.__new__(participants.FMUParticipant)
    p.fmu, p.name = _FakeFmu(during), "fake"
    return p


@pytest.fixture
def worker_handler(monkeypatch):
    monkeypatch.setattr(workers, "_STOPPING", False)
    monkeypatch.setattr(workers, "_STOP_PENDING", False)
    participants.set_after_fmu_call(workers._stop_if_pending)
    yield
    participants.set_after_fmu_call(None)


def test_a_stop_inside_an_fmu_call_waits_for_the_call_to_return(worker_handler):
    seen = []

    def during():
        assert participants.in_fmu_call()
        workers._on_sigterm(15, None)  # deferred: no exception inside the FMU's code
        seen.append("call finished")

    p = _participant(during)
    with pytest.raises(workers._Stop):
        p._call("doStep", 0.0, 0.05)
    assert seen == ["call finished"] and not participants.in_fmu_call()


def test_a_stop_outside_an_fmu_call_is_at_once(worker_handler):
    assert not participants.in_fmu_call()
    with pytest.raises(workers._Stop):
        workers._on_sigterm(15, None)
    workers._on_sigterm(15, None)  # a second signal while stopping: nothing more


def test_without_a_stop_the_call_returns_its_value(worker_handler):
    assert _participant(lambda: None)._call("doStep", 0.0, 0.05) == "done"
