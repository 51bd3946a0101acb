"""The bus-log audit (hil/audit/, ``truck-hil audit``) on synthetic logs with known faults."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dbc import database as dbm
from dbc.codec import Codec, CommandMode, DamperCommand
from dbc.logs import write_messages
from dbc.traffic import simulated_traffic
from hil.audit import DurationHistogram, audit_messages, percentiles_ms
from hil.cli import main as cli_main


def traffic(duration: float = 0.5, latency: float = 6e-4):
    return simulated_traffic(duration, latency=latency)


def commands(msgs):
    return [i for i, m in enumerate(msgs) if m.arbitration_id == dbm.ID_COMMAND]


def test_healthy_log_is_clean_and_latency_matches_the_timestamps():
    msgs = traffic()
    s = audit_messages(msgs).summary
    assert s["ok"] and s["states"] == s["answers"] == 100
    assert s["non_passive"] == 0 and s["unmatched_commands"] == 0 and s["e2e_errors"] == {}
    # independent: each command follows the 5th frame of its state by `latency`
    assert s["latency_ms"]["p50"] == pytest.approx(0.6, abs=1e-3)
    assert s["period_ms"]["max"] == pytest.approx(5.0, abs=1e-3)


def _replace_command(msgs, idx, forces, mode=CommandMode.ACTIVE):
    """Re-encode command frame idx with other forces (valid E2E, same counter and seq)."""
    codec = Codec()
    old = codec.decode_command(msgs[idx])
    new = codec.encode_command(DamperCommand(seq=old.seq, forces=np.asarray(forces, float),
                                             mode=mode), counter=old.counter,
                               timestamp=msgs[idx].timestamp)
    msgs[idx] = new
    return old


def test_active_force_is_non_passive_and_fails(tmp_path, capsys):
    msgs = traffic()
    i = commands(msgs)[40]
    old = _replace_command(msgs, i, np.zeros(4))
    # find the state velocity that command answers and push the force of the active sign
    codec = Codec()
    res = audit_messages(msgs)
    rec = next(r for r in res.records if r.t_bus == pytest.approx(old.timestamp))
    active = 800.0 * np.sign(rec.v_state)  # u * v > 0: energy into the suspension
    _replace_command(msgs, i, active)
    s = audit_messages(msgs, codec=codec).summary
    assert s["non_passive"] == 1 and not s["ok"]
    log = tmp_path / "bad.log"
    write_messages(log, msgs)
    assert cli_main(["audit", str(log)]) == 1
    out = capsys.readouterr().out
    assert "NON-PASSIVE" in out and "non-passive          1" in out


def test_missing_duplicated_and_corrupted_commands_are_counted(tmp_path, capsys):
    msgs = traffic()
    idx = commands(msgs)
    dup = msgs[idx[10]]
    corrupt = msgs[idx[30]]
    corrupt.data[0] ^= 0xFF
    del msgs[idx[20]]  # state 20 unanswered
    msgs.insert(idx[10] + 1, Codec().encode_command(
        Codec().decode_command(dup), counter=(dup.data[1] & 0x0F), timestamp=dup.timestamp))
    s = audit_messages(msgs).summary
    assert s["unanswered_states"] >= 2  # 20 (deleted) and 30 (corrupted)
    assert s["e2e_errors"].get("WRONG_CRC") == 1
    assert s["e2e_errors"].get("REPEATED", 0) >= 1  # the repeated frame's counter
    log = tmp_path / "faults.log"
    write_messages(log, msgs)
    assert cli_main(["audit", str(log), "--json", "--plots", str(tmp_path / "p")]) == 1
    obj = json.loads(capsys.readouterr().out)
    for key in ("states", "commands", "unmatched_commands", "unanswered_states", "non_passive",
                "fallbacks", "e2e_errors", "latency_ms", "period_ms"):
        assert key in obj
    assert obj["unanswered_states"] == s["unanswered_states"]
    assert (tmp_path / "p" / "audit_passivity.png").is_file()
    assert (tmp_path / "p" / "audit_timing.png").is_file()


def test_failsafe_frames_are_not_answers():
    msgs = traffic()
    i = commands(msgs)[-1]
    codec = Codec()
    last = codec.decode_command(msgs[i])
    msgs.append(codec.encode_command(DamperCommand(seq=last.seq, forces=np.zeros(4),
                                                   mode=CommandMode.SHUTDOWN),
                                     counter=(last.counter + 1) % 15,
                                     timestamp=msgs[-1].timestamp + 1e-3))
    s = audit_messages(msgs).summary
    assert s["ok"] and s["failsafe_frames"] == 1 and s["duplicates"] == 0
    assert s["fallbacks"] == {"shutdown": 1}


def test_percentiles_against_numpy():
    x = np.random.default_rng(1).exponential(1e-3, 5000)
    p = percentiles_ms(x)
    assert p["p99"] == pytest.approx(1e3 * np.quantile(x, 0.99))
    assert p["max"] == pytest.approx(1e3 * x.max()) and p["n"] == 5000
    assert percentiles_ms([])["p50"] is None


def test_unreadable_log_is_exit_2(tmp_path, capsys):
    assert cli_main(["audit", str(tmp_path / "nope.log")]) == 2
    assert "nope.log" in capsys.readouterr().err


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_every_log_format_gives_the_same_audit(tmp_path, suffix):
    msgs = traffic(0.3)
    ref = audit_messages(msgs).summary
    path = tmp_path / f"run{suffix}"
    write_messages(path, msgs)
    from hil.audit import audit_log

    got = audit_log(path).summary
    for key in ("states", "commands", "answers", "non_passive", "unanswered_states",
                "unmatched_commands", "e2e_errors"):
        assert got[key] == ref[key], (suffix, key)
    assert got["latency_ms"]["p50"] == pytest.approx(ref["latency_ms"]["p50"], abs=0.01)


def test_answers_later_than_the_sequence_space_are_ambiguous_not_misattributed():
    """From command 40 on the controller answers 100 ms (20 cycles) late, in order: by its
    4-bit sequence each such command would be joined to the state 15 cycles after the one it
    answers (and its passivity checked against the wrong velocity)."""
    msgs = traffic(1.0)
    idx = commands(msgs)
    for i in idx[40:]:
        msgs[i].timestamp += 0.1
    msgs.sort(key=lambda m: m.timestamp)
    res = audit_messages(msgs)
    s = res.summary
    assert s["ambiguous_commands"] > 0 and not s["ok"]
    assert s["non_passive"] == 0  # nothing was checked against a state it does not answer
    answered = [r for r in res.records if r.state_n is not None]
    # every attributed answer is to its own state: state index == the k-th command's state
    codec = Codec()
    for r in answered:
        assert r.state_seq == r.state_n % 15
    assert max(r.latency for r in answered) < 0.076
    # the simulated traffic answers state k with the passive law of state k: check the forces
    from dbc.traffic import simulated_state
    for r in answered:
        q = codec.quantize_state(simulated_state(r.state_n))
        assert np.allclose(r.v_state, q.x[11:15])


# -- attribution after skipped states (synthetic loops where the answer is known) ------------
def synth(n_states: int, skip=(), t_of=None, t_cmd=None, t0: float = 1.7e9):
    """States 0..n_states-1 (first frame at ``t_of(k)``, default every 5 ms; 5 frames 0.32 ms
    apart), answered in order by the passive law of their own (quantised) state, except the
    states in ``skip``; the answer to k at ``t_cmd(k, t_done)`` (default 0.6 ms after the
    state's last frame). Returns the frames in bus order and {command time: state answered}."""
    from dbc.traffic import C_PASSIVE, simulated_state

    plant, ctrl = Codec(), Codec()
    t_of = t_of or (lambda k: t0 + k * dbm.CYCLE)
    t_cmd = t_cmd or (lambda k, done: done + 6e-4)
    msgs, cmds = [], []
    for k in range(n_states):
        st = simulated_state(k)
        frames = plant.encode_state(st)
        for i, m in enumerate(frames):
            m.timestamp = t_of(k) + i * 3.2e-4
        msgs += frames
        if k not in skip:
            v = ctrl.quantize_state(st).x[11:15]
            cmds.append((t_cmd(k, frames[-1].timestamp), k, np.clip(-C_PASSIVE * v, -12e3, 12e3),
                         st.seq))
    cmds.sort(key=lambda c: c[0])
    truth = {}
    for t, k, f, seq in cmds:  # encoded in send order: the E2E counter runs on
        msgs.append(ctrl.encode_command(DamperCommand(seq=seq, forces=f,
                                                      mode=CommandMode.PASSIVE), timestamp=t))
        truth[round(t, 6)] = k
    msgs.sort(key=lambda m: m.timestamp)
    return msgs, truth


def attributed(res, truth):
    """(records attributed to their own state, records attributed to another one)."""
    good, bad = [], []
    for r in res.records:
        if r.state_n is not None:
            (good if truth[round(r.t_bus, 6)] == r.state_n else bad).append(r)
    return good, bad


@pytest.mark.parametrize("gap", [1, 14, 15, 40])
def test_answers_after_skipped_states_are_attributed_to_their_own_state(gap):
    """The daemon skips ``gap`` states (stale) and answers the next one at once: every answer
    is matched to its own state (the sequence wraps many times over the log), none ambiguous;
    the skipped states - and only they - are unanswered."""
    skip = set(range(100, 100 + gap)) | set(range(200, 200 + gap))
    msgs, truth = synth(320, skip)
    res = audit_messages(msgs)
    s = res.summary
    good, bad = attributed(res, truth)
    assert not bad and len(good) == 320 - len(skip)
    assert s["ambiguous_commands"] == s["out_of_order_commands"] == 0
    assert s["unmatched_commands"] == s["duplicates"] == s["non_passive"] == 0
    assert s["unanswered_states"] == len(skip) and not s["ok"]
    assert s["unanswered_runs"] == {"n": 2, "max": gap, "ge_15": 2 * (gap >= 15)}
    assert s["latency_ms"]["max"] == pytest.approx(0.6, abs=1e-3)


def test_answers_up_to_the_alias_window_are_matched_and_older_ones_unmatched():
    """Answers 60 ms late (12 periods, inside the daemon's 14-period guarantee) are matched to
    their state; with 15 states in between, the same 4-bit sequence is not confused."""
    msgs, truth = synth(200, t_cmd=lambda k, done: done + 0.060)
    res = audit_messages(msgs)
    good, bad = attributed(res, truth)
    assert not bad and len(good) == 200
    assert res.summary["ok"] and res.summary["latency_ms"]["p50"] == pytest.approx(60, abs=0.01)


def _burst(k: int, t0: float = 1.7e9) -> float:
    """States 60..89 sent 1.6 ms apart (a sender's burst), the rest every 5 ms."""
    if k < 60:
        return t0 + k * dbm.CYCLE
    if k < 90:
        return t0 + 60 * dbm.CYCLE + (k - 60) * 1.6e-3
    return t0 + 60 * dbm.CYCLE + 48e-3 + (k - 90) * dbm.CYCLE


def test_a_burst_answered_in_order_is_attributed_by_the_order():
    """Two states of one sequence inside the window (a burst), but the answers come in order:
    the previous answer rules the older one out, nothing is ambiguous."""
    msgs, truth = synth(150, t_of=_burst, t_cmd=lambda k, done: done + 2e-4)
    res = audit_messages(msgs)
    good, bad = attributed(res, truth)
    assert not bad and len(good) == 150 and res.summary["ambiguous_commands"] == 0


def test_an_answer_after_a_skip_into_a_burst_is_ambiguous():
    """The daemon skips 60..84 of a burst and answers 85: states 70 and 85 carry its sequence,
    both inside the window and after the last answer (59): it cannot be told, is not checked,
    and the audit fails. So it stays for the answers that follow while the state 15 before
    each is still inside the window (an in-order answerer 15 states behind fits them too);
    after that they are matched again, and nothing is attributed to a wrong state."""
    msgs, truth = synth(150, skip=set(range(60, 85)), t_of=_burst,
                        t_cmd=lambda k, done: done + 2e-4)
    res = audit_messages(msgs)
    s = res.summary
    good, bad = attributed(res, truth)
    amb = [truth[round(r.t_bus, 6)] for r in res.records if r.ambiguous]
    assert not bad and not s["ok"] and s["ambiguous_commands"] == len(amb)
    assert amb[0] == 85 and amb == list(range(85, 85 + len(amb))) and amb[-1] < 110
    assert all(r.margin is None for r in res.records if r.ambiguous)
    assert {r.state_n for r in good} >= set(range(110, 150))


def test_a_stall_between_pick_up_and_send_is_caught_and_resolved_by_the_answer_order():
    """The daemon stalls 103 ms after picking up state 30, then sends its answers to 30..50 in
    a rush: the answers to 30..35 carry the sequence of 45..50, which were sent before them.
    The following answers (36.. < 50) show it: 30..35 are attributed by the order, flagged
    ambiguous (older than the 14-period window) and not checked; 36 (72 ms old, nothing newer
    with its sequence) is unmatched; 37..50 are matched to their own states; nothing is
    attributed to a wrong state."""
    t0 = 1.7e9

    def t_cmd(k, done):
        if 30 <= k <= 50:
            return t0 + 30 * dbm.CYCLE + 0.103 + (k - 30) * 1e-4
        return done + 6e-4

    msgs, truth = synth(200, t_cmd=t_cmd)
    res = audit_messages(msgs)
    s = res.summary
    good, bad = attributed(res, truth)
    assert not bad
    amb = sorted(truth[round(r.t_bus, 6)] for r in res.records if r.ambiguous)
    assert amb == [30, 31, 32, 33, 34, 35]
    assert {r.state_n for r in good} == set(range(200)) - set(amb) - {36}
    assert s["unmatched_commands"] == 1 and s["unanswered_states"] == 7
    assert s["out_of_order_commands"] == 0 and s["duplicates"] == 0 and not s["ok"]


def test_an_answer_to_an_older_state_than_the_previous_is_out_of_order():
    """Answers ..., 11 -> sent after 12 (in-sequence E2E counters): the daemon answers in order,
    so this cannot be a clean log; 11 is flagged, not credited."""
    t0 = 1.7e9

    def t_cmd(k, done):
        return done + (6e-3 if k == 11 else 6e-4)  # 11 answered after 12's answer

    msgs, truth = synth(60, t_cmd=t_cmd)
    res = audit_messages(msgs)
    s = res.summary
    good, bad = attributed(res, truth)
    assert not bad and s["out_of_order_commands"] == 1 and not s["ok"]
    assert s["unanswered_states"] == 1
    assert next(r for r in res.records if r.out_of_order).state_n is None
    assert t0  # (t0 documents the time base of the log)


def test_duration_histogram_percentiles_match_numpy_in_fixed_memory():
    """The streaming audits (the plant's, the soak's) keep latency and period in fixed 10 us
    bins: percentiles within half a bin (5 us) of numpy's on the samples, also in a sparse
    tail, exact count and max, and the same array however many samples."""
    rng = np.random.default_rng(3)
    x = np.concatenate([rng.exponential(1.5e-3, 20000), [0.0, -1e-6, 0.75]])
    h = DurationHistogram()
    size = h.counts.nbytes
    for v in x:
        h.add(float(v))
    s = h.summary()
    assert s["n"] == x.size and s["max"] == pytest.approx(750.0)
    for key, q in (("p50", 50), ("p99", 99), ("p999", 99.9)):
        assert s[key] == pytest.approx(1e3 * np.percentile(x, q), abs=0.0051), key
    sparse = DurationHistogram()
    tail = np.concatenate([rng.normal(1e-3, 1e-4, 1197), [4e-3, 9e-3, 20e-3]])
    for v in tail:
        sparse.add(float(v))
    for key, q in (("p50", 50), ("p99", 99), ("p999", 99.9)):
        assert sparse.summary()[key] == pytest.approx(1e3 * np.percentile(tail, q),
                                                      abs=0.0051), key
    assert h.counts.nbytes == size and DurationHistogram().summary()["p50"] is None


# -- the streaming audit (StreamAudit): the same verdicts in bounded memory ------------------
def _long_log(n: int = 4000, t0: float = 1.7e9):
    """n states (20 s) with every fault the attribution must resolve, spread over the log so
    that the streaming audit fixes its choices and forgets states in between: three stalls
    (answers 103 ms late in a rush, as in the stall test), two skips (stale states), answers
    60 ms late, a burst, then a corrupted, a deleted and a copied command."""
    stalls = (300, 1700, 3100)

    def t_of(k):
        if 2400 <= k < 2430:  # a burst: 1.6 ms apart
            return t0 + 2400 * dbm.CYCLE + (k - 2400) * 1.6e-3
        return t0 + k * dbm.CYCLE - (30 * (dbm.CYCLE - 1.6e-3) if k >= 2430 else 0.0)

    def t_cmd(k, done):
        for s in stalls:
            if s <= k <= s + 20:
                return t_of(s) + 16e-4 + 0.103 + (k - s) * 1e-4
        if 1000 <= k < 1100:
            return done + 0.060
        return done + 6e-4

    msgs, truth = synth(n, skip=set(range(900, 940)) | set(range(2000, 2003)), t_of=t_of,
                        t_cmd=t_cmd, t0=t0)
    idx = commands(msgs)  # edited from the end: the indices before stay valid
    dup = msgs[idx[2600]]
    msgs.insert(idx[2600] + 1, Codec().encode_command(
        Codec().decode_command(dup), counter=(dup.data[1] & 0x0F), timestamp=dup.timestamp))
    del msgs[idx[1500]]
    msgs[idx[500]].data[0] ^= 0xFF
    return msgs, truth


def _same_record(a, b):
    return (a.t_bus, a.mode, a.state_n, a.duplicate, a.ambiguous, a.out_of_order, a.e2e) == \
        (b.t_bus, b.mode, b.state_n, b.duplicate, b.ambiguous, b.out_of_order, b.e2e) and \
        (a.margin == b.margin) and (a.latency == b.latency)


def test_streaming_audit_gives_the_whole_log_audit_record_for_record():
    """StreamAudit (answer order fixed 2 s back, states forgotten after, histograms) on a 20 s
    log with stalls, skips, late answers, a burst and corrupted / deleted / copied commands:
    every record the same as the whole-log audit's, in the same order, every count the same,
    and the percentiles within half a 10 us bin."""
    from hil.audit import StreamAudit

    msgs, truth = _long_log()
    whole = audit_messages(msgs)
    got = []
    audit = StreamAudit(on_record=got.append)
    for m in msgs:
        audit.feed(m)
    res = audit.finish()
    assert audit._lo > 2500  # it forgot states as it went (the log has 4000)
    assert not res.records and res.state_times.size == 0  # it kept none
    assert len(got) == len(whole.records)
    assert all(_same_record(a, b) for a, b in zip(got, whole.records, strict=True))
    good, bad = attributed(whole, truth)
    assert not bad and len(good) > 3800
    w, s = whole.summary, res.summary
    assert w["ambiguous_commands"] >= 18 and w["duplicates"] == 1 and w["unanswered_runs"]["n"] > 5
    for key in w:
        if key not in ("latency_ms", "period_ms"):
            assert s[key] == w[key], key
    for key in ("latency_ms", "period_ms"):
        assert s[key]["n"] == w[key]["n"] and s[key]["max"] == pytest.approx(w[key]["max"])
        for q in ("p50", "p99", "p999"):
            assert s[key][q] == pytest.approx(w[key][q], abs=0.0051), (key, q)
    assert res.first_state_t == pytest.approx(whole.state_times[0])


def test_fixed_lag_answer_order_equals_the_whole_chain():
    """AnswerChain.decide in steps of the streaming audit (fix what is 2 s back) gives the choices
    of the Viterbi pass over the whole chain (resolve_answers), on chains with stalls: the
    best path's prefix has settled long before 2 s."""
    from hil.audit import AnswerChain, resolve_answers

    rng = np.random.default_rng(5)
    for trial in range(5):
        n = 3000
        t_state = np.arange(n + 60) * dbm.CYCLE
        t_cmd, cands = [], []
        k = 45
        lag = 0.0
        while k < n:
            if rng.random() < 0.01:
                lag = rng.uniform(0.0, 0.12)  # a stall: answers late, for a while
            elif rng.random() < 0.1:
                lag = 0.0
            t = t_state[k] + 6e-4 + lag
            newest = max(j for j in range(k, min(k + 60, n + 60)) if t_state[j] <= t
                         and j % 15 == k % 15)
            cands.append([newest - 15 * i for i in range(4)])
            t_cmd.append(t)
            k += 1 + int(rng.random() < 0.05)
        whole = resolve_answers(t_cmd, cands, t_state, 0.07)
        chain, got = AnswerChain(0.07), []
        for t, c in zip(t_cmd, cands, strict=True):
            chain.add(t, c, t_state)
            if chain.t[-1] - chain.t[0] > 4.0:
                got += chain.decide(int(np.searchsorted(np.array(chain.t), chain.t[-1] - 2.0)))
        got += chain.decide(len(chain.t))
        assert got == whole, trial
        assert any(w != 0 for w in whole)  # some answers were attributed to an older state


def _endless(n_cycles: int, t0: float = 1.7e9):
    """A healthy loop of n_cycles, generated frame by frame (nothing held)."""
    from dbc.traffic import C_PASSIVE, simulated_state

    plant, ctrl = Codec(), Codec()
    for k in range(n_cycles):
        st = simulated_state(k % 1000)
        st.seq = k % 15
        frames = plant.encode_state(st)
        for i, m in enumerate(frames):
            m.timestamp = t0 + k * dbm.CYCLE + i * 3.2e-4
            yield m
        v = ctrl.quantize_state(st).x[11:15]
        yield ctrl.encode_command(DamperCommand(seq=st.seq, forces=-C_PASSIVE * v,
                                                mode=CommandMode.PASSIVE),
                                  timestamp=frames[-1].timestamp + 6e-4)


def test_streaming_audit_memory_does_not_grow_with_the_log():
    """Peak Python memory of the streaming audit (tracemalloc) on a 10 s and a 40 s log: the
    4x longer log costs less than 0.5 MB more (the whole-log audit holds about 1 kB per
    command: 6 MB more for the 6000 commands)."""
    import tracemalloc

    from hil.audit import StreamAudit

    peaks = []
    for n in (2000, 8000):
        audit = StreamAudit()
        tracemalloc.start()
        for m in _endless(n):
            audit.feed(m)
        s = audit.finish().summary
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
        assert s["ok"] and s["states"] == s["answers"] == n, s["violations"]
    assert peaks[1] - peaks[0] < 0.5e6, peaks


def test_cli_stream_gives_the_same_audit_and_command_table(tmp_path, capsys):
    """``truck-hil audit --stream`` on the 20 s faulty log: the same counts as the whole-log
    audit, the same per-command CSV row for row (written as the audit goes), exit 1 for the
    violations; ``--stream --plots`` is refused with exit 2 and says why."""
    import csv

    msgs, _ = _long_log()
    log = tmp_path / "long.log"
    write_messages(log, msgs)
    out = {}
    for mode in ("whole", "stream"):
        extra = ["--stream"] if mode == "stream" else []
        table = tmp_path / f"{mode}.csv"
        assert cli_main(["audit", str(log), "--json", "--commands", str(table), *extra]) == 1
        out[mode] = (json.loads(capsys.readouterr().out), list(csv.reader(open(table))))
    (w, wrows), (s, srows) = out["whole"], out["stream"]
    for key in ("states", "commands", "unmatched_commands", "duplicates", "ambiguous_commands",
                "unanswered_states", "unanswered_runs", "non_passive", "e2e_errors", "modes"):
        assert s[key] == w[key], key
    assert srows == wrows and len(wrows) == 1 + w["commands"]
    assert wrows[0][:4] == ["t", "state", "state_seq", "latency_ms"]
    assert cli_main(["audit", str(log), "--stream", "--plots", str(tmp_path / "p")]) == 2
    assert "--plots needs every record" in capsys.readouterr().err


def test_unanswered_runs_are_located_and_tell_a_controller_stall_from_a_machine_stall():
    """``unanswered_at`` lists each run of unanswered states with its time and the longest
    silences around it. The controller silent for 20 states while the plant runs: a command
    gap of ~21 periods beside a 5 ms state gap. The whole machine stopped for 100 ms after
    state 300 (no states, the answer 100 ms late, unmatched): both gaps ~105 ms."""
    t0 = 1.7e9

    def t_of(k):
        return t0 + k * dbm.CYCLE + (0.1 if k > 300 else 0.0)

    def t_cmd(k, done):
        return done + (0.1 if k == 300 else 6e-4)

    msgs, _ = synth(400, skip=set(range(100, 120)), t_of=t_of, t_cmd=t_cmd)
    s = audit_messages(msgs).summary
    (ctrl, machine) = s["unanswered_at"]
    assert ctrl["states"] == 20 and ctrl["t_s"] == pytest.approx(0.5, abs=1e-6)
    assert ctrl["max_state_gap_ms"] == pytest.approx(5.0, abs=0.01)
    assert ctrl["max_command_gap_ms"] == pytest.approx(21 * 5.0, abs=0.01)
    assert machine["states"] == 1 and machine["t_s"] == pytest.approx(1.5, abs=1e-6)
    assert machine["max_state_gap_ms"] == pytest.approx(105.0, abs=0.01)
    # 299's answer (0.6 ms after it) to 300's late one (100 ms after 300, 5 ms later)
    assert machine["max_command_gap_ms"] == pytest.approx(104.4, abs=0.01)
    assert s["unanswered_runs"] == {"n": 2, "max": 20, "ge_15": 1}


def test_unanswered_at_keeps_the_longest_runs_in_time_order():
    """60 single skipped states, then a run of 3: 61 runs, the 50 listed are the longest
    (the run of 3 and the 49 earliest single ones), in time order."""
    from hil.audit import UNANSWERED_LISTED

    skip = {10 * k for k in range(1, 61)} | {700, 701, 702}
    msgs, _ = synth(720, skip=skip)
    s = audit_messages(msgs).summary
    at = s["unanswered_at"]
    assert s["unanswered_runs"]["n"] == 61 and len(at) == UNANSWERED_LISTED == 50
    assert [u["t_s"] for u in at] == sorted(u["t_s"] for u in at)
    assert at[-1]["states"] == 3 and at[-1]["t_s"] == pytest.approx(3.5, abs=1e-6)
    assert [u["t_s"] for u in at[:-1]] == pytest.approx([0.05 * k for k in range(1, 50)])


# -- non-passive split: active (u v > 0) vs passive outside the realisable region ---------------
def _rec(forces, v, margin: float):
    from hil.audit import Record

    return Record(t_bus=0.0, mode="FALLBACK_DEADLINE_MISS", state_seq=0, state_n=0,
                  latency=0.001, margin=margin, forces=np.asarray(forces, dtype=float),
                  v_state=np.asarray(v, dtype=float))


def test_audit_tells_active_from_outside_the_region():
    from hil.audit import Record, RecordTally

    tally = RecordTally(tolerance=8.0)
    v = np.array([0.07, 1.04, -1.44, -2.32])
    tally.add(_rec([-1088, -15456, 0, 0], v, -3600.0))  # passive, under c_min |v|
    tally.add(_rec([-1088, -15456, 16, 0], v, -3584.0))  # +16 N at v < 0: still passive
    tally.add(_rec([-1088, -15456, -16, 0], v, -3616.0))  # -16 N at v < 0: active
    tally.add(_rec([-1088, -15456, 3600, 5800], v, -2.0))  # inside the tolerance: fine
    tally.add(Record(t_bus=0.0, mode="FALLBACK_DEADLINE_MISS", state_seq=0, state_n=0,
                     margin=-100.0))  # no forces or velocity: counted as non-passive only
    s = tally.summary(n_states=5, unanswered=0)
    assert s["non_passive"] == 4
    assert s["non_passive_active"] == 1 and s["non_passive_outside_region"] == 2
    assert not s["ok"]


def test_audit_split_is_zero_when_every_command_is_in_the_region():
    from hil.audit import RecordTally

    tally = RecordTally(tolerance=8.0)
    tally.add(_rec([-100, 100, 0, 0], [0.01, -0.01, 0.0, 0.0], 0.0))
    s = tally.summary(n_states=1, unanswered=0)
    assert s["non_passive"] == s["non_passive_active"] == s["non_passive_outside_region"] == 0
    assert s["ok"]


def test_log_audit_splits_non_passive_by_the_answered_states_velocity(tmp_path, capsys):
    """From a bus log: one fallback with 0 N on every damper (passive, under c_min |v| where the
    state moves) and one command with a force of the active sign; the split is computed here
    from the decoded state velocities and the region (independent of the audit's margin)."""
    from plant.damper_region import PassivityRegion
    from plant.params import load_params

    region = PassivityRegion.from_params(load_params().dampers)
    msgs = traffic()
    idx = commands(msgs)
    base = {r.t_bus: r for r in audit_messages(msgs).records if r.mode}
    fast = [i for i in idx[5:] if np.abs(base[msgs[i].timestamp].v_state).max() > 0.01]
    i_zero, i_active = fast[0], fast[1]
    v_zero = base[msgs[i_zero].timestamp].v_state
    v_act = base[msgs[i_active].timestamp].v_state
    _replace_command(msgs, i_zero, np.zeros(4), CommandMode.FALLBACK_DEADLINE_MISS)
    _replace_command(msgs, i_active, 800.0 * np.sign(v_act))
    s = audit_messages(msgs).summary
    # the independent expectation: the quantised state velocity and the region
    assert np.all(np.zeros(4) * v_zero <= 0.0)
    assert region.margin(v_zero, np.zeros(4)).min() < -8.0
    assert ((800.0 * np.sign(v_act)) * v_act > 0).any()
    assert s["non_passive"] == 2
    assert s["non_passive_active"] == 1 and s["non_passive_outside_region"] == 1
    log = tmp_path / "split.log"
    write_messages(log, msgs)
    assert cli_main(["audit", str(log)]) == 1
    out = capsys.readouterr().out
    assert "1 active u*v > 0, 1 passive outside the region" in out


@pytest.mark.parametrize("mode", [CommandMode.FAILSAFE_NO_INPUT,
                                  CommandMode.FAILSAFE_INVALID_INPUT, CommandMode.SHUTDOWN])
def test_failsafe_requests_answer_no_state(mode):
    """A fail-safe request (zero forces) in place of a state's answer is counted as a
    fail-safe frame and left out of the join: that state is unanswered, nothing non-passive."""
    msgs = traffic()
    i = commands(msgs)[40]
    _replace_command(msgs, i, np.zeros(4), mode)
    s = audit_messages(msgs).summary
    assert s["failsafe_frames"] == 1 and s["modes"][mode.name] == 1
    assert s["answers"] == 99 and s["unanswered_states"] == 1
    assert s["non_passive"] == 0 and s["unmatched_commands"] == 0


def _held_state_traffic():
    """40 lockstep states and answers, the plant held 60 ms between two frames of state 20
    (and its answer after them); and the truth of which command answers which state."""

    def t_of(k):
        return 1.7e9 + k * dbm.CYCLE + (0.06 if k > 20 else 0.0)

    def t_cmd(k, done):  # state 20 answered after its last frames, as in lockstep
        return done + 6e-4 + (0.06 if k == 20 else 0.0)

    msgs, truth = synth(40, t_of=t_of, t_cmd=t_cmd)
    for m in msgs:  # state 20's last two frames after the stop
        if m.arbitration_id != dbm.ID_COMMAND and 1.7e9 + 20 * dbm.CYCLE + 6e-4 < \
                m.timestamp < 1.7e9 + 21 * dbm.CYCLE:
            m.timestamp += 0.06
    msgs.sort(key=lambda m: m.timestamp)
    return msgs, truth


def test_a_state_held_between_two_of_its_frames_is_one_state_with_the_lockstep_spread():
    """Lockstep: the plant may be held between two frames of a state (the machine stopped it
    for 60 ms). The default receiver spread (10 periods) splits that state and its answer goes
    out of order; with the daemon's lockstep spread (hil.rig passes it) it is one state,
    answered in order, as the daemon saw it."""
    from controller.daemon.loop_base import LOCKSTEP_MAX_SPREAD

    msgs, truth = _held_state_traffic()
    window = 1.0  # the rig's lockstep matching window (2 x lockstep_wait)
    split = audit_messages(msgs, max_age=window).summary
    assert split["states"] == 39 and split["out_of_order_commands"] == 1, split
    res = audit_messages(msgs, max_age=window, max_spread=LOCKSTEP_MAX_SPREAD)
    a = res.summary
    assert a["states"] == a["answers"] == 40 and a["out_of_order_commands"] == 0, a
    good, bad = attributed(res, truth)
    assert len(good) == 40 and not bad
    # the rig's audit of a lockstep run takes that spread (and of a real-time run the default)
    from types import SimpleNamespace

    from hil.rig import _audit_run
    from plant.params import load_params

    cfg = SimpleNamespace(period=dbm.CYCLE, lockstep_wait=window / 2)
    assert _audit_run(msgs, load_params(), "lockstep", cfg).summary["states"] == 40
    assert _audit_run(msgs, load_params(), "realtime", cfg).summary["states"] == 39
    with pytest.raises(ValueError, match="max_spread"):
        audit_messages(msgs, max_spread=0.0)


def test_clock_window_is_the_daemon_guarantee_in_real_time_and_the_wait_in_lockstep():
    from controller.daemon.loop_base import LOCKSTEP_MAX_SPREAD
    from hil.audit import ALIAS_CYCLES, clock_window

    assert clock_window("realtime") == (ALIAS_CYCLES * dbm.CYCLE, None)
    assert clock_window("realtime", period=0.01).max_age == pytest.approx(ALIAS_CYCLES * 0.01)
    assert clock_window("lockstep", lockstep_wait=0.3) == (0.6, LOCKSTEP_MAX_SPREAD)
    with pytest.raises(ValueError, match="clock must be one of.*'wallclock'"):
        clock_window("wallclock")


@pytest.mark.parametrize("stream", [False, True])
def test_audit_cli_clock_lockstep_keeps_a_held_state_whole(tmp_path, capsys, stream):
    """``truck-hil audit --clock lockstep`` audits a lockstep log with that clock's window:
    the state held between its frames is one state, every answer in order (exit 0); the
    default real-time window splits it (exit 1)."""
    msgs, _ = _held_state_traffic()
    log = tmp_path / "lockstep.log"
    write_messages(log, msgs)
    extra = ["--stream"] if stream else []
    assert cli_main(["audit", str(log), "--json", *extra]) == 1
    split = json.loads(capsys.readouterr().out)
    assert split["states"] == 39 and not split["ok"], split
    assert cli_main(["audit", str(log), "--json", "--clock", "lockstep", *extra]) == 0
    whole = json.loads(capsys.readouterr().out)
    assert whole["states"] == whole["answers"] == 40 and whole["ok"], whole
    assert cli_main(["audit", str(log), "--clock", "lockstep", "--lockstep-wait", "0"]) == 2
    assert "--lockstep-wait must be > 0 s, got 0" in capsys.readouterr().err
