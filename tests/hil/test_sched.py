"""hil/sched.py: SCHED_FIFO where permitted, else a warning that names the tool."""

from __future__ import annotations

import os

from hil.sched import try_sched_fifo


def test_not_permitted_returns_false_and_warns_with_the_name(monkeypatch, capsys):
    def refuse(pid, policy, param):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    assert try_sched_fifo(55, "truck-hil faults") is False
    err = capsys.readouterr().err
    assert "truck-hil faults: SCHED_FIFO 55 not permitted" in err
    assert try_sched_fifo(55) is False and capsys.readouterr().err == ""  # silent without a name


def test_granted_sets_fifo_at_that_priority(monkeypatch):
    calls = []
    monkeypatch.setattr(os, "sched_setscheduler", lambda pid, pol, p: calls.append(
        (pid, pol, p.sched_priority)))
    assert try_sched_fifo(60, "soak plant") is True
    assert calls == [(0, os.SCHED_FIFO, 60)]
