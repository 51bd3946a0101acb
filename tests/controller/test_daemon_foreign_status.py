"""Status frames from a foreign source (controller/daemon/wire.py ``FOREIGN_STATUS``): the
DamperStatus or ControllerStatus PGN from another source address is counted
(``foreign_status_frames`` in the summary, ``truckhil_foreign_status_frames``) and logged
(``foreign_status``, rate-limited), and is no input fault: the watchdog's mode and counts do not
change (the daemon reads no status frame; they are not state input)."""

from __future__ import annotations

import numpy as np

from controller.daemon import watchdog as W
from controller.daemon.metrics import StatsCollector, format_summary
from controller.daemon.wire import FOREIGN_STATUS, DbcWire, log_due
from dbc.codec import Codec, ControllerStatus, DamperStatus, TruckStateFrame
from tests.controller.daemon_bus import smooth_state
from tests.controller.test_daemon_skipped_checks import _Clock
from tests.controller.test_daemon_stale import _inline_passive_loop

CODEC = Codec()


def _status_frames(rng: np.random.Generator, n: int):
    """n DamperStatus / ControllerStatus frames (alternating), each from a random source
    address other than the DBC's: (frame, its id with the DBC's source address)."""
    out = []
    for i in range(n):
        if i % 2:
            m = CODEC.encode_damper_status(DamperStatus(np.full(4, 100.0), np.zeros(4, bool)))
        else:
            m = CODEC.encode_controller_status(ControllerStatus())
        sa = int(rng.integers(0, 256))
        sa ^= int(sa == m.arbitration_id & 0xFF)
        genuine = m.arbitration_id
        m.arbitration_id = (genuine & ~0xFF) | sa
        out.append((m, genuine))
    return out


def test_the_wire_names_status_pgns_from_a_foreign_source():
    """Every foreign-source status frame is one FOREIGN_STATUS event naming its id and the
    expected source; the same frames from the DBC's source address are no event (the daemon
    ignores genuine status frames)."""
    wire = DbcWire()
    for m, genuine in _status_frames(np.random.default_rng(1), 40):
        (ev,) = wire.feed(m, 1.0)
        assert ev.kind == FOREIGN_STATUS and ev.arbitration_id == m.arbitration_id
        assert f"expected 0x{genuine & 0xFF:02X}" in ev.detail, ev.detail
        m.arbitration_id = genuine
        assert wire.feed(m, 1.0) == []


def test_foreign_status_frames_are_counted_and_logged_but_no_input_fault():
    """250 foreign status frames between clean states: all counted, 12 log records (the first
    ten, then the 100th and 200th), the summary line, the metric; the watchdog stays ACTIVE
    with no fault and every state is answered."""
    loop, bus, worker = _inline_passive_loop("foreign-status")
    loop.clock = clock = _Clock(loop.clock())
    logged: list[tuple[str, str, dict]] = []
    loop.log.emit = lambda level, event, **f: logged.append((level, event, f))
    frames = iter(_status_frames(np.random.default_rng(2), 250))
    try:
        for k in range(60):
            batch = CODEC.encode_state(TruckStateFrame(seq=k, x=smooth_state(k), speed=15.0))
            if k >= 10:  # ACTIVE by then (recover_cycles 3)
                batch[2:2] = [m for m, _ in (next(frames) for _ in range(5))]
            for m in batch:
                m.timestamp = 0.0
            clock.t += 0.005
            loop.on_frames(batch, clock())
        s = loop.summary()
    finally:
        worker.stop()
        bus.shutdown()
    assert s["foreign_status_frames"] == 250
    assert loop.wd.mode == W.Mode.ACTIVE and s["mode"] == "ACTIVE"
    assert s["input_faults"] == {} and s["watchdog_faults"] == {}, s
    assert s["unknown_frames"] == 0 and s["own_id_frames"] == 0
    assert s["states"] == 60 and s["unanswered_states"] == 0
    recs = [f for level, event, f in logged if event == FOREIGN_STATUS]
    assert [r["count"] for r in recs] == [*range(1, 11), 100, 200]
    assert all(level == "warning" for level, event, _ in logged if event == FOREIGN_STATUS)
    assert all(r["id"].startswith("0x") and "from source" in r["detail"] for r in recs)
    assert "foreign status frames 250" in format_summary(s)
    got = {smp.name: smp.value for fam in StatsCollector(loop.stats).collect()
           for smp in fam.samples}
    assert got["truckhil_foreign_status_frames_total"] == 250


def test_log_due_writes_the_first_ten_then_every_nth():
    assert [n for n in range(1, 400) if log_due(n, 100)] == [*range(1, 11), 100, 200, 300]
