"""The request accounting the three executors share: ids, what is outstanding and since when,
and the counts of the answers dropped (late, speculative, skipped)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .pipe import SKIPPED, Answer, RawAnswer


class RequestLedger:
    """Every request gets exactly one answer (solved, ERROR or SKIPPED), so ``outstanding``
    is exact and the executor never has more in flight than the loop allows. Base of the
    executors: the attributes are theirs (the loop reads and adds to ``late_discarded``)."""

    def __init__(self) -> None:
        self.next_id = 0  # the next request's id (ids are never reused, also across restarts)
        self.outstanding = 0  # requests sent and not yet answered
        self.oldest_sent: dict[int, float] = {}  # request id -> monotonic s it was sent
        self.late_discarded = 0  # answers read after their cycle had given up on them
        self.discarded = 0  # answers to speculative requests no longer wanted
        self.skipped = 0  # answers SKIPPED by the solver (a newer request was queued)
        self._discard: set[int] = set()

    def _new_id(self) -> int:
        """The id of the request about to be sent."""
        rid = self.next_id
        self.next_id += 1
        return rid

    def _sent(self, rid: int, now: float) -> None:
        """Request ``rid`` went out at ``now`` (monotonic s)."""
        self.outstanding += 1
        self.oldest_sent[rid] = now

    def _answered(self, rid: int, status: int) -> bool:
        """Book the answer to ``rid``; False if nobody wants it (discarded, counted)."""
        self.outstanding -= 1
        self.oldest_sent.pop(rid, None)
        if status == SKIPPED:
            self.skipped += 1
        if rid in self._discard:
            self._discard.discard(rid)
            self.discarded += 1
            return False
        return True

    def _take(self, raw: RawAnswer, clock: Callable[[], float]) -> Answer | None:
        """Book answer ``raw``: its Answer, received at ``clock()`` (monotonic s); None if
        nobody wants it (discarded)."""
        rid, s64, u, dt, cpu, status = raw
        if not self._answered(rid, status):
            return None
        return Answer(rid, s64, np.array(u), dt, status, clock(), cpu)

    def _late(self, status: int) -> None:
        """An answer nobody waited for any more (a SKIPPED one is counted as skipped only)."""
        self.late_discarded += status != SKIPPED

    def _is_for(self, ans: Answer, rid: int) -> bool:
        """Whether ``ans`` answers request ``rid``; any other answer read while waiting for it
        is late (:meth:`_late`)."""
        if ans.req_id == rid:
            return True
        self._late(ans.status)
        return False

    def _forget(self) -> None:
        """A fresh solver: nothing outstanding, nothing to discard (the counts stay)."""
        self.outstanding = 0
        self.oldest_sent.clear()
        self._discard.clear()

    def discard(self, rid: int) -> None:
        """Drop request ``rid``'s answer when it arrives, counted in ``discarded``, not as late.

        For a speculative request whose state then degraded the daemon.
        """
        self._discard.add(rid)

    def oldest_age(self, now: float) -> float:
        """Age of the oldest unanswered request.

        Args:
            now: monotonic s.

        Returns:
            s; 0 if none.
        """
        return now - min(self.oldest_sent.values()) if self.oldest_sent else 0.0
