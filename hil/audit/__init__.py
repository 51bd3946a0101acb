"""The passivity and timing audit of every damper command, from a bus log alone.

``audit_messages(messages)`` reads the frames of a recorded bus log (candump .log, .asc, .blf,
any python-can format via dbc.logs), checks every frame with the DBC (E2E, range; frames and
states assembled by dbc.audit.LogFrames), attributes every DamperCommand to the
TruckState cycle it answers (same 4-bit sequence number, the newest such state completed before
it and not more than 14 periods before it; the answer order resolves what the sequence cannot,
see ``audit_messages``), and for each command computes its latency (command timestamp -
timestamp of the frame that completed the state), its passivity margin
(``PassivityRegion.margin`` at the damper velocity of that state as decoded, min over the four
dampers, N), its mode and reason.

``StreamAudit`` is that audit one frame at a time in bounded memory (``audit_messages`` is
it with every record kept): the soak's final audit and ``truck-hil audit --stream``, for logs
of hours.

Commands with mode FAILSAFE_NO_INPUT, FAILSAFE_INVALID_INPUT or SHUTDOWN (zero forces, "apply
your own fail-safe law") do not answer a state: they are counted as ``failsafe_frames`` and left
out of the join checks.

The audit object (``RecordTally``, ``summarize_records``), shared by ``truck-hil audit
--json``, ``truck-hil demo --json`` (key ``audit``), the plant node's summary and the soak
report::

    states, commands, answers, unmatched_commands, duplicates, ambiguous_commands,
    out_of_order_commands, unanswered_states, unanswered_runs, unanswered_at (the last two:
    log audit only; StreamAudit._close_run), non_passive, non_passive_active,
    non_passive_outside_region, margin_min_N, tolerance_N,
    failsafe_frames, modes (mode -> count), fallbacks (reason -> count),
    e2e_errors (kind -> count), latency_ms, period_ms ({p50, p99, p999, max, n}), ok,
    violations (list of text)

A command is non-passive when its margin is below ``-tolerance`` (default: half the DBC force
resolution, 8 N: the daemon checks the quantised forces against the region, so a force at the
region's edge may sit up to half a step outside it; a force of the active sign is always more
than that outside). ``non_passive`` splits into ``non_passive_active`` (a damper's force has
the active sign, u v > 0 exactly, at the answered state's velocity: a safety violation) and
``non_passive_outside_region`` (every force passive, u v <= 0, but one outside the realisable
region beyond the tolerance, e.g. 0 N under the minimum force c_min |v|: the damper saturates
it onto the region); a record without forces or velocity counts in neither. ``ok`` is False
on any non-passive, unmatched, duplicated, ambiguous or out-of-order command or any
unanswered state (a state the daemon skipped as stale is a cycle without a command, like any
other).

Where it lives (one module per concern, every name re-exported here):

- ``records``: the command ``Record``, ``is_answer`` (fail-safe requests are no answers),
  ``force_tolerance``, ``AuditResult``;
- ``matching``: which state a command answers (``ALIAS_CYCLES``, candidates of its sequence,
  the answer order: ``AnswerChain``, ``resolve_answers``);
- ``tally``: the passivity judgement and the audit object (``RecordTally``,
  ``summarize_records``);
- ``durations``: timing statistics (``percentiles_ms``, ``ExactDurations``,
  ``DurationHistogram``, ``Periods``);
- ``stream``: ``StreamAudit`` and the entry points ``audit_messages``, ``audit_log``,
  ``stream_log``;
- ``report``: text and plots (``format_summary``, ``format_percentiles``, ``command_row``,
  ``save_audit_plots``).
"""

from hil.audit.durations import (
    PERCENTILES,
    DurationHistogram,
    ExactDurations,
    Periods,
    percentiles_ms,
)
from hil.audit.matching import (
    ALIAS_CYCLES,
    CANDIDATES,
    CLOCKS,
    AnswerChain,
    AuditWindow,
    clock_window,
    newest_candidates,
    resolve_answers,
)
from hil.audit.records import (
    FAILSAFE_REQUEST,
    AuditResult,
    Record,
    force_tolerance,
    forces_of,
    is_answer,
)
from hil.audit.report import (
    SHOWN_RUNS,
    command_row,
    format_percentiles,
    format_summary,
    save_audit_plots,
)
from hil.audit.stream import (
    REORDER_SLACK_S,
    STALL_CONTEXT_S,
    STREAM_LAG_S,
    UNANSWERED_LISTED,
    StreamAudit,
    audit_log,
    audit_messages,
    stream_log,
)
from hil.audit.tally import RecordTally, summarize_records

__all__ = [
    "ALIAS_CYCLES", "CANDIDATES", "CLOCKS", "FAILSAFE_REQUEST", "PERCENTILES", "REORDER_SLACK_S",
    "SHOWN_RUNS", "STALL_CONTEXT_S", "STREAM_LAG_S", "UNANSWERED_LISTED", "AnswerChain",
    "AuditResult", "AuditWindow", "DurationHistogram", "ExactDurations", "Periods", "Record",
    "RecordTally", "StreamAudit", "audit_log", "audit_messages", "clock_window", "command_row",
    "force_tolerance", "forces_of", "format_percentiles", "format_summary", "is_answer",
    "newest_candidates", "percentiles_ms", "resolve_answers", "save_audit_plots", "stream_log",
    "summarize_records",
]
