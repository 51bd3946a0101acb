"""The state sequence on the wire and its alias windows: the one home of the rule.

A TruckState cycle goes on the wire with its sequence number modulo :data:`SEQ_MODULUS` (15:
the P11 E2E alive counter, 0..14, shared by the cycle's five frames), and a DamperCommand names
the state it answers by the same counter (``state_seq``). State n and state n + 15 look alike,
so an answer can be attributed to n only while n + 15 is not yet on the bus. Two windows follow,
in periods (realtime: bus time; lockstep: states):

- :data:`ALIAS_CYCLES` = 14, the matching window: the damper ECU (``hil/plant_matching.py``,
  ``max_age_cycles``) and the log audit (``hil/audit``) attribute a command to the newest state
  of its sequence sent before it, if that state was sent not more than 14 periods before it;
  otherwise the command is unmatched.
- :data:`ANSWER_CYCLES` = 13, the daemon's answer window, one period inside it
  (``controller/daemon/decision.py``, ``skipped.py``): a state skipped behind fewer than 13
  newer states is answered at once with a passive fallback, behind more it is left unanswered,
  and every answer is
  re-checked right before the send to be less than 13 periods old. The period of margin is the
  answer's trip to the bus and the receiver's own timing, so whatever the daemon sends lands
  inside the 14 of the ECU and the audit, and none of its answers can alias.

The daemon's own age limit (``timing.max_state_age + timing.deadline``, controller/daemon/
config.py) stays below :data:`ALIAS_CYCLES` periods for the same reason.
"""

from __future__ import annotations

from dbc.e2e import COUNTER_MODULUS

SEQ_MODULUS = COUNTER_MODULUS  # state sequence numbers on the wire run 0..14
ALIAS_CYCLES = SEQ_MODULUS - 1  # 14: a command matches a state at most this many periods old
ANSWER_CYCLES = ALIAS_CYCLES - 1  # 13: the daemon answers a state only while younger than this
